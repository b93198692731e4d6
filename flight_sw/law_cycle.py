"""The control law's arithmetic, written once: the float64 law, the fixed-point law and the design of
their filters, as plain Python functions that run on numpy arrays and compile with numba unchanged.

Every function here takes either scalars (one parameter set; what :mod:`flight_sw.kernel` compiles with
``numba.njit`` — the same function objects) or arrays whose leading axis is the quantity and whose
trailing axis is the batch (what the numpy references :mod:`flight_sw.law` and
:mod:`flight_sw.law_fixed` pass; the batch is broadcasting). They use only arithmetic, indexing,
``abs``, ``range``, and four helpers that must differ between the two (:func:`clip`, :func:`select`,
:func:`quantise_word` and nothing else): the implementations below are the numpy ones; the scalar
ones are registered with ``numba.extending.overload`` in :mod:`flight_sw.kernel`, so numba uses them
whenever it compiles a call to the helper (the documented way to give a pure-Python function a
compiled implementation). Everything else — the order of every operation, the rounding rule, the
saturation counting — is one text, so the references and the kernels agree bit for bit by
construction.

Shapes (one member / a batch of B):

* ``sc``: the scalar coefficients, indexed by the ``L_*`` (float) or ``F_*`` (fixed) columns — a row of
  ``LawPack.scal`` / ``FixedPack.scal``, or a sequence of (B,) arrays (:func:`flight_sw.law.columns`);
* a biquad ``c``: indexed 0..4 (b0, b1, b2, a1, a2) — a (5,) row, or (5, B);
* ``bend``: the bending cascade, ``bend[i]`` a biquad, ``bend.shape[0]`` sections;
* ``s``: the state vector (layouts below), updated in place — (n,) or (n, B) (a transposed (B, n));
* ``fmt`` / ``fsc``: the fixed-point formats (``FixedPack.fmt`` / ``.fsc``; rows in ``Q_*`` order).

numba compiles module constants into the cached code, and it stamps a function's cache with its own
file: :mod:`flight_sw.kernel` stamps the functions it compiles from this file with both files' hash and
refuses to import when this file's hash is not the one it records (the compiled transient inlines
them under the kernel file's stamp; docs/kernel.md, "The numba cache").
"""

from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------------------ the float64 law
# Columns of the scalar coefficients (``LawPack.scal``, ``law.columns``).
L_THETA_C, L_K_F, L_KFB, L_KV_LR, L_KD_LR, L_C_V, L_C_D, L_MAG, L_BUCKET, L_T = range(10)
N_L = 10

# State vector (float64, length ``law_state_size(nsec)``):
#     0 θ_m of the previous cycle   1 accumulated θ̇_high
#     2,3 load-relief low-pass      4,5 estimator low-pass of θ̇_low   6,7 estimator low-pass of θ̇_high
#     8.. bending-filter sections, two states each (transposed direct form II)
S_THETA_PREV, S_RATE_ACC, S_LR, S_EST_LOW, S_EST_HIGH, S_BEND = 0, 1, 2, 4, 6, 8


def law_state_size(nsec: int) -> int:
    return S_BEND + 2 * nsec


# ------------------------------------------------------------------------------ the fixed-point law
# Columns of the scalar coefficients (raw words; ``FixedPack.scal``, ``law_fixed.columns``).
F_THETA_C, F_K_F, F_KFB, F_KV_LR, F_KD_LR, F_C_V, F_C_D, F_INV_T, F_MAG, F_BUCKET = range(10)
N_F = 10

# State vector (int64 raw words, length ``fixed_state_size(nsec)``):
#     0 θ_m of the previous cycle (angle)        1 the rate accumulator θ̇_high (rate)
#     2..5 load-relief low-pass (x⁻¹, x⁻², y⁻¹, y⁻²)   6..9 estimator low-pass of θ̇_low
#     10..13 estimator low-pass of θ̇_high        14..27 saturation counters (SATURATION_SIGNALS order)
#     28.. bending-filter sections, four words each (x⁻¹, x⁻², y⁻¹, y⁻²)
SF_THETA_PREV, SF_RATE_ACC, SF_LR, SF_EST_LOW, SF_EST_HIGH, SF_SAT, SF_BEND = 0, 1, 2, 6, 10, 14, 28

# Rows of the formats (``fmt``: frac bits, raw min, raw max; ``fsc``: 2^F, 2^-F), in the order of
# ``law_fixed.QUANTITIES`` (law_fixed checks it against QUANTITY_ORDER at import).
Q_ANGLE, Q_RATE, Q_COMMAND, Q_DV, Q_DELTA, Q_BIQUAD, Q_K_F, Q_KFB, Q_KV_LR, Q_KD_LR, Q_C_V, Q_C_D, Q_INV_T = range(13)
QUANTITY_ORDER = ("angle", "rate", "command", "dv", "delta", "biquad", "k_f", "kfb", "kv_lr", "kd_lr", "c_v",
                  "c_d", "inv_t")

#: Saturation counters, one per signal that can clamp (offsets from SF_SAT).
SATURATION_SIGNALS = ("theta_m", "dv_n", "delta_m", "error", "lr_in", "theta_lr", "x", "rate_low", "rate_acc",
                      "acc_low", "omega_fb", "u", "bend", "delta_c")
X_THETA_M, X_DV_N, X_DELTA_M, X_ERROR, X_LR_IN, X_THETA_LR, X_X, X_RATE_LOW, X_RATE_ACC, X_ACC_LOW, \
    X_OMEGA_FB, X_U, X_BEND, X_DELTA_C = range(14)
N_SAT = SF_BEND - SF_SAT


def fixed_state_size(nsec: int) -> int:
    return SF_BEND + 4 * nsec


# ------------------------------------------------------------------ the helpers with two implementations
# The numpy implementations (the scalar ones: flight_sw.kernel, numba.extending.overload).


def clip(x, lo, hi):
    """x limited to [lo, hi] (NaN stays NaN)."""
    return np.clip(x, lo, hi)


def select(cond, a, b):
    """``a`` where ``cond``, else ``b``."""
    return np.where(cond, a, b)


def quantise_word(x, scale, lo, hi):
    """(raw, over): floor(x·scale + 0.5) as int64, clamped to [lo, hi] (±inf to the ends, NaN to 0),
    and whether it had to be (NaN counts)."""
    x = np.asarray(x, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        scaled = np.floor(x * scale + 0.5)
    over = ~((scaled <= hi) & (scaled >= lo))  # NaN compares False: counted
    raw = np.clip(np.nan_to_num(scaled, nan=0.0, posinf=hi, neginf=lo), lo, hi)
    return raw.astype(np.int64), over


# ------------------------------------------------------------------------------ one float64 cycle


def biquad(c, s, i, u):
    """One section in transposed direct form II, states s[i], s[i + 1]."""
    y = c[0] * u + s[i]
    s[i] = c[1] * u - c[3] * y + s[i + 1]
    s[i + 1] = c[2] * u - c[4] * y
    return y


def float_cycle(sc, lr, est, bend, s, theta_m, dv, dm):
    """One cycle of the float64 law (spec §2) on the state ``s`` (updated in place).

    Returns (δc, e, θ_LR, ω_FB, bending-filter output y, x = e − θ_LR)."""
    e = sc[L_THETA_C] - theta_m
    theta_lr = biquad(lr, s, S_LR, sc[L_KV_LR] * dv + sc[L_KD_LR] * dm)
    x = e - theta_lr
    mag = sc[L_MAG]
    x_lim = clip(x, -mag, mag)
    rate_low = biquad(est, s, S_EST_LOW, (theta_m - s[S_THETA_PREV]) / sc[L_T])
    acc = s[S_RATE_ACC] + (sc[L_C_V] * dv + sc[L_C_D] * dm)
    acc_low = biquad(est, s, S_EST_HIGH, acc)
    omega_fb = sc[L_KFB] * (rate_low + (acc - acc_low))
    y = sc[L_K_F] * (x_lim - omega_fb)
    for i in range(bend.shape[0]):
        y = biquad(bend[i], s, S_BEND + 2 * i, y)
    bucket = sc[L_BUCKET]
    dc = clip(y, -bucket, bucket)
    s[S_THETA_PREV] = theta_m
    s[S_RATE_ACC] = acc
    return dc, e, theta_lr, omega_fb, y, x


# ------------------------------------------------------------------------------ one fixed-point cycle
# Every product exact in int64 and brought to its format by the one rounding rule (nearest, ties toward
# +inf: (acc + 2^(s-1)) >> s, arithmetic), every result clamped to its word and each clamp counted in
# the state; the filters in direct form I, one rounding per section.


def round_shift(acc, shift):
    """acc · 2^-shift, nearest, ties toward +inf (exact for shift <= 0)."""
    if shift <= 0:
        return acc << -shift
    return (acc + (1 << (shift - 1))) >> shift


def saturate(raw, fmt, q, s, counter):
    """``raw`` clamped to format q's word, the clamp counted in s[SF_SAT + counter]."""
    lo = fmt[q, 1]
    hi = fmt[q, 2]
    s[SF_SAT + counter] += (raw > hi) | (raw < lo)
    return clip(raw, lo, hi)


def mul(a, fa, b, fb, fmt, q, s, counter):
    """a·b (fractional bits fa, fb) exactly, one rounding into format q, then saturation."""
    return saturate(round_shift(a * b, fa + fb - fmt[q, 0]), fmt, q, s, counter)


def quantise_input(x, fmt, fsc, q, s, counter):
    """An input in format q (nearest, ties toward +inf, clamped; the clamp counted)."""
    raw, over = quantise_word(x, fsc[q, 0], fmt[q, 1], fmt[q, 2])
    s[SF_SAT + counter] += over
    return raw


def biquad_df1(c, s, i, x, fmt, q, counter):
    """One section in direct form I, history s[i..i+3] = (x⁻¹, x⁻², y⁻¹, y⁻²) in format q."""
    acc = c[0] * x + c[1] * s[i] + c[2] * s[i + 1] - c[3] * s[i + 2] - c[4] * s[i + 3]
    y = saturate(round_shift(acc, fmt[Q_BIQUAD, 0]), fmt, q, s, counter)
    s[i + 3] = s[i + 2]  # oldest first: on arrays s[i] is a view of the state
    s[i + 2] = y
    s[i + 1] = s[i]
    s[i] = x
    return y


def fixed_cycle(sc, lr, est, bend, fmt, fsc, s, theta_m, dv_n, delta_m):
    """One fixed-point cycle on the raw state ``s`` (updated in place, counters included); the inputs
    are floats, quantised on entry.

    Returns the raw words (δc, e, θ_LR, ω_FB, bending-filter output y, x = e − θ_LR)."""
    th = quantise_input(theta_m, fmt, fsc, Q_ANGLE, s, X_THETA_M)
    dv = quantise_input(dv_n, fmt, fsc, Q_DV, s, X_DV_N)
    dm = quantise_input(delta_m, fmt, fsc, Q_DELTA, s, X_DELTA_M)
    fa, fr, fdv, fdm = fmt[Q_ANGLE, 0], fmt[Q_RATE, 0], fmt[Q_DV, 0], fmt[Q_DELTA, 0]

    e = saturate(sc[F_THETA_C] - th, fmt, Q_ANGLE, s, X_ERROR)
    lr_in = saturate(mul(sc[F_KV_LR], fmt[Q_KV_LR, 0], dv, fdv, fmt, Q_ANGLE, s, X_LR_IN)
                     + mul(sc[F_KD_LR], fmt[Q_KD_LR, 0], dm, fdm, fmt, Q_ANGLE, s, X_LR_IN),
                     fmt, Q_ANGLE, s, X_LR_IN)
    theta_lr = biquad_df1(lr, s, SF_LR, lr_in, fmt, Q_ANGLE, X_THETA_LR)
    x = saturate(e - theta_lr, fmt, Q_ANGLE, s, X_X)
    mag = sc[F_MAG]
    x_lim = clip(x, -mag, mag)

    d_theta = saturate(th - s[SF_THETA_PREV], fmt, Q_ANGLE, s, X_RATE_LOW)
    rate_in = mul(d_theta, fa, sc[F_INV_T], fmt[Q_INV_T, 0], fmt, Q_RATE, s, X_RATE_LOW)
    rate_low = biquad_df1(est, s, SF_EST_LOW, rate_in, fmt, Q_RATE, X_RATE_LOW)
    incr = saturate(mul(sc[F_C_V], fmt[Q_C_V, 0], dv, fdv, fmt, Q_RATE, s, X_RATE_ACC)
                    + mul(sc[F_C_D], fmt[Q_C_D, 0], dm, fdm, fmt, Q_RATE, s, X_RATE_ACC),
                    fmt, Q_RATE, s, X_RATE_ACC)
    acc = saturate(s[SF_RATE_ACC] + incr, fmt, Q_RATE, s, X_RATE_ACC)
    acc_low = biquad_df1(est, s, SF_EST_HIGH, acc, fmt, Q_RATE, X_ACC_LOW)
    omega_hat = saturate(rate_low + saturate(acc - acc_low, fmt, Q_RATE, s, X_ACC_LOW),
                         fmt, Q_RATE, s, X_OMEGA_FB)
    omega_fb = mul(sc[F_KFB], fmt[Q_KFB, 0], omega_hat, fr, fmt, Q_ANGLE, s, X_OMEGA_FB)

    err = saturate(x_lim - omega_fb, fmt, Q_ANGLE, s, X_U)
    y = mul(sc[F_K_F], fmt[Q_K_F, 0], err, fa, fmt, Q_COMMAND, s, X_U)
    for i in range(bend.shape[0]):
        y = biquad_df1(bend[i], s, SF_BEND + 4 * i, y, fmt, Q_COMMAND, X_BEND)
    bucket = sc[F_BUCKET]
    dc = clip(y, -bucket, bucket)
    s[SF_THETA_PREV] = th
    s[SF_RATE_ACC] = acc
    return dc, e, theta_lr, omega_fb, y, x


def fixed_values(sc, lr, est, bend, fmt, fsc, s, theta_m, dv_n, delta_m):
    """:func:`fixed_cycle` with its words' values, as the law outputs them: (δc, e, θ_LR, ω_FB, filter
    output) as floats (word · 2^-F) and the magnitude and bucket limiter flags (|x| > limit,
    |y| > limit)."""
    dc, e, theta_lr, omega_fb, y, x = fixed_cycle(sc, lr, est, bend, fmt, fsc, s, theta_m, dv_n, delta_m)
    la = fsc[Q_ANGLE, 1]
    lc = fsc[Q_COMMAND, 1]
    return (dc * lc, e * la, theta_lr * la, omega_fb * la, y * lc, abs(x) > sc[F_MAG],
            abs(y) > sc[F_BUCKET])


# ------------------------------------------------------------------------------ the filter design
# The w-plane sections mapped by w = (1 − z⁻¹)/(1 + z⁻¹): each power w^k of an order-n section becomes
# (1 − z⁻¹)^k(1 + z⁻¹)^(n−k), whose small-integer coefficients are written out; the sums start from 0.0
# and run highest power first, the operations ``filters.bilinear_w`` has always done (bit for bit).

# The fixed notch at the second bending mode (spec §2; study's values).
NOTCH_ZETA_NUM = 0.11168
NOTCH_WN_NUM = 0.70088
NOTCH_ZETA_DEN = 0.22042
NOTCH_WN_DEN = 0.70530
NOTCH_NUM_W = (1.0, 2 * NOTCH_ZETA_NUM * NOTCH_WN_NUM, NOTCH_WN_NUM ** 2)
NOTCH_DEN_W = (1.0, 2 * NOTCH_ZETA_DEN * NOTCH_WN_DEN, NOTCH_WN_DEN ** 2)
NOTCH_DC = NOTCH_NUM_W[2] * (1.0 / NOTCH_DEN_W[2])  # D(0) of the notch, as a real number


def _to_z1(p0, p1):
    return (0.0 + p0 * 1.0) + p1 * 1.0, (0.0 + p0 * -1.0) + p1 * 1.0


def _to_z2(p0, p1, p2):
    return (((0.0 + p0 * 1.0) + p1 * 1.0) + p2 * 1.0,
            ((0.0 + p0 * -2.0) + p1 * 0.0) + p2 * 2.0,
            ((0.0 + p0 * 1.0) + p1 * -1.0) + p2 * 1.0)


def bilinear_1(n0, n1, d0, d1):
    """The biquad (b0, b1, b2, a1, a2) of the first-order section (n0·w + n1)/(d0·w + d1)."""
    b0, b1 = _to_z1(n0, n1)
    a0, a1 = _to_z1(d0, d1)
    return b0 / a0, b1 / a0, 0.0, a1 / a0, 0.0


def bilinear_2(n0, n1, n2, d0, d1, d2):
    """The biquad of the second-order section (n0·w² + n1·w + n2)/(d0·w² + d1·w + d2)."""
    b0, b1, b2 = _to_z2(n0, n1, n2)
    a0, a1, a2 = _to_z2(d0, d1, d2)
    return b0 / a0, b1 / a0, b2 / a0, a1 / a0, a2 / a0


NOTCH_SOS = bilinear_2(*NOTCH_NUM_W, *NOTCH_DEN_W)


def lowpass(tau, T):
    """The biquad of the bilinear image of 1/(τs + 1): 1/((2τ/T)·w + 1)."""
    return bilinear_1(0.0, 1.0, 2.0 * tau / T, 1.0)


def bending_lead(order, zero, pole1, pole2, unit_dc):
    """The bending filter's first section in the w-plane: (n0, n1, d1, d2) of (n0·w + n1)/(w + d1)
    (order 1) or (n0·w + n1)/(w² + d1·w + d2) (order 4, followed by the notch). ``unit_dc`` (true or
    false, per member) scales it so that D(0) = 1: D(0) of the real cascade is Π num₀·(1/den₀), what
    numpy's complex polyval and division give at w = 0."""
    if order == 1:
        d1 = pole1
        d2 = 0.0 * pole1
        last = pole1
    else:
        d1 = pole1 + pole2
        d2 = pole1 * pole2
        last = d2
    dc = zero * (1.0 / last)
    if order != 1:
        dc = dc * NOTCH_DC
    dc = select(unit_dc, dc, 1.0)  # x / 1.0 is x: the unscaled section unchanged
    return 1.0 / dc, zero / dc, d1, d2


def bending_first(order, zero, pole1, pole2, unit_dc):
    """The biquad of the bending filter's first section (the second of order 4 is :data:`NOTCH_SOS`)."""
    n0, n1, d1, d2 = bending_lead(order, zero, pole1, pole2, unit_dc)
    if order == 1:
        return bilinear_1(n0, n1, 1.0, d1)
    return bilinear_2(0.0, n0, n1, 1.0, d1, d2)


#: The table values a design reads, in this order (``law.table_values``): the first nine are the float
#: law's scalar coefficients (the ``L_*`` columns), then the filters' parameters (``D_*``).
TABLE_COLUMNS = ("theta_c", "k_f", "kfb", "kv_lr", "kd_lr", "c_v", "c_d", "mag_limit", "bucket_limit",
                 "tau_lr", "tau_est", "zero", "pole1", "pole2", "filter_unit_dc")
D_TAU_LR, D_TAU_EST, D_ZERO, D_POLE1, D_POLE2, D_UNIT_DC = range(9, 15)


def design_filters(v, order, T):
    """The biquads (load-relief low-pass, estimator low-pass, bending filter's first section) of the
    table values ``v`` (indexed by the ``D_*`` columns: one table's row, or the (15, B) transpose of a
    batch's). The one design: ``law.design`` runs it on a batch, ``kernel.pack_tables`` compiled."""
    return (lowpass(v[D_TAU_LR], T), lowpass(v[D_TAU_EST], T),
            bending_first(order, v[D_ZERO], v[D_POLE1], v[D_POLE2], v[D_UNIT_DC] != 0.0))
