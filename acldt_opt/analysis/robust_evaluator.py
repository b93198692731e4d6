"""An evaluator over several flight conditions at once: the robust-design problem (spec §7).

:class:`RobustEvaluator` implements the :class:`~acldt_opt.analysis.evaluator.Evaluator` interface
over the nominal condition and the four off-nominal ones (or any subset): it flies each table's
design on every condition's plant (each condition's flight software with the estimator
coefficients it is told, :meth:`~acldt_opt.analysis.evaluator.InProcessEvaluator.as_told`) and returns

* **margins** — per margin, the worst over the conditions (GML, PMR, PMB: the smallest; GMH, GMB:
  the largest, i.e. the closest to 0 dB), each with the crossings of the condition that sets it; a
  margin missing under any condition is missing. Where the off-nominal conditions have their own
  constraint values (``constraint_set``, :func:`~acldt_opt.analysis.conditions.offnominal_constraints`)
  each condition's margin is first *referred to the nominal constraint* — value − (that condition's
  constraint − the nominal one) — so that "the worst margin meets the case's constraint" is exactly
  "every condition meets its own"; with the default set ``"nominal"`` the values are the true ones;
* **transients** — Max α_eff (Max α times the condition's load factor, spec §4): the worst over the
  conditions (``cost="worst"``) or the nominal one (``cost="nominal"``, which flies the nominal plant
  only); recorded histories carry the same per cycle (|α|·load factor, elementwise worst), which is
  what a window-peak model needs.

Any optimiser then meets its margin constraints at every condition while minimising the nominal or
the worst-case Max α_eff, without knowing there is more than one plant. :meth:`margins_each` gives the
per-condition margins (the smooth constraints a gradient method wants: the worst of several is not
differentiable where the worst condition changes), :meth:`evaluate_each` every condition's full result.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from flight_sw.params import ParamTable
from plant_sim.vehicle import Vehicle

from .cases import MARGINS, Case, Constraints
from .conditions import NOMINAL, condition_names, get_condition, get_constraint_set, offnominal_constraints
from .evaluator import InProcessEvaluator, evaluate
from .margins import Margins, constraints_met
from .transient import TransientConfig, TransientResult

COSTS = ("worst", "nominal")
_WORST = {"gml": min, "pmr": min, "gmh": max, "pmb": min, "gmb": max}


class RobustEvaluator:
    """The worst case over ``conditions`` of one case on one vehicle (see the module doc)."""

    def __init__(self, case: Case, vehicle: Vehicle | None = None, cfg: TransientConfig = TransientConfig(),
                 *, conditions: Sequence[str] | None = None, cost: str = "worst", refine: str = "batch",
                 constraint_set: str = NOMINAL) -> None:
        if cost not in COSTS:
            raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
        names = tuple(dict.fromkeys(conditions)) if conditions is not None else condition_names()
        for c in names:
            get_condition(c)  # an unknown name is a UsageError naming the known ones
        if NOMINAL not in names:
            names = (NOMINAL, *names)
        self.members = [InProcessEvaluator(case, vehicle, cfg, condition=c, refine=refine) for c in names]
        nominal = self.members[names.index(NOMINAL)]
        self.conditions = names
        self.cost = cost
        self.constraint_set = constraint_set
        relaxed = offnominal_constraints(case.constraints, get_constraint_set(constraint_set))
        #: the constraint values each condition must meet (the case's own at nominal)
        self.constraints: dict[str, Constraints] = {c: case.constraints if c == NOMINAL else relaxed for c in names}
        #: per condition, per constrained margin: its constraint − the nominal constraint
        self.offsets = {c: {m: v - case.constraints.values[m] for m, v in self.constraints[c].values.items()}
                        for c in names}
        self.name = f"robust ({cost} of {', '.join(names)})"
        self.case, self.vehicle, self.cfg, self.pm = case, nominal.vehicle, cfg, nominal.pm
        self.condition = f"{cost} of {len(names)} conditions"
        self.load_factor = 1.0
        self._nominal = nominal

    def table(self, design: Mapping[str, float]) -> ParamTable:
        """The complete flight-software table of ``design`` (the nominal member's)."""
        return self._nominal.table(design)

    def margins_each(self, tables: Sequence[ParamTable]) -> list[list[Margins]]:
        """Per table, the margins under each condition (in ``self.conditions`` order)."""
        per = [m.margins([m.as_told(t) for t in tables]) for m in self.members]  # per condition, per table
        return [[p[i] for p in per] for i in range(len(tables))]

    def worst(self, each: Sequence[Margins]) -> Margins:
        """The worst of one table's per-condition margins, referred to the nominal constraints."""
        return worst_margins([_referred(m, self.offsets[c]) for c, m in zip(self.conditions, each)])

    def margins(self, tables: Sequence[ParamTable]) -> list[Margins]:
        """Per table, the worst margins over the conditions, referred to the nominal constraints."""
        return [self.worst(each) for each in self.margins_each(tables)]

    def transients(self, tables: Sequence[ParamTable], cfg: TransientConfig | None = None,
                   record: bool = False) -> TransientResult:
        """The transients: the nominal one (cost ``nominal``) or, per table, the largest Max α_eff
        over the conditions (diverged if any diverged; histories the nominal member's)."""
        if self.cost == "nominal":
            return self._nominal.transients(tables, cfg, record)
        results = [m.transients([m.as_told(t) for t in tables], cfg, record) for m in self.members]
        eff = np.array([m.load_factor * r.max_alpha_deg for m, r in zip(self.members, results)])
        diverged = np.any([r.diverged for r in results], axis=0)
        out = TransientResult(max_alpha_deg=np.where(diverged, np.inf, eff.max(axis=0)), diverged=diverged)
        if record:
            nominal = results[self.members.index(self._nominal)]
            out.t = nominal.t
            out.history = dict(nominal.history)
            n = min(len(r.history["alpha"]) for r in results)
            out.history["alpha"] = np.max([m.load_factor * np.abs(r.history["alpha"][:n])
                                           for m, r in zip(self.members, results)], axis=0)
        return out

    def closed_loop_radius(self, table: ParamTable) -> float:
        """The largest closed-loop root of ``table`` over the conditions (< 1: stable at all)."""
        return max(m.closed_loop_radius(m.as_told(table)) for m in self.members)

    def evaluate_each(self, design: Mapping[str, float]) -> dict[str, dict]:
        """``design`` judged under every condition against that condition's own constraint values:
        Max α, Max α_eff, the five margins, constraints met, closed-loop stability (noise as ``cfg``)."""
        out = {}
        for c, m in zip(self.conditions, self.members):
            e = evaluate(m, design)
            out[c] = {"max_alpha_deg": None if e.diverged else e.max_alpha_deg,
                      "max_alpha_eff_deg": None if e.diverged else e.max_alpha_eff_deg,
                      "load_factor": e.load_factor, "margins": e.margins.as_dict(),
                      "pmb_gain_stabilised": e.margins.pmb_gain_stabilised,
                      "constraints_met": constraints_met(e.margins, self.constraints[c]),
                      "closed_loop_stable": e.closed_loop_radius < 1.0}
            out[c]["all_constraints_met"] = all(out[c]["constraints_met"].values())
        return out


def _referred(m: Margins, offsets: Mapping[str, float]) -> Margins:
    """``m`` with each constrained margin minus its offset (its constraint − the nominal constraint)."""
    if not any(offsets.values()):
        return m
    values = {k: (None if getattr(m, k) is None else getattr(m, k) - offsets.get(k, 0.0)) for k in MARGINS}
    return Margins(**values, pmb_gain_stabilised=m.pmb_gain_stabilised, crossings=m.crossings, pmb_peak=m.pmb_peak)


def worst_margins(each: Sequence[Margins]) -> Margins:
    """Per margin the worst of ``each`` (see the module doc), with that member's crossings. PMB: a
    gain-stabilised member (no crossing, the PMB constraint met) is passed over; the first mode is
    gain-stabilised in the worst case only when it is in every member; the peak gain is the largest."""
    values: dict[str, float | None] = {}
    crossings = {}
    for name in MARGINS:
        got = [(getattr(m, name), m) for m in each if not (name == "pmb" and m.pmb_gain_stabilised)]
        if not got or any(v is None for v, _ in got):
            values[name] = None
            continue
        v, member = _WORST[name](got, key=lambda g: g[0])
        values[name] = v
        crossings[name] = member.crossings.get(name, [])
    gs = all(m.pmb_gain_stabilised for m in each)
    if gs:
        crossings["pmb"] = []
    peaks = [m.pmb_peak for m in each if m.pmb_peak is not None]
    return Margins(**values, pmb_gain_stabilised=gs, crossings=crossings,
                   pmb_peak=max(peaks, key=lambda c: c.gain_db, default=None))
