"""Off-nominal conditions (spec §7) and the effective angle of attack (spec §4), as data.

A condition is a set of percentage changes of F, M, I_yy, l_cg, V, Q, C_Nα and l_cp applied to the
vehicle and the flight condition a case uses (``acldt_opt/data/offnominal.toml``, validated by
:class:`OffNominalData`). ``nominal`` is the condition with every change 0. A change of l_cg is a move
of the cg along the body: the IMU, fixed to the structure, moves the other way relative to the cg
(l_IMU − Δl_cg); the cp arm l_cp is held, as the study's table holds it (:func:`scaled`).

What the flight software is told of a condition (docs/vehicle.md, "What the flight software knows"):
its table's estimator coefficients c_V, c_D are derived from the condition's thrust, mass and pitch
inertia (:data:`TOLD`: the motor's predicted performance and the vehicle's mass properties, known at
launch) with the nominal geometry and aerodynamics (:func:`told_plant`); the design parameters are
flown unchanged. A dispersed plant (Monte Carlo, :mod:`acldt_opt.robustness.dispersion`) is not told:
its table is the nominal one.

Loads under an off-nominal condition are compared through the effective angle of attack
α_eff = L·α' with L = S·Q'·C'_Nα·(1 + l'_cp/l'_cg) / (S·Q·C_Nα·(1 + l_cp/l_cg)) (:func:`load_factor`),
proportional to the normal load F_N = S·Q·C_Nα·(1 + l_cp/l_cg)·α, with the primes the condition
states (as the study weighted its tables); under a change of speed the vehicle's C_Nα also follows
the Mach number (:func:`mach_response`), which the plant flies and :func:`normal_load_factor` weights.

The constraint values a robust design meets at the off-nominal conditions are data too
(``[constraints.NAME]`` of the same file, :class:`Relaxation`): each margin's requirement relaxed by a
stated amount off-nominal. ``nominal`` (every relaxation 0: the case's own values at every condition)
is reserved; ``study`` is the allowance the study gave its "worst case" trajectory (spec §6, cases 5–6
against 3–4). :func:`offnominal_constraints` applies one to a case's constraints (docs/robustness.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

from plant_sim.schema import DataError, build, param, parse_toml, tables
from plant_sim.vehicle import FlightCondition, PlantModel, Vehicle, plant_model

from ..errors import UsageError
from .cases import Constraints

NOMINAL = "nominal"

#: the quantities a condition changes, in the spec's column order: key -> what it scales
QUANTITIES: Mapping[str, str] = {
    "thrust": "F", "mass": "M", "pitch_inertia": "I_yy", "l_cg": "l_cg", "velocity": "V", "q": "Q",
    "c_na": "C_Na", "l_cp": "l_cp",
}


def _pct(what: str):
    return param(-50.0, 50.0, "%", f"change of {what} from nominal", default=0.0)


@dataclass(frozen=True)
class OffNominal:
    """``[condition.NAME]``: percentage changes from nominal (0 where left out)."""

    thrust_pct: float = _pct("thrust F")
    mass_pct: float = _pct("mass M")
    pitch_inertia_pct: float = _pct("pitch inertia I_yy")
    l_cg_pct: float = _pct("cg to hinge line l_cg")
    velocity_pct: float = _pct("air-relative speed V")
    q_pct: float = _pct("dynamic pressure Q")
    c_na_pct: float = _pct("normal-force slope C_Na")
    l_cp_pct: float = _pct("cg to cp l_cp")

    def factors(self) -> dict[str, float]:
        """Each quantity's multiplier: 1 + pct/100."""
        return {k: 1.0 + getattr(self, f"{k}_pct") / 100.0 for k in QUANTITIES}


def _relax(what: str, unit: str, lo: float, hi: float):
    return param(lo, hi, unit, f"{what} requirement relaxed off-nominal by (negative: stricter)", default=0.0)


@dataclass(frozen=True)
class Relaxation:
    """``[constraints.NAME]``: how much each margin's requirement is relaxed at an off-nominal
    condition, in the margin's unit, towards the unsafe side (GML, PMR, PMB lower; GMH, GMB closer to
    0 dB); 0 where left out."""

    gml_db: float = _relax("GML", "dB", -3.0, 3.0)
    pmr_deg: float = _relax("PMR", "deg", -15.0, 15.0)
    gmh_db: float = _relax("GMH", "dB", -3.0, 3.0)
    pmb_deg: float = _relax("PMB", "deg", -15.0, 15.0)
    gmb_db: float = _relax("GMB", "dB", -3.0, 3.0)

    def of(self, margin: str) -> float:
        """The relaxation of margin ``name`` (``gml`` ... ``gmb``) in its unit (dB or deg)."""
        unit = "db" if margin in ("gml", "gmh", "gmb") else "deg"
        return float(getattr(self, f"{margin}_{unit}"))


@dataclass(frozen=True)
class OffNominalData:
    """The whole of ``offnominal.toml``."""

    condition: Mapping[str, OffNominal] = tables(OffNominal)
    constraints: Mapping[str, Relaxation] = tables(Relaxation, optional=True)


def _load(text: str | None, source: str) -> OffNominalData:
    if text is None:
        text = resources.files("acldt_opt").joinpath("data/offnominal.toml").read_text()
    raw = parse_toml(text, source)
    data = build(OffNominalData, raw, source)
    if NOMINAL in data.condition:
        raise DataError(f"{source}: [condition.{NOMINAL}] is reserved (nominal is every change 0)")
    if NOMINAL in data.constraints:
        raise DataError(f"{source}: [constraints.{NOMINAL}] is reserved (the case's own values at every condition)")
    return data


def load_conditions(text: str | None = None, source: str = "acldt_opt/data/offnominal.toml") -> dict[str, OffNominal]:
    """The packaged off-nominal conditions (or those of ``text``), ``nominal`` first."""
    return {NOMINAL: OffNominal(), **_load(text, source).condition}


def load_constraint_sets(text: str | None = None,
                         source: str = "acldt_opt/data/offnominal.toml") -> dict[str, Relaxation]:
    """The packaged off-nominal constraint sets (or those of ``text``), ``nominal`` (no relaxation) first."""
    return {NOMINAL: Relaxation(), **_load(text, source).constraints}


def constraint_set_names() -> tuple[str, ...]:
    """The names of the packaged off-nominal constraint sets, ``nominal`` first."""
    return tuple(load_constraint_sets())


def get_constraint_set(name: str) -> Relaxation:
    """The packaged constraint set ``name``; an unknown name is a UsageError (exit 2)."""
    known = load_constraint_sets()
    if name not in known:
        raise UsageError(f"no off-nominal constraint set {name!r}; known: {', '.join(known)}")
    return known[name]


def offnominal_constraints(constraints: Constraints, relaxation: Relaxation) -> Constraints:
    """``constraints`` (a case's :class:`~acldt_opt.analysis.cases.Constraints`) relaxed by
    ``relaxation``: GML, PMR, PMB lowered, GMH, GMB raised towards 0 dB; the error ranges unchanged."""
    values = {m: c + (relaxation.of(m) if m in ("gmh", "gmb") else -relaxation.of(m))
              for m, c in constraints.values.items()}
    return dataclasses.replace(constraints, values=values)


_CONDITIONS: dict[str, OffNominal] | None = None


def conditions() -> dict[str, OffNominal]:
    """The packaged off-nominal conditions by name, ``nominal`` first (loaded once)."""
    global _CONDITIONS
    if _CONDITIONS is None:
        _CONDITIONS = load_conditions()
    return _CONDITIONS


def condition_names() -> tuple[str, ...]:
    """The names of the packaged off-nominal conditions, ``nominal`` first."""
    return tuple(conditions())


def get_condition(name: str) -> OffNominal:
    """The packaged off-nominal condition ``name``; an unknown name is a UsageError (exit 2)."""
    known = conditions()
    if name not in known:
        raise UsageError(f"no off-nominal condition {name!r}; known: {', '.join(known)}")
    return known[name]


def scaled(vehicle: Vehicle, cond: FlightCondition, factors: Mapping[str, float],
           name: str | None = None) -> tuple[Vehicle, FlightCondition]:
    """``vehicle`` and ``cond`` with the quantities of :data:`QUANTITIES` multiplied by ``factors``
    (missing keys: 1). C_Nα and l_cp are scaled where they take effect: the condition's values
    when it overrides the airframe's, the airframe's otherwise (the result always states them). A
    change of l_cg moves the cg along the body, so the IMU's arm l_IMU changes by −Δl_cg (the IMU is
    fixed to the structure); l_cp is held (the study lists it and leaves it unchanged). A change of
    air speed changes the Mach number (the same altitude), and C_Nα follows it as the vehicle says
    (:func:`mach_response`: ``airframe.cna_speed_exponent``), on top of any stated change of C_Nα."""
    unknown = sorted(set(factors) - set(QUANTITIES))
    if unknown:
        raise ValueError(f"unknown quantities {unknown}; known: {list(QUANTITIES)}")
    f = {k: float(factors.get(k, 1.0)) for k in QUANTITIES}
    f["c_na"] *= mach_response(vehicle, f["velocity"])
    a = vehicle.airframe
    s_cna, l_cp = cond.aero(a)
    l_cg = a.l_cg_ft * f["l_cg"]
    airframe = dataclasses.replace(a, thrust_lbf=a.thrust_lbf * f["thrust"], mass_slug=a.mass_slug * f["mass"],
                                   pitch_inertia_slugft2=a.pitch_inertia_slugft2 * f["pitch_inertia"],
                                   l_cg_ft=l_cg, l_imu_ft=a.l_imu_ft - (l_cg - a.l_cg_ft))
    new_cond = dataclasses.replace(cond, name=name or cond.name, q_psf=cond.q_psf * f["q"],
                                   velocity_fps=cond.velocity_fps * f["velocity"],
                                   s_cna_ft2=s_cna * f["c_na"], l_cp_ft=l_cp * f["l_cp"])
    return dataclasses.replace(vehicle, airframe=airframe, conditions=(new_cond,)), new_cond


def mach_response(vehicle: Vehicle, velocity_factor: float) -> float:
    """The factor on C_Nα of a change of air speed by ``velocity_factor`` at the same altitude:
    (V'/V)**k, k = ``airframe.cna_speed_exponent`` (d ln C_Nα / d ln V; 1 when V is unchanged)."""
    return float(velocity_factor) ** vehicle.airframe.cna_speed_exponent


#: the quantities of a condition the flight software's table is derived from (the rest nominal)
TOLD = ("thrust", "mass", "pitch_inertia")


def told_factors(name: str) -> dict[str, float]:
    """The multipliers of :data:`TOLD` that condition ``name`` gives the flight software."""
    factors = get_condition(name).factors()
    return {k: factors[k] for k in TOLD}


def told_plant(pm: PlantModel, name: str) -> PlantModel:
    """The plant the flight software's table is derived for when the nominal plant ``pm`` flies
    condition ``name``: ``pm`` with the condition's changes of :data:`TOLD` only (docs/vehicle.md)."""
    if name == NOMINAL:
        return pm
    vehicle, cond = scaled(pm.vehicle, pm.condition, told_factors(name), name=f"{pm.condition.name}/{name} (as told)")
    return plant_model(vehicle, cond)


def off_nominal_plant(pm: PlantModel, name: str) -> PlantModel:
    """The plant ``pm`` (a vehicle at a flight condition) under off-nominal condition ``name``."""
    if name == NOMINAL:
        return pm
    vehicle, cond = scaled(pm.vehicle, pm.condition, get_condition(name).factors(),
                           name=f"{pm.condition.name}/{name}")
    return plant_model(vehicle, cond)


def published_offnominal() -> dict[int, dict[str, dict[str, float]]]:
    """The study's off-nominal results (its Tables 5-19 and 5-20: cases 3-4 final designs,
    ``acldt_opt/data/published_offnominal.toml``): case → condition (``nominal`` first) → quantity
    (``max_alpha_eff`` in degrees, the five margins in dB / deg) → value."""
    source = "acldt_opt/data/published_offnominal.toml"
    raw = parse_toml(resources.files("acldt_opt").joinpath("data/published_offnominal.toml").read_text(), source)
    try:
        rows = raw["rows"]
        out = {int(n): {cond: {k: float(v[i]) for k, v in table.items()} for i, cond in enumerate(rows)}
               for n, table in raw["case"].items()}
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise DataError(f"{source}: {exc}") from exc
    for n, conds in out.items():
        unknown = set(conds) - set(condition_names())
        if unknown:
            raise DataError(f"{source} [case.{n}]: unknown condition(s) {sorted(unknown)}")
    return out


def load_factor(pm: PlantModel, nominal: PlantModel) -> float:
    """α_eff / α' (spec §4): S·Q'·C'_Nα·(1 + l'_cp/l'_cg) / (S·Q·C_Nα·(1 + l_cp/l_cg)) with the primes
    the condition *states* (spec §7's table: Q' +10 % and C'_Nα unchanged under high thrust), as the
    study weights its tables: the vehicle's own response of C_Nα to the condition's change of speed
    (:func:`mach_response`) is flown but not weighted (docs/vehicle.md, "The thrust conditions' normal
    force"). :func:`normal_load_factor` is the flown normal load's."""
    mach = mach_response(nominal.vehicle, pm.condition.velocity_fps / nominal.condition.velocity_fps)
    return normal_load_factor(pm, nominal) / mach


def normal_load_factor(pm: PlantModel, nominal: PlantModel) -> float:
    """The flown normal load's ratio per unit α': S·Q'·C'_Nα·(1 + l'_cp/l'_cg) / (S·Q·C_Nα·(1 + l_cp/l_cg))
    with the C'_Nα the plant flies (the Mach response included)."""
    return (pm.n_alpha * (1.0 + pm.l_cp / pm.l_cg)) / (nominal.n_alpha * (1.0 + nominal.l_cp / nominal.l_cg))
