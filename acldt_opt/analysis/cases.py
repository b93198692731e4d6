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
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from flight_sw.params import BY_NAME, DESIGN_NAMES, ParamError, ParamTable, check_value, make_table
from plant_sim.vehicle import PlantModel, Vehicle, plant_model

#: the five margins, in the study's order, and their units
MARGINS = ("gml", "pmr", "gmh", "pmb", "gmb")
MARGIN_UNITS: Mapping[str, str] = {"gml": "dB", "pmr": "deg", "gmh": "dB", "pmb": "deg", "gmb": "dB"}
#: the published cases (spec §6)
CASE_NUMBERS = tuple(range(1, 7))


@dataclass(frozen=True)
class Constraints:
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
        if name not in self.points:
            raise ParamError(f"case {self.number} has no published '{name}' point; "
                             f"available: {', '.join(self.points)}")
        return self.points[name]


def _kd_sign(filter_order: int) -> float:
    return -1.0 if filter_order == 4 else 1.0


def load_cases(text: str | None = None) -> dict[int, Case]:
    """Parse the packaged published cases (or ``text``, a TOML document of the same shape)."""
    if text is None:
        text = resources.files("acldt_opt").joinpath("data/published_cases.toml").read_text()
    data = tomllib.loads(text)
    out: dict[int, Case] = {}
    for key, c in data["case"].items():
        n = int(key)
        order = {"first_order": 1, "fourth_order": 4}[c["filter"]]
        cons = data["constraints"][c["constraints"]]
        constraints = Constraints(
            values={m: float(cons[m]) for m in MARGINS if m in cons},
            ranges={m: float(v) for m, v in cons["ranges"].items()},
        )
        points = {}
        for pname in ("initial", "final"):
            if pname not in c:
                continue
            p = c[pname]
            params = {name: float(p[name]) for name in DESIGN_NAMES if name in p}
            kd_pub = params["kd_lr"]
            params["kd_lr"] = _kd_sign(order) * kd_pub + 0.0  # + 0.0: no "-0.0"
            if order == 1:
                params.pop("pole2", None)
            published = {k: float(p[k]) for k in ("max_alpha_deg", *MARGINS) if k in p}
            points[pname] = DesignPoint(params=params, published=published, kd_lr_published=kd_pub,
                                        weighting_r=p.get("weighting_r"))
        out[n] = Case(number=n, filter_order=order, load_relief=c["load_relief"], q_psf=float(c["q_psf"]),
                      constraints=constraints, points=points)
    return out


_CASES: dict[int, Case] | None = None


def get_case(n: int) -> Case:
    global _CASES
    if _CASES is None:
        _CASES = load_cases()
    if n not in _CASES:
        raise ParamError(f"no case {n}; the study has cases {min(_CASES)}–{max(_CASES)}")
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
    return plant_model(vehicle, vehicle.condition_for_q(case.q_psf))


def fsw_table(case: Case, design: Mapping[str, float], pm: PlantModel) -> ParamTable:
    """The complete flight-software table for ``design`` on ``case``: the design parameters plus the
    estimator coefficients derived from the (nominal) vehicle and the case's filter order."""
    c_v, c_d = estimator_coefficients(pm)
    values: dict[str, Any] = {p.name: p.default for p in BY_NAME.values()}
    values.update(design)
    if case.filter_order == 1:
        values["pole2"] = BY_NAME["pole2"].default  # unused by a first-order filter
    if case.load_relief == "conventional" and values["kd_lr"] != 0.0:
        raise ParamError(f"case {case.number} uses conventional load relief: kd_lr must be 0, "
                         f"got {values['kd_lr']!r}")
    values.update(c_v=c_v, c_d=c_d, filter_order=float(case.filter_order))
    return make_table(values)


def load_params_file(path: str | Path, case: Case) -> dict[str, float]:
    """Read a ``--params`` TOML file: exactly the case's design keys (pole2 only for fourth order)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ParamError(f"cannot read parameter file {p}: {exc.strerror}") from exc
    except UnicodeDecodeError:
        raise ParamError(f"{p}: not a text file (a TOML file of design parameters is expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(f"{p}: not valid TOML: {exc}") from exc
    required = [n for n in DESIGN_NAMES if not (n == "pole2" and case.filter_order == 1)]
    unknown = sorted(set(data) - set(required))
    if unknown:
        extra = " (pole2 applies to fourth-order cases only)" if "pole2" in unknown else ""
        raise ParamError(f"{p}: unknown key(s) {', '.join(unknown)}{extra}; "
                         f"case {case.number} takes: {', '.join(required)}")
    missing = [n for n in required if n not in data]
    if missing:
        raise ParamError(f"{p}: missing key(s) {', '.join(missing)} for case {case.number}")
    out = {}
    for name in required:
        try:
            out[name] = check_value(name, data[name])
        except ParamError as exc:
            raise ParamError(f"{p}: {exc}") from None
    if case.load_relief == "conventional" and out["kd_lr"] != 0.0:
        raise ParamError(f"{p}: case {case.number} uses conventional load relief: kd_lr must be 0, "
                         f"got {out['kd_lr']!r}")
    return out
