"""One closed-loop run of the plant, any batch size: the cycle loop shared by every user.

The in-process transient (``acldt_opt.analysis.transient.simulate``, a batch of tables) and the
plant process (:mod:`plant_sim.node`, batch 1) both run, per cycle k::

    sensors = run.sample()          # the IMU at t_k
    truth = run.truth()             # α, θ, γ, δ, ... of state k (named, via plant_sim.eom)
    ... the command δc(k) ...       # the law in process, ACT_CMD on the bus
    run.advance(δc(k))              # ZOH with the computation delay, RK4 to t_{k+1}, Max |α|
    if run.all_diverged(): stop

Max α is the running ``np.maximum`` of |α| at every RK4 step end (the 5 ms grid), starting from 0 —
t = 0 included (α = 0 in steady flight); the operations and their order are those the published
numbers were made with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .eom import DEL, DELD, GAM, N_MODES, Q0, TH, THD, angle_of_attack
from .imu import ImuSampler
from .plant import PlantCycle

__all__ = ["PlantRun", "Truth"]


@dataclass(frozen=True)
class Truth:
    """The truth signals of state k (arrays of the batch shape; rad, rad/s, ft)."""

    alpha: np.ndarray
    alpha_w: float
    theta: np.ndarray
    theta_dot: np.ndarray
    gamma: np.ndarray
    delta: np.ndarray
    delta_dot: np.ndarray
    q: np.ndarray  # (..., 7): the bending coordinates q_1..q_7
    delta_c_applied: np.ndarray  # the command held at t_k (δc(k−1))


class PlantRun:
    """State, sampling, truth and the ZOH advance of one run; Max |α| and divergence per member.

    :param cycle: the plant cycle (vehicle, wind, RK4 step, computation delay).
    :param imu: the sensor model of the run (noise sequence and seed).
    :param batch: the number of members (1 on the bus).
    :param divergence_alpha_rad: |α| above this makes a member diverged.
    """

    def __init__(self, cycle: PlantCycle, imu: ImuSampler, batch: int, divergence_alpha_rad: float) -> None:
        self.cycle = cycle
        self.imu = imu
        self.divergence_alpha_rad = divergence_alpha_rad
        self.k = 0
        self.x = cycle.initial_state((batch,))
        self.dc_prev = np.zeros(batch)
        self.max_alpha = np.zeros(batch)

    def sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The IMU at t_k: (θ_m, ΔV_N, δ_m)."""
        return self.imu.sample(self.x)

    def truth(self) -> Truth:
        """The truth signals of state k."""
        x = self.x
        aw = self.cycle.wind.alpha_w(self.k * self.cycle.T)
        return Truth(alpha=angle_of_attack(x, aw), alpha_w=aw, theta=x[..., TH], theta_dot=x[..., THD],
                     gamma=x[..., GAM], delta=x[..., DEL], delta_dot=x[..., DELD],
                     q=x[..., Q0:Q0 + N_MODES], delta_c_applied=self.dc_prev)

    def advance(self, dc: np.ndarray) -> None:
        """Integrate t_k → t_{k+1} holding δc(k−1) for the computation delay, then ``dc``; Max |α|."""
        self.x, alphas = self.cycle.advance(self.x, self.k, self.dc_prev, dc)
        self.dc_prev = dc
        for a in alphas:
            np.maximum(self.max_alpha, np.abs(a), out=self.max_alpha)
        self.k += 1

    def diverged(self) -> np.ndarray:
        """Per member: Max |α| not finite or above the divergence limit."""
        return ~np.isfinite(self.max_alpha) | (self.max_alpha > self.divergence_alpha_rad)

    def all_diverged(self) -> bool:
        return bool(np.all(self.diverged()))
