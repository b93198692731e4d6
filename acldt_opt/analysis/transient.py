"""In-process closed-loop transient: the plant of ``plant_sim`` and the law of ``flight_sw``, 5 s of
the design wind, Max α (spec §4). Runs a batch of parameter sets at once (same noise sequence).

Per cycle k (the cycle loop is :class:`plant_sim.run.PlantRun`, shared with the plant process):
sample the IMU at t_k → control law → δc(k) → plant integrates t_k → t_{k+1} holding
δc(k−1) for the computation delay, then δc(k). Max α is the largest |α| over every RK4 step end
(5 ms grid), t = 0 included.

``TransientConfig(wire=True)`` applies exactly what the CAN bus of the SIL bench does to the loop
(docs/plant_process.md): the parameter table rounded to binary32 (as PARAM_SET carries it), the
sensor values and δc passed through their DBC wire formats (``bus_defs.dbc.wire_value``: clamp to
the DBC range, nearest LSB, ties to even). With it, a lockstep run through the bus gives the same
Max α to the last bit. ``wire=False`` (the default) is the unchanged ideal loop.

``TransientConfig(injection=...)`` (one table) adds the loop measurement's test signal at δc exactly
as the flight software does (:class:`flight_sw.injection.Injector`, docs/measure.md) on the plant node's
own (compiled) cycle, so that the record is the bench's; with ``record``
the history then also holds ``injected`` (e) and ``law_delta_c`` (r), through FSW_TLM_MEAS's wire
format when ``wire``. A measurement run has no wind: give ``wind`` a zero ramp of the run's length.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from flight_sw.backends import DEFAULT_BACKEND, check_backend, get_backend
from flight_sw.injection import InjectionConfig, Injector
from flight_sw.params import ParamError, ParamTable
from plant_sim.eom import N_MODES
from plant_sim.imu import ImuSampler, SensorConfig
from plant_sim.plant import PlantCycle
from plant_sim.run import PlantRun, Truth
from plant_sim.vehicle import PlantModel
from plant_sim.wind import DESIGN_WIND, RampWind

RAD2DEG = 180.0 / math.pi


@dataclass(frozen=True)
class TransientConfig:
    """How the wind transient runs: IMU noise and quantisation, seed, wind, divergence threshold,
    wire rounding, law backend and word length, an optional test-signal injection."""
    noise: bool = True
    quantise: bool = True
    seed: int = 1
    wind: RampWind = DESIGN_WIND
    divergence_alpha_rad: float = 1.0  # |α| above this ends the run as diverged (Max α = inf)
    wire: bool = False  # apply the bus's binary32 parameters and wire LSBs (see the module doc)
    backend: str = DEFAULT_BACKEND  # the control law's numeric backend (flight_sw.backends)
    word_bits: int | None = None  # a fixed-point backend's word length (None: the backend's default)
    injection: InjectionConfig | None = None  # the loop measurement's test signal at δc (one table)

    def __post_init__(self) -> None:
        check_backend(self.backend)
        if self.word_bits is not None and not hasattr(get_backend(self.backend), "formats"):
            raise ParamError(f"a word length applies to a fixed-point backend only, not {self.backend!r}")

    def design(self, tables: Sequence[ParamTable], T: float):
        """The backend's coefficients of ``tables`` (at ``word_bits`` for a fixed-point backend)."""
        kwargs = {} if self.word_bits is None else {"word_bits": self.word_bits}
        return get_backend(self.backend).design(tables, T, **kwargs)


@dataclass
class TransientResult:
    """Max α per batch member and, when recorded, per-cycle histories of shape (n_cycles, B)."""

    max_alpha_deg: np.ndarray
    diverged: np.ndarray
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    history: dict[str, np.ndarray] = field(default_factory=dict)


HISTORY_SIGNALS = ("alpha", "alpha_w", "theta", "gamma", "delta", "delta_c", "theta_m", "dv_n",
                   "delta_m", "error", "theta_lr", "omega_fb", *(f"q{i}" for i in range(1, N_MODES + 1)))


def _binary32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", float(value)))[0])


def wire_table(table: ParamTable) -> ParamTable:
    """``table`` as the flight software holds it after a PARAM_SET upload: every value rounded to
    IEEE-754 binary32 (not re-validated: the flight software validates what it receives)."""
    return dataclasses.replace(table, **{k: _binary32(v) for k, v in table.as_dict().items()})


def _wire_sensors(th_m: np.ndarray, dv: np.ndarray, d_m: np.ndarray) -> tuple[np.ndarray, ...]:
    from bus_defs.dbc import wire_value

    return (wire_value("SENSORS_IMU", "THETA_M", th_m), wire_value("SENSORS_IMU", "DV_N", dv),
            wire_value("SENSORS_NOZ", "DELTA_M", d_m))


def _wire_command(delta_c: np.ndarray) -> np.ndarray:
    from bus_defs.dbc import wire_value

    return wire_value("ACT_CMD", "DELTA_C", delta_c)


def _record(hist: dict[str, list[np.ndarray]], tr: Truth, B: int, dc: np.ndarray,
            sensors: tuple[np.ndarray, ...], out) -> None:
    th_m, dv, d_m = sensors
    for name, val in (("alpha", tr.alpha), ("alpha_w", np.full(B, tr.alpha_w)), ("theta", tr.theta),
                      ("gamma", tr.gamma), ("delta", tr.delta), ("delta_c", dc), ("theta_m", th_m),
                      ("dv_n", dv), ("delta_m", d_m), ("error", out.error), ("theta_lr", out.theta_lr),
                      ("omega_fb", out.omega_fb), *((f"q{i}", tr.q[..., i - 1]) for i in range(1, N_MODES + 1))):
        hist[name].append(np.array(val, dtype=float))


def _node_cycle(pm: PlantModel, wind: RampWind):
    """The plant node's cycle (the compiled one, batch 1): a measurement's record is the bench's."""
    from plant_sim.kernel import CompiledCycle

    return CompiledCycle(pm, wind)


def _injector(cfg: TransientConfig, T: float, coeffs, hist: dict) -> Injector | None:
    if cfg.injection is None:
        return None
    if coeffs.batch != 1:
        raise ValueError("the loop measurement's injection runs with one table at a time")
    if hist:
        hist["injected"], hist["law_delta_c"] = [], []
    return Injector(cfg.injection, T, coeffs)


def _inject(injector: Injector, delta_c: np.ndarray, hist: dict, wire: bool) -> np.ndarray:
    """The plant's command u = lim_B(δc + e) of this cycle; e and r = δc into the history (as the
    flight software's FSW_TLM_MEAS carries them when ``wire``)."""
    from bus_defs.dbc import wire_value

    r = float(delta_c[0])
    u, e, _ = injector.step(r)
    if "injected" in hist:
        hist["injected"].append(np.array([wire_value("FSW_TLM_MEAS", "INJ", e) if wire else e]))
        hist["law_delta_c"].append(np.array([wire_value("FSW_TLM_MEAS", "LOOP_RETURN", r) if wire else r]))
    return np.array([u])


def simulate(pm: PlantModel, tables: ParamTable | Sequence[ParamTable],
             cfg: TransientConfig = TransientConfig(), record: bool = False) -> TransientResult:
    """Run the closed-loop transient for one table or a batch of tables."""
    if isinstance(tables, ParamTable):
        tables = [tables]
    if cfg.wire:
        tables = [wire_table(t) for t in tables]
    law = get_backend(cfg.backend)
    timing = pm.vehicle.timing
    T = timing.sample_period_s
    coeffs = cfg.design(tables, T)
    B = coeffs.batch
    plant = PlantCycle(pm, cfg.wind) if cfg.injection is None else _node_cycle(pm, cfg.wind)
    imu = ImuSampler(pm, SensorConfig(quantise=cfg.quantise, noise=cfg.noise, seed=cfg.seed))
    n_cycles = int(round(cfg.wind.duration_s / T))

    run = PlantRun(plant, imu, B, cfg.divergence_alpha_rad)
    ls = law.initial_state(coeffs)
    hist: dict[str, list[np.ndarray]] = {k: [] for k in HISTORY_SIGNALS} if record else {}
    injector = _injector(cfg, T, coeffs, hist)
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(n_cycles):
            th_m, dv, d_m = run.sample()
            if cfg.wire:
                th_m, dv, d_m = _wire_sensors(th_m, dv, d_m)
            ls, out = law.step(ls, law.LawInputs(th_m, dv, d_m), coeffs)
            dc = out.delta_c if injector is None else _inject(injector, out.delta_c, hist, cfg.wire)
            dc = _wire_command(dc) if cfg.wire else dc
            if record:
                _record(hist, run.truth(), B, dc, (th_m, dv, d_m), out)
            run.advance(dc)
            if run.all_diverged():
                break
    max_alpha = run.max_alpha
    diverged = run.diverged()
    result = TransientResult(max_alpha_deg=np.where(diverged, np.inf, max_alpha * RAD2DEG),
                             diverged=diverged)
    if record:
        result.t = np.arange(len(hist["alpha"])) * T
        result.history = {k: np.array(v) for k, v in hist.items()}
    return result
