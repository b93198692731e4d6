"""Robust design (spec §7, issue 15 item 4; docs/robustness.md "Robust design"): any registered
optimiser on a :class:`~acldt_opt.analysis.robust_evaluator.RobustEvaluator` problem — every margin
constrained at the nominal and the off-nominal conditions, the cost the worst-case (or the nominal)
Max α_eff — started through the feasibility phase wherever its start violates a constraint.

:func:`run_design` is :func:`~acldt_opt.optimize.methods.run_method` with two things in front:

* **the feasibility phase** (:mod:`acldt_opt.optimize.feasibility`, frequency runs only) from every start that
  violates a constraint at some condition (``feasibility="auto"``; ``"off"``: the plain start, which
  both methods leave at once, infeasible);
* **several starts** (``starts``): the given start (default the published initial point), the
  case's published final design, and the nominal-only design of the same method from the given
  start. The robust problem has local minima far apart (case 2, SQP: worst Max α_eff 0.57 from the
  published final, 1.53–1.68 from the two others), so the best of the runs is kept: every
  constraint met first, then the lowest cost.

The result's ``initial`` is the given start (not a phase's end); its evaluation counts and wall time
include every start, phase and the nominal-only run; ``result.extra`` says what each start did
(``starts``) and what the chosen run's feasibility phase did (``feasibility``). :func:`robust_json`
is the per-condition account of a run: the conditions, the constraint values used at each, and the
start's and the final design's Max α, Max α_eff and every margin under every condition.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..analysis.cases import constraints_text
from ..analysis.conditions import get_constraint_set
from ..errors import UsageError
from ..optimize.feasibility import FeasibilityOptions, restore_feasibility
from ..optimize.methods import make_problem, run_method
from ..optimize.problem import Problem, Result

Logger = Callable[[str], None]
FEASIBILITY = ("auto", "on", "off")
#: the starts of a robust design (see the module doc)
STARTS = ("start", "published-final", "nominal-design")


def _quiet(_: str) -> None:
    pass


def run_design(problem: Problem, method: str, x0: np.ndarray | None = None, *,
               starts: Sequence[str] = STARTS, feasibility: str = "auto",
               feasibility_options: FeasibilityOptions = FeasibilityOptions(), max_major: int | None = None,
               progress: Logger | None = None, log: Logger | None = None,
               observe: Callable[[dict[str, Any]], None] | None = None, **options: Any) -> Result:
    """Run ``method`` on ``problem`` from each of ``starts`` (see the module doc; ``x0`` is the given
    start, default the published initial point) and return the best run."""
    if feasibility not in FEASIBILITY:
        raise UsageError(f"feasibility must be one of {', '.join(FEASIBILITY)}, got {feasibility!r}")
    bad = [s for s in starts if s not in STARTS]
    if bad or not starts:
        raise UsageError(f"unknown start(s) {', '.join(map(repr, bad)) or '(none given)'}; "
                         f"available: {', '.join(STARTS)}")
    progress, log = progress or _quiet, log or _quiet
    nominal_options = dict(options)  # the nominal-only design runs with the method's usual rules
    robust = len(problem.conditions) > 1  # else a nominal design through the phase (optimize --feasibility)
    if robust and method != "acldt":
        options.setdefault("rtol", 0.0)  # docs/robustness.md: the 1 % rule stops the robust SQP too early
    t0 = time.perf_counter()
    label = "robust design" if robust else "design"
    start = problem.x0() if x0 is None else problem.clip(np.asarray(x0, dtype=float))
    points, spent = _start_points(problem, method, start, starts, max_major, progress, nominal_options)
    runs = []
    for name, x in points:
        progress(f"{label}: start '{name}'")
        res = _run_from(problem, method, x, feasibility, feasibility_options, max_major, progress, log, observe,
                        options)
        runs.append((name, res))
        spent = {k: spent[k] + res.evaluations[k] for k in spent}
    best_name, best = min(runs, key=lambda r: (not r[1].final.all_met(problem), _finite(r[1].final.cost)))
    # each start's own record first: the whole design's totals below overwrite the chosen run's
    per_start = [_start_json(problem, n, r, n == best_name) for n, r in runs]
    problem.reset()
    best.initial = problem.evaluate(start)
    best.evaluations = {k: spent[k] + problem.count.as_dict()[k] for k in spent}
    best.wall_s = time.perf_counter() - t0
    best.extra = {"starts": per_start, "chosen_start": best_name,
                  "feasibility": best.extra.get("feasibility", {"ran": False})}
    progress(f"{label}: best from start '{best_name}': {best.final.cost:.5f} deg, "
             f"{constraints_text(best.final.met(problem))}")
    return best


def _finite(z: float | None) -> float:
    return math.inf if z is None or not math.isfinite(z) else z


def _start_points(problem: Problem, method: str, start: np.ndarray, starts: Sequence[str], max_major: int | None,
                  progress: Logger, options: dict) -> tuple[list[tuple[str, np.ndarray]], dict[str, int]]:
    """(name, x) of every start that exists for this case, and the evaluations spent finding them."""
    spent = {"frequency": 0, "transient": 0}
    points = []
    for name in dict.fromkeys(starts):
        if name == "start":
            points.append((name, start))
        elif name == "published-final":
            if "final" in problem.case.points:
                points.append((name, problem.x0("final")))
            else:
                progress(f"robust design: case {problem.case.number} publishes no final design; start skipped")
        else:
            nominal = make_problem(method, problem.case, problem.vehicle, problem.cfg)
            res = run_method(nominal, method, start, max_major=max_major, **options)
            spent = {k: spent[k] + res.evaluations[k] for k in spent}
            progress(f"robust design: the nominal-only {method} design from the start: "
                     f"Max alpha {res.final.cost:.5f} deg")
            points.append((name, res.final.x))
    return points, spent


def _run_from(problem: Problem, method: str, x: np.ndarray, feasibility: str, fopts: FeasibilityOptions,
              max_major: int | None, progress: Logger, log: Logger, observe, options: dict) -> Result:
    """One start: the feasibility phase if needed, then the method (counts and wall time include both)."""
    problem.reset()
    initial = problem.evaluate(x)
    phase = None
    if feasibility == "on" or (feasibility == "auto" and not initial.all_met(problem)):
        def both(line: str) -> None:
            progress(line)
            log(line)

        both(f"feasibility phase: the start does not meet its constraints at every condition "
             f"({constraints_text(initial.met(problem))}); minimising the worst violation with frequency runs")
        phase = restore_feasibility(problem, x, fopts, log=log)
        both(f"feasibility phase: {phase.message}; worst row {phase.worst:+.3f} error ranges ({phase.binding}), "
             f"{phase.frequency_runs} frequency runs, {phase.wall_s:.2f} s")
    spent, wall = problem.count.as_dict(), problem.wall()
    res = run_method(problem, method, x if phase is None else phase.x, max_major=max_major, progress=progress,
                     log=log, observe=observe, **options)
    res.initial = initial
    res.evaluations = {k: res.evaluations[k] + spent[k] for k in spent}
    res.wall_s += wall
    res.extra = {"feasibility": phase.to_json(problem) if phase is not None else {"ran": False}}
    return res


def _start_json(problem: Problem, name: str, res: Result, chosen: bool) -> dict[str, Any]:
    f = res.extra["feasibility"]
    z0, z = res.initial.cost, res.final.cost
    return {"start": name, "chosen": chosen, "start_cost_deg": None if not math.isfinite(z0) else z0,
            "start_all_constraints_met": res.initial.all_met(problem), "feasibility_ran": f["ran"],
            "feasibility_reached": f.get("feasible"), "final_cost_deg": None if not math.isfinite(z) else z,
            "final_all_constraints_met": res.final.all_met(problem), "stop_reason": res.stop_reason,
            "evaluations": dict(res.evaluations), "wall_s": res.wall_s, "final_params": problem.design(res.final.x)}


def robust_json(problem: Problem, res: Result) -> dict[str, Any]:
    """The robust run's per-condition account (see the module doc); needs a robust problem."""
    ev = problem.evaluator
    if not hasattr(ev, "evaluate_each"):
        raise ValueError("robust_json needs a problem on a RobustEvaluator")
    relax = get_constraint_set(ev.constraint_set)
    designs = {"initial": problem.design(res.initial.x), "final": problem.design(res.final.x)}
    return {
        "conditions": list(ev.conditions),
        "cost": ev.cost,
        "constraint_set": ev.constraint_set,
        "relaxation": {m: relax.of(m) for m in problem.margins},
        "constraints": {c: dict(ev.constraints[c].values) for c in ev.conditions},
        "ranges": dict(problem.case.constraints.ranges),
        **{name: condition_summary(ev.evaluate_each(d)) for name, d in designs.items()},
    }


def condition_summary(each: dict[str, dict]) -> dict[str, Any]:
    """Per condition and the worst over them: Max α, Max α_eff, margins, constraints met."""
    effs = [r["max_alpha_eff_deg"] for r in each.values()]
    alphas = [r["max_alpha_deg"] for r in each.values()]
    return {
        "per_condition": each,
        "nominal_max_alpha_deg": each["nominal"]["max_alpha_deg"],
        "worst_max_alpha_deg": None if None in alphas else max(alphas),
        "worst_max_alpha_eff_deg": None if None in effs else max(effs),
        "worst_condition": None if None in effs else max(each, key=lambda c: each[c]["max_alpha_eff_deg"]),
        "all_constraints_met": all(r["all_constraints_met"] for r in each.values()),
        "not_met": sorted(f"{m.upper()} at {c}" for c, r in each.items() for m, ok in r["constraints_met"].items()
                          if not ok),
    }
