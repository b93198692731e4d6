"""Benchmark of the optimisers: evaluations per second and wall time per case.

``python -m acldt_opt.optimize.optimizer_benchmark [--quick] [--cases N ...] [--modern sqp]`` first measures the
evaluator in this process (one transient alone, a batch of n transients, one margin evaluation),
then runs ACLDT (as the study ran it: one run, the default) and the modern method on each case and
prints, per run, the wall time, the transient and frequency runs, evaluations per second and the
ratio of the wall time to what the runs would cost one at a time at the baseline rates (below 1:
batching pays). ``--search-scaling [--cases N] [--workers W]``: instead, ACLDT's every-basis search of case N
(default 3) serially and then on a local Dask cluster of W workers (default 2) in this process, the ratio
and whether the finals are the same bit for bit (docs/scaling.md).
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from collections.abc import Sequence
from typing import Any

from ..analysis.cases import CASE_NUMBERS
from ..analysis.evaluator_benchmark import best_of
from .methods import make_problem, method_names, run_method
from .problem import Problem


def measure_optimizers(case_number: int = 3) -> list[dict[str, Any]]:
    """Both optimisers on one case from its published initial point (ACLDT: one run, the default;
    ``search`` names it)."""
    rows = []
    for method in ("acldt", "sqp"):
        problem = make_problem(method, case_number)
        res = run_method(problem, method)
        j = res.to_json(problem)
        rows.append({"case": case_number, "method": method, "wall_s": res.wall_s, "evaluations": res.evaluations,
                     "initial_max_alpha_deg": j["initial"]["max_alpha_deg"],
                     "final_max_alpha_deg": j["final"]["max_alpha_deg"],
                     "all_constraints_met": j["final"]["all_constraints_met"],
                     **({"search": j["search"]["label"]} if "search" in j else {})})
    return rows


def _warm(case_number: int) -> None:
    """Load the compiled kernels in this process (a worker's first task would otherwise pay for it)."""
    problem = make_problem("acldt", case_number)
    problem.evaluate(problem.x0())


def _finals(res: Any) -> list[str]:
    return [float(st["final_max_alpha_deg"]).hex() for st in res.extra["basis_starts"]]


def measure_search_scaling(case_number: int = 3, workers: int = 2, max_major: int | None = None,
                           repeat: int = 1) -> dict[str, Any]:
    """ACLDT's every-basis search of one case serially and on a local Dask cluster of ``workers``, in
    this process, one BLAS thread everywhere, ``repeat`` times in turn (serial, then Dask): each pair's
    wall times (the cluster's start and warm-up apart) and ratio, the CPU seconds of the serial run, of
    the client and of each worker during the Dask run (the bound on free cores: serial CPU over the busiest
    process's, which a shared host's load does not change), whether the finals are the same bit for bit,
    and the load average before and after."""
    from threadpoolctl import threadpool_limits

    from ..cluster import completed, dask_client

    load_before = os.getloadavg()
    pairs, same, cpu = [], True, []
    with threadpool_limits(limits=1, user_api="blas"):
        _warm(case_number)
        t0 = time.perf_counter()
        with dask_client("local", workers) as client:
            t_start = time.perf_counter() - t0
            client.run(_warm, case_number)
            t_warm = time.perf_counter() - t0 - t_start
            for _ in range(repeat):
                c0 = time.process_time()
                serial = run_method(make_problem("acldt", case_number), "acldt", search="every", max_major=max_major)
                c1, w0 = time.process_time(), client.run(time.process_time)
                dask = run_method(make_problem("acldt", case_number), "acldt", search="every", max_major=max_major,
                                  starts_map=functools.partial(completed, client))
                w1 = client.run(time.process_time)
                pairs.append((serial.wall_s, dask.wall_s))
                cpu.append((c1 - c0, time.process_time() - c1, [w1[w] - w0[w] for w in sorted(w0)]))
                same = same and serial.final.cost.hex() == dask.final.cost.hex() and \
                    bool((serial.final.x == dask.final.x).all()) and _finals(serial) == _finals(dask)
    return {"case": case_number, "workers": workers, "runs": len(serial.extra["basis_starts"]), "pairs": pairs,
            "cpu_s": cpu, "speed_up": [s / d for s, d in pairs], "cluster_start_s": t_start, "warm_up_s": t_warm,
            "final_max_alpha_deg": serial.final.cost, "same_finals": same,
            "load_before": load_before, "load_after": os.getloadavg()}


def print_search_scaling(r: dict[str, Any]) -> None:
    """The lines of :func:`measure_search_scaling`."""
    def load(v: tuple[float, ...]) -> str:
        return " ".join(f"{x:.2f}" for x in v)

    print(f"ACLDT every-basis search, case {r['case']}, {r['runs']} runs, serial vs {r['workers']} Dask workers "
          f"(load average {load(r['load_before'])} before, {load(r['load_after'])} after, {os.cpu_count()} cores; "
          f"cluster start {r['cluster_start_s']:.1f} s and worker warm-up {r['warm_up_s']:.1f} s not counted)")
    for k, ((s, d), x, (cs, cc, cw)) in enumerate(zip(r["pairs"], r["speed_up"], r["cpu_s"]), 1):
        print(f"  pair {k}: serial {s:6.2f} s, {r['workers']} workers {d:6.2f} s: {x:.2f}x; CPU serial {cs:.2f} s, "
              f"workers {' + '.join(f'{c:.2f}' for c in cw)} s, client {cc:.2f} s: on {r['workers']} free cores "
              f"{cs / max(max(cw), cc):.2f}x")
    print(f"  final Max alpha {r['final_max_alpha_deg']:.5f} deg; every pair's finals (the chosen and every run's) "
          f"the same bit for bit: {r['same_finals']}")


def main(argv: Sequence[str] | None = None) -> int:
    from .methods import run_method

    ap = argparse.ArgumentParser(
        prog="python -m acldt_opt.optimize.optimizer_benchmark", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--quick", action="store_true", help="case 1 only, at most 3 major loops / iterations")
    ap.add_argument("--cases", type=int, nargs="*", help="cases (default all six)")
    ap.add_argument("--modern", default="sqp", choices=tuple(m for m in method_names() if m != "acldt"))
    ap.add_argument("--search-scaling", action="store_true",
                    help="instead: ACLDT's every-basis search serially and on a local Dask cluster (--workers), "
                    "wall times and ratio (case: the first of --cases, default 3)")
    ap.add_argument("--workers", type=int, default=2, help="--search-scaling: the local cluster's workers (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="--search-scaling: serial and Dask this many times in turn")
    args = ap.parse_args(argv)
    if args.search_scaling:
        print_search_scaling(measure_search_scaling((args.cases or [3])[0], args.workers,
                                                    3 if args.quick else None, args.repeat))
        return 0
    cases = [1] if args.quick else (args.cases or list(CASE_NUMBERS))
    max_major = 3 if args.quick else None

    P = Problem(cases[0])
    x = P.x0()
    n = len(x)
    t_single = best_of(lambda: (P.reset(), P.costs([x])))
    xs = [x * (1 + 1e-3 * (i + 1)) for i in range(n)]
    t_batch = best_of(lambda: (P.reset(), P.costs(xs)))
    t_margin = best_of(lambda: (P.reset(), [P.frequency(x * (1 + 1e-4 * i)) for i in range(20)])) / 20
    print(
        f"evaluator baseline (case {cases[0]}): transient {1e3 * t_single:.1f} ms alone, "
        f"{1e3 * t_batch / n:.1f} ms each in a batch of {n}; margins {1e3 * t_margin:.2f} ms"
    )
    print()
    print(
        f"{'case':>4} {'method':<7} {'wall s':>7} {'transient':>10} {'frequency':>10} {'evals/s':>8} "
        f"{'transient/s':>12} {'vs one at a time':>17} {'final Max α':>12}"
    )
    for c in cases:
        for method in ("acldt", args.modern):
            problem = make_problem(method, c)
            res = run_method(problem, method, max_major=max_major)
            ev = res.evaluations
            serial = ev["transient"] * t_single + ev["frequency"] * t_margin
            rate = (ev["transient"] + ev["frequency"]) / res.wall_s
            print(
                f"{c:>4} {method:<7} {res.wall_s:>7.1f} {ev['transient']:>10} {ev['frequency']:>10} "
                f"{rate:>8.1f} "
                f"{ev['transient'] / res.wall_s:>12.1f} {res.wall_s / serial:>17.2f} {res.final.cost:>12.4f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
