"""IMU sampling: quantisation steps, pulse conservation, noise repeatability."""

from __future__ import annotations

import numpy as np

from plant_sim.eom import DEL, N_STATE, TH, VIMU
from plant_sim.imu import ImuSampler, SensorConfig


def _states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 1, N_STATE))
    x[:, 0, TH] = np.cumsum(rng.normal(0, 1e-4, n))
    x[:, 0, VIMU] = np.cumsum(rng.normal(0.05, 0.02, n))
    x[:, 0, DEL] = rng.normal(0, 0.02, n)
    return x


def test_quantised_readings_are_whole_multiples_of_their_steps(pm_nominal):
    imu = pm_nominal.vehicle.imu
    s = ImuSampler(pm_nominal, SensorConfig(quantise=True, noise=True, seed=5))
    for x in _states(300):
        th, dv, dl = s.sample(x)
        for val, lsb in ((th, imu.theta_lsb_rad), (dv, imu.dv_pulse_fps), (dl, imu.delta_lsb_rad)):
            assert float(val[0] / lsb).is_integer()


def test_no_pulse_is_lost(pm_nominal):
    """ΔV_N pulses sum to the pulse count of the total velocity change (remainders carry over)."""
    pulse = pm_nominal.vehicle.imu.dv_pulse_fps
    s = ImuSampler(pm_nominal, SensorConfig(quantise=True, noise=False))
    xs = _states(500)
    total = sum(s.sample(x)[1][0] for x in xs)
    expected = pulse * (np.floor(xs[-1, 0, VIMU] / pulse) - np.floor(xs[0, 0, VIMU] / pulse))
    assert total == expected


def test_switches_off_give_the_exact_signals(pm_nominal):
    s = ImuSampler(pm_nominal, SensorConfig(quantise=False, noise=False))
    xs = _states(3)
    s.sample(xs[0])
    th, dv, dl = s.sample(xs[1])
    assert th[0] == xs[1, 0, TH]  # no mode deflection in these states
    assert dv[0] == xs[1, 0, VIMU] - xs[0, 0, VIMU]
    assert dl[0] == xs[1, 0, DEL]


def test_noise_is_seeded(pm_nominal):
    xs = _states(50)

    def run(seed):
        s = ImuSampler(pm_nominal, SensorConfig(quantise=True, noise=True, seed=seed))
        return np.array([np.concatenate(s.sample(x)) for x in xs])

    assert np.array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))
