"""Actuator: the linear second-order response (ωa, ζa) and the deflection and rate limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.eom import DEL, DELD
from plant_sim.plant import PlantCycle
from plant_sim.wind import RampWind

CALM = RampWind(peak_deg=0.0, rise_s=1.0, fall_s=1.0)
DEG = math.pi / 180


def _step_response(pm, dc: float, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hold δc from t = 0 (no delay effect: δc_prev = δc_new); return t, δ, δ̇ at every cycle."""
    plant = PlantCycle(pm, CALM)
    x = plant.initial_state((1,))
    t, d, dd = [0.0], [0.0], [0.0]
    for k in range(int(round(seconds / plant.T))):
        x, _ = plant.advance(x, k, dc, dc)
        t.append((k + 1) * plant.T)
        d.append(x[0, DEL])
        dd.append(x[0, DELD])
    return np.array(t), np.array(d), np.array(dd)


def test_small_step_matches_second_order(pm_nominal):
    w, z = pm_nominal.act_w, pm_nominal.act_z
    assert (w, z) == (62.8, 0.5)
    amp = 0.1 * DEG  # peak rate ≈ 0.1°·ωa·0.77 ≈ 5°/s: well inside the 40°/s limit
    t, d, _ = _step_response(pm_nominal, amp, 0.5)
    wd = w * math.sqrt(1 - z * z)
    exact = amp * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t)))
    # TWD and bending do not act back on the actuator: the response is the pure second order,
    # integrated by RK4 at 5 ms (ωa·h = 0.31: error well under 0.1 % of the step).
    assert np.max(np.abs(d - exact)) < 1e-3 * amp
    overshoot = d.max() / amp - 1
    assert overshoot == pytest.approx(math.exp(-z * math.pi / math.sqrt(1 - z * z)), abs=0.01)


def test_rate_limit_holds_and_slews_at_the_limit(pm_nominal):
    t, d, dd = _step_response(pm_nominal, 4.0 * DEG, 0.4)
    rate = 40.0 * DEG
    assert np.max(np.abs(dd)) <= rate * (1 + 1e-12)
    # The middle of a 4° step is a slew at exactly the rate limit.
    i = np.searchsorted(d, 2.0 * DEG)
    slope = (d[i + 2] - d[i - 2]) / (t[i + 2] - t[i - 2])
    assert slope == pytest.approx(rate, rel=1e-6)


def test_deflection_limit_holds_even_with_overshoot(pm_nominal):
    # A command at the limit overshoots by 16 % in the linear model; the stop holds it at 6°.
    t, d, dd = _step_response(pm_nominal, 6.0 * DEG, 1.0)
    assert np.max(d) <= 6.0 * DEG * (1 + 1e-12)
    assert d[-1] == pytest.approx(6.0 * DEG, rel=1e-9)
    t, d, dd = _step_response(pm_nominal, -30.0 * DEG, 1.0)
    assert np.min(d) >= -6.0 * DEG * (1 + 1e-12)
    assert np.max(np.abs(dd)) <= 40.0 * DEG * (1 + 1e-12)
