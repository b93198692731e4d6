"""The linearised one-cycle map of the sampled closed loop.

With the limiters inactive, noise and quantisation off and no wind, one 10 ms cycle of the loop
(IMU sample → control law → plant) is a linear map of the stacked state
s = [plant state, held δc, previous v_IMU read-out, law state]. :func:`closed_loop_matrix` measures
that map column by column by running a batch of unit-perturbed states through the flight software's
own step function and either

* ``plant="rk4"``: the simulation's own RK4 plant cycle — its eigenvalues say whether the *simulated*
  loop is stable; or
* ``plant="zoh"``: the exact ZOH-with-delay discretisation of the linear plant used by the frequency
  domain (``acldt_opt.frequency``) — the closed loop whose stability the margins predict.

``gain`` scales the command the plant receives (the loop gain, wherever the single loop is broken).
"""

from __future__ import annotations

import numpy as np

from flight_sw import law
from flight_sw.params import ParamTable
from plant_sim.eom import DEL, N_STATE, VIMU, imu_attitude
from plant_sim.plant import PlantCycle
from plant_sim.vehicle import PlantModel
from plant_sim.wind import RampWind

_CALM = RampWind(peak_deg=0.0, rise_s=1.0, fall_s=1.0)


def _pack(x: np.ndarray, ls: law.LawState, dc: np.ndarray, v_prev: np.ndarray) -> np.ndarray:
    parts = [x, dc[:, None], v_prev[:, None]] + [np.reshape(a, (a.shape[0], -1)) for a in ls]
    return np.concatenate(parts, axis=1)


def _unpack(s: np.ndarray, template: law.LawState) -> tuple[np.ndarray, law.LawState, np.ndarray, np.ndarray]:
    x = s[:, :N_STATE].copy()
    dc = s[:, N_STATE]
    v_prev = s[:, N_STATE + 1]
    i = N_STATE + 2
    fields = []
    for a in template:
        n = int(np.prod(a.shape[1:]))
        fields.append(s[:, i:i + n].reshape((s.shape[0],) + a.shape[1:]))
        i += n
    return x, law.LawState(*fields), dc, v_prev


def closed_loop_matrix(pm: PlantModel, table: ParamTable, eps: float = 1e-7, plant: str = "rk4",
                       gain: float = 1.0) -> np.ndarray:
    """The matrix Φ_cl with s(k+1) = Φ_cl·s(k) for the linearised sampled closed loop."""
    if plant not in ("rk4", "zoh"):
        raise ValueError(f"plant must be 'rk4' or 'zoh', got {plant!r}")
    cycle = PlantCycle(pm, _CALM)
    plant_step = cycle.advance
    if plant == "zoh":
        from .frequency import sample_plant

        sp = sample_plant(pm)

        def plant_step(x, k, dc_prev, dc_new):  # noqa: F811 - same signature as PlantCycle.advance
            return x @ sp.phi.T + np.outer(dc_new, sp.gamma0) + np.outer(dc_prev, sp.gamma1), []
    coeffs1 = law.design(table, pm.vehicle.timing.sample_period_s)
    template = law.initial_state(coeffs1)
    n = _pack(cycle.initial_state((1,)), template, np.zeros(1), np.zeros(1)).shape[1]
    B = n + 1
    coeffs = law.design([table] * B, pm.vehicle.timing.sample_period_s)
    s0 = np.zeros((B, n))
    s0[1:] = eps * np.eye(n)
    x, ls, dc_prev, v_prev = _unpack(s0, law.initial_state(coeffs))
    # IMU without quantisation or noise: θ_m = θ_IMU, ΔV_N = v_IMU − v_prev, δ_m = δ.
    th_m = imu_attitude(x, pm)
    dv = x[:, VIMU] - v_prev
    ls, out = law.step(ls, law.LawInputs(th_m, dv, x[:, DEL]), coeffs)
    v_new = x[:, VIMU].copy()
    dc = gain * out.delta_c
    x, _ = plant_step(x, 0, dc_prev, dc)
    s1 = _pack(x, ls, dc, v_new)
    return ((s1[1:] - s1[0]) / eps).T


def neutral_directions(pm: PlantModel, table: ParamTable) -> np.ndarray:
    """The two directions the loop cannot see (columns, each mapped onto itself by Φ_cl):

    * the level of v_IMU together with the IMU's previous read-out (only differences are sensed);
    * the level of the rate accumulator θ̇_high together with its low-pass at the same DC value
      (the complementary high-pass removes it).
    """
    coeffs = law.design(table, pm.vehicle.timing.sample_period_s)
    ls0 = law.initial_state(coeffs)
    x = np.zeros((1, N_STATE))
    x[0, VIMU] = 1.0
    d1 = _pack(x, ls0, np.zeros(1), np.ones(1))[0]
    b0 = coeffs.est_sos[0, 0, 0]
    est_high = np.zeros_like(ls0.est_high)
    est_high[0, 0, 0] = 1.0 - b0
    ls1 = ls0._replace(rate_acc=np.ones(1), est_high=est_high)
    d2 = _pack(np.zeros((1, N_STATE)), ls1, np.zeros(1), np.zeros(1))[0]
    return np.stack([d1, d2], axis=1)


def closed_loop_eigenvalues(pm: PlantModel, table: ParamTable, plant: str = "rk4",
                            gain: float = 1.0) -> np.ndarray:
    """Eigenvalues of Φ_cl on the quotient by its neutral directions (which are checked to be
    invariant), i.e. every mode that can affect what the loop senses."""
    phi = closed_loop_matrix(pm, table, plant=plant, gain=gain)
    nd = neutral_directions(pm, table)
    if not np.allclose(phi @ nd, nd, atol=1e-6):
        raise AssertionError("neutral directions of the closed loop are not invariant")
    q_full, _ = np.linalg.qr(np.concatenate([nd, np.eye(phi.shape[0])], axis=1))
    q = q_full[:, nd.shape[1]:phi.shape[0]]
    return np.linalg.eigvals(q.T @ phi @ q)


def spectral_radius(pm: PlantModel, table: ParamTable, plant: str = "rk4", gain: float = 1.0) -> float:
    """Largest closed-loop eigenvalue magnitude (< 1: the loop is stable)."""
    return float(np.max(np.abs(closed_loop_eigenvalues(pm, table, plant=plant, gain=gain))))
