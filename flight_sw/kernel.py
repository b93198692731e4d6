"""Compiled (numba) steps of the control law (no fast-math), compiled from the one definition of its
arithmetic, :mod:`flight_sw.law_cycle` — the same Python functions the numpy references run on arrays:

* :func:`law_step` — the float64 law, ``law_cycle.float_cycle`` (what :func:`flight_sw.law.step` runs)
  on the scalars of one parameter set;
* :func:`fixed_law_step` — the fixed-point law, ``law_cycle.fixed_cycle`` (what
  :func:`flight_sw.law_fixed.step` runs) on the raw words of one parameter set (int64 words holding the
  int32 values, products and sums in int64 as the reference's 64-bit accumulator, the one rounding
  rule, saturation counted, never wrapped), equal to it bit for bit.

How: every function of ``law_cycle`` is registered with ``numba.extending.register_jitable`` (numba
compiles the Python function itself when jit code calls it; the cycles themselves with
``inline="always"``, compiled into their caller: see below), and its three helpers that must differ
on scalars (``clip``, ``select``, ``quantise_word``) get their scalar implementations here with
``numba.extending.overload``. The filter design of :func:`pack_tables` is ``law.design_filters``,
compiled the same way.

:func:`pack_law` turns :class:`flight_sw.law.LawCoefficients` (a batch of B tables) into plain
arrays; :func:`law_step` runs one cycle for batch member ``b`` on a flat state vector (layout below)
and returns ``(δc, e, θ_LR, ω_FB, filter output)``. The fixed-point step follows the same pattern:
:func:`pack_fixed` (or :func:`pack_fixed_tables`, without the per-table Python design) packs
:class:`flight_sw.law_fixed.FixedCoefficients` into :class:`FixedPack`, and :data:`FIXED_KERNEL`
runs it behind the backend protocol of :mod:`flight_sw.backends` (what the flight-software process
steps; see "the fixed-point law step" below for its state layout).

The state vectors' layouts are ``law_cycle``'s (``S_*``, ``SF_*``).
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.extending import overload, register_jitable

from . import law, law_cycle, law_fixed
from .law import LawCoefficients, LawInputs, LawOutputs
from .law_cycle import (  # noqa: F401 (the layouts, re-exported: the compiled transient indexes with them)
    F_BUCKET,
    F_C_D,
    F_C_V,
    F_INV_T,
    F_K_F,
    F_KD_LR,
    F_KFB,
    F_KV_LR,
    F_MAG,
    F_THETA_C,
    L_BUCKET,
    L_C_D,
    L_C_V,
    L_K_F,
    L_KD_LR,
    L_KFB,
    L_KV_LR,
    L_MAG,
    L_T,
    L_THETA_C,
    N_F,
    N_L,
    N_SAT,
    NOTCH_SOS,
    Q_ANGLE,
    Q_BIQUAD,
    Q_C_D,
    Q_C_V,
    Q_COMMAND,
    Q_DELTA,
    Q_DV,
    Q_INV_T,
    Q_K_F,
    Q_KD_LR,
    Q_KFB,
    Q_KV_LR,
    Q_RATE,
    S_BEND,
    S_EST_HIGH,
    S_EST_LOW,
    S_LR,
    S_RATE_ACC,
    S_THETA_PREV,
    SF_BEND,
    SF_EST_HIGH,
    SF_EST_LOW,
    SF_LR,
    SF_RATE_ACC,
    SF_SAT,
    SF_THETA_PREV,
    fixed_state_size,
    law_state_size,
)

# numba stamps a function's on-disk cache with its own file, and the compiled transient
# (acldt_opt/analysis/kernel_transient.py) stamps its loops with this file's content: both must change
# when the arithmetic they compile in does. So this file records law_cycle.py's hash and refuses to
# import with another one (edit the hash with the arithmetic: that recompiles every user).
LAW_CYCLE_SHA256 = "90d573df9880261be299e496c99fd7ea439ef4ad74654876f72e937a2c6b1f0d"
_got = hashlib.sha256(open(law_cycle.__file__, "rb").read()).hexdigest()
if _got != LAW_CYCLE_SHA256:  # pragma: no cover - a guard for the next edit
    raise ImportError(f"flight_sw/law_cycle.py changed: set LAW_CYCLE_SHA256 = {_got!r} in flight_sw/kernel.py "
                      "(so that every cached kernel recompiles with the new arithmetic)")

# -------------------------------------------------------------------- the one arithmetic, compiled
# The three cycles compile INTO the function that calls them (numba-IR inlining, ``inline="always"``),
# as the pre-law_cycle kernels had their arithmetic written in ``law_step``/``fixed_law_step``: called as
# a separate function (LLVM declines to inline one of their size), a cycle takes every array view it is
# given by reference count — atomic NRT_incref/decref pairs on both sides of the call, which numba's
# pruning cannot remove — and that made the float64 step 1.6x the inline code's time (112 against
# 68 ns, this host) and the fixed one, two calls deep, 1.9x. The small helpers stay separate functions:
# LLVM inlines them and their reference counts are pruned (inlining them at the IR level too only
# multiplies the compile time: ~10x for the fixed step). tests/test_kernel.py holds it (no call into
# law_cycle is left).
_INLINED = (law_cycle.float_cycle, law_cycle.fixed_cycle, law_cycle.fixed_values)
for _fn in (law_cycle.biquad, law_cycle.round_shift, law_cycle.saturate, law_cycle.mul, law_cycle.quantise_input,
            law_cycle.biquad_df1, law_cycle._to_z1, law_cycle._to_z2, law_cycle.bilinear_1, law_cycle.bilinear_2,
            law_cycle.lowpass, law_cycle.bending_lead, law_cycle.bending_first, law_cycle.design_filters):
    register_jitable(_fn)
for _fn in _INLINED:
    register_jitable(inline="always")(_fn)


@overload(law_cycle.clip)
def _clip_scalar(x, lo, hi):
    def clip(x, lo, hi):
        if x < lo:
            return lo
        if x > hi:
            return hi
        return x
    return clip


@overload(law_cycle.select)
def _select_scalar(cond, a, b):
    def select(cond, a, b):
        if cond:
            return a
        return b
    return select


@overload(law_cycle.quantise_word)
def _quantise_word_scalar(x, scale, lo, hi):
    def quantise_word(x, scale, lo, hi):
        scaled = np.floor(x * scale + 0.5)
        if scaled <= hi and scaled >= lo:
            return np.int64(scaled), False
        if scaled > hi:
            return hi, True
        if scaled < lo:
            return lo, True
        return np.int64(0), True  # NaN
    return quantise_word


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
    scal = np.column_stack(np.broadcast_arrays(*law.columns(c))).astype(float)
    return LawPack(scal=scal, lr=np.ascontiguousarray(c.lr_sos[:, 0, :]),
                   est=np.ascontiguousarray(c.est_sos[:, 0, :]), bend=np.ascontiguousarray(c.bend_sos))


def initial_state(pack: LawPack) -> np.ndarray:
    """(B, state size) zeros: every filter at rest, previous θ_m = 0 (as ``law.initial_state``)."""
    return np.zeros((pack.batch, law_state_size(pack.nsec)))


@njit(cache=True)
def law_step(scal, lr, est, bend, b, s, theta_m, dv, dm):
    """One control cycle of member ``b`` on state ``s`` (updated in place).

    Returns (δc, e, θ_LR, ω_FB, bending-filter output)."""
    dc, e, theta_lr, omega_fb, y, _x = law_cycle.float_cycle(scal[b], lr[b], est[b], bend[b], s, theta_m, dv, dm)
    return dc, e, theta_lr, omega_fb, y


# ------------------------------------------------------------------- fast packing of many tables
#
# ``law.design`` runs ``law.design_filters`` on numpy arrays (a batch at once); ``pack_tables`` runs the
# same function compiled, one table at a time, with no numpy call per table (a single table's design in
# numpy costs about what a compiled transient does). The result equals ``pack_law(law.design(...))``
# bit for bit (tests/test_kernel.py).


@njit(cache=True)
def _row(out, sec):
    for j in range(5):
        out[j] = sec[j]


@njit(cache=True, error_model="numpy")
def _design(vals, order, T, scal, lr, est, bend):
    for k in range(vals.shape[0]):
        v = vals[k]
        for c in range(9):
            scal[k, c] = v[c]
        scal[k, L_T] = T
        low_lr, low_est, first = law_cycle.design_filters(v, order, T)
        _row(lr[k], low_lr)
        _row(est[k], low_est)
        _row(bend[k, 0], first)
        if order != 1:
            _row(bend[k, 1], NOTCH_SOS)


def pack_tables(tables, T: float) -> LawPack:
    """``pack_law(law.design(tables, T))``, bit for bit, without the per-table Python filter design."""

    if not tables:
        raise ValueError("pack_tables() needs at least one parameter table")
    tables, order = law.batch(tables)
    vals = law.table_values(tables)
    B = len(tables)
    nsec = 1 if order == 1 else 2
    scal = np.empty((B, N_L))
    lr = np.empty((B, 5))
    est = np.empty((B, 5))
    bend = np.empty((B, nsec, 5))
    _design(vals, order, float(T), scal, lr, est, bend)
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
# ``law_cycle.fixed_cycle`` on the raw words of one member (its layout: ``law_cycle.SF_*``); the formats
# arrive as arrays built at run time (``FixedPack.fmt``, ``.fsc``, rows in ``law_cycle.Q_*`` order, which
# law_fixed checks against its QUANTITIES at import).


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
    scal = np.column_stack(law_fixed.columns(c)).astype(np.int64)
    fmt, fsc = law_fixed.format_arrays(c.q)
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


@njit(cache=True)
def fixed_law_step(scal, lr, est, bend, fmt, fsc, b, s, theta_m, dv_n, delta_m):
    """One fixed-point cycle of member ``b`` on the raw state ``s`` (updated in place, counters
    included); the inputs are floats, quantised on entry.

    Returns the raw words (δc, e, θ_LR, ω_FB, bending-filter output, x = e − θ_LR)."""
    return law_cycle.fixed_cycle(scal[b], lr[b], est[b], bend[b], fmt, fsc, s, theta_m, dv_n, delta_m)


@njit(cache=True)
def fixed_law_values(scal, lr, est, bend, fmt, fsc, b, s, theta_m, dv_n, delta_m):
    """:func:`fixed_law_step` with its words' values, as ``law_fixed.step`` outputs them: (δc, e, θ_LR,
    ω_FB, filter output) as floats (word · 2^-F) and the magnitude and bucket limiter flags
    (|x| > limit, |y| > limit)."""
    return law_cycle.fixed_values(scal[b], lr[b], est[b], bend[b], fmt, fsc, s, theta_m, dv_n, delta_m)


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
        return law_fixed.state_of(self.words.copy())

    @classmethod
    def from_state(cls, st: law_fixed.FixedState) -> FixedWords:
        """The words of a reference state."""
        return cls(law_fixed.state_words(st))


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
