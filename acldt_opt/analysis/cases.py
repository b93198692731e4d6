"""The six published cases (spec §6) as package data, and the design parameter sets they start from.

KD_LR sign convention: the project uses θ_LR = LP(KV_LR·ΔV_N + KD_LR·δ_m) everywhere. The study's
first-order runs (cases 1–2) print KD_LR in that convention; its fourth-order runs (cases 3–6) print
it with the opposite sign (spec §8: only that reading reproduces their weighting factors R and gives
load relief). :func:`load_cases` converts the fourth-order values on load; ``kd_lr_published`` keeps
the printed number.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from flight_sw.filters import NOTCH_WN_DEN, NOTCH_WN_NUM, NOTCH_ZETA_DEN, NOTCH_ZETA_NUM
from flight_sw.params import BY_NAME, DESIGN_NAMES, ParamError, ParamTable, check_value, make_table
from plant_sim.schema import DataError, build, choice, param, parse_toml, table, tables
from plant_sim.vehicle import PlantModel, Vehicle, plant_model

from ..errors import UsageError

#: the five margins, in the study's order, and their units
MARGINS = ("gml", "pmr", "gmh", "pmb", "gmb")
MARGIN_UNITS: Mapping[str, str] = {"gml": "dB", "pmr": "deg", "gmh": "dB", "pmb": "deg", "gmb": "dB"}
#: the published cases (spec §6)
CASE_NUMBERS = tuple(range(1, 7))


def constraints_text(met: Mapping[str, bool]) -> str:
    """``"all constraints met"`` or ``"constraints met: 4 of 5 (not met: GMH)"`` for progress lines."""
    if all(met.values()):
        return "all constraints met"
    failed = ", ".join(m.upper() for m, ok in met.items() if not ok)
    return f"constraints met: {sum(met.values())} of {len(met)} (not met: {failed})"


def margin_symbol(name: str) -> str:
    """The unit of margin ``name`` as plots and Markdown tables print it (``°`` for ``deg``)."""
    unit = MARGIN_UNITS[name]
    return "°" if unit == "deg" else unit


@dataclass(frozen=True)
class Constraints:
    """A case's margin constraints: per margin its required value (dB or deg) and its error range."""
    values: Mapping[str, float]  # margin name -> constraint (dB or deg)
    ranges: Mapping[str, float]  # margin name -> error range


@dataclass(frozen=True)
class DesignPoint:
    """A published parameter set of a case, with its published results."""

    params: Mapping[str, float]          # design parameters in the project's convention
    published: Mapping[str, float]       # max_alpha_deg and the published margins
    kd_lr_published: float
    weighting_r: float | None


@dataclass(frozen=True)
class Case:
    """One published case: filter order, load relief, dynamic pressure (lb/ft²), constraints and its
    published design points."""
    number: int
    filter_order: int          # 1 or 4
    load_relief: str           # "conventional" or "alternative"
    q_psf: float
    constraints: Constraints
    points: Mapping[str, DesignPoint]  # "initial" and, where published, "final"

    @property
    def free_names(self) -> tuple[str, ...]:
        """The ACLDT decision variables of this case (no pole2 for first order, no KD_LR for
        conventional load relief)."""
        names = list(DESIGN_NAMES)
        if self.filter_order == 1:
            names.remove("pole2")
        if self.load_relief == "conventional":
            names.remove("kd_lr")
        return tuple(names)

    def point(self, name: str) -> DesignPoint:
        """The published design point ``name``; one the case does not publish is a UsageError (exit 2)."""
        if name not in self.points:
            raise UsageError(f"case {self.number} has no published '{name}' point; "
                             f"available: {', '.join(self.points)}")
        return self.points[name]


def _kd_sign(filter_order: int) -> float:
    return -1.0 if filter_order == 4 else 1.0


# -- the schema of published_cases.toml (plant_sim.schema: every key, type and range declared) ---------

_DB_WIDE = (-100.0, 100.0)


def _design(name: str, required: bool = True):
    """A design parameter of a published point: the flight software's declared range and unit."""
    s = BY_NAME[name]
    return param(s.lo, s.hi, s.unit, s.doc, **({} if required else {"default": None}))


def _margin(lo: float, hi: float, doc: str, required: bool = True, *, unit: str):
    return param(lo, hi, unit, doc, **({} if required else {"default": None}))


@dataclass(frozen=True)
class NotchData:
    """``[notch]``: the study's fixed notch; must equal the flight software's (flight_sw.filters)."""

    zeta_num: float = param(0.0, 2.0, "", "numerator damping")
    wn_num: float = param(0.0, 100.0, "", "numerator natural frequency (w-plane)", lo_open=True)
    zeta_den: float = param(0.0, 2.0, "", "denominator damping")
    wn_den: float = param(0.0, 100.0, "", "denominator natural frequency (w-plane)", lo_open=True)


@dataclass(frozen=True)
class RangesData:
    """``ranges = {...}`` of a constraint set: the error range of each constrained margin."""

    gml: float | None = param(0.0, 10.0, MARGIN_UNITS["gml"], "GML error range", default=None)
    pmr: float | None = param(0.0, 30.0, MARGIN_UNITS["pmr"], "PMR error range", default=None)
    gmh: float | None = param(0.0, 10.0, MARGIN_UNITS["gmh"], "GMH error range", default=None)
    pmb: float | None = param(0.0, 30.0, MARGIN_UNITS["pmb"], "PMB error range", default=None)
    gmb: float | None = param(0.0, 10.0, MARGIN_UNITS["gmb"], "GMB error range", default=None)


@dataclass(frozen=True, kw_only=True)
class ConstraintsData:
    """``[constraints.NAME]``: a constraint set (GMH and GMB are negative gains in dB)."""

    ranges: RangesData = table(RangesData, "the error range of each constrained margin")
    gml: float | None = param(0.0, 40.0, MARGIN_UNITS["gml"], "low-frequency gain margin", default=None)
    pmr: float | None = param(0.0, 180.0, MARGIN_UNITS["pmr"], "rigid-body phase margin", default=None)
    gmh: float | None = param(-40.0, 0.0, MARGIN_UNITS["gmh"], "high-frequency gain margin", default=None)
    pmb: float | None = param(0.0, 180.0, MARGIN_UNITS["pmb"], "first-bending phase margin", default=None)
    gmb: float | None = param(-60.0, 0.0, MARGIN_UNITS["gmb"], "second-bending gain margin", default=None)


@dataclass(frozen=True, kw_only=True)
class PointData:
    """``[case.N.initial]`` / ``[case.N.final]``: a published design (KD_LR as printed) and its
    published results."""

    k_f: float = _design("k_f")
    zero: float = _design("zero")
    pole1: float = _design("pole1")
    tau_est: float = _design("tau_est")
    kfb: float = _design("kfb")
    kv_lr: float = _design("kv_lr")
    kd_lr: float = _design("kd_lr")
    tau_lr: float = _design("tau_lr")
    pole2: float | None = _design("pole2", required=False)
    max_alpha_deg: float = param(0.0, 90.0, "deg", "published Max alpha", lo_open=True)
    gml: float | None = _margin(*_DB_WIDE, "published GML", False, unit=MARGIN_UNITS["gml"])
    pmr: float | None = _margin(-180.0, 180.0, "published PMR", False, unit=MARGIN_UNITS["pmr"])
    gmh: float | None = _margin(*_DB_WIDE, "published GMH", False, unit=MARGIN_UNITS["gmh"])
    pmb: float | None = _margin(-180.0, 180.0, "published PMB", False, unit=MARGIN_UNITS["pmb"])
    gmb: float | None = _margin(*_DB_WIDE, "published GMB", False, unit=MARGIN_UNITS["gmb"])
    weighting_r: float | None = param(-100.0, 100.0, "", "the study's weighting factor R", default=None)


@dataclass(frozen=True, kw_only=True)
class CaseData:
    """``[case.N]``: one published case."""

    filter: str = choice(("first_order", "fourth_order"), "bending filter")
    load_relief: str = choice(("conventional", "alternative"), "load-relief law")
    q_psf: float = param(0.0, 2.0e4, "lb/ft^2", "dynamic pressure", lo_open=True)
    constraints: str = field(metadata={"doc": "name of a [constraints.NAME] table"})
    initial: PointData = table(PointData, "the published initial design")
    final: PointData | None = table(PointData, "the published final design", default=None)


@dataclass(frozen=True)
class PublishedData:
    """The whole of ``published_cases.toml``."""

    notch: NotchData = table(NotchData)
    constraints: Mapping[str, ConstraintsData] = tables(ConstraintsData)
    case: Mapping[str, CaseData] = tables(CaseData, keys=[str(n) for n in CASE_NUMBERS])


_ORDER = {"first_order": 1, "fourth_order": 4}
_NOTCH = {"zeta_num": NOTCH_ZETA_NUM, "wn_num": NOTCH_WN_NUM, "zeta_den": NOTCH_ZETA_DEN,
          "wn_den": NOTCH_WN_DEN}


def _constraints(name: str, c: ConstraintsData, where: str) -> Constraints:
    values = {m: getattr(c, m) for m in MARGINS if getattr(c, m) is not None}
    ranges = {m: getattr(c.ranges, m) for m in MARGINS if getattr(c.ranges, m) is not None}
    if set(values) != set(ranges):
        raise DataError(f"{where}: [constraints.{name}] constrains {', '.join(values)} but 'ranges' "
                        f"gives {', '.join(ranges)}; every constrained margin needs exactly one range")
    return Constraints(values=values, ranges=ranges)


def _point(p: PointData, order: int, where: str) -> DesignPoint:
    if order == 4 and p.pole2 is None:
        raise DataError(f"{where}: missing key 'pole2' (a fourth-order case needs it)")
    params = {name: getattr(p, name) for name in DESIGN_NAMES if getattr(p, name) is not None}
    kd_pub = params["kd_lr"]
    params["kd_lr"] = _kd_sign(order) * kd_pub + 0.0  # + 0.0: no "-0.0"
    if order == 1:
        params.pop("pole2", None)
    published = {k: getattr(p, k) for k in ("max_alpha_deg", *MARGINS) if getattr(p, k) is not None}
    return DesignPoint(params=params, published=published, kd_lr_published=kd_pub, weighting_r=p.weighting_r)


def load_cases(text: str | None = None, source: str = "acldt_opt/data/published_cases.toml") -> dict[int, Case]:
    """Parse the packaged published cases (or ``text``, a TOML document of the same shape).

    Every key is declared above (:class:`PublishedData`); a bad file raises
    :class:`plant_sim.schema.DataError` naming ``source``, the table, the key and the allowed range.
    """
    if text is None:
        text = resources.files("acldt_opt").joinpath("data/published_cases.toml").read_text()
    raw = parse_toml(text, source)
    data = build(PublishedData, raw, source)
    for k, v in _NOTCH.items():
        if getattr(data.notch, k) != v:
            raise DataError(f"{source} [notch]: '{k}' = {getattr(data.notch, k)!r} differs from the flight "
                            f"software's fixed notch ({v!r}, flight_sw/filters.py)")
    constraints = {name: _constraints(name, c, source) for name, c in data.constraints.items()}
    out: dict[int, Case] = {}
    for key, c in data.case.items():
        n = int(key)
        where = f"{source} [case.{key}]"
        if c.constraints not in constraints:
            raise DataError(f"{where}: 'constraints' must name a [constraints.NAME] table "
                            f"({', '.join(map(repr, constraints))}), got {c.constraints!r}")
        order = _ORDER[c.filter]
        points = {"initial": _point(c.initial, order, f"{where[:-1]}.initial]")}
        if c.final is not None:
            points["final"] = _point(c.final, order, f"{where[:-1]}.final]")
        out[n] = Case(number=n, filter_order=order, load_relief=c.load_relief, q_psf=c.q_psf,
                      constraints=constraints[c.constraints], points=points)
    return out


_CASES: dict[int, Case] | None = None


def get_case(n: int) -> Case:
    """Published case ``n`` (loaded once); an unknown number is a UsageError (exit 2)."""
    global _CASES
    if _CASES is None:
        _CASES = load_cases()
    if n not in _CASES:
        raise UsageError(f"no case {n}; the study has cases {min(_CASES)}–{max(_CASES)}")
    return _CASES[n]


def estimator_coefficients(pm: PlantModel) -> tuple[float, float]:
    """c_V and c_D of the high-frequency rate estimate Δθ̇ = c_V·ΔV_N + c_D·δ_m (docs/flight_sw.md).

    From I·θ̈ = F·l_cg·δ + N_α·l_cp·α and a_IMU = (N_α·α − F·δ)/M + l_IMU·θ̈, eliminating α:
    θ̈·(I + M·l_cp·l_IMU) = M·l_cp·a_IMU + F·(l_cg + l_cp)·δ; over one cycle a_IMU·T = ΔV_N.
    """
    den = pm.iyy + pm.m * pm.l_cp * pm.l_imu
    T = pm.vehicle.timing.sample_period_s
    return pm.m * pm.l_cp / den, pm.f * (pm.l_cg + pm.l_cp) * T / den


def case_plant(case: Case, vehicle: Vehicle) -> PlantModel:
    """The linear plant model of ``vehicle`` at the flight condition of the case's dynamic pressure."""
    return plant_model(vehicle, vehicle.condition_for_q(case.q_psf))


def fsw_table(case: Case, design: Mapping[str, float], pm: PlantModel) -> ParamTable:
    """The complete flight-software table for ``design`` on ``case``: the design parameters plus the
    estimator coefficients derived from ``pm`` (the plant the flight software is told: the nominal
    one, or an off-nominal condition's thrust and mass properties) and the case's filter order."""
    c_v, c_d = estimator_coefficients(pm)
    values: dict[str, Any] = {p.name: p.default for p in BY_NAME.values()}
    values.update(design)
    if case.filter_order == 1:
        values["pole2"] = BY_NAME["pole2"].default  # unused by a first-order filter
    if case.load_relief == "conventional" and values["kd_lr"] != 0.0:
        raise UsageError(f"case {case.number} uses conventional load relief: kd_lr must be 0, "
                         f"got {values['kd_lr']!r}")
    values.update(c_v=c_v, c_d=c_d, filter_order=float(case.filter_order))
    return make_table(values)


def load_params_file(path: str | Path, case: Case) -> dict[str, float]:
    """Read a ``--params`` TOML file: exactly the case's design keys (pole2 only for fourth order)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"cannot read parameter file {p}: {exc.strerror}") from exc
    except UnicodeDecodeError:
        raise UsageError(f"{p}: not a text file (a TOML file of design parameters is expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{p}: not valid TOML: {exc}") from exc
    required = [n for n in DESIGN_NAMES if not (n == "pole2" and case.filter_order == 1)]
    unknown = sorted(set(data) - set(required))
    if unknown:
        extra = " (pole2 applies to fourth-order cases only)" if "pole2" in unknown else ""
        raise UsageError(f"{p}: unknown key(s) {', '.join(unknown)}{extra}; "
                         f"case {case.number} takes: {', '.join(required)}")
    missing = [n for n in required if n not in data]
    if missing:
        raise UsageError(f"{p}: missing key(s) {', '.join(missing)} for case {case.number}")
    out = {}
    for name in required:
        try:
            out[name] = check_value(name, data[name])
        except ParamError as exc:
            raise UsageError(f"{p}: {exc}") from None
    if case.load_relief == "conventional" and out["kd_lr"] != 0.0:
        raise UsageError(f"{p}: case {case.number} uses conventional load relief: kd_lr must be 0, "
                         f"got {out['kd_lr']!r}")
    return out
