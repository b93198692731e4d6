"""Benchmark of the compiled transient kernel and the batched margins against their references.

    PYTHONPATH=. python tools/bench_kernel.py [--quick]

Prints (case 3 initial, 5 s design wind, noise on, seed 1):

* transient: compiled single run (ms), compiled batch of 1024 (ms/run), the numpy reference single
  run (ms), the ratios numpy/compiled; the cost of packing a table (``pack_tables``, compiled) and
  what ``law.design`` (Python) would cost instead;
* margins: ms per set with the batched refinement and with the scalar (brentq) reference, ratio;
* first-call JIT cost, each in a fresh process: with an empty cache (compile + write) and with the
  cache just written (load). A temporary NUMBA_CACHE_DIR is used for both, so the in-tree cache of the
  checkout is neither used nor disturbed.

Timings are the median of repeated calls (best-of also shown): small numpy timings have slow tails
on this machine (OpenBLAS threading, OPENBLAS_CORETYPE).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_FIRST_CALL = r"""
import json, time
t0 = time.perf_counter()
from acldt_opt.analysis.kernel_transient import simulate_compiled
from acldt_opt.analysis.margins import MarginEngine, load_bands
from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from plant_sim.vehicle import default_vehicle
t_import = time.perf_counter() - t0
case = get_case(3); pm = case_plant(case, default_vehicle())
table = fsw_table(case, case.point("initial").params, pm)
eng = MarginEngine(pm, load_bands(3))
t1 = time.perf_counter(); simulate_compiled(pm, table); t_tr = time.perf_counter() - t1
t1 = time.perf_counter(); simulate_compiled(pm, table); t_tr2 = time.perf_counter() - t1
t1 = time.perf_counter(); simulate_compiled(pm, [table] * 4); t_b = time.perf_counter() - t1
t1 = time.perf_counter(); eng.margins(table); t_m = time.perf_counter() - t1
print(json.dumps({"import": t_import, "transient_first": t_tr, "transient_second": t_tr2,
                  "batch_first": t_b, "margins_first": t_m}))
"""


def timed(fn, repeat: int) -> tuple[float, float]:
    """(median, best) wall time of ``repeat`` calls (s)."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(min(ts))


def first_call(cache_dir: str) -> dict[str, float]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--no-jit-cost", action="store_true", help="skip the fresh-process JIT measurements")
    args = ap.parse_args(argv)

    from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
    from acldt_opt.analysis.kernel_transient import simulate_compiled
    from acldt_opt.analysis.margins import MarginEngine, load_bands
    from acldt_opt.analysis.transient import TransientConfig, simulate
    from flight_sw import law
    from flight_sw.kernel import pack_tables
    from plant_sim.vehicle import default_vehicle

    case = get_case(3)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("initial").params, pm)
    cfg = TransientConfig()
    q = args.quick
    simulate_compiled(pm, table, cfg)  # JIT (or cache load) outside the timings

    single, single_best = timed(lambda: simulate_compiled(pm, table, cfg), 20 if q else 100)
    batch = [table] * 1024
    tb, tb_best = timed(lambda: simulate_compiled(pm, batch, cfg), 2 if q else 5)
    ref, ref_best = timed(lambda: simulate(pm, table, cfg), 3 if q else 7)
    T = pm.vehicle.timing.sample_period_s
    design, _ = timed(lambda: law.design([table], T), 50)
    packing, _ = timed(lambda: pack_tables([table], T), 200)
    a = simulate(pm, table, cfg).max_alpha_deg[0]
    b = simulate_compiled(pm, table, cfg).max_alpha_deg[0]

    print("transient: case 3 initial, 5 s, RK4 5 ms, 7 modes, noise on (seed 1), float64 law")
    print(f"  numpy reference, single      {1e3 * ref:9.3f} ms/run   (best {1e3 * ref_best:.3f})")
    print(f"  compiled, single             {1e3 * single:9.3f} ms/run   (best {1e3 * single_best:.3f})"
          f"   {ref / single:7.0f}x the numpy single")
    print(f"  compiled, batch of 1024      {1e3 * tb / 1024:9.3f} ms/run   (best {1e3 * tb_best / 1024:.3f})"
          f"   {ref / (tb / 1024):7.0f}x the numpy single")
    print(f"    table packing: pack_tables {1e3 * packing:.3f} ms/table "
          f"(law.design would be {1e3 * design:.3f})")
    print(f"  Max α numpy {a!r}  compiled {b!r}  rel diff {abs(b / a - 1):.1e}")

    eng_new = MarginEngine(pm, load_bands(3))
    eng_old = MarginEngine(pm, load_bands(3), refine="scalar")
    eng_new.margins(table)
    m_new, m_new_best = timed(lambda: eng_new.margins(table), 50 if q else 300)
    m_old, m_old_best = timed(lambda: eng_old.margins(table), 10 if q else 50)
    print()
    print(f"margins (five, every crossing refined), grid of {len(eng_new.omega)} frequencies")
    print(f"  batched refinement (default) {1e3 * m_new:9.3f} ms/set   (best {1e3 * m_new_best:.3f})")
    print(f"  scalar brentq (reference)    {1e3 * m_old:9.3f} ms/set   (best {1e3 * m_old_best:.3f})"
          f"   ratio {m_old / m_new:.1f}x")

    if not args.no_jit_cost:
        with tempfile.TemporaryDirectory(prefix="numba_cache_") as d:
            cold = first_call(d)
            warm = first_call(d)
        print()
        print("first calls in a fresh process (s): import of the kernel modules, first single transient,"
              " first batch (the lockstep path), first margins")
        for name, r in (("no on-disk cache (compile+write)", cold), ("on-disk cache (load)", warm)):
            print(f"  {name:34s} import {r['import']:5.2f}   single {r['transient_first']:5.2f}"
                  f"   batch {r['batch_first']:5.2f}   margins {r['margins_first']:5.2f}"
                  f"   (second single {1e3 * r['transient_second']:.2f} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
