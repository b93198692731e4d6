"""Calibrate the representative vehicle to the study's published margins and Max α (issue 4).

The study publishes, for ten parameter sets, the five margins and Max α its (unpublished) vehicle
produced. A weighted nonlinear least-squares fit (SciPy ``least_squares``, trust-region reflective,
bounded, several starts) of the vehicle's free parameters reproduces them, the way an engineer
reconstructs a model from a report.

* Residuals are normalised by the target accuracies (GML, GMH 0.3 dB; PMR 1.5°; PMB 3°; GMB 0.5 dB;
  Max α 10 %), so |r| ≤ 1 means "on target".
* Max α is fitted on the exact linear sampled loop (:mod:`acldt_opt.linear_transient`, 4 ms a run,
  within 2e-5 of the simulation with noise off) and re-checked on the full nonlinear simulation with
  noise and quantisation on in the report.
* One vehicle serves both trajectory points: only the dynamic pressure Q, the speed V and what follows
  from the Mach number — the normal-force slope S·C_Nα and the centre of pressure l_cp — differ
  between Q = 4670 and Q = 6000; mass, inertia, thrust, geometry, nozzle and modes are shared.
* Thrust is held at 7.0e5 lbf: the loop only sees force/mass/inertia ratios, so one scale must be fixed.
  Each mode is normalised to unit displacement at the hinge line (φ_NHL = 1) for the same reason.
* The computation delay must be a whole number of 5 ms RK4 steps (0, 5 or 10 ms): it is fitted by
  running the continuous fit for each and keeping the best.
* Sensor noise and quantisation are not fitted: they move Max α by under 0.5 % and no margin at all,
  so the data cannot identify them (their columns of the Jacobian are zero); they stay as chosen.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from plant_sim.vehicle import Vehicle

from ..analysis.cases import CASE_NUMBERS, MARGINS, Case, get_case, margin_symbol
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.offnominal_study import (
    FITTED_TRENDS,
    LEFT,
    TRENDS,
    case_trends,
    evaluate_offnominal,
    offnominal_cells,
    summary,
    trend_residuals,
)
from ..analysis.transient import TransientConfig

#: the nominal targets (issue 23): a published point's margin or Max α is on target within these
TOLERANCE = {"gml": 0.15, "pmr": 1.0, "gmh": 0.15, "pmb": 2.0, "gmb": 0.2}
ALPHA_TOL_REL = 0.05
MISSING_RESIDUAL = 20.0  # a margin that has no crossing in its band (or a diverged run)
#: the weight of an off-nominal residual beside a nominal one (docs/vehicle.md, "Weights")
OFF_WEIGHT = 0.7
#: how much steeper a residual grows past its target (|r| > 1) than inside it: the targets are counts
#: of cells within tolerance, so a cell just outside costs more than one well inside gains
BEYOND = 2.0
#: where the steeper part starts, in tolerances: a little inside the target, so that a cell the fit
#: holds at the start of the steep part is met with room (5 %), not by the last digit of its error
AIM = 0.95


def steep(r: float) -> float:
    """A residual in tolerances, ``BEYOND`` times steeper past ``AIM`` (near a missed target)."""
    a = abs(r)
    return r if a <= AIM else math.copysign(a + BEYOND * (a - AIM), r)

#: the fit's path of the nozzle's radius of gyration k_n (J_n = m_n·k_n², not a key of the vehicle file)
NOZZLE_GYRATION = "airframe.nozzle_gyration_ft"


@dataclass(frozen=True)
class FitParam:
    """One vehicle quantity the fit may change: its path in the vehicle, its bounds, why those
    bounds, and whether it is fitted on a log scale."""
    path: str      # "airframe.mass_slug", "mode.1a.zeta", "condition.q6000.velocity_fps"
    lo: float
    hi: float
    why: str       # the physical reason for the bounds
    log: bool = False

    def get(self, v: Vehicle) -> float:
        """The quantity's value in vehicle ``v``."""
        kind, *rest = self.path.split(".")
        if self.path == NOZZLE_GYRATION:
            return math.sqrt(v.airframe.nozzle_inertia_slugft2 / v.airframe.nozzle_mass_slug)
        if kind == "airframe":
            return getattr(v.airframe, rest[0])
        if kind == "mode":
            return getattr(next(m for m in v.modes if m.name == rest[0]), rest[1])
        if kind == "condition":
            cond = v.condition(rest[0])
            value = getattr(cond, rest[1])
            if value is None:  # an aerodynamic override not given: the airframe's value
                value = getattr(v.airframe, rest[1])
            return value
        raise KeyError(self.path)


FIT_PARAMS: tuple[FitParam, ...] = (
    FitParam("airframe.mass_slug", 3000.0, 12000.0, "first stage at max-Q, thrust/weight 1.9-7.5", log=True),
    FitParam("airframe.pitch_inertia_slugft2", 3.0e5, 6.0e6, "radius of gyration 7-30 ft", log=True),
    FitParam("airframe.l_cg_ft", 20.0, 70.0, "cg 20-70 ft above the hinge of a 70-150 ft stack"),
    FitParam("airframe.l_cp_ft", 2.0, 30.0, "cp ahead of the cg (aerodynamically unstable), not past the nose"),
    FitParam("airframe.l_imu_ft", -30.0, 60.0, "IMU anywhere between the aft skirt and the forward bay"),
    FitParam("airframe.s_cna_ft2", 150.0, 900.0, "S 50-150 ft^2 times C_Na 2-6 /rad", log=True),
    FitParam("airframe.nozzle_mass_slug", 5.0, 150.0, "movable nozzle 160-4800 lb", log=True),
    FitParam(NOZZLE_GYRATION, 0.5, 3.5, "radius of gyration of the nozzle about its own cg, J_n = m_n*k_n^2 "
             "(an exit cone 3-12 ft long)"),
    FitParam("airframe.nozzle_l_ft", 0.5, 4.0, "nozzle cg 0.5-4 ft aft of the hinge line"),
    FitParam("airframe.s_ca_ft2", 5.0, 90.0, "S 50-150 ft^2 times C_A 0.1-0.6 (supersonic, motor burning)", log=True),
    FitParam("airframe.cna_speed_exponent", -2.0, 0.0, "d ln C_Na / d ln V under a thrust condition's change of "
             "speed: 0 (slender-body theory) to -2 (linear supersonic theory, -Ma^2/(Ma^2-1), at Mach 1.41)"),
    FitParam("condition.q4670.velocity_fps", 1500.0, 4500.0, "max-Q at Mach 1.5-4"),
    FitParam("condition.q6000.velocity_fps", 1500.0, 5000.0, "max-Q at Mach 1.5-4.5"),
    FitParam("condition.q6000.s_cna_ft2", 150.0, 900.0, "S*C_Na at the worst-case point's Mach number", log=True),
    FitParam("condition.q6000.l_cp_ft", 2.0, 30.0, "cp at the worst-case point's Mach number"),
    *(p for name in ("1a", "1b", "2") for p in (
        FitParam(f"mode.{name}.zeta", 0.002, 0.05, "structural damping 0.2-5 %", log=True),
        FitParam(f"mode.{name}.gen_mass_slug", 200.0, 3.0e4, "generalised mass for unit hinge displacement", log=True),
        FitParam(f"mode.{name}.sigma_nhl", -0.25, 0.25, "hinge-line slope of a 70-150 ft free-free mode"),
        FitParam(f"mode.{name}.phi_imu", -1.5, 1.5, "IMU displacement relative to the hinge line's"),
        FitParam(f"mode.{name}.sigma_imu", -0.15, 0.15, "IMU slope"),
    )),
)

DELAYS = (0.0, 0.005, 0.01)


def apply(vehicle: Vehicle, values: dict[str, float]) -> Vehicle:
    """A copy of ``vehicle`` with the fit parameters (by path) replaced."""
    air = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("airframe.") and k != NOZZLE_GYRATION}
    if NOZZLE_GYRATION in values:  # J_n = m_n·k_n²: the nozzle's inertia follows its mass and size
        m_n = air.get("nozzle_mass_slug", vehicle.airframe.nozzle_mass_slug)
        air["nozzle_inertia_slugft2"] = m_n * values[NOZZLE_GYRATION] ** 2
    modes = list(vehicle.modes)
    for i, m in enumerate(modes):
        ch = {k.split(".")[2]: v for k, v in values.items() if k.startswith(f"mode.{m.name}.")}
        if ch:
            modes[i] = dataclasses.replace(m, **ch)
    conds = list(vehicle.conditions)
    for i, c in enumerate(conds):
        ch = {k.split(".")[2]: v for k, v in values.items() if k.startswith(f"condition.{c.name}.")}
        if ch:
            conds[i] = dataclasses.replace(c, **ch)
    timing = vehicle.timing
    if "timing.computation_delay_s" in values:
        timing = dataclasses.replace(timing, computation_delay_s=values["timing.computation_delay_s"])
    return dataclasses.replace(vehicle, airframe=dataclasses.replace(vehicle.airframe, **air),
                               modes=tuple(modes), conditions=tuple(conds), timing=timing)


def targets() -> list[tuple[Case, str]]:
    """The ten published sets: cases 1–4 initial and final, cases 5–6 initial."""
    return [(get_case(n), p) for n in CASE_NUMBERS for p in ("initial", "final") if p in get_case(n).points]


def n_nominal_residuals() -> int:
    """One residual per published margin and one per Max α of the published sets (56)."""
    return sum(len([m for m in MARGINS if m in c.point(p).published]) + 1 for c, p in targets())


def n_residuals() -> int:
    """The nominal residuals (:func:`n_nominal_residuals`), one per off-nominal cell fitted (the 48 of
    cases 3-4 less the cells :data:`LEFT`) and one per case and margin trend the study's tables agree on
    (:data:`FITTED_TRENDS`)."""
    cells = offnominal_cells()
    return n_nominal_residuals() + sum(1 for c in cells if (c[1], c[2]) not in LEFT) \
        + len(FITTED_TRENDS) * len({c[0] for c in cells})


@dataclass
class PointResult:
    """One published point on a vehicle: its computed margins and Max α beside the published ones."""
    case: int
    point: str
    computed: dict[str, float | None]
    published: dict[str, float]

    def residuals(self) -> list[float]:
        """The point's residuals: each published margin's error in tolerances, then Max α's relative
        error in its tolerance (a missing value counts as a large residual)."""
        out = []
        for m in MARGINS:
            if m not in self.published:
                continue
            v = self.computed[m]
            out.append(MISSING_RESIDUAL if v is None else steep((v - self.published[m]) / TOLERANCE[m]))
        a, ap = self.computed["max_alpha_deg"], self.published["max_alpha_deg"]
        out.append(MISSING_RESIDUAL if a is None or not math.isfinite(a) else steep((a / ap - 1) / ALPHA_TOL_REL))
        return out


def evaluate_vehicle(vehicle: Vehicle, full: bool = False, filter_unit_dc: float = 1.0) -> list[PointResult]:
    """Margins and Max α of the ten published sets on ``vehicle``; ``full`` uses the nonlinear
    simulation (noise on) for Max α instead of the linear loop; ``filter_unit_dc`` = 0 evaluates the
    bending filters as printed (for the comparison in docs/vehicle.md)."""
    evaluators: dict[int, InProcessEvaluator] = {}
    out = []
    for case, point in targets():
        if case.number not in evaluators:
            evaluators[case.number] = InProcessEvaluator(
                case, vehicle, TransientConfig(), transient_model="kernel" if full else "linear")
        ev = evaluators[case.number]
        table = ev.table(case.point(point).params)
        if table.filter_unit_dc != filter_unit_dc:
            table = table.replace(filter_unit_dc=filter_unit_dc)
        m = ev.margins([table])[0]
        res = ev.transients([table])
        alpha = None if res.diverged[0] else float(res.max_alpha_deg[0])
        computed: dict[str, float | None] = dict(m.as_dict())
        computed["max_alpha_deg"] = alpha if alpha is None or math.isfinite(alpha) else None
        out.append(PointResult(case.number, point, computed, dict(case.point(point).published)))
    return out


class Fit:
    """The least-squares problem in normalised coordinates u ∈ [0, 1] (log scale where declared)."""

    def __init__(self, base: Vehicle, params: Sequence[FitParam] = FIT_PARAMS, filter_unit_dc: float = 1.0,
                 offnominal: bool = True, off_weight: float = OFF_WEIGHT):
        self.base = base
        self.params = tuple(params)
        self.filter_unit_dc = filter_unit_dc
        #: fit the study's off-nominal cells too (weighted by ``off_weight``)
        self.offnominal = offnominal
        self.off_weight = off_weight
        self.nfev = 0

    def to_u(self, values: np.ndarray) -> np.ndarray:
        """The normalised coordinates u ∈ [0, 1] of the quantities ``values``."""
        u = np.empty(len(self.params))
        for i, (p, x) in enumerate(zip(self.params, values)):
            u[i] = (math.log(x / p.lo) / math.log(p.hi / p.lo)) if p.log else (x - p.lo) / (p.hi - p.lo)
        return u

    def from_u(self, u: np.ndarray) -> np.ndarray:
        """The quantities of the normalised coordinates ``u`` (clipped to [0, 1])."""
        x = np.empty(len(self.params))
        for i, (p, ui) in enumerate(zip(self.params, np.clip(u, 0.0, 1.0))):
            x[i] = p.lo * (p.hi / p.lo) ** ui if p.log else p.lo + ui * (p.hi - p.lo)
        return x

    def vehicle(self, x: np.ndarray, delay: float) -> Vehicle:
        """The base vehicle with the quantities ``x`` and the computation delay ``delay`` (s)."""
        vals = {p.path: float(v) for p, v in zip(self.params, x)}
        vals["timing.computation_delay_s"] = delay
        return apply(self.base, vals)

    def residuals(self, u: np.ndarray, delay: float) -> np.ndarray:
        """Every published point's residuals at ``u`` and ``delay`` (s), counted in ``nfev``; a vehicle
        that cannot be evaluated gives large residuals."""
        self.nfev += 1
        try:
            vehicle = self.vehicle(self.from_u(u), delay)
            pts = evaluate_vehicle(vehicle, filter_unit_dc=self.filter_unit_dc)
            cells = evaluate_offnominal(vehicle) if self.offnominal else []
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            return np.full(n_residuals() if self.offnominal else n_nominal_residuals(), MISSING_RESIDUAL)
        off = [steep(c.residual()) for c in cells if c.left is None] + (trend_residuals(cells) if cells else [])
        return np.array([r for p in pts for r in p.residuals()] + [self.off_weight * r for r in off])

    def current(self) -> np.ndarray:
        """The base vehicle's values of the fitted quantities."""
        return np.array([p.get(self.base) for p in self.params])


def run_fit(base: Vehicle, starts: int = 3, delays: Sequence[float] = DELAYS, max_nfev: int = 60,
            seed: int = 0, progress: Callable[[str], None] | None = None,
            filter_unit_dc: float = 1.0, offnominal: bool = True) -> dict[str, Any]:
    """Fit from the current vehicle and ``starts − 1`` random starts, for every delay; best wins.
    ``offnominal``: the study's off-nominal cells (and trends) are residuals too."""
    progress = progress or (lambda s: print(s, file=sys.stderr, flush=True))
    fit = Fit(base, filter_unit_dc=filter_unit_dc, offnominal=offnominal)
    rng = np.random.default_rng(seed)
    x0 = np.clip(fit.current(), [p.lo for p in fit.params], [p.hi for p in fit.params])
    u_starts = [fit.to_u(x0)] + [rng.uniform(0.1, 0.9, len(fit.params)) for _ in range(starts - 1)]
    best: dict[str, Any] | None = None
    runs = []
    t0 = time.perf_counter()
    n_fits = len(delays) * len(u_starts)
    for j, (delay, (i, u0)) in enumerate((d, s) for d in delays for s in enumerate(u_starts)):
        progress(f"calibrate: fit {j + 1} of {n_fits} (delay {1e3 * delay:g} ms, start {i}): "
                 f"at most {max_nfev} evaluations of the ten published sets ...")

        def residuals(u: np.ndarray, delay: float, fit: Fit = fit, start: int = fit.nfev) -> np.ndarray:
            r = fit.residuals(u, delay)
            if (fit.nfev - start) % 25 == 0:
                progress(f"calibrate:   {fit.nfev - start} evaluations, sum r^2 = {float(np.sum(r ** 2)):.2f}, "
                         f"{time.perf_counter() - t0:.0f} s")
            return r

        res = least_squares(residuals, u0, args=(delay,), bounds=(0.0, 1.0), method="trf",
                            diff_step=1e-4, x_scale=1.0, max_nfev=max_nfev)
        cost = float(np.sum(res.fun ** 2))
        runs.append({"delay_s": delay, "start": i, "cost": cost, "max_abs_residual": float(np.max(np.abs(res.fun))),
                     "nfev": int(res.nfev)})
        progress(f"calibrate: delay {1e3 * delay:4.1f} ms start {i}: sum r^2 = {cost:9.2f}, "
                 f"max |r| = {np.max(np.abs(res.fun)):6.2f}, {res.nfev} evaluations, "
                 f"{time.perf_counter() - t0:6.1f} s")
        if best is None or cost < best["cost"]:
            best = {"u": res.x, "delay_s": delay, "cost": cost}
    assert best is not None
    x = fit.from_u(best["u"])
    return {"vehicle": fit.vehicle(x, best["delay_s"]), "values": dict(zip((p.path for p in fit.params), x)),
            "u": best["u"], "delay_s": best["delay_s"], "cost": best["cost"], "runs": runs,
            "evaluations": fit.nfev, "wall_s": time.perf_counter() - t0}


def section8(vehicle: Vehicle) -> dict[str, float]:
    """The relations of spec §8 on ``vehicle`` at Q = 4670 (and the weighting-factor ratio)."""
    a = vehicle.airframe
    T = vehicle.timing.sample_period_s
    n = a.s_cna_ft2 * vehicle.condition_for_q(4670.0).q_psf
    return {
        "N*l_cp/(F*l_cg) (spec: 0.87)": n * a.l_cp_ft / (a.thrust_lbf * a.l_cg_ft),
        "M*l_cg/(N*(l_cp+l_cg)*T) (spec: 0.232)": a.mass_slug * a.l_cg_ft / (n * (a.l_cp_ft + a.l_cg_ft) * T),
        "F*(l_cp+l_cg)*T/(M*l_cp) (spec: 4.94)": a.thrust_lbf * (a.l_cp_ft + a.l_cg_ft) * T / (a.mass_slug * a.l_cp_ft),
    }


def weighting_r(vehicle: Vehicle, kv: float, kd: float) -> float:
    """R = F(l_cp+l_cg)T·KV / (F(l_cp+l_cg)T·KV − M·l_cp·KD) (spec §2), project sign convention."""
    a = vehicle.airframe
    f = a.thrust_lbf * (a.l_cp_ft + a.l_cg_ft) * vehicle.timing.sample_period_s * kv
    return f / (f - a.mass_slug * a.l_cp_ft * kd)


def report(vehicle: Vehicle, fit: dict[str, Any] | None = None) -> str:
    """Markdown: the fitted numbers with their bounds, published vs computed for the ten sets (Max α
    on the full simulation, noise on), summary statistics, the §8 relations and the R factors."""
    lines = [f"# Calibration of vehicle '{vehicle.name}'", ""]
    if fit is not None:
        lines += [f"Least squares: best sum of squared normalised residuals {fit['cost']:.2f} "
                  f"(computation delay {1e3 * fit['delay_s']:.0f} ms), {fit['evaluations']} evaluations, "
                  f"{fit['wall_s']:.0f} s.", "", "| run | delay (ms) | start | sum r² | max abs r | evaluations |",
                  "|---|---|---|---|---|---|"]
        for i, r in enumerate(fit["runs"]):
            lines.append(f"| {i} | {1e3 * r['delay_s']:.0f} | {r['start']} | {r['cost']:.2f} | "
                         f"{r['max_abs_residual']:.2f} | {r['nfev']} |")
        lines.append("")
    lines += ["## Parameters", "", "| parameter | value | lower | upper | on a bound | bounds because |",
              "|---|---|---|---|---|---|"]
    for p in FIT_PARAMS:
        v = p.get(vehicle)
        span = (math.log(p.hi / p.lo) if p.log else p.hi - p.lo)
        pos = (math.log(v / p.lo) / span) if p.log else (v - p.lo) / span
        flag = "**lower**" if pos < 0.005 else ("**upper**" if pos > 0.995 else "")
        lines.append(f"| {p.path} | {v:.6g} | {p.lo:g} | {p.hi:g} | {flag} | {p.why} |")
    lines += ["", f"Fixed: thrust {vehicle.airframe.thrust_lbf:g} lbf (scale), φ_NHL = 1 (mode normalisation), "
              f"computation delay {1e3 * vehicle.timing.computation_delay_s:g} ms, higher-mode frequencies, IMU noise "
              "and quantisation, the flight-path angles γ₀ of the two trajectory points.", ""]
    pts = evaluate_vehicle(vehicle, full=True)
    lines += ["## Published vs computed", "",
              "Max α from the full nonlinear simulation (noise and quantisation on, seed 1). Error in "
              "units (margins) or percent (Max α); ✓ = within the target (GML/GMH "
              f"{TOLERANCE['gml']:g} dB, PMR {TOLERANCE['pmr']:g}°, PMB {TOLERANCE['pmb']:g}°, GMB "
              f"{TOLERANCE['gmb']:g} dB, Max α {100 * ALPHA_TOL_REL:g} %).", "",
              "| case | point | " + " | ".join(f"{m.upper()} pub / ours (err)" for m in MARGINS)
              + " | Max α pub / ours (err) |", "|---|---|" + "---|" * 6]
    errs: dict[str, list[float]] = {m: [] for m in (*MARGINS, "max_alpha_deg")}
    for p in pts:
        cells = []
        for m in MARGINS:
            pub, ours = p.published.get(m), p.computed[m]
            if pub is None:
                cells.append("— / " + ("none" if ours is None else f"{ours:.2f}"))
                continue
            if ours is None:
                cells.append(f"{pub:.2f} / none ✗")
                errs[m].append(math.inf)
                continue
            e = ours - pub
            errs[m].append(e)
            cells.append(f"{pub:.2f} / {ours:.2f} ({e:+.2f}{margin_symbol(m)}){' ✓' if abs(e) <= TOLERANCE[m] else ''}")
        pub, ours = p.published["max_alpha_deg"], p.computed["max_alpha_deg"]
        if ours is None:
            cells.append(f"{pub:.4f} / diverged ✗")
            errs["max_alpha_deg"].append(math.inf)
        else:
            e = 100 * (ours / pub - 1)
            errs["max_alpha_deg"].append(e)
            cells.append(f"{pub:.4f} / {ours:.4f} ({e:+.1f} %){' ✓' if abs(e) <= 100 * ALPHA_TOL_REL else ''}")
        lines.append(f"| {p.case} | {p.point} | " + " | ".join(cells) + " |")
    lines += ["", "## Summary", "", "| quantity | target | within target | RMS error | max abs error |",
              "|---|---|---|---|---|"]
    for m, es in errs.items():
        tol = 100 * ALPHA_TOL_REL if m == "max_alpha_deg" else TOLERANCE[m]
        unit = "%" if m == "max_alpha_deg" else margin_symbol(m)
        arr = np.array(es)
        fin = arr[np.isfinite(arr)]
        rms = float(np.sqrt(np.mean(fin ** 2))) if len(fin) else math.nan
        lines.append(f"| {m} | {tol:g} {unit} | {int(np.sum(np.abs(arr) <= tol))} of {len(arr)} | "
                     f"{rms:.2f} {unit} | {float(np.max(np.abs(arr))):.2f} {unit} |")
    lines += offnominal_report(vehicle)
    lines += ["", "## Spec §8 relations", "", "| relation | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in section8(vehicle).items()]
    lines += ["", "## Weighting factor R of the alternative designs (project sign convention)", "",
              "| case | point | R computed | R published |", "|---|---|---|---|"]
    for n in (2, 4, 6):
        case = get_case(n)
        for point, dp in case.points.items():
            r = weighting_r(vehicle, dp.params["kv_lr"], dp.params["kd_lr"])
            pub = dp.weighting_r
            lines.append(f"| {n} | {point} | {r:.3f} | {'—' if pub is None else f'{pub:.3f}'} |")
    return "\n".join(lines) + "\n"


def offnominal_report(vehicle: Vehicle) -> list[str]:
    """Markdown lines: every cell of the study's off-nominal tables (cases 3-4 final) on ``vehicle``
    (the nonlinear simulation, noise off, as the robustness report runs it): the study's value, ours,
    the error against its target, and whether it is fitted or left (with the reason); then the counts
    and the trends."""
    cells = evaluate_offnominal(vehicle, full=True)
    lines = ["", "## Off-nominal cells (cases 3-4 final designs, the study's Tables 5-19 and 5-20)", "",
             "Margins by value (target 1 dB, 2°); Max α_eff by its change from the same design at nominal "
             "(target 10 points). Nonlinear simulation, noise off.", "",
             "| case | condition | quantity | study | ours | error | target | status |",
             "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        unit = "points" if c.quantity == "max_alpha_eff" else margin_symbol(c.quantity)
        q = "Max α_eff change (%)" if c.quantity == "max_alpha_eff" else c.quantity.upper()
        status = "left: no vehicle obeying spec §1 can meet it" if c.left else ("✓" if c.met else "✗ (fitted, missed)")
        ours = "none" if c.computed is None else f"{c.computed:.2f}"
        err = "—" if c.error is None else f"{c.error:+.2f}"
        lines.append(f"| {c.case} | {c.condition} | {q} | {c.published:.2f} | {ours} | {err} | {c.tolerance:g} {unit} "
                     f"| {status} |")
    s = summary(cells)
    lines += ["", f"Margins within target: {s['margins_met']} of {s['margins']} (target 90 %); Max α_eff change "
              f"within 10 points: {s['alpha_met']} of {s['alpha']} (target 7 of 8).", ""]
    for (cond, q), why in LEFT.items():
        lines.append(f"* Left, {cond} {q.upper()} (both cases): {why}.")
    lines += ["", "| case | " + " | ".join(t[0] for t in TRENDS) + " |", "|---|" + "---|" * len(TRENDS)]
    for n, trends in case_trends(cells).items():
        lines.append(f"| {n} | " + " | ".join("✓" if ok else "✗" for _, ok in trends) + " |")
    return lines
