"""The IMU: sampled attitude, integrating accelerometer (ΔV_N) and nozzle-position pick-off.

Every 10 ms, at t_k, the IMU reports

* θ_m(k) = Q_θ[ θ_IMU(t_k) + n_θ ]                       (rounded to the nearest LSB)
* ΔV_N(k) = P[ v_IMU(t_k) + n_v ] − P[ v_IMU(t_{k−1}) + n_v' ]  (pulse count × pulse weight)
* δ_m(k)  = Q_δ[ δ(t_k) + n_δ ]                           (rounded to the nearest LSB)

where v_IMU is the exact integral of the sensed normal acceleration (a state of the equations of
motion), P[v] = pulse·floor(v / pulse) is the pulse count of an integrating accelerometer (no pulse is
ever lost: the fractional remainder carries over), and the n are independent Gaussian read-out noises
drawn from one seeded generator in a fixed order (θ, v, δ) per sample. The first sample has no
previous read-out: ΔV_N(0) = 0. Quantisation and noise are switched independently. Noise is drawn
once per sample and shared by every member of a batch (common random numbers), so a batch of
parameter sets sees the same sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .eom import DEL, VIMU, imu_attitude
from .vehicle import Imu, PlantModel


@dataclass(frozen=True)
class SensorConfig:
    """Whether the IMU samples are quantised and noisy, and the noise seed."""
    quantise: bool = True
    noise: bool = True
    seed: int = 1


def _round_to(x: np.ndarray, lsb: float) -> np.ndarray:
    return lsb * np.floor(x / lsb + 0.5)


class ImuSampler:
    """Stateful sampler for one run (or one batch of runs sharing the noise sequence)."""

    def __init__(self, pm: PlantModel, cfg: SensorConfig):
        self.pm = pm
        self.imu: Imu = pm.vehicle.imu
        self.cfg = cfg
        self._rng = np.random.Generator(np.random.PCG64(cfg.seed))
        self._prev_v: np.ndarray | None = None
        sig = self.imu
        self._sigma = np.array([sig.theta_noise_rad, sig.dv_noise_fps, sig.delta_noise_rad])

    @property
    def sigma(self) -> np.ndarray:
        """The noise standard deviations (θ_m rad, ΔV_N ft/s, δ_m rad) the draws are scaled by."""
        return self._sigma.copy()

    def draw_noise(self) -> np.ndarray:
        """The next noise sample (θ_m, ΔV_N, δ_m): three normals of the run's stream times σ.
        (:meth:`sample` draws it this way; the compiled kernel is handed the same stream.)"""
        return self._rng.standard_normal(3) * self._sigma

    def sample(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (θ_m, ΔV_N, δ_m) for state(s) ``x`` at the current sample time."""
        imu = self.imu
        if self.cfg.noise:
            n = self.draw_noise()
        else:
            n = np.zeros(3)
        th = imu_attitude(x, self.pm) + n[0]
        v = x[..., VIMU] + n[1]
        dl = x[..., DEL] + n[2]
        if self.cfg.quantise:
            th = _round_to(th, imu.theta_lsb_rad) if imu.theta_lsb_rad > 0 else th
            v = imu.dv_pulse_fps * np.floor(v / imu.dv_pulse_fps) if imu.dv_pulse_fps > 0 else v
            dl = _round_to(dl, imu.delta_lsb_rad) if imu.delta_lsb_rad > 0 else dl
        dv = np.zeros_like(v) if self._prev_v is None else v - self._prev_v
        self._prev_v = v
        return th, dv, dl
