"""Benchmark: the fixed-point law's step cost (compiled and numpy) against float64, its first-call
latency, and the real-time jitter and latency percentiles of the bench, each set measured in one run.

``python -m acldt_opt.bench.timing [--steps N] [--repeat R] [--no-realtime] [--json]``

1. *Step cost*: one law step of the flight-software process (batch 1, the published case-4 final
   table, sensor-like inputs): the compiled fixed-point step (``fixed``, what the process runs:
   ``backends.get_compiled_backend``), the numpy fixed-point reference (``fixed-numpy``) and the
   numpy float64 law (``float64``, what the process runs for that backend), alternately in this
   process; µs per step (median of five blocks of N steps) and the ratios against float64 and
   between the two fixed-point implementations.
2. *First call*: a fresh interpreter loading the compiled step (import + ``get_compiled_backend``),
   from numba's on-disk cache and, with an empty ``NUMBA_CACHE_DIR``, compiling it (seconds).
3. *Real time*: ``acldt sil --mode realtime --json --repeat R`` with each law — ``fixed`` (compiled),
   ``fixed-numpy`` (``--fsw-numpy-law``) and ``float64`` — one after the other in one bus
   environment (host vcan or one User-Mode Linux guest); the p50 / p99 / max of |jitter|,
   sensor-to-command latency and cycle time the flight software published, its overruns, and the
   p50 ratios against float64. Figures only: nothing here is a pass/fail bound (docs/timing.md).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from flight_sw.backends import COMPILED, get_backend, get_compiled_backend

from ..analysis.cases import case_plant, fsw_table, get_case

#: the laws measured: label → (backend, compiled step)
LAWS: dict[str, tuple[str, bool]] = {"fixed": ("fixed", True), "fixed-numpy": ("fixed", False),
                                     "float64": ("float64", False)}
BACKENDS = tuple(LAWS)
FIGURES = (("abs_jitter_us", "|jitter|"), ("latency_us", "latency"), ("exec_time_us", "cycle time"))
ROOT = Path(__file__).resolve().parents[2]


def _law(label: str):
    backend, compiled = LAWS[label]
    return get_compiled_backend(backend) if compiled else get_backend(backend)


def step_cost_us(steps: int, blocks: int = 5) -> dict[str, float]:
    """Median µs per law step of each law of :data:`LAWS` (batch 1), blocks interleaved to share the
    host's state."""
    from plant_sim.vehicle import default_vehicle

    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    T = pm.vehicle.timing.sample_period_s
    rng = np.random.default_rng(1)
    th = np.round(rng.normal(0, 0.01, steps) * 2 ** 16) / 2 ** 16  # on the sensors' grids
    dv = np.round(rng.normal(0, 0.5, steps) * 2 ** 8) / 2 ** 8
    dm = np.round(rng.normal(0, 0.01, steps) * 2 ** 14) / 2 ** 14
    laws = {b: _law(b) for b in BACKENDS}
    setup = {}
    for b, law in laws.items():
        coeffs = law.design([table], T)
        inputs = [law.LawInputs(th[i:i + 1], dv[i:i + 1], dm[i:i + 1]) for i in range(steps)]
        setup[b] = (coeffs, inputs)
    times: dict[str, list[float]] = {b: [] for b in BACKENDS}
    for _ in range(blocks):
        for b, law in laws.items():
            coeffs, inputs = setup[b]
            state = law.initial_state(coeffs)
            t0 = time.perf_counter()
            for inp in inputs:
                state, _ = law.step(state, inp, coeffs)
            times[b].append((time.perf_counter() - t0) / steps * 1e6)
    return {b: statistics.median(v) for b, v in times.items()}


_FIRST_CALL = ("import time; t0 = time.perf_counter(); from flight_sw import kernel; "
               "from flight_sw.backends import get_compiled_backend; t1 = time.perf_counter(); "
               "get_compiled_backend('fixed'); print(t1 - t0, time.perf_counter() - t1)")


def first_call_s() -> dict[str, float]:
    """A fresh interpreter: seconds to import the kernel module (numba included: ``import``), then to
    get the warmed compiled fixed-point step (``backends.get_compiled_backend("fixed")``, what the
    flight-software process does before it serves): loaded from the on-disk cache (``cache``) and
    compiled into an empty ``NUMBA_CACHE_DIR`` (``compile``)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = {}
    get_compiled_backend("fixed")  # the cache holds it (compiled here if it did not)
    with tempfile.TemporaryDirectory(prefix="acldt-jit-") as tmp:
        for label, extra in (("cache", {}), ("compile", {"NUMBA_CACHE_DIR": tmp})):
            proc = subprocess.run([sys.executable, "-c", _FIRST_CALL], capture_output=True, text=True,
                                  env={**env, **extra}, cwd=ROOT, timeout=600, check=True)
            imp, first = (float(x) for x in proc.stdout.strip().splitlines()[-1].split())
            out.setdefault("import", imp)
            out[label] = first
    return out


def realtime_runs(repeat: int, timeout: float = 1200.0) -> dict[str, Any]:
    """``acldt sil --mode realtime --json`` with each backend, in one bus environment."""
    from acldt_opt.bus_host.vcan import run_on_vcan

    with tempfile.TemporaryDirectory(prefix="acldt-timing-") as tmp:
        d = Path(tmp)
        cmds = []
        for b in BACKENDS:
            backend, compiled = LAWS[b]
            argv = [sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final", "--mode",
                    "realtime", "--json", "--quiet", "--repeat", str(repeat), "--backend", backend,
                    *(() if compiled or backend not in COMPILED else ("--fsw-numpy-law",))]
            cmds.append(" ".join(shlex.quote(a) for a in argv) + f" > {shlex.quote(str(d / b))}.json")
        run_on_vcan(["sh", "-c", "; ".join(cmds)], cwd=ROOT, timeout=timeout, realtime=True)
        out = {}
        for b in BACKENDS:
            f = d / f"{b}.json"
            out[b] = json.loads(f.read_text()) if f.exists() and f.stat().st_size else None
    return out


def _report_realtime(runs: dict[str, Any]) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for b, r in runs.items():
        if r is None or not r.get("timing"):
            print(f"  {b:8s}: no result (the run did not complete)")
            continue
        t = r["timing"]
        rows[b] = {key: {p: t[key].get(p) for p in ("p50", "p99", "max", "n")} for key, _ in FIGURES}
        rows[b]["overruns"] = t["overruns"]
        rows[b]["valid"] = r["valid"]
        rows[b]["cycles"] = r["cycles"]
        figs = ", ".join(f"{label} p50/p99/max {t[key]['p50']:.0f}/{t[key]['p99']:.0f}/{t[key]['max']:.0f} us"
                         for key, label in FIGURES if t[key].get("n"))
        print(f"  {b:8s}: {r['cycles']} cycles, {figs}; overruns fsw {t['overruns']['fsw']}, "
              f"plant late commands {r['node_faults']['PLANT']['STALE']}")
    for b in (x for x in BACKENDS if x != "float64" and x in rows and "float64" in rows):
        for key, label in FIGURES:
            f, g = rows[b][key]["p50"], rows["float64"][key]["p50"]
            if f is not None and g:
                print(f"  ratio {b} / float64, {label} p50: {f / g:.2f}")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.timing", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000, help="law steps per timed block (default 2000)")
    p.add_argument("--repeat", type=int, default=1, help="real time: 5 s runs per law (default 1)")
    p.add_argument("--no-realtime", action="store_true", help="only the step cost (no bus)")
    p.add_argument("--no-first-call", action="store_true", help="skip the first-call latency (two fresh processes)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    load = os.getloadavg()
    cost = step_cost_us(args.steps)
    out: dict[str, Any] = {
        "load_average": list(load), "step_us": cost,
        "step_ratio_fixed_over_float64": cost["fixed"] / cost["float64"],
        "step_ratio_fixed_numpy_over_float64": cost["fixed-numpy"] / cost["float64"],
        "step_ratio_fixed_numpy_over_fixed": cost["fixed-numpy"] / cost["fixed"]}
    print(f"law step (batch 1, case 4 final, median of 5 x {args.steps}; load average {load[0]:.2f}): "
          + ", ".join(f"{b} {cost[b]:.1f} us" for b in BACKENDS))
    print(f"  ratios: fixed / float64 {out['step_ratio_fixed_over_float64']:.3f}, fixed-numpy / float64 "
          f"{out['step_ratio_fixed_numpy_over_float64']:.2f}, fixed-numpy / fixed "
          f"{out['step_ratio_fixed_numpy_over_fixed']:.1f}")
    if not args.no_first_call:
        out["first_call_s"] = first = first_call_s()
        print(f"compiled fixed step in a fresh process: import {first['import']:.2f} s, then first call "
              f"{first['cache']:.2f} s from the cache ({first['compile']:.2f} s compiling into an empty one)")
    if not args.no_realtime:
        print(f"real time, {args.repeat} x 5 s per law, in one bus environment:")
        out["realtime"] = _report_realtime(realtime_runs(args.repeat))
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
