"""The design transient on the exact linear sampled loop (noise, quantisation and limiters off).

The continuous plant of :mod:`plant_sim.linear` is augmented with the wind angle of attack as a
state (α̇_w = r, with r the ramp slope, constant over every cycle), discretised exactly over the two
parts of each cycle (the previous command held for the computation delay d, then the new one), and
closed with the autopilot's own difference equations (their state space measured from
``flight_sw.law.step``, which is linear with the limiters inactive). α is sampled at both part
ends, i.e. on the same 5 ms grid as the simulation's Max α.

This is the fast evaluator the calibration fits with (~2 ms a run instead of ~180 ms); it agrees
with the nonlinear RK4 simulation with noise off to ~1e-4 relative (tested), and every calibrated
result is re-checked on the full simulation.
"""

from __future__ import annotations

import math

import numpy as np

from flight_sw import law
from flight_sw.params import ParamTable
from plant_sim.eom import DEL, GAM, N_STATE, TH, VIMU
from plant_sim.linear import Y_THETA, linearise
from plant_sim.vehicle import PlantModel
from plant_sim.wind import DESIGN_WIND, RampWind

from .frequency import zoh


def law_state_space(table: ParamTable, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of the autopilot with inputs (θ_m, ΔV_N, δ_m) and output δc, measured from the
    law's step function by unit perturbations (exact: the law is linear inside its limiters)."""
    c1 = law.design(table, T)
    s0 = law.initial_state(c1)
    sizes = [int(np.prod(a.shape[1:])) for a in s0]
    n = sum(sizes)
    b = n + 3 + 1
    coeffs = law.design([table] * b, T)
    eps = 1e-6
    flat = np.zeros((b, n))
    flat[1:n + 1] = eps * np.eye(n)
    inp = np.zeros((b, 3))
    inp[n + 1:] = eps * np.eye(3)
    fields, i = [], 0
    for a, k in zip(s0, sizes):
        fields.append(flat[:, i:i + k].reshape((b,) + a.shape[1:]).copy())
        i += k
    state = law.LawState(*fields)
    new, out = law.step(state, law.LawInputs(inp[:, 0], inp[:, 1], inp[:, 2]), coeffs)
    new_flat = np.concatenate([np.reshape(a, (b, -1)) for a in new], axis=1)
    dstate = (new_flat - new_flat[0]) / eps
    dout = (out.delta_c - out.delta_c[0]) / eps
    return dstate[1:n + 1].T, dstate[n + 1:].T, dout[1:n + 1], dout[n + 1:]


def max_alpha_linear(pm: PlantModel, table: ParamTable, wind: RampWind = DESIGN_WIND) -> float:
    """Max |α| in degrees over the design transient on the exact linear loop (inf if it diverges)."""
    timing = pm.vehicle.timing
    T, d = timing.sample_period_s, timing.computation_delay_s
    lin = linearise(pm)
    n = N_STATE
    # augmented plant z = [x; α_w], inputs [δc, r]
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = lin.a
    a[:n, n] = lin.e
    bz = np.zeros((n + 1, 2))
    bz[:n, 0] = lin.b
    bz[n, 1] = 1.0
    phi_d, gam_d = zoh(a, bz, d)
    phi_a, gam_a = zoh(a, bz, T - d)
    c_alpha = np.zeros(n + 1)
    c_alpha[TH], c_alpha[GAM], c_alpha[n] = 1.0, -1.0, 1.0
    c_th = np.concatenate([lin.c[Y_THETA], [0.0]])
    al, bl, cl, dl = law_state_space(table, T)
    nl = al.shape[0]
    # closed-loop state s = [z (n+1), δc(k−1), v_IMU(k−1), law state]; s(k+1) = M·s(k) + g·r(k)
    iz, idc, iv, il = slice(0, n + 1), n + 1, n + 2, slice(n + 3, n + 3 + nl)
    ns = n + 3 + nl
    cy = np.zeros((3, ns))  # law inputs θ_m, ΔV_N, δ_m
    cy[0, iz] = c_th
    cy[1, VIMU], cy[1, iv] = 1.0, -1.0
    cy[2, DEL] = 1.0
    kdc = dl @ cy
    kdc[il] += cl                      # δc(k) as a row over s
    mid = np.zeros((n + 1, ns))        # z at t_k + d, without the r term
    mid[:, iz] = phi_d
    mid[:, idc] = gam_d[:, 0]
    m = np.zeros((ns, ns))
    m[iz] = phi_a @ mid + np.outer(gam_a[:, 0], kdc)
    m[idc] = kdc
    m[iv, VIMU] = 1.0
    m[il] = bl @ cy
    m[il, il] += al
    g = np.zeros(ns)
    g[iz] = phi_a @ gam_d[:, 1] + gam_a[:, 1]
    a_mid, a_mid_r = c_alpha @ mid, c_alpha @ gam_d[:, 1]
    a_end = np.zeros(ns)
    a_end[iz] = c_alpha

    slope = math.radians(wind.peak_deg) / wind.rise_s
    fall = -math.radians(wind.peak_deg) / wind.fall_s
    k_rise = int(round(wind.rise_s / T))
    n_cycles = int(round(wind.duration_s / T))
    st = np.zeros(ns)
    peak = 0.0
    for k in range(n_cycles):
        r = slope if k < k_rise else fall
        am = abs(a_mid @ st + a_mid_r * r)
        st = m @ st + g * r
        peak = max(peak, am, abs(a_end @ st))
        if not peak < 1.0:  # diverged (or NaN)
            return math.inf
    return math.degrees(peak)
