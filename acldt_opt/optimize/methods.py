"""The registry of optimisation methods: name → the function that runs it.

Modelled on python-can's ``BACKENDS``: each entry names a module and a runner, imported only when
the method is used, so adding a method is one entry here and one module. Every runner has the
signature ``runner(problem, x0, *, max_major, progress, log, history, **options) -> Result``; each
appends its trace rows (``problem.history_entry``) to ``history``, so an observer given to
:func:`run_method` hears every iteration as it happens (e.g. the Rerun telemetry of
:mod:`acldt_opt.record.optimizer`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.vehicle import Vehicle

from ..analysis.cases import Case, get_case
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.robust_evaluator import COSTS, RobustEvaluator
from ..analysis.transient import TransientConfig
from ..errors import UsageError
from .problem import Problem, Result

Logger = Callable[[str], None]


@dataclass(frozen=True)
class Method:
    """One registered method: where its runner lives and what it is."""

    name: str
    module: str
    runner: str
    summary: str
    options: tuple[str, ...] = ()  # the method's own keyword options
    margin_refine: str = "batch"  # the margin engine's refinement the method is run on (see below)


#: The margin refinement ACLDT runs on. Before the ACLDT issue's rules its path was chaotic in the
#: margins at the 1e-8 level (the batched refinement, within 2e-8 deg of brentq at every point of a
#: run, moved its finals by -19 % to +27 %), and it was pinned to the brentq reference. With the rules
#: (docs/optimizer.md, choices 7-11) the two refinements' finals agree to 0.2-8 % and meet every
#: target on both, so ACLDT runs on the fast batched refinement like the modern methods; "scalar"
#: stays available (``Method.margin_refine``) to reproduce the reference.
ACLDT_MARGIN_REFINE = "batch"

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("acldt", "acldt_opt.optimize.acldt", "run_method",
               "the study's Automated Control Loop Design Tool (bounded-simplex LP loops), one run from the "
               "study's basis rule (--search every: the project's search from every initial basis)",
               ("constraints", "basis_rule", "search", "starts_map"), margin_refine=ACLDT_MARGIN_REFINE),
        Method("sqp", "acldt_opt.optimize.modern", "run_method",
               "the modern trust-region SQP on an epigraph of window peaks", ("model", "rtol")),
        Method("slsqp", "acldt_opt.optimize.modern", "run_method",
               "SciPy SLSQP on the same formulation", ("model", "rtol")),
        Method("trust-constr", "acldt_opt.optimize.modern", "run_method",
               "SciPy trust-constr on the same formulation", ("model", "rtol")),
    )
}


def method_names() -> tuple[str, ...]:
    """The names of the registered optimisation methods."""
    return tuple(METHODS)


def get_method(name: str) -> Method:
    """The registered method ``name``; an unknown name is a UsageError (exit 2)."""
    try:
        return METHODS[name]
    except KeyError:
        raise UsageError(f"unknown optimisation method {name!r}; available: {', '.join(METHODS)}") from None


def get_runner(name: str) -> Callable[..., Result]:
    """The runner of method ``name`` (imported on first use)."""
    spec = get_method(name)
    return getattr(importlib.import_module(spec.module), spec.runner)


def make_problem(method: str, case: Case | int, vehicle: Vehicle | None = None,
                 cfg: TransientConfig = TransientConfig(), condition: str = "nominal", *,
                 robust: str | None = None, conditions: Sequence[str] | None = None,
                 constraint_set: str = "nominal") -> Problem:
    """The :class:`Problem` of ``case`` on the evaluator method ``method`` is meant to run on (the
    loop flown under off-nominal ``condition``, spec §7). ``robust="worst"`` or ``"nominal"``: the
    margins constrained at the nominal and the off-nominal ``conditions`` (default all four) at once,
    each meeting the values of ``constraint_set`` off-nominal (default ``"nominal"``: the case's own),
    the cost the worst-case or the nominal Max α_eff
    (:class:`~acldt_opt.analysis.robust_evaluator.RobustEvaluator`)."""
    spec = get_method(method)
    case = get_case(case) if isinstance(case, int) else case
    if robust is not None:
        if condition != "nominal":
            raise UsageError("--robust covers every condition; do not give --condition with it "
                             "(choose the conditions with --conditions)")
        if robust not in COSTS:
            raise UsageError(f"unknown robust cost {robust!r}; available: {', '.join(COSTS)}")
        return Problem(case, evaluator=RobustEvaluator(case, vehicle, cfg, cost=robust, refine=spec.margin_refine,
                                                       conditions=conditions, constraint_set=constraint_set))
    if conditions is not None or constraint_set != "nominal":
        raise UsageError("--conditions and --offnominal-constraints belong to a robust design: give --robust")
    return Problem(case, evaluator=InProcessEvaluator(case, vehicle, cfg, refine=spec.margin_refine,
                                                      condition=condition))


def _quiet(_: str) -> None:
    pass


class ObservedHistory(list):
    """The trace list handed to a runner: every appended row is also given to ``observer``."""

    def __init__(self, observer: Callable[[dict[str, Any]], None]) -> None:
        super().__init__()
        self.observer = observer

    def append(self, row: dict[str, Any]) -> None:
        """Append ``row`` and hand it to the observer."""
        super().append(row)
        self.observer(row)


def run_method(problem: Problem, method: str, x0: np.ndarray | None = None, *, max_major: int | None = None,
               progress: Logger | None = None, log: Logger | None = None,
               observe: Callable[[dict[str, Any]], None] | None = None, **options: Any) -> Result:
    """Run the registered ``method`` on ``problem``; ``max_major`` bounds ACLDT major loops or modern
    iterations; ``options`` are the method's own (e.g. ``constraints=`` for acldt, ``model=`` for the
    modern methods)."""
    spec = get_method(method)
    foreign = sorted(set(options) - set(spec.options))
    if foreign:
        raise UsageError(f"method {method!r} takes no option {', '.join(foreign)}"
                         f" (its options: {', '.join(spec.options) or 'none'})")
    runner = get_runner(method)
    history = ObservedHistory(observe) if observe is not None else None
    return runner(problem, x0, method=method, max_major=max_major, progress=progress or _quiet,
                  log=log or _quiet, history=history, **options)
