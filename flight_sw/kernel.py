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

import functools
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


# ------------------------------------------------------------------- fast packing of many tables
#
# ``law.design`` builds each table's biquads in Python (``filters.bilinear_w``: np.convolve per term;
# ``bending_filter_w(unit_dc=True)``: D(0) by complex polyval). That costs ~0.2 ms a table, as much as
# a compiled transient. ``pack_tables`` does the same floating-point operations, in the same order,
# compiled: bilinear_w's terms (1 − z⁻¹)^k(1 + z⁻¹)^(n−k) have small-integer coefficients and its
# sums start from 0.0, all of which is reproduced literally; numpy's complex division of two
# real-valued numbers is a·(1/b) (its Smith formula with a zero imaginary part), and polyval at w = 0
# returns the last coefficient, so D(0) of a real cascade is Π num₀·(1/den₀) in real arithmetic.
# The result equals ``pack_law(law.design(...))`` bit for bit (tests/test_kernel.py).

_TERMS1 = np.array([[1.0, -1.0], [1.0, 1.0]])
_TERMS2 = np.array([[1.0, -2.0, 1.0], [1.0, 0.0, -1.0], [1.0, 2.0, 1.0]])


@njit(cache=True)
def _to_z(p, n, terms, out):
    # bilinear_w.to_z for a polynomial ``p`` already padded to n + 1 coefficients
    for j in range(n + 1):
        out[j] = 0.0
    for i in range(n + 1):
        c = p[i]
        for j in range(n + 1):
            out[j] = out[j] + c * terms[i, j]


@njit(cache=True)
def _bilinear(num, den, n, terms, row):
    """bilinear_w(num, den) into ``row`` (5,): num/den padded to n + 1 coefficients."""
    b = np.empty(3)
    a = np.empty(3)
    _to_z(num, n, terms, b)
    _to_z(den, n, terms, a)
    a0 = a[0]
    for j in range(n + 1):
        b[j] = b[j] / a0
        a[j] = a[j] / a0
    for j in range(n + 1, 3):
        b[j] = 0.0
        a[j] = 0.0
    row[0] = b[0]
    row[1] = b[1]
    row[2] = b[2]
    row[3] = a[1]
    row[4] = a[2]


@njit(cache=True)
def _design(vals, order, T, notch_sos, notch_dc, scal, lr, est, bend):
    B = vals.shape[0]
    num = np.empty(3)
    den = np.empty(3)
    for k in range(B):
        v = vals[k]
        for c in range(9):
            scal[k, c] = v[c]
        scal[k, L_T] = T
        for tau, row in ((v[9], lr[k]), (v[10], est[k])):
            # lowpass_w: [1.0], [2τ/T, 1.0]
            num[0] = 0.0
            num[1] = 1.0
            den[0] = 2.0 * tau / T
            den[1] = 1.0
            _bilinear(num, den, 1, _TERMS1, row)
        zero, p1, p2, unit = v[11], v[12], v[13], v[14]
        if order == 1:
            d_last = p1
        else:
            d_mid = p1 + p2
            d_last = p1 * p2
        n0 = 1.0
        n1 = zero
        if unit != 0.0:
            dc = zero * (1.0 / d_last)
            if order == 4:
                dc = dc * notch_dc
            n0 = 1.0 / dc
            n1 = zero / dc
        if order == 1:
            num[0] = n0
            num[1] = n1
            den[0] = 1.0
            den[1] = p1
            _bilinear(num, den, 1, _TERMS1, bend[k, 0])
        else:
            num[0] = 0.0
            num[1] = n0
            num[2] = n1
            den[0] = 1.0
            den[1] = d_mid
            den[2] = d_last
            _bilinear(num, den, 2, _TERMS2, bend[k, 0])
            for j in range(5):
                bend[k, 1, j] = notch_sos[j]


@functools.cache
def _notch() -> tuple[np.ndarray, float]:
    """The fixed notch's biquad (bilinear_w) and its D(0) as eval_w computes it."""
    from .filters import NOTCH_WN_DEN, NOTCH_WN_NUM, NOTCH_ZETA_DEN, NOTCH_ZETA_NUM, bilinear_w

    notch_num = [1.0, 2 * NOTCH_ZETA_NUM * NOTCH_WN_NUM, NOTCH_WN_NUM ** 2]
    notch_den = [1.0, 2 * NOTCH_ZETA_DEN * NOTCH_WN_DEN, NOTCH_WN_DEN ** 2]
    sos = bilinear_w(notch_num, notch_den)
    sos.setflags(write=False)
    return sos, notch_num[-1] * (1.0 / notch_den[-1])


def pack_tables(tables, T: float) -> LawPack:
    """``pack_law(law.design(tables, T))``, bit for bit, without the per-table Python filter design."""

    if not tables:
        raise ValueError("pack_tables() needs at least one parameter table")
    orders = {int(t.filter_order) for t in tables}
    if len(orders) != 1:
        raise ValueError(f"a batch must share one filter order, got {sorted(orders)}")
    order = orders.pop()
    if order not in (1, 4):
        raise ValueError(f"filter order must be 1 or 4, got {order}")
    B = len(tables)
    vals = np.array([(t.theta_c, t.k_f, t.kfb, t.kv_lr, t.kd_lr, t.c_v, t.c_d, t.mag_limit, t.bucket_limit,
                      t.tau_lr, t.tau_est, t.zero, t.pole1, t.pole2, t.filter_unit_dc) for t in tables],
                    dtype=float)
    notch_sos, notch_dc = _notch()
    nsec = 1 if order == 1 else 2
    scal = np.empty((B, N_L))
    lr = np.empty((B, 5))
    est = np.empty((B, 5))
    bend = np.empty((B, nsec, 5))
    _design(vals, order, float(T), notch_sos, notch_dc, scal, lr, est, bend)
    return LawPack(scal=scal, lr=lr, est=est, bend=bend)
