"""An evaluator over several flight conditions at once: the robust-design problem (spec §7).

:class:`RobustEvaluator` implements the :class:`~acldt_opt.analysis.evaluator.Evaluator` interface
over the nominal condition and the four off-nominal ones (or any subset): it flies each table on
every condition's plant (the flight software's table stays the nominal one) and returns

* **margins** — per margin, the worst over the conditions (GML, PMR, PMB: the smallest; GMH, GMB:
  the largest, i.e. the closest to 0 dB), each with the crossings of the condition that sets it; a
  margin missing under any condition is missing;
* **transients** — Max α_eff (Max α times the condition's load factor, spec §4): the worst over the
  conditions (``cost="worst"``) or the nominal one (``cost="nominal"``); recorded histories carry the
  same per cycle (|α|·load factor, elementwise worst), which is what a window-peak model needs.

Any optimiser then meets its margin constraints at every condition while minimising the nominal or
the worst-case Max α_eff, without knowing there is more than one plant.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from flight_sw.params import ParamTable
from plant_sim.vehicle import Vehicle

from .cases import MARGINS, Case
from .conditions import NOMINAL, condition_names
from .evaluator import InProcessEvaluator
from .margins import Margins
from .transient import TransientConfig, TransientResult

COSTS = ("worst", "nominal")
_WORST = {"gml": min, "pmr": min, "gmh": max, "pmb": min, "gmb": max}


class RobustEvaluator:
    """The worst case over ``conditions`` of one case on one vehicle (see the module doc)."""

    def __init__(self, case: Case, vehicle: Vehicle | None = None, cfg: TransientConfig = TransientConfig(),
                 *, conditions: Sequence[str] | None = None, cost: str = "worst", refine: str = "batch") -> None:
        if cost not in COSTS:
            raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
        names = tuple(conditions) if conditions is not None else condition_names()
        if NOMINAL not in names:
            names = (NOMINAL, *names)
        self.members = [InProcessEvaluator(case, vehicle, cfg, condition=c, refine=refine) for c in names]
        nominal = self.members[names.index(NOMINAL)]
        self.conditions = names
        self.cost = cost
        self.name = f"robust ({cost} of {', '.join(names)})"
        self.case, self.vehicle, self.cfg, self.pm = case, nominal.vehicle, cfg, nominal.pm
        self.condition = f"{cost} of {len(names)} conditions"
        self.load_factor = 1.0
        self._nominal = nominal

    def table(self, design: Mapping[str, float]) -> ParamTable:
        return self._nominal.table(design)

    def margins(self, tables: Sequence[ParamTable]) -> list[Margins]:
        per = [m.margins(tables) for m in self.members]  # per condition, per table
        return [worst_margins([p[i] for p in per]) for i in range(len(tables))]

    def transients(self, tables: Sequence[ParamTable], cfg: TransientConfig | None = None,
                   record: bool = False) -> TransientResult:
        results = [m.transients(tables, cfg, record) for m in self.members]
        if self.cost == "nominal":
            return results[self.members.index(self._nominal)]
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
        return max(m.closed_loop_radius(table) for m in self.members)


def worst_margins(each: Sequence[Margins]) -> Margins:
    """Per margin the worst of ``each`` (see the module doc), with that member's crossings."""
    values: dict[str, float | None] = {}
    crossings = {}
    for name in MARGINS:
        got = [(getattr(m, name), m) for m in each]
        if any(v is None for v, _ in got):
            values[name] = None
            continue
        v, member = _WORST[name](got, key=lambda g: g[0])
        values[name] = v
        crossings[name] = member.crossings.get(name, [])
    gs = all(m.pmb_gain_stabilised for m in each)
    return Margins(**values, pmb_gain_stabilised=gs, crossings=crossings)
