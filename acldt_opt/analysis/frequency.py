"""Exact sampled-data loop response of the autopilot and the plant (spec §3).

Plant: the continuous linear model of :mod:`plant_sim.linear`, discretised exactly through the ZOH
with the computation delay d: over [t_k, t_k + d) the previous command δc(k−1) is held, over
[t_k + d, t_{k+1}) the new one δc(k), so

    x(k+1) = Φ·x(k) + Γ₀·δc(k) + Γ₁·δc(k−1),   Φ = e^{AT},
    Γ₀ = ∫₀^{T−d} e^{Aτ}dτ·B,   Γ₁ = e^{A(T−d)}·∫₀^{d} e^{Aτ}dτ·B,

and the sampled responses are H_y(z) = C_y·(zI − Φ)⁻¹·(Γ₀ + Γ₁·z⁻¹) for y = θ_IMU, v_IMU, δ.
ΔV_N = (1 − z⁻¹)·v_IMU.

Autopilot (limiters inactive): every block is evaluated from its w-plane form with
w = (1 − z⁻¹)/(1 + z⁻¹) (w = j·tan(ωT/2) on the unit circle); the differences and the accumulator
are written in w too (1 − z⁻¹ = 2w/(1 + w)), and the accumulator's pole at z = 1 is cancelled
analytically by the complementary high-pass. The loop is broken at the error point: with
G = θ_m + θ_LR + ω_FB per unit δc, δc = −K_F·D·G·δc, so the loop transfer is L = K_F·D·G and the
closed loop is stable when 1 + L has no zero outside the unit circle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from flight_sw.filters import eval_w, lowpass_w
from flight_sw.params import ParamTable
from plant_sim.linear import Y_DELTA, Y_THETA, Y_V, LinearPlant, linearise
from plant_sim.vehicle import PlantModel


@dataclass(frozen=True)
class SampledPlant:
    """Exact ZOH-with-delay discretisation of a linear plant, diagonalised for fast evaluation."""

    T: float
    delay: float
    phi: np.ndarray
    gamma0: np.ndarray
    gamma1: np.ndarray
    c: np.ndarray
    lin: LinearPlant
    _eig: np.ndarray
    _cv: np.ndarray    # C·V   (outputs × n)
    _vg0: np.ndarray   # V⁻¹·Γ₀
    _vg1: np.ndarray   # V⁻¹·Γ₁

    def responses(self, z: np.ndarray) -> np.ndarray:
        """H(z) for every output row of C: shape (n_outputs, len(z))."""
        z = np.asarray(z, dtype=complex)
        inv = 1.0 / (z[None, :] - self._eig[:, None])  # (n, nz)
        g = self._vg0[:, None] + self._vg1[:, None] / z[None, :]
        return self._cv @ (inv * g)

    def responses_direct(self, z: np.ndarray) -> np.ndarray:
        """The same by a linear solve per frequency (slow; for cross-checks)."""
        n = self.phi.shape[0]
        out = np.empty((self.c.shape[0], len(z)), dtype=complex)
        for i, zi in enumerate(np.asarray(z, dtype=complex)):
            out[:, i] = self.c @ np.linalg.solve(zi * np.eye(n) - self.phi, self.gamma0 + self.gamma1 / zi)
        return out


def zoh(a: np.ndarray, b: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold over ``t``: (e^{At}, ∫₀ᵗ e^{Aτ}dτ·B) from one matrix exponential of the
    augmented matrix [[A, B], [0, 0]]. ``b`` is one input column (shape (n,), the result too) or
    several (shape (n, m))."""
    n = a.shape[0]
    cols = b.reshape(n, -1)
    k = cols.shape[1]
    m = np.zeros((n + k, n + k))
    m[:n, :n] = a
    m[:n, n:] = cols
    em = expm(m * t)
    gamma = em[:n, n:]
    return em[:n, :n], (gamma[:, 0] if b.ndim == 1 else gamma)


def sample_plant(pm: PlantModel, lin: LinearPlant | None = None) -> SampledPlant:
    """The plant sampled at the cycle T with the computation delay d: ZOH of the previous command
    over d, of the new one over T − d (``lin``: the linearisation, made if not given)."""
    lin = lin or linearise(pm)
    timing = pm.vehicle.timing
    T, d = timing.sample_period_s, timing.computation_delay_s
    phi_a, g_a = zoh(lin.a, lin.b, T - d)   # last part of the cycle, new command
    phi_d, g_d = zoh(lin.a, lin.b, d)       # first part, previous command
    return _sampled(T, d, phi_a @ phi_d, g_a, phi_a @ g_d, lin)


def sample_plant_rk4(pm: PlantModel, lin: LinearPlant | None = None, eps: float = 1e-6) -> SampledPlant:
    """The cycle map of the plant as the bench integrates it: the simulation's own cycle
    (:class:`plant_sim.plant.PlantCycle`, RK4 steps of ``rk4_step_s``, the previous command for the
    computation delay), linearised at rest without wind by central differences — x(k+1) = Φ·x(k) +
    Γ₀·δc(k) + Γ₁·δc(k−1). The exact ZOH (:func:`sample_plant`) is the margins' model; this one is
    what a measurement on the bench sees (docs/measure.md: RK4's numerical damping at the second
    bending mode). The outputs are the linear model's (``lin``)."""
    from plant_sim.plant import PlantCycle
    from plant_sim.wind import RampWind

    lin = lin or linearise(pm)
    timing = pm.vehicle.timing
    n = lin.a.shape[0]
    cycle = PlantCycle(pm, RampWind(peak_deg=0.0, rise_s=1.0, fall_s=1.0))
    columns = np.zeros((n + 2, n + 2))  # the perturbations: every state, then δc(k), then δc(k−1)
    columns[:, :] = np.eye(n + 2) * eps
    out = []
    for sign in (1.0, -1.0):
        d = sign * columns
        x1, _ = cycle.advance(d[:, :n].copy(), 0, d[:, n + 1], d[:, n])
        out.append(x1)
    jac = ((out[0] - out[1]) / (2 * eps)).T  # (n, n + 2)
    return _sampled(timing.sample_period_s, timing.computation_delay_s, jac[:, :n], jac[:, n], jac[:, n + 1], lin)


def _sampled(T: float, d: float, phi: np.ndarray, gamma0: np.ndarray, gamma1: np.ndarray,
             lin: LinearPlant) -> SampledPlant:
    eig, v = np.linalg.eig(phi)
    vinv = np.linalg.inv(v)
    return SampledPlant(T=T, delay=d, phi=phi, gamma0=gamma0, gamma1=gamma1, c=lin.c, lin=lin,
                        _eig=eig, _cv=lin.c @ v, _vg0=vinv @ gamma0, _vg1=vinv @ gamma1)


@dataclass(frozen=True)
class LoopResponse:
    """The open loop and its pieces at the evaluation points ``z``."""

    z: np.ndarray
    loop: np.ndarray           # L = K_F·D·G
    filter: np.ndarray         # D
    plant: np.ndarray          # (3, nz): θ_IMU, v_IMU, δ per unit δc


def law_terms(table: ParamTable, T: float, z: np.ndarray) -> dict[str, np.ndarray]:
    """The autopilot's linear blocks at ``z``, each from its w-plane form."""
    z = np.asarray(z, dtype=complex)
    w = (1.0 - 1.0 / z) / (1.0 + 1.0 / z)
    d = eval_w(table.bending_sections(), w)
    lp_est = eval_w([lowpass_w(table.tau_est, T)], w)
    lp_lr = eval_w([lowpass_w(table.tau_lr, T)], w)
    diff = 2.0 * w / (1.0 + w)  # 1 − z⁻¹
    # accumulator followed by the complementary high-pass: (1 − LP)/(1 − z⁻¹) = (τ/T)(1 + w)/((2τ/T)w + 1)
    hp_acc = (table.tau_est / T) * (1.0 + w) / ((2.0 * table.tau_est / T) * w + 1.0)
    return {"D": d, "lp_est": lp_est, "lp_lr": lp_lr, "diff": diff, "hp_acc": hp_acc}


def combine(h: np.ndarray, table: ParamTable, T: float, z: np.ndarray) -> LoopResponse:
    """The loop from precomputed plant responses ``h`` (rows θ_IMU, v_IMU, δ at ``z``)."""
    h_th, h_v, h_d = h[Y_THETA], h[Y_V], h[Y_DELTA]
    t = law_terms(table, T, z)
    dv = t["diff"] * h_v
    theta_lr = t["lp_lr"] * (table.kv_lr * dv + table.kd_lr * h_d)
    omega_hat = (t["lp_est"] * t["diff"] / T * h_th
                 + t["hp_acc"] * (table.c_v * dv + table.c_d * h_d))
    g = h_th + theta_lr + table.kfb * omega_hat
    loop = table.k_f * t["D"] * g
    return LoopResponse(z=z, loop=loop, filter=t["D"], plant=np.stack([h_th, h_v, h_d]))


def loop_response(sp: SampledPlant, table: ParamTable, z: np.ndarray) -> LoopResponse:
    """L(z) of the loop broken at the error point, for a flight-software table on a sampled plant."""
    z = np.asarray(z, dtype=complex)
    return combine(sp.responses(z)[:3], table, sp.T, z)


def unit_circle(omega: np.ndarray, T: float) -> np.ndarray:
    """z = e^{jωT} at each ω (rad/s) for the sample period ``T`` (s)."""
    return np.exp(1j * np.asarray(omega, dtype=float) * T)
