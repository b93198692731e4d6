"""The study's off-nominal results (spec §7; its Tables 5-19 and 5-20: the final designs of cases 3
and 4 under the four off-nominal conditions) against a vehicle, cell by cell.

A *cell* is one quantity of one condition of one case: a margin (compared by value, target 1 dB or
2°) or Max α_eff (compared by its change from the same design at nominal, in percent: the study's
nominal and the vehicle's differ by the nominal fit's error; target 10 points). The calibration fits
these cells (:mod:`acldt_opt.vehicle.calibrate`) and the robustness report prints them beside the
study's (:mod:`acldt_opt.robustness.offnominal`). :data:`LEFT` names the cells no vehicle obeying
spec §1 can meet, and why; they are reported, not fitted. :func:`study_trends` checks the trends the
study's two tables agree on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from plant_sim.vehicle import Vehicle

from .cases import MARGINS, case_plant, get_case
from .conditions import NOMINAL, load_factor, off_nominal_plant, published_offnominal
from .evaluator import InProcessEvaluator
from .transient import TransientConfig

MISSING = 20.0  # the residual of a cell with no value (no crossing, a diverged run)

#: the off-nominal tables the study gives (cases 3-4 final designs, spec §7) and their targets: a margin
#: within 1 dB / 2° of the study's value, Max α_eff's change from nominal within 10 points of the study's
OFFNOMINAL_CASES = (3, 4)
OFF_TOLERANCE = {"gml": 1.0, "pmr": 2.0, "gmh": 1.0, "pmb": 2.0, "gmb": 1.0}
OFF_ALPHA_TOL_PTS = 10.0
#: the cells no vehicle obeying spec §1 can meet, left out of the fit (docs/vehicle.md, "Off-nominal")
LEFT: dict[tuple[str, str], str] = {
    ("high_aero", "gml"): "Q, C_Na and l_cp each +10 % raise the aerodynamic moment N_a*l_cp by 33 %, which "
                          "lowers the low-frequency gain margin by 20*log10(1.33) = 2.5 dB whatever the rest of the "
                          "vehicle; the study prints -0.0 (case 3) and -0.5 dB (case 4)",
    ("low_aero", "gml"): "the aerodynamic moment falls 27 %, which raises GML by 2.7 dB; the study prints GML "
                         "falling (-0.9 dB case 3, -0.4 dB case 4), the same way as under high aero",
}


def offnominal_cells() -> list[tuple[int, str, str]]:
    """(case, condition, quantity) of every off-nominal cell the study gives (nominal rows excluded)."""
    pub = published_offnominal()
    return [(n, cond, q) for n in OFFNOMINAL_CASES for cond in pub[n] if cond != NOMINAL
            for q in ("max_alpha_eff", *MARGINS)]


@dataclass
class OffNominalCell:
    """One cell of the study's off-nominal tables on a vehicle. ``max_alpha_eff`` cells compare the
    change from nominal in percent (the study's nominal and the vehicle's differ by the nominal fit's
    error); margin cells compare values. ``left``: why the fit leaves the cell out (None: fitted)."""
    case: int
    condition: str
    quantity: str
    published: float
    computed: float | None
    left: str | None = None

    @property
    def error(self) -> float | None:
        """Computed − published (points of percent for ``max_alpha_eff``, dB or deg for margins)."""
        return None if self.computed is None else self.computed - self.published

    @property
    def tolerance(self) -> float:
        """The cell's target (OFF_ALPHA_TOL_PTS or OFF_TOLERANCE)."""
        return OFF_ALPHA_TOL_PTS if self.quantity == "max_alpha_eff" else OFF_TOLERANCE[self.quantity]

    @property
    def met(self) -> bool:
        """Within the target."""
        return self.error is not None and abs(self.error) <= self.tolerance

    def residual(self) -> float:
        """The error in tolerances (a missing value counts as a large residual)."""
        e = self.error
        return MISSING if e is None or not math.isfinite(e) else e / self.tolerance


def case_cells(n: int, values: Mapping[str, Mapping[str, float | None]],
               nominal: bool = False) -> list[OffNominalCell]:
    """The cells of case ``n`` from our ``values`` (condition → ``max_alpha_eff`` in degrees and the five
    margins, for every condition of the study's table, nominal included); ``nominal``: the nominal
    row's cells too (its Max α_eff change is 0 on both sides)."""
    pub = published_offnominal()[n]
    nominal_alpha, nominal_pub = values[NOMINAL]["max_alpha_eff"], pub[NOMINAL]["max_alpha_eff"]
    out = []
    for cond, p in pub.items():
        if cond == NOMINAL and not nominal:
            continue
        a = values[cond]["max_alpha_eff"]
        d = None if a is None or nominal_alpha is None else 100.0 * (a / nominal_alpha - 1.0)
        out.append(OffNominalCell(n, cond, "max_alpha_eff", 100.0 * (p["max_alpha_eff"] / nominal_pub - 1.0), d))
        for q in MARGINS:
            out.append(OffNominalCell(n, cond, q, p[q], values[cond][q], LEFT.get((cond, q))))
    return out


def evaluate_offnominal(vehicle: Vehicle, full: bool = False) -> list[OffNominalCell]:
    """The study's off-nominal cells (cases 3-4 final, four conditions) on ``vehicle``: margins and
    Max α_eff's change from the same design at nominal; Max α on the linear loop (``full``: the
    nonlinear simulation, noise off, as the robustness report runs it)."""
    pub = published_offnominal()
    cfg = TransientConfig(noise=False)
    out = []
    for n in OFFNOMINAL_CASES:
        case = get_case(n)
        design = case.point("final").params
        values: dict[str, dict[str, float | None]] = {}
        for cond in pub[n]:
            ev = InProcessEvaluator(case, vehicle, cfg, transient_model="kernel" if full else "linear",
                                    condition=cond)
            table = ev.table(design)
            res = ev.transients([table])
            values[cond] = {**ev.margins([table])[0].as_dict(),
                            "max_alpha_eff": None if res.diverged[0] else float(res.max_alpha_deg[0]) * ev.load_factor}
        out += case_cells(n, values)
    return out


def lowfreq_alpha_eff_change(vehicle: Vehicle, n: int, point: str, condition: str) -> float:
    """Max α_eff's change (percent) from nominal under ``condition`` by the study's own low-frequency
    analysis (spec §8) of a conventional load relief: α/α_w ≈ K_o/(1 + K_o·K_LR), with
    K_o = K_F·F·l_cg/(K_F·F·l_cg − N_α·l_cp) and K_LR = KV_LR·N_α·(l_cp + l_cg)·T/(M·l_cg) of the flown
    plant, the design unchanged; the estimator does not enter it. A check of what the study's tables
    say the physics does, independent of the full model (docs/vehicle.md, "Off-nominal")."""
    case = get_case(n)
    if case.load_relief != "conventional":
        raise ValueError(f"case {n}: the low-frequency formula here is the conventional load relief's")
    d = case.point(point).params
    nominal = case_plant(case, vehicle)
    T = vehicle.timing.sample_period_s

    def ratio(pm) -> float:
        k_o = d["k_f"] * pm.f * pm.l_cg / (d["k_f"] * pm.f * pm.l_cg - pm.n_alpha * pm.l_cp)
        k_lr = d["kv_lr"] * pm.n_alpha * (pm.l_cp + pm.l_cg) * T / (pm.m * pm.l_cg)
        return k_o / (1.0 + k_o * k_lr)

    off = off_nominal_plant(nominal, condition)
    return 100.0 * (load_factor(off, nominal) * ratio(off) / ratio(nominal) - 1.0)


#: the trends both of the study's tables show: (what, condition above, condition below, quantity)
TRENDS: tuple[tuple[str, str, str, str], ...] = (
    ("GMB rises with thrust", "high_thrust", "low_thrust", "gmb"),
    ("PMB falls with thrust", "low_thrust", "high_thrust", "pmb"),
    ("loads rise with thrust (high)", "high_thrust", NOMINAL, "max_alpha_eff"),
    ("loads rise with thrust (low)", NOMINAL, "low_thrust", "max_alpha_eff"),
    ("loads rise with aero (high)", "high_aero", NOMINAL, "max_alpha_eff"),
    ("loads rise with aero (low)", NOMINAL, "low_aero", "max_alpha_eff"),
)


def study_trends(values: dict[str, dict[str, float | None]]) -> list[tuple[str, bool]]:
    """Each of :data:`TRENDS` on one case's ``values`` (condition → quantity → value, ``max_alpha_eff``
    in degrees or as its change from nominal: the order is the same): (what, whether the vehicle shows it)."""
    out = []
    for what, above, below, q in TRENDS:
        a, b = values[above].get(q), values[below].get(q)
        out.append((what, a is not None and b is not None and math.isfinite(a) and math.isfinite(b) and a > b))
    return out


#: how far a trend may go the wrong way before its residual is 1 (a hinge: 0 while the trend holds);
#: Max α_eff in points of its change from nominal
TREND_SCALE = {"gmb": 0.3, "pmb": 1.0, "max_alpha_eff": 1.0}

#: the trends the calibration fits as hinges: all of them (a Max α_eff cell within its 10 points of
#: the study's does not fix the sign of a 7-point change; the hinge does, and costs nothing once it holds)
FITTED_TRENDS = TRENDS


def _values(cells: Sequence[OffNominalCell]) -> dict[int, dict[str, dict[str, float | None]]]:
    """case → condition → quantity → our value, Max α_eff as its change from nominal (nominal: 0)."""
    out: dict[int, dict[str, dict[str, float | None]]] = {}
    for c in cells:
        out.setdefault(c.case, {NOMINAL: {"max_alpha_eff": 0.0}}).setdefault(c.condition, {})[c.quantity] = c.computed
    return out


def case_trends(cells: Sequence[OffNominalCell]) -> dict[int, list[tuple[str, bool]]]:
    """:func:`study_trends` of each case of ``cells``."""
    return {n: study_trends(vals) for n, vals in sorted(_values(cells).items())}


def trend_residuals(cells: Sequence[OffNominalCell]) -> list[float]:
    """One residual per case and trend of :data:`FITTED_TRENDS`: 0 while the vehicle shows the trend,
    else how far it goes the other way in :data:`TREND_SCALE`."""
    out = []
    for _n, vals in sorted(_values(cells).items()):
        for _what, above, below, q in FITTED_TRENDS:
            a, b = vals.get(above, {}).get(q), vals.get(below, {}).get(q)
            if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
                out.append(MISSING)
            else:
                out.append(max(0.0, b - a) / TREND_SCALE[q])
    return out


def summary(cells: Sequence[OffNominalCell]) -> dict[str, int]:
    """Counts against the targets: margin cells within 1 dB / 2° (of 40), Max α_eff cells within 10
    points (of 8), and the cells left out of the fit."""
    margins = [c for c in cells if c.quantity != "max_alpha_eff"]
    alpha = [c for c in cells if c.quantity == "max_alpha_eff"]
    return {"margins_met": sum(c.met for c in margins), "margins": len(margins),
            "alpha_met": sum(c.met for c in alpha), "alpha": len(alpha), "left": sum(c.left is not None for c in cells)}
