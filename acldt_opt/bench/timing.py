"""Benchmark: the fixed-point law's step cost against float64, and the real-time jitter and latency
percentiles of the bench, each pair measured in the same run.

``python -m acldt_opt.bench.timing [--steps N] [--repeat R] [--no-realtime] [--json]``

1. *Step cost*: one law step of the flight-software process (batch 1, the published case-4 final
   table, sensor-like inputs), ``fixed`` and ``float64`` numpy laws alternately in this process;
   µs per step (median of five blocks of N steps) and the ratio fixed / float64.
2. *Real time*: ``acldt sil --mode realtime --json --repeat R`` with each law, one after the other
   in one bus environment (host vcan or one User-Mode Linux guest); the p50 / p99 / max of |jitter|,
   sensor-to-command latency and cycle time the flight software published, its overruns, and the
   p50 ratio fixed / float64. Figures only: nothing here is a pass/fail bound (docs/timing.md).
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from flight_sw.backends import get_backend

from ..analysis.cases import case_plant, fsw_table, get_case

BACKENDS = ("fixed", "float64")
FIGURES = (("abs_jitter_us", "|jitter|"), ("latency_us", "latency"), ("exec_time_us", "cycle time"))


def step_cost_us(steps: int, blocks: int = 5) -> dict[str, float]:
    """Median µs per law step of each backend (batch 1), blocks interleaved to share the host's state."""
    from plant_sim.vehicle import default_vehicle

    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    T = pm.vehicle.timing.sample_period_s
    rng = np.random.default_rng(1)
    th = np.round(rng.normal(0, 0.01, steps) * 2 ** 16) / 2 ** 16  # on the sensors' grids
    dv = np.round(rng.normal(0, 0.5, steps) * 2 ** 8) / 2 ** 8
    dm = np.round(rng.normal(0, 0.01, steps) * 2 ** 14) / 2 ** 14
    laws = {b: get_backend(b) for b in BACKENDS}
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


def realtime_runs(repeat: int, timeout: float = 1200.0) -> dict[str, Any]:
    """``acldt sil --mode realtime --json`` with each backend, in one bus environment."""
    from bus_defs.vcan import run_on_vcan

    with tempfile.TemporaryDirectory(prefix="acldt-timing-") as tmp:
        d = Path(tmp)
        cmds = []
        for b in BACKENDS:
            argv = [sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final", "--mode",
                    "realtime", "--json", "--quiet", "--repeat", str(repeat), "--backend", b]
            cmds.append(" ".join(shlex.quote(a) for a in argv) + f" > {shlex.quote(str(d / b))}.json")
        run_on_vcan(["sh", "-c", "; ".join(cmds)], cwd=Path(__file__).resolve().parents[2], timeout=timeout)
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
    if set(rows) == set(BACKENDS):
        for key, label in FIGURES:
            f, g = rows["fixed"][key]["p50"], rows["float64"][key]["p50"]
            if f is not None and g:
                print(f"  ratio fixed / float64, {label} p50: {f / g:.2f}")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.timing", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000, help="law steps per timed block (default 2000)")
    p.add_argument("--repeat", type=int, default=1, help="real time: 5 s runs per law (default 1)")
    p.add_argument("--no-realtime", action="store_true", help="only the step cost (no bus)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    cost = step_cost_us(args.steps)
    out: dict[str, Any] = {"step_us": cost, "step_ratio_fixed_over_float64": cost["fixed"] / cost["float64"]}
    print(f"law step (batch 1, case 4 final, median of 5 x {args.steps}): fixed {cost['fixed']:.1f} us, "
          f"float64 {cost['float64']:.1f} us, ratio fixed / float64 {out['step_ratio_fixed_over_float64']:.2f}")
    if not args.no_realtime:
        print(f"real time, {args.repeat} x 5 s per law, in one bus environment:")
        out["realtime"] = _report_realtime(realtime_runs(args.repeat))
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
