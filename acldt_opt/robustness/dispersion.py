"""Monte Carlo dispersions as data, one draw per (campaign seed, draw index), and the dispersed plant.

``acldt_opt/data/dispersions.toml`` (validated by :class:`DispersionData`) gives each dispersed
quantity's spread in percent of nominal. Draw ``i`` of a campaign with seed ``S`` uses the random
stream ``numpy.random.SeedSequence(S, spawn_key=(i,))``: any draw is re-runnable alone, whichever
worker computed it and in whichever order (``acldt montecarlo --draw I --seed S``).

The computation delay stays a whole number of RK4 steps (plant_sim's timing rule): it is drawn as
0, 1 or 2 steps with the file's probabilities, and a delay longer than the sample period is refused.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

import numpy as np

from plant_sim.schema import DataError, build, choice, param, table, tables
from plant_sim.vehicle import PlantModel, plant_model

from ..analysis.conditions import QUANTITIES, scaled

#: the scalar dispersions (each one factor per draw); the mode ones are drawn per mode
SCALARS = ("thrust", "mass", "pitch_inertia", "l_cg", "l_cp", "c_na", "q", "actuator_omega", "sensor_noise")
PER_MODE = ("mode_freq", "mode_zeta", "mode_gain")
SPREAD_KEYS = SCALARS + PER_MODE


@dataclass(frozen=True)
class Spread:
    """``[spread.NAME]``: how one quantity is dispersed about its nominal value."""

    dist: str = choice(("normal", "uniform"), "normal: pct is 1 sigma; uniform: pct is the half-width")
    pct: float = param(0.0, 60.0, "%", "spread in percent of nominal")


@dataclass(frozen=True)
class DelayData:
    """``[computation_delay]``: probabilities of a delay of one and of two RK4 steps."""

    p_1_step: float = param(0.0, 1.0, "", "probability of a one-step delay", default=0.0)
    p_2_steps: float = param(0.0, 1.0, "", "probability of a two-step delay", default=0.0)


@dataclass(frozen=True)
class DispersionData:
    """The whole of ``dispersions.toml``; a spread left out is not dispersed."""

    clip_sigma: float = param(1.0, 10.0, "sigma", "normal draws are truncated at this many sigmas")
    spread: Mapping[str, Spread] = tables(Spread, keys=SPREAD_KEYS)
    computation_delay: DelayData = table(DelayData, default=DelayData())


def load_dispersions(text: str | None = None, source: str = "acldt_opt/data/dispersions.toml") -> DispersionData:
    if text is None:
        text = resources.files("acldt_opt").joinpath("data/dispersions.toml").read_text()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{source}: not valid TOML: {exc}") from exc
    data = build(DispersionData, raw, source)
    d = data.computation_delay
    if d.p_1_step + d.p_2_steps > 1.0:
        raise DataError(f"{source} [computation_delay]: p_1_step + p_2_steps = "
                        f"{d.p_1_step + d.p_2_steps:g} must be at most 1")
    for name, s in data.spread.items():
        if s.dist == "uniform" and s.pct >= 100.0 or s.dist == "normal" and s.pct * data.clip_sigma >= 100.0:
            raise DataError(f"{source} [spread.{name}]: the spread reaches zero (pct {s.pct:g})")
    return data


def draw_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The random stream of draw ``index`` of the campaign with seed ``seed``."""
    return np.random.SeedSequence(seed, spawn_key=(index,))


def _factor(rng: np.random.Generator, s: Spread | None, clip: float, n: int = 1) -> np.ndarray:
    if s is None:
        return np.ones(n)
    if s.dist == "uniform":
        u = rng.uniform(-1.0, 1.0, n)
    else:
        u = np.clip(rng.standard_normal(n), -clip, clip)
    return 1.0 + u * s.pct / 100.0


def draw(data: DispersionData, seed: int, index: int, n_modes: int) -> dict[str, float]:
    """One draw: a factor per scalar (``thrust`` ...), per mode (``mode_freq_1`` ...), the delay in RK4
    steps (``delay_steps``) and the IMU noise seed (``noise_seed``). Always the same for (seed, index)."""
    rng = np.random.default_rng(draw_seed(seed, index))
    out: dict[str, float] = {}
    for name in SCALARS:  # the order is part of the stream: do not reorder
        out[name] = float(_factor(rng, data.spread.get(name), data.clip_sigma)[0])
    for name in PER_MODE:
        for i, v in enumerate(_factor(rng, data.spread.get(name), data.clip_sigma, n_modes)):
            out[f"{name}_{i + 1}"] = float(v)
    d = data.computation_delay
    u = rng.uniform()
    out["delay_steps"] = 2 if u < d.p_2_steps else (1 if u < d.p_2_steps + d.p_1_step else 0)
    out["noise_seed"] = int(rng.integers(0, 2**31 - 1))
    return out


def dispersed_plant(nominal: PlantModel, factors: Mapping[str, float]) -> PlantModel:
    """``nominal`` (the case's vehicle at its flight condition) with a draw's factors applied."""
    rigid = {k: factors[k] for k in QUANTITIES if k in factors}
    vehicle, cond = scaled(nominal.vehicle, nominal.condition, rigid, name=f"{nominal.condition.name}/dispersed")
    modes = tuple(
        dataclasses.replace(m, freq_hz=m.freq_hz * factors.get(f"mode_freq_{i + 1}", 1.0),
                            zeta=m.zeta * factors.get(f"mode_zeta_{i + 1}", 1.0),
                            gen_mass_slug=m.gen_mass_slug / factors.get(f"mode_gain_{i + 1}", 1.0))
        for i, m in enumerate(vehicle.modes))
    act = dataclasses.replace(vehicle.actuator,
                              omega_rad_s=vehicle.actuator.omega_rad_s * factors.get("actuator_omega", 1.0))
    k = factors.get("sensor_noise", 1.0)
    imu = dataclasses.replace(vehicle.imu, theta_noise_rad=vehicle.imu.theta_noise_rad * k,
                              dv_noise_fps=vehicle.imu.dv_noise_fps * k,
                              delta_noise_rad=vehicle.imu.delta_noise_rad * k)
    t = vehicle.timing
    steps = int(factors.get("delay_steps", round(t.computation_delay_s / t.rk4_step_s)))
    delay = steps * t.rk4_step_s
    if delay > t.sample_period_s + 1e-12:
        raise DataError(f"a computation delay of {steps} RK4 steps ({delay:g} s) exceeds the sample period "
                        f"({t.sample_period_s:g} s)")
    timing = dataclasses.replace(t, computation_delay_s=delay)
    vehicle = dataclasses.replace(vehicle, modes=modes, actuator=act, imu=imu, timing=timing)
    return plant_model(vehicle, cond)


def factor_columns(n_modes: int) -> tuple[str, ...]:
    """The names :func:`draw` returns, in order."""
    return (*SCALARS, *(f"{p}_{i + 1}" for p in PER_MODE for i in range(n_modes)), "delay_steps", "noise_seed")
