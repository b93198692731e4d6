"""Compiled (numba) step of the float64 control law: the arithmetic of :func:`flight_sw.law.step` on
the scalars of one parameter set, operation by operation (no fast-math).

:func:`pack_law` turns :class:`flight_sw.law.LawCoefficients` (a batch of B tables) into plain
arrays; :func:`law_step` runs one cycle for batch member ``b`` on a flat state vector (layout below)
and returns ``(δc, e, θ_LR, ω_FB, filter output)``. A fixed-point backend can sit beside it with the
same packing and state layout.

State vector of one member (length ``law_state_size(nsec)``)::

    0 θ_m of the previous cycle   1 accumulated θ̇_high
    2,3 load-relief low-pass      4,5 estimator low-pass of θ̇_low   6,7 estimator low-pass of θ̇_high
    8.. bending-filter sections, two states each (transposed direct form II)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .law import LawCoefficients

# Columns of ``LawPack.scal``.
L_THETA_C, L_K_F, L_KFB, L_KV_LR, L_KD_LR, L_C_V, L_C_D, L_MAG, L_BUCKET, L_T = range(10)
N_L = 10

S_THETA_PREV, S_RATE_ACC, S_LR, S_EST_LOW, S_EST_HIGH, S_BEND = 0, 1, 2, 4, 6, 8


class LawPack(NamedTuple):
    scal: np.ndarray  # (B, N_L)
    lr: np.ndarray    # (B, 5) load-relief low-pass biquad
    est: np.ndarray   # (B, 5) estimator low-pass biquad
    bend: np.ndarray  # (B, nsec, 5) bending filter

    @property
    def batch(self) -> int:
        return self.scal.shape[0]

    @property
    def nsec(self) -> int:
        return self.bend.shape[1]


def pack_law(c: LawCoefficients) -> LawPack:
    """Arrays of the law's coefficients for a batch."""
    b = c.batch
    scal = np.empty((b, N_L))
    for col, v in ((L_THETA_C, c.theta_c), (L_K_F, c.k_f), (L_KFB, c.kfb), (L_KV_LR, c.kv_lr),
                   (L_KD_LR, c.kd_lr), (L_C_V, c.c_v), (L_C_D, c.c_d), (L_MAG, c.mag_limit),
                   (L_BUCKET, c.bucket_limit)):
        scal[:, col] = v
    scal[:, L_T] = c.T
    return LawPack(scal=scal, lr=np.ascontiguousarray(c.lr_sos[:, 0, :]),
                   est=np.ascontiguousarray(c.est_sos[:, 0, :]), bend=np.ascontiguousarray(c.bend_sos))


def law_state_size(nsec: int) -> int:
    return S_BEND + 2 * nsec


def initial_state(pack: LawPack) -> np.ndarray:
    """(B, state size) zeros: every filter at rest, previous θ_m = 0 (as ``law.initial_state``)."""
    return np.zeros((pack.batch, law_state_size(pack.nsec)))


@njit(cache=True)
def _biquad(c, s, i, u):
    # sos_step for one section: coefficients c[0..4], states s[i], s[i+1]
    y = c[0] * u + s[i]
    s[i] = c[1] * u - c[3] * y + s[i + 1]
    s[i + 1] = c[2] * u - c[4] * y
    return y


@njit(cache=True)
def _clip(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(cache=True)
def law_step(scal, lr, est, bend, b, s, theta_m, dv, dm):
    """One control cycle of member ``b`` on state ``s`` (updated in place).

    Returns (δc, e, θ_LR, ω_FB, bending-filter output)."""
    sc = scal[b]
    e = sc[L_THETA_C] - theta_m
    theta_lr = _biquad(lr[b], s, S_LR, sc[L_KV_LR] * dv + sc[L_KD_LR] * dm)
    x = e - theta_lr
    mag = sc[L_MAG]
    x_lim = _clip(x, -mag, mag)
    rate_low = _biquad(est[b], s, S_EST_LOW, (theta_m - s[S_THETA_PREV]) / sc[L_T])
    acc = s[S_RATE_ACC] + (sc[L_C_V] * dv + sc[L_C_D] * dm)
    acc_low = _biquad(est[b], s, S_EST_HIGH, acc)
    omega_fb = sc[L_KFB] * (rate_low + (acc - acc_low))
    y = sc[L_K_F] * (x_lim - omega_fb)
    bb = bend[b]
    for i in range(bb.shape[0]):
        y = _biquad(bb[i], s, S_BEND + 2 * i, y)
    bucket = sc[L_BUCKET]
    dc = _clip(y, -bucket, bucket)
    s[S_THETA_PREV] = theta_m
    s[S_RATE_ACC] = acc
    return dc, e, theta_lr, omega_fb, y
