"""Vehicle data: frozen dataclasses loaded from TOML package data and validated.

Units are the study's: feet, slugs, pounds, seconds; angles in radians inside the code (the TOML
states degrees only where the key says ``_deg``). Sign conventions (``docs/vehicle.md``): x forward
along the roll axis, y normal in the pitch plane, θ positive nose-up, lengths from the cg positive
forward except ``l_cg_ft`` (cg → nozzle hinge line, positive aft by definition) and ``l_cp_ft``
(cg → centre of pressure, positive when the cp is ahead of the cg: aerodynamically unstable).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .schema import DataError, build, check_number, param, parse_toml, spec

DEG = math.pi / 180.0
G_FPS2 = 32.174  # standard gravity, ft/s^2


@dataclass(frozen=True)
class Airframe:
    """Rigid-body mass properties, geometry, propulsion and aerodynamics (independent of Q)."""

    mass_slug: float = param(500.0, 1.0e5, "slug", "vehicle mass M")
    pitch_inertia_slugft2: float = param(1.0e4, 1.0e8, "slug*ft^2", "pitch inertia I_yy")
    thrust_lbf: float = param(1.0e4, 1.0e7, "lbf", "thrust F")
    l_cg_ft: float = param(1.0, 200.0, "ft", "cg to nozzle hinge line (aft)")
    l_cp_ft: float = param(-100.0, 100.0, "ft", "cg to centre of pressure (+ = cp ahead of cg)")
    l_imu_ft: float = param(-200.0, 200.0, "ft", "cg to IMU (+ = forward)")
    s_cna_ft2: float = param(1.0, 5.0e3, "ft^2/rad", "reference area times normal-force slope S*C_Na")
    s_ca_ft2: float = param(0.0, 1.0e3, "ft^2", "reference area times axial-force coefficient S*C_A (drag along x)")
    nozzle_mass_slug: float = param(0.0, 500.0, "slug", "nozzle mass m_n")
    nozzle_inertia_slugft2: float = param(0.0, 1.0e4, "slug*ft^2", "nozzle inertia about its own cg J_n")
    nozzle_l_ft: float = param(0.0, 20.0, "ft", "nozzle cg aft of the hinge line l_n")
    cna_speed_exponent: float = param(
        -3.0, 1.0, "", "d ln C_Na / d ln V at the same altitude (Mach number proportional to V): under a change "
        "of air speed V -> V' the normal-force slope is C_Na*(V'/V)**k (0: independent of Mach; the study's "
        "thrust conditions, docs/vehicle.md)", default=0.0)


@dataclass(frozen=True)
class Actuator:
    """Second-order nozzle actuator with position and rate limits."""

    omega_rad_s: float = param(1.0, 1000.0, "rad/s", "natural frequency")
    zeta: float = param(0.05, 2.0, "", "damping ratio")
    limit_deg: float = param(0.5, 20.0, "deg", "deflection limit")
    rate_limit_deg_s: float = param(1.0, 500.0, "deg/s", "deflection-rate limit")


@dataclass(frozen=True)
class Imu:
    """Quantisation steps and 1-sigma noise of the three sampled measurements."""

    theta_lsb_rad: float = param(0.0, 1.0e-2, "rad", "attitude quantisation step")
    dv_pulse_fps: float = param(0.0, 1.0, "ft/s", "integrating-accelerometer pulse weight")
    delta_lsb_rad: float = param(0.0, 1.0e-2, "rad", "nozzle-position quantisation step")
    theta_noise_rad: float = param(0.0, 1.0e-2, "rad", "attitude noise (1 sigma per sample)")
    dv_noise_fps: float = param(0.0, 1.0, "ft/s", "integrated-velocity read-out noise (1 sigma)")
    delta_noise_rad: float = param(0.0, 1.0e-2, "rad", "nozzle-position noise (1 sigma)")


@dataclass(frozen=True)
class BendingMode:
    """One free-free bending mode, normalised to unit displacement at the nozzle hinge line."""

    name: str
    freq_hz: float = param(0.5, 200.0, "Hz", "natural frequency")
    zeta: float = param(0.0, 0.2, "", "structural damping ratio")
    gen_mass_slug: float = param(1.0, 1.0e6, "slug", "generalised mass GM")
    phi_nhl: float = param(-10.0, 10.0, "ft/ft", "displacement at the hinge line")
    sigma_nhl: float = param(-1.0, 1.0, "rad/ft", "slope at the hinge line")
    phi_imu: float = param(-10.0, 10.0, "ft/ft", "displacement at the IMU")
    sigma_imu: float = param(-1.0, 1.0, "rad/ft", "slope at the IMU")

    @property
    def omega(self) -> float:
        """The mode's natural frequency (rad/s)."""
        return 2.0 * math.pi * self.freq_hz


@dataclass(frozen=True)
class Timing:
    """The sampled-data timing shared by the simulation, the frequency domain and the SIL bench."""

    sample_period_s: float = param(0.001, 0.1, "s", "autopilot cycle T")
    rk4_step_s: float = param(1.0e-4, 0.1, "s", "integration step h (T must be a multiple)")
    computation_delay_s: float = param(0.0, 0.1, "s", "sampling to new command taking effect")


@dataclass(frozen=True)
class FlightCondition:
    """A trajectory point: what changes between max-Q points of different trajectories.

    Q and V, the trajectory's flight-path angle γ₀, and the aerodynamic coefficients that follow from
    the Mach number: ``s_cna_ft2`` and ``l_cp_ft`` override the airframe's values at this point when
    given.
    """

    name: str
    q_psf: float = param(10.0, 2.0e4, "lb/ft^2", "dynamic pressure Q")
    velocity_fps: float = param(100.0, 2.0e4, "ft/s", "air-relative speed V")
    flight_path_deg: float = param(-90.0, 90.0, "deg", "flight-path angle above the horizontal at this point, "
                                   "gamma_0 (the gravity term of the flight-path rotation)")
    s_cna_ft2: float | None = dataclasses.field(
        default=None, metadata=spec(1.0, 5.0e3, "ft^2/rad", "S*C_Na at this Mach number (default: the airframe's)"))
    l_cp_ft: float | None = dataclasses.field(
        default=None, metadata=spec(-100.0, 100.0, "ft", "cg to cp at this Mach number (default: the airframe's)"))

    def aero(self, airframe: Airframe) -> tuple[float, float]:
        """(S·C_Nα, l_cp) at this condition."""
        return (airframe.s_cna_ft2 if self.s_cna_ft2 is None else self.s_cna_ft2,
                airframe.l_cp_ft if self.l_cp_ft is None else self.l_cp_ft)


@dataclass(frozen=True)
class Vehicle:
    """The whole representative vehicle: airframe, actuator, IMU, modes, timing, flight conditions."""

    name: str
    airframe: Airframe
    actuator: Actuator
    imu: Imu
    modes: tuple[BendingMode, ...]
    timing: Timing
    conditions: tuple[FlightCondition, ...]

    def condition(self, name: str) -> FlightCondition:
        """The flight condition ``name``; an unknown name is a DataError (exit 2)."""
        for c in self.conditions:
            if c.name == name:
                return c
        raise DataError(f"vehicle '{self.name}': no flight condition '{name}'; "
                        f"known: {', '.join(c.name for c in self.conditions)}")

    def condition_for_q(self, q_psf: float) -> FlightCondition:
        """The flight condition at dynamic pressure ``q_psf`` (lb/ft²); none there is a DataError (exit 2)."""
        for c in self.conditions:
            if abs(c.q_psf - q_psf) < 1e-9:
                return c
        raise DataError(f"vehicle '{self.name}': no flight condition with Q = {q_psf:g} lb/ft^2; "
                        f"known: {', '.join(f'{c.name} (Q={c.q_psf:g})' for c in self.conditions)}")


def _check_timing(t: Timing, where: str) -> None:
    steps = t.sample_period_s / t.rk4_step_s
    if abs(steps - round(steps)) > 1e-9:
        raise DataError(f"{where}: sample_period_s ({t.sample_period_s:g}) must be a whole multiple of "
                        f"rk4_step_s ({t.rk4_step_s:g})")
    delay_steps = t.computation_delay_s / t.rk4_step_s
    if abs(delay_steps - round(delay_steps)) > 1e-9 or t.computation_delay_s > t.sample_period_s:
        raise DataError(f"{where}: computation_delay_s ({t.computation_delay_s:g}) must be a whole "
                        f"multiple of rk4_step_s ({t.rk4_step_s:g}) and at most sample_period_s")


def vehicle_from_dict(data: dict[str, Any], source: str) -> Vehicle:
    """Validate a parsed vehicle TOML document; ``source`` names it in error messages."""
    known = {"name", "airframe", "actuator", "imu", "mode", "timing", "condition"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise DataError(f"{source}: unknown table(s) {', '.join(map(repr, unknown))}; "
                        f"allowed: {', '.join(sorted(known))}")
    for key in known - {"name"}:
        if key not in data:
            raise DataError(f"{source}: missing table [{key}]")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise DataError(f"{source}: 'name' must be a string")
    modes_raw = data["mode"]
    if not isinstance(modes_raw, list) or len(modes_raw) != 7:
        n = len(modes_raw) if isinstance(modes_raw, list) else "no"
        raise DataError(f"{source}: expected exactly 7 [[mode]] tables (the study's seven bending "
                        f"modes), found {n}")
    modes = tuple(build(BendingMode, m, f"{source} [[mode]] #{i + 1}") for i, m in enumerate(modes_raw))
    conds_raw = data["condition"]
    if not isinstance(conds_raw, list) or not conds_raw:
        raise DataError(f"{source}: expected one or more [[condition]] tables")
    conds = tuple(build(FlightCondition, c, f"{source} [[condition]] #{i + 1}")
                  for i, c in enumerate(conds_raw))
    timing = build(Timing, data["timing"], f"{source} [timing]")
    _check_timing(timing, f"{source} [timing]")
    return Vehicle(
        name=name,
        airframe=build(Airframe, data["airframe"], f"{source} [airframe]"),
        actuator=build(Actuator, data["actuator"], f"{source} [actuator]"),
        imu=build(Imu, data["imu"], f"{source} [imu]"),
        modes=modes,
        timing=timing,
        conditions=conds,
    )


def vehicle_text(path: str | Path | None = None) -> tuple[str, str]:
    """A vehicle file's text and the name its errors give (``None``: the package's default vehicle);
    a file that cannot be read is a DataError naming it."""
    if path is None:
        return (resources.files("plant_sim").joinpath("data/representative.toml").read_text(),
                "plant_sim/data/representative.toml")
    p = Path(path)
    try:
        return p.read_text(), str(p)
    except OSError as exc:
        raise DataError(f"cannot read vehicle file {p}: {exc.strerror}") from exc


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Load and validate a vehicle file; ``None`` loads the package's default vehicle."""
    text, source = vehicle_text(path)
    return vehicle_from_dict(parse_toml(text, source), source)


def vehicle_toml(vehicle: Vehicle, header: str = "") -> str:
    """The vehicle as a TOML document in the package's format (every float as ``repr``, so that
    :func:`load_vehicle` of the text gives the same numbers to the last bit)."""
    import tomli_w

    doc = {
        "name": vehicle.name,
        "airframe": dataclasses.asdict(vehicle.airframe),
        "actuator": dataclasses.asdict(vehicle.actuator),
        "imu": dataclasses.asdict(vehicle.imu),
        "timing": dataclasses.asdict(vehicle.timing),
        "mode": [dataclasses.asdict(m) for m in vehicle.modes],
        "condition": [{k: v for k, v in dataclasses.asdict(c).items() if v is not None} for c in vehicle.conditions],
    }
    return "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + "\n" + tomli_w.dumps(doc)


def flown_crc(pm: PlantModel) -> int:
    """The identity of what a plant flies: the CRC-32 of the vehicle as :func:`vehicle_toml` writes it
    (every number to the last bit, the RK4 step included) and of the flight condition's name. The plant
    sends it in its authenticated result (PLANT_REPORT_2.VEHICLE_CRC), the tuner compares it with the
    vehicle it handed over (docs/plant_process.md PLANT-14)."""
    return zlib.crc32(f"{vehicle_toml(pm.vehicle)}\n# flown at {pm.condition.name}\n".encode())


def with_rk4_step(vehicle: Vehicle, rk4_step_s: float, where: str = "rk4_step_s") -> Vehicle:
    """``vehicle`` integrated with another RK4 step (everything else the same): a simulation-fidelity
    setting, not a property of the vehicle. The step must divide the sample period and the
    computation delay, and lie within the parameter's range; :class:`DataError` names ``where``."""
    meta = next(f.metadata for f in dataclasses.fields(Timing) if f.name == "rk4_step_s")
    timing = dataclasses.replace(vehicle.timing, rk4_step_s=check_number(where, "rk4_step_s", rk4_step_s, meta))
    _check_timing(timing, where)
    return dataclasses.replace(vehicle, timing=timing)


_DEFAULT: Vehicle | None = None


def default_vehicle() -> Vehicle:
    """The package's representative vehicle (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_vehicle()
    return _DEFAULT


@dataclass(frozen=True)
class PlantModel:
    """A vehicle at one flight condition, with the derived numbers the equations of motion use.

    Everything is in radians, feet, slugs, pounds, seconds. Mode quantities are arrays over the seven
    modes.
    """

    vehicle: Vehicle
    condition: FlightCondition
    m: float
    iyy: float
    f: float
    l_cg: float
    l_cp: float
    l_imu: float
    n_alpha: float  # S*Q*C_Na, lb/rad
    d_axial: float  # S*Q*C_A, lb: the axial aerodynamic force (drag along the roll axis)
    v: float
    g_sin_gamma0: float  # g*sin(gamma_0), ft/s^2: gravity's part in the flight-path rotation
    m_n: float
    j_n: float
    l_n: float
    act_w: float
    act_z: float
    act_lim: float
    act_rate: float
    w: np.ndarray = dataclasses.field(repr=False)
    z: np.ndarray = dataclasses.field(repr=False)
    gm: np.ndarray = dataclasses.field(repr=False)
    phi_nhl: np.ndarray = dataclasses.field(repr=False)
    sig_nhl: np.ndarray = dataclasses.field(repr=False)
    phi_imu: np.ndarray = dataclasses.field(repr=False)
    sig_imu: np.ndarray = dataclasses.field(repr=False)

    @property
    def n_modes(self) -> int:
        """The number of bending modes."""
        return len(self.w)

    @property
    def twd_inertia(self) -> float:
        """(m_n*l_n*l_cg + J_n): the tail-wags-dog moment per unit nozzle angular acceleration."""
        return self.m_n * self.l_n * self.l_cg + self.j_n


def plant_model(vehicle: Vehicle, condition: str | FlightCondition) -> PlantModel:
    """Combine a vehicle and a flight condition (by name or object) into a :class:`PlantModel`."""
    cond = vehicle.condition(condition) if isinstance(condition, str) else condition
    a, act = vehicle.airframe, vehicle.actuator
    modes = vehicle.modes
    arr = lambda attr: np.array([getattr(md, attr) for md in modes], dtype=float)  # noqa: E731
    s_cna, l_cp = cond.aero(a)
    return PlantModel(
        vehicle=vehicle,
        condition=cond,
        m=a.mass_slug,
        iyy=a.pitch_inertia_slugft2,
        f=a.thrust_lbf,
        l_cg=a.l_cg_ft,
        l_cp=l_cp,
        l_imu=a.l_imu_ft,
        n_alpha=s_cna * cond.q_psf,
        d_axial=a.s_ca_ft2 * cond.q_psf,
        v=cond.velocity_fps,
        g_sin_gamma0=G_FPS2 * math.sin(cond.flight_path_deg * DEG),
        m_n=a.nozzle_mass_slug,
        j_n=a.nozzle_inertia_slugft2,
        l_n=a.nozzle_l_ft,
        act_w=act.omega_rad_s,
        act_z=act.zeta,
        act_lim=act.limit_deg * DEG,
        act_rate=act.rate_limit_deg_s * DEG,
        w=np.array([md.omega for md in modes]),
        z=arr("zeta"),
        gm=arr("gen_mass_slug"),
        phi_nhl=arr("phi_nhl"),
        sig_nhl=arr("sigma_nhl"),
        phi_imu=arr("phi_imu"),
        sig_imu=arr("sigma_imu"),
    )
