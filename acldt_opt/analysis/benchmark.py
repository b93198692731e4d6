"""Benchmark: in-process transients and margin evaluations per second.

``python -m acldt_opt.analysis.benchmark [--quick]`` prints

* transient runs per second for one run at a time (the baseline, measured in the same process) and
  for batches of parameter sets, with the speed-up ratio;
* margin evaluations per second for one parameter set on a prepared engine (the plant discretised
  and its responses cached once), and the cost of preparing an engine, as a ratio to one evaluation.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from plant_sim.vehicle import default_vehicle

from .cases import get_case
from .evaluator import InProcessEvaluator
from .transient import TransientConfig


def best_of(fn, repeat: int = 3) -> float:
    """The shortest wall time of ``repeat`` calls of ``fn`` (s)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m acldt_opt.analysis.benchmark", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and smaller batches")
    args = ap.parse_args(argv)
    case = get_case(3)
    cfg = TransientConfig()
    vehicle = default_vehicle()
    ev = InProcessEvaluator(case, vehicle, cfg)
    table = ev.table(case.point("initial").params)
    repeat = 2 if args.quick else 3
    batches = (16, 64) if args.quick else (16, 64, 256, 1024)

    t1 = best_of(lambda: ev.transients([table]), repeat)
    base = 1.0 / t1
    print("in-process transient: case 3 initial, 5 s, RK4 5 ms, 7 modes, noise on, float64 law")
    print(f"{'batch':>6} {'wall s':>9} {'ms/run':>9} {'runs/s':>10} {'vs single':>10}")
    print(f"{1:>6} {t1:>9.4f} {1e3 * t1:>9.3f} {base:>10.1f} {1.0:>10.2f}")
    for b in batches:
        tb = best_of(lambda b=b: ev.transients([table] * b), max(1, repeat - 1))
        rate = b / tb
        print(f"{b:>6} {tb:>9.4f} {1e3 * tb / b:>9.3f} {rate:>10.1f} {rate / base:>10.2f}")

    n_eval = 20 if args.quick else 100
    t_engine = best_of(lambda: InProcessEvaluator(case, vehicle, cfg), repeat)
    t_m = best_of(lambda: ev.margins([table] * n_eval), repeat) / n_eval
    print()
    print(f"margins (five, every crossing refined): grid of {len(ev.engine.omega)} frequencies")
    print(f"  one evaluation  {1e3 * t_m:8.3f} ms   {1 / t_m:8.1f} evaluations/s")
    print(f"  evaluator set-up  {1e3 * t_engine:8.3f} ms   ({t_engine / t_m:.1f} evaluations' worth)")
    print(f"  transient / margins cost ratio: {t1 / t_m:.1f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
