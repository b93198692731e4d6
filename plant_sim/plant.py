"""One autopilot cycle of the plant: ZOH of δc with the computation delay, RK4 at the 5 ms step.

Timeline of cycle k (t_k = k·T): the IMU is sampled at t_k; the autopilot's new command δc(k) takes
effect at t_k + d (d = the computation delay, a whole number of RK4 steps); until then the previous
command δc(k−1) is held. With the default T = 10 ms, h = 5 ms, d = 5 ms the cycle is one RK4 step
on δc(k−1) then one on δc(k).
"""

from __future__ import annotations

import numpy as np

from .actuator import project
from .eom import DEL, DELD, N_STATE, Dynamics, angle_of_attack
from .integrate import rk4_step
from .vehicle import PlantModel
from .wind import RampWind


class PlantCycle:
    """Advance the plant state by one sample period. Pure apart from the precomputed coefficients."""

    def __init__(self, pm: PlantModel, wind: RampWind):
        self.pm = pm
        self.dyn = Dynamics(pm)
        self.wind = wind
        t = pm.vehicle.timing
        self.T = t.sample_period_s
        self.h = t.rk4_step_s
        self.n_sub = int(round(self.T / self.h))
        self.n_delay = int(round(t.computation_delay_s / self.h))

    def initial_state(self, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
        """Steady flight: every perturbation zero (α = α̇ = θ̈ = 0, no command error)."""
        return np.zeros(batch_shape + (N_STATE,))

    def advance(self, x: np.ndarray, k: int, dc_prev: np.ndarray | float,
                dc_new: np.ndarray | float) -> tuple[np.ndarray, list[np.ndarray]]:
        """Integrate from t_k to t_{k+1}; return the new state and α at each RK4 step's end."""
        pm, dyn, h = self.pm, self.dyn, self.h
        alphas = []
        t = k * self.T
        for s in range(self.n_sub):
            dc = dc_prev if s < self.n_delay else dc_new
            wind = self.wind.alpha_w

            def f(tt: float, xx: np.ndarray, dc=dc, wind=wind) -> np.ndarray:
                return dyn.rates(xx, dc, wind(tt))[0]

            x = rk4_step(f, t, x, h)
            d, dd = project(x[..., DEL], x[..., DELD], pm.act_lim, pm.act_rate)
            x[..., DEL] = d
            x[..., DELD] = dd
            t = k * self.T + (s + 1) * h
            alphas.append(angle_of_attack(x, wind(t)))
        return x, alphas
