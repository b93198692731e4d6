"""The in-process evaluator's speed, with the ratios against baselines measured in
the same run.

Measured on case 3's initial point (5 s design wind, noise on, seed 1, float64 law):

* the compiled transient (:mod:`acldt_opt.analysis.kernel_transient`), one run alone and per run in a
  batch of 1024, against the readable numpy path (:func:`acldt_opt.analysis.transient.simulate`) — the
  reference that a test holds the kernel to;
* the five margins of one table with the batched refinement (the default), against the scalar
  brentq refinement kept as the reference;
* the first call's cost in a fresh process, with an empty on-disk JIT cache (compile and write) and
  with the cache just written (load); a temporary ``NUMBA_CACHE_DIR`` keeps the checkout's cache out
  of it;
* (``acldt bench --optimize`` adds both optimisers on case 3: :mod:`acldt_opt.optimize.optimizer_benchmark`).

Timings are medians of repeated calls (the best is shown too): small numpy timings have slow tails on
this machine (OpenBLAS threading). A benchmark, not a test: it prints figures, it asserts nothing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from plant_sim.vehicle import default_vehicle

from .cases import get_case
from .evaluator import InProcessEvaluator
from .transient import TransientConfig, simulate

_FIRST_CALL = r"""
import json, time
t0 = time.perf_counter()
from acldt_opt.analysis.cases import get_case
from acldt_opt.analysis.evaluator import InProcessEvaluator
t_import = time.perf_counter() - t0
case = get_case(3)
ev = InProcessEvaluator(case)
table = ev.table(case.point("initial").params)
t1 = time.perf_counter(); ev.transients([table]); t_single = time.perf_counter() - t1
t1 = time.perf_counter(); ev.transients([table] * 4); t_batch = time.perf_counter() - t1
t1 = time.perf_counter(); ev.margins([table]); t_margins = time.perf_counter() - t1
print(json.dumps({"import_s": t_import, "single_s": t_single, "batch_s": t_batch, "margins_s": t_margins}))
"""


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    """The shortest wall time of ``repeat`` calls of ``fn`` (s)."""
    return timed(fn, repeat)[1]


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(median, best) wall time of ``repeat`` calls of ``fn`` (s)."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(min(ts))


def first_call(cache_dir: str) -> dict[str, float]:
    """The first evaluator calls in a fresh process using ``cache_dir`` as the JIT cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, check=True, capture_output=True,
                         text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def measure(quick: bool = False, jit: bool = True) -> dict[str, Any]:
    """Every figure of the benchmark (ms unless the key says otherwise)."""
    case = get_case(3)
    cfg = TransientConfig()
    ev = InProcessEvaluator(case, default_vehicle(), cfg)
    table = ev.table(case.point("initial").params)
    ev.transients([table])  # JIT (or cache load) outside the timings
    ev.margins([table])
    single, single_best = timed(lambda: ev.transients([table]), 20 if quick else 100)
    batch, batch_best = timed(lambda: ev.transients([table] * 1024), 2 if quick else 5)
    ref, ref_best = timed(lambda: simulate(ev.pm, table, cfg), 3 if quick else 7)
    scalar = InProcessEvaluator(case, ev.vehicle, cfg, refine="scalar")
    m, m_best = timed(lambda: ev.margins([table]), 50 if quick else 300)
    m_ref, m_ref_best = timed(lambda: scalar.margins([table]), 10 if quick else 50)
    out: dict[str, Any] = {
        "case": 3, "point": "initial", "backend": cfg.backend, "noise": cfg.noise, "seed": cfg.seed,
        "transient_single_ms": 1e3 * single, "transient_single_best_ms": 1e3 * single_best,
        "transient_batch_ms_per_run": 1e3 * batch / 1024, "transient_batch_best_ms_per_run": 1e3 * batch_best / 1024,
        "reference_numpy_ms": 1e3 * ref, "reference_numpy_best_ms": 1e3 * ref_best,
        "ratio_numpy_to_single": ref / single, "ratio_numpy_to_batch": ref / (batch / 1024),
        "margins_ms": 1e3 * m, "margins_best_ms": 1e3 * m_best,
        "margins_reference_scalar_ms": 1e3 * m_ref, "ratio_margins_scalar_to_batched": m_ref / m,
        "max_alpha_deg": float(ev.transients([table]).max_alpha_deg[0]),
        "max_alpha_numpy_deg": float(simulate(ev.pm, table, cfg).max_alpha_deg[0]),
    }
    if jit:
        with tempfile.TemporaryDirectory(prefix="numba_cache_") as d:
            cold, warm = first_call(d), first_call(d)
        out["jit_first_call_s"] = cold["single_s"]
        out["jit_first_call_cached_s"] = warm["single_s"]
        out["jit_first_call"] = {"no_cache": cold, "cached": warm}
    return out


def print_figures(r: dict[str, Any]) -> None:
    print("transient: case 3 initial, 5 s, RK4 5 ms, 7 modes, noise on (seed 1), float64 law")
    print(f"  numpy reference, single   {r['reference_numpy_ms']:9.3f} ms/run   (best "
          f"{r['reference_numpy_best_ms']:.3f})")
    print(f"  compiled, single          {r['transient_single_ms']:9.3f} ms/run   (best "
          f"{r['transient_single_best_ms']:.3f})   {r['ratio_numpy_to_single']:6.0f}x the numpy path")
    print(f"  compiled, batch of 1024   {r['transient_batch_ms_per_run']:9.3f} ms/run   (best "
          f"{r['transient_batch_best_ms_per_run']:.3f})   {r['ratio_numpy_to_batch']:6.0f}x the numpy path")
    print(f"  Max alpha: compiled {r['max_alpha_deg']!r}, numpy {r['max_alpha_numpy_deg']!r}")
    print("margins (five, every crossing refined)")
    print(f"  batched refinement        {r['margins_ms']:9.3f} ms/set   (best {r['margins_best_ms']:.3f})")
    print(f"  scalar brentq reference   {r['margins_reference_scalar_ms']:9.3f} ms/set   "
          f"{r['ratio_margins_scalar_to_batched']:6.1f}x the batched")
    if "jit_first_call" in r:
        print("first call in a fresh process (s): import, first single transient, first batch, first margins")
        for name, key in (("no on-disk cache (compile and write)", "no_cache"), ("on-disk cache (load)", "cached")):
            c = r["jit_first_call"][key]
            print(f"  {name:37s} import {c['import_s']:5.2f}  single {c['single_s']:5.2f}  batch "
                  f"{c['batch_s']:5.2f}  margins {c['margins_s']:5.2f}")
