"""Compiled (numba) steps of the control law, operation by operation (no fast-math):

* :func:`law_step` — the float64 law, the arithmetic of :func:`flight_sw.law.step` on the scalars of
  one parameter set;
* :func:`fixed_law_step` — the fixed-point law, the integer arithmetic of
  :func:`flight_sw.law_fixed.step` on the raw words of one parameter set (int64 words holding the
  int32 values, products and sums in int64 as the reference's 64-bit accumulator, the one rounding
  rule, saturation counted, never wrapped), equal to it bit for bit.

:func:`pack_law` turns :class:`flight_sw.law.LawCoefficients` (a batch of B tables) into plain
arrays; :func:`law_step` runs one cycle for batch member ``b`` on a flat state vector (layout below)
and returns ``(δc, e, θ_LR, ω_FB, filter output)``. The fixed-point step follows the same pattern:
:func:`pack_fixed` (or :func:`pack_fixed_tables`, without the per-table Python design) packs
:class:`flight_sw.law_fixed.FixedCoefficients` into :class:`FixedPack`, and :data:`FIXED_KERNEL`
runs it behind the backend protocol of :mod:`flight_sw.backends` (what the flight-software process
steps; see "the fixed-point law step" below for its state layout).

State vector of one member of the float64 law (length ``law_state_size(nsec)``)::

    0 θ_m of the previous cycle   1 accumulated θ̇_high
    2,3 load-relief low-pass      4,5 estimator low-pass of θ̇_low   6,7 estimator low-pass of θ̇_high
    8.. bending-filter sections, two states each (transposed direct form II)
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from numba import njit

from . import law_fixed
from .law import LawCoefficients, LawInputs, LawOutputs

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


def unpack_law(pack: LawPack) -> LawCoefficients:
    """The :class:`~flight_sw.law.LawCoefficients` of a pack (the inverse of :func:`pack_law`)."""
    col = lambda c: pack.scal[:, c].copy()  # noqa: E731
    return LawCoefficients(T=float(pack.scal[0, L_T]), theta_c=col(L_THETA_C), k_f=col(L_K_F), kfb=col(L_KFB),
                           kv_lr=col(L_KV_LR), kd_lr=col(L_KD_LR), c_v=col(L_C_V), c_d=col(L_C_D),
                           mag_limit=col(L_MAG), bucket_limit=col(L_BUCKET), lr_sos=pack.lr[:, None, :].copy(),
                           est_sos=pack.est[:, None, :].copy(), bend_sos=pack.bend.copy())


# ------------------------------------------------------------------------ the fixed-point law step
#
# flight_sw.law_fixed.step on the raw words of one member, in the reference's order: every product
# formed exactly in int64 and brought to its format by the one rounding rule (nearest, ties toward
# +inf: (acc + 2^(s-1)) >> s, arithmetic), every result clamped to its word and each clamp counted in
# the state; the filters in direct form I, one rounding per section. Raw words are int64 (the int32
# values the reference holds in int64 arrays), so the integer arithmetic is the reference's literally.
#
# State vector of one member (int64, length ``fixed_state_size(nsec)``), raw words::
#
#     0 θ_m of the previous cycle (angle)        1 the rate accumulator θ̇_high (rate)
#     2..5 load-relief low-pass (x⁻¹, x⁻², y⁻¹, y⁻²)   6..9 estimator low-pass of θ̇_low
#     10..13 estimator low-pass of θ̇_high        14..27 saturation counters (SATURATION_SIGNALS order)
#     28.. bending-filter sections, four words each (x⁻¹, x⁻², y⁻¹, y⁻²)

# Columns of ``FixedPack.scal`` (raw words).
F_THETA_C, F_K_F, F_KFB, F_KV_LR, F_KD_LR, F_C_V, F_C_D, F_INV_T, F_MAG, F_BUCKET = range(10)
N_F = 10

SF_THETA_PREV, SF_RATE_ACC, SF_LR, SF_EST_LOW, SF_EST_HIGH, SF_SAT, SF_BEND = 0, 1, 2, 6, 10, 14, 28
N_SAT = SF_BEND - SF_SAT  # len(SATURATION_SIGNALS), checked below

# Rows of ``FixedPack.fmt`` (frac bits, raw min, raw max) and ``FixedPack.fsc`` (2^F, 2^-F): the
# formats of ``law_fixed.QUANTITIES``, in that order. Written out, not derived: numba compiles module
# constants into the cached code, whose stamp is this file's, so a change of the reference's order
# must be a change of this file (the check below fails at import until it is).
Q_ANGLE, Q_RATE, Q_COMMAND, Q_DV, Q_DELTA, Q_BIQUAD, Q_K_F, Q_KFB, Q_KV_LR, Q_KD_LR, Q_C_V, Q_C_D, Q_INV_T = range(13)
_Q_ORDER = ("angle", "rate", "command", "dv", "delta", "biquad", "k_f", "kfb", "kv_lr", "kd_lr", "c_v", "c_d",
            "inv_t")

# Saturation counters (offsets from SF_SAT), in ``law_fixed.SATURATION_SIGNALS`` order.
X_THETA_M, X_DV_N, X_DELTA_M, X_ERROR, X_LR_IN, X_THETA_LR, X_X, X_RATE_LOW, X_RATE_ACC, X_ACC_LOW, \
    X_OMEGA_FB, X_U, X_BEND, X_DELTA_C = range(14)
_SAT_ORDER = ("theta_m", "dv_n", "delta_m", "error", "lr_in", "theta_lr", "x", "rate_low", "rate_acc", "acc_low",
              "omega_fb", "u", "bend", "delta_c")
if (tuple(q.name for q in law_fixed.QUANTITIES) != _Q_ORDER
        or law_fixed.SATURATION_SIGNALS != _SAT_ORDER):  # pragma: no cover - a guard for the next edit
    raise ImportError("flight_sw.kernel: law_fixed's quantities or saturation signals changed order; "
                      "update the kernel's Q_* / X_* constants")


class FixedPack(NamedTuple):
    scal: np.ndarray  # (B, N_F) int64
    lr: np.ndarray    # (B, 5) int64 load-relief low-pass biquad
    est: np.ndarray   # (B, 5) int64 estimator low-pass biquad
    bend: np.ndarray  # (B, nsec, 5) int64 bending filter
    fmt: np.ndarray   # (len(QUANTITIES), 3) int64: frac bits, raw min, raw max of each format
    fsc: np.ndarray   # (len(QUANTITIES), 2) float64: 2^F (quantising an input) and 2^-F (a word's value)

    @property
    def batch(self) -> int:
        return self.scal.shape[0]

    @property
    def nsec(self) -> int:
        return self.bend.shape[1]


def pack_fixed(c: law_fixed.FixedCoefficients) -> FixedPack:
    """Arrays of the quantised coefficients and formats of a batch, for :func:`fixed_law_step`."""
    scal = np.empty((c.batch, N_F), dtype=np.int64)
    for col, v in ((F_THETA_C, c.theta_c), (F_K_F, c.k_f), (F_KFB, c.kfb), (F_KV_LR, c.kv_lr),
                   (F_KD_LR, c.kd_lr), (F_C_V, c.c_v), (F_C_D, c.c_d), (F_INV_T, c.inv_t),
                   (F_MAG, c.mag_limit), (F_BUCKET, c.bucket_limit)):
        scal[:, col] = v
    qs = [c.q[q.name] for q in law_fixed.QUANTITIES]
    fmt = np.array([(q.frac_bits, q.raw_min, q.raw_max) for q in qs], dtype=np.int64)
    # the reference's own expressions: quantise() scales by 2.0 ** F, to_float() multiplies by q.lsb
    fsc = np.array([(2.0 ** q.frac_bits, q.lsb) for q in qs], dtype=np.float64)
    i64 = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
    return FixedPack(scal=scal, lr=i64(c.lr_sos[:, 0, :]), est=i64(c.est_sos[:, 0, :]), bend=i64(c.bend_sos),
                     fmt=fmt, fsc=fsc)


def pack_fixed_tables(tables, T: float, word_bits: int = law_fixed.DEFAULT_WORD_BITS
                      ) -> tuple[law_fixed.FixedCoefficients, FixedPack]:
    """``law_fixed.design(tables, T, word_bits)`` and its pack, bit for bit, the float64 design done by
    :func:`pack_tables` (no per-table Python filter design); the same :class:`ParamError` for a
    coefficient that does not fit."""
    c = law_fixed.quantise_design(unpack_law(pack_tables(tables, T)), word_bits)
    return c, pack_fixed(c)


def fixed_state_size(nsec: int) -> int:
    return SF_BEND + 4 * nsec


@njit(cache=True)
def _round_shift(acc, shift):
    # law_fixed._round_shift: acc · 2^-shift, nearest, ties toward +inf (exact for shift <= 0)
    if shift <= 0:
        return acc << -shift
    return (acc + (1 << (shift - 1))) >> shift


@njit(cache=True)
def _saturate(raw, fmt, q, s, counter):
    # law_fixed._saturate: clamp to format q's word, counting the clamp in s[SF_SAT + counter]
    lo = fmt[q, 1]
    hi = fmt[q, 2]
    if raw > hi:
        s[SF_SAT + counter] += 1
        return hi
    if raw < lo:
        s[SF_SAT + counter] += 1
        return lo
    return raw


@njit(cache=True)
def _mul(a, fa, b, fb, fmt, q, s, counter):
    # law_fixed._mul: a·b exactly in int64, one rounding into format q, then saturation
    return _saturate(_round_shift(a * b, fa + fb - fmt[q, 0]), fmt, q, s, counter)


@njit(cache=True)
def _quantise(x, fmt, fsc, q, s, counter):
    # law_fixed.quantise of one input: floor(x·2^F + 0.5), clamped (±inf to the word's ends, NaN to
    # 0; both counted)
    scaled = np.floor(x * fsc[q, 0] + 0.5)
    lo = fmt[q, 1]
    hi = fmt[q, 2]
    if scaled <= hi and scaled >= lo:
        return np.int64(scaled)
    s[SF_SAT + counter] += 1
    if scaled > hi:
        return hi
    if scaled < lo:
        return lo
    return np.int64(0)  # NaN


@njit(cache=True)
def _biquad_df1(c, s, i, x, fmt, q, counter):
    # one section of law_fixed._biquads: history s[i..i+3] = (x⁻¹, x⁻², y⁻¹, y⁻²) in format q
    x1 = s[i]
    x2 = s[i + 1]
    y1 = s[i + 2]
    y2 = s[i + 3]
    acc = c[0] * x + c[1] * x1 + c[2] * x2 - c[3] * y1 - c[4] * y2
    y = _saturate(_round_shift(acc, fmt[Q_BIQUAD, 0]), fmt, q, s, counter)
    s[i] = x
    s[i + 1] = x1
    s[i + 2] = y
    s[i + 3] = y1
    return y


@njit(cache=True)
def fixed_law_step(scal, lr, est, bend, fmt, fsc, b, s, theta_m, dv_n, delta_m):
    """One fixed-point cycle of member ``b`` on the raw state ``s`` (updated in place, counters
    included); the inputs are floats, quantised on entry.

    Returns the raw words (δc, e, θ_LR, ω_FB, bending-filter output, x = e − θ_LR)."""
    sc = scal[b]
    th = _quantise(theta_m, fmt, fsc, Q_ANGLE, s, X_THETA_M)
    dv = _quantise(dv_n, fmt, fsc, Q_DV, s, X_DV_N)
    dm = _quantise(delta_m, fmt, fsc, Q_DELTA, s, X_DELTA_M)
    fa, fr, fdv, fdm = fmt[Q_ANGLE, 0], fmt[Q_RATE, 0], fmt[Q_DV, 0], fmt[Q_DELTA, 0]

    e = _saturate(sc[F_THETA_C] - th, fmt, Q_ANGLE, s, X_ERROR)
    lr_in = _saturate(_mul(sc[F_KV_LR], fmt[Q_KV_LR, 0], dv, fdv, fmt, Q_ANGLE, s, X_LR_IN)
                      + _mul(sc[F_KD_LR], fmt[Q_KD_LR, 0], dm, fdm, fmt, Q_ANGLE, s, X_LR_IN),
                      fmt, Q_ANGLE, s, X_LR_IN)
    theta_lr = _biquad_df1(lr[b], s, SF_LR, lr_in, fmt, Q_ANGLE, X_THETA_LR)
    x = _saturate(e - theta_lr, fmt, Q_ANGLE, s, X_X)
    mag = sc[F_MAG]
    x_lim = _clip(x, -mag, mag)

    d_theta = _saturate(th - s[SF_THETA_PREV], fmt, Q_ANGLE, s, X_RATE_LOW)
    rate_in = _mul(d_theta, fa, sc[F_INV_T], fmt[Q_INV_T, 0], fmt, Q_RATE, s, X_RATE_LOW)
    rate_low = _biquad_df1(est[b], s, SF_EST_LOW, rate_in, fmt, Q_RATE, X_RATE_LOW)
    incr = _saturate(_mul(sc[F_C_V], fmt[Q_C_V, 0], dv, fdv, fmt, Q_RATE, s, X_RATE_ACC)
                     + _mul(sc[F_C_D], fmt[Q_C_D, 0], dm, fdm, fmt, Q_RATE, s, X_RATE_ACC),
                     fmt, Q_RATE, s, X_RATE_ACC)
    acc = _saturate(s[SF_RATE_ACC] + incr, fmt, Q_RATE, s, X_RATE_ACC)
    acc_low = _biquad_df1(est[b], s, SF_EST_HIGH, acc, fmt, Q_RATE, X_ACC_LOW)
    omega_hat = _saturate(rate_low + _saturate(acc - acc_low, fmt, Q_RATE, s, X_ACC_LOW),
                          fmt, Q_RATE, s, X_OMEGA_FB)
    omega_fb = _mul(sc[F_KFB], fmt[Q_KFB, 0], omega_hat, fr, fmt, Q_ANGLE, s, X_OMEGA_FB)

    err = _saturate(x_lim - omega_fb, fmt, Q_ANGLE, s, X_U)
    y = _mul(sc[F_K_F], fmt[Q_K_F, 0], err, fa, fmt, Q_COMMAND, s, X_U)
    bb = bend[b]
    for i in range(bb.shape[0]):
        y = _biquad_df1(bb[i], s, SF_BEND + 4 * i, y, fmt, Q_COMMAND, X_BEND)
    bucket = sc[F_BUCKET]
    dc = _clip(y, -bucket, bucket)
    s[SF_THETA_PREV] = th
    s[SF_RATE_ACC] = acc
    return dc, e, theta_lr, omega_fb, y, x


@njit(cache=True)
def fixed_law_values(scal, lr, est, bend, fmt, fsc, b, s, theta_m, dv_n, delta_m):
    """:func:`fixed_law_step` with its words' values, as ``law_fixed.step`` outputs them: (δc, e, θ_LR,
    ω_FB, filter output) as floats (word · 2^-F) and the magnitude and bucket limiter flags
    (|x| > limit, |y| > limit)."""
    dc, e, theta_lr, omega_fb, y, x = fixed_law_step(scal, lr, est, bend, fmt, fsc, b, s, theta_m, dv_n, delta_m)
    la = fsc[Q_ANGLE, 1]
    lc = fsc[Q_COMMAND, 1]
    return (dc * lc, e * la, theta_lr * la, omega_fb * la, y * lc, abs(x) > scal[b, F_MAG],
            abs(y) > scal[b, F_BUCKET])


@njit(cache=True)
def fixed_law_batch(scal, lr, est, bend, fmt, fsc, words, theta_m, dv_n, delta_m, out, limited):
    """:func:`fixed_law_values` for every member ``b`` of ``words`` (B, state size), inputs (B,):
    ``out`` (5, B) δc, e, θ_LR, ω_FB and the filter output, ``limited`` (2, B) the limiter flags."""
    for b in range(words.shape[0]):
        dc, e, theta_lr, omega_fb, y, mag_limited, bucket_limited = fixed_law_values(
            scal, lr, est, bend, fmt, fsc, b, words[b], theta_m[b], dv_n[b], delta_m[b])
        out[0, b] = dc
        out[1, b] = e
        out[2, b] = theta_lr
        out[3, b] = omega_fb
        out[4, b] = y
        limited[0, b] = mag_limited
        limited[1, b] = bucket_limited


# ------------------------------------------------------------- the compiled fixed-point backend


class FixedKernelCoefficients(NamedTuple):
    """What :meth:`FixedKernelLaw.design` returns: the reference's coefficients and their pack."""

    coeffs: law_fixed.FixedCoefficients
    pack: FixedPack

    @property
    def batch(self) -> int:
        return self.pack.batch

    @property
    def T(self) -> float:
        return self.coeffs.T


class FixedWords(NamedTuple):
    """The compiled law's state of a batch: one raw state vector per member (layout above)."""

    words: np.ndarray  # (B, fixed_state_size(nsec)) int64

    @property
    def saturations(self) -> np.ndarray:
        """(B, len(SATURATION_SIGNALS)) clamp counts since the start of the run (a view)."""
        return self.words[:, SF_SAT:SF_SAT + N_SAT]

    @property
    def rate_acc(self) -> np.ndarray:
        """(B,) the rate accumulator θ̇_high (raw, a view)."""
        return self.words[:, SF_RATE_ACC]

    def to_state(self) -> law_fixed.FixedState:
        """The same words as the reference's :class:`~flight_sw.law_fixed.FixedState`."""
        w = self.words
        B = w.shape[0]
        nsec = (w.shape[1] - SF_BEND) // 4
        return law_fixed.FixedState(theta_prev=w[:, SF_THETA_PREV].copy(), rate_acc=w[:, SF_RATE_ACC].copy(),
                                    lr=w[:, SF_LR:SF_LR + 4].reshape(B, 1, 4).copy(),
                                    est_low=w[:, SF_EST_LOW:SF_EST_LOW + 4].reshape(B, 1, 4).copy(),
                                    est_high=w[:, SF_EST_HIGH:SF_EST_HIGH + 4].reshape(B, 1, 4).copy(),
                                    bend=w[:, SF_BEND:].reshape(B, nsec, 4).copy(),
                                    saturations=self.saturations.copy())

    @classmethod
    def from_state(cls, st: law_fixed.FixedState) -> FixedWords:
        """The words of a reference state."""
        B = st.theta_prev.shape[0]
        w = np.zeros((B, fixed_state_size(st.bend.shape[1])), dtype=np.int64)
        w[:, SF_THETA_PREV], w[:, SF_RATE_ACC] = st.theta_prev, st.rate_acc
        for off, h in ((SF_LR, st.lr), (SF_EST_LOW, st.est_low), (SF_EST_HIGH, st.est_high)):
            w[:, off:off + 4] = h[:, 0, :]
        w[:, SF_SAT:SF_SAT + N_SAT] = st.saturations
        w[:, SF_BEND:] = st.bend.reshape(B, -1)
        return cls(w)


def _member_inputs(v, B: int) -> np.ndarray:
    """One input per member as a contiguous float64 (B,) array (a scalar is every member's, as the
    reference broadcasts it)."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape == (B,):
        return np.ascontiguousarray(a)
    if a.ndim == 0:
        return np.full(B, float(a))
    return np.ascontiguousarray(np.broadcast_to(a, (B,)))


class FixedKernelLaw:
    """The fixed-point law compiled, behind the backend protocol of :mod:`flight_sw.backends`
    (``design``, ``initial_state``, ``step``, pure and batched, :class:`~flight_sw.law.LawInputs` in and
    :class:`~flight_sw.law.LawOutputs` out): bit for bit :mod:`flight_sw.law_fixed` — the same
    coefficients, outputs, state words and saturation counters. :data:`FIXED_KERNEL` is the instance
    the registry hands out (``backends.get_compiled_backend("fixed")``)."""

    name = "fixed"
    reference = law_fixed
    LawInputs = LawInputs
    LawOutputs = LawOutputs
    DEFAULT_WORD_BITS = law_fixed.DEFAULT_WORD_BITS
    formats = staticmethod(law_fixed.formats)

    def __init__(self) -> None:
        self._warm = False

    def design(self, tables, T: float, word_bits: int = law_fixed.DEFAULT_WORD_BITS) -> FixedKernelCoefficients:
        """``law_fixed.design`` and its pack (raises the same :class:`ParamError`)."""
        c = law_fixed.design(tables, T, word_bits)
        return FixedKernelCoefficients(c, pack_fixed(c))

    def initial_state(self, c: FixedKernelCoefficients) -> FixedWords:
        return FixedWords(np.zeros((c.batch, fixed_state_size(c.pack.nsec)), dtype=np.int64))

    def step(self, state: FixedWords, inp: LawInputs, c: FixedKernelCoefficients) -> tuple[FixedWords, LawOutputs]:
        """One control cycle (pure: the new state is a copy)."""
        p = c.pack
        B = p.batch
        words = state.words.copy()
        out = np.empty((5, B))
        limited = np.empty((2, B), dtype=np.bool_)
        fixed_law_batch(p.scal, p.lr, p.est, p.bend, p.fmt, p.fsc, words, _member_inputs(inp[0], B),
                        _member_inputs(inp[1], B), _member_inputs(inp[2], B), out, limited)
        return FixedWords(words), LawOutputs(delta_c=out[0], error=out[1], theta_lr=out[2], omega_fb=out[3],
                                             filter_out=out[4], mag_limited=limited[0], bucket_limited=limited[1])

    def warm_up(self) -> None:
        """Load (or compile) the step now, not in the first 10 ms cycle of a run."""
        if self._warm:
            return
        from .params import default_table

        c = self.design(default_table(), 0.01)
        self.step(self.initial_state(c), LawInputs(np.zeros(1), np.zeros(1), np.zeros(1)), c)
        self._warm = True


#: the compiled fixed-point backend (``flight_sw.backends.COMPILED["fixed"]``)
FIXED_KERNEL = FixedKernelLaw()
