"""The control law in fixed-point arithmetic: the flight computer's backend (``fixed``).

The same law as :mod:`flight_sw.law` (spec §2, the same blocks in the same order), computed the way a
fixed-point flight computer computes it:

* **Storage** is a signed word of ``word_bits`` bits (int32 by default) for every state, signal and
  coefficient, each in a declared Q format (:data:`QUANTITIES`): a quantity of range ±2^I holds
  F = W − 1 − I fractional bits (coefficients also leave ``guard`` bits, below).
* **Products** are formed exactly in a 64-bit accumulator (a flight computer's multiply–accumulate
  unit) and brought back to the target format once, after the sum. Coefficients give up
  ``guard = max(0, 2W + 1 − 63)`` fractional bits so that a sum of five full-scale products (a biquad)
  cannot overflow the accumulator: 2 bits at W = 32, none at W ≤ 31.
* **One rounding rule**, round to nearest with ties toward +∞: ``(acc + 2^(s−1)) >> s`` (an
  arithmetic shift). The same rule quantises inputs and coefficients.
* **Saturation, never wrap**: every result is clamped to its word and each clamp is counted per
  signal in the state (:attr:`FixedState.saturations`, in :data:`SATURATION_SIGNALS` order).
* **Filters** run in direct form I: the past inputs and outputs are stored in the signal's format,
  the accumulator is rounded once per sample (no rounding of internal states).

Coefficients come from :func:`flight_sw.law.design` (the exact w→z map) and are quantised here;
:func:`effective_coefficients` returns the quantised values as a float64
:class:`~flight_sw.law.LawCoefficients`, which is what the frequency-domain model analyses for this
backend. The interface is the float backend's: :func:`design`, :func:`initial_state`, :func:`step`,
with :class:`~flight_sw.law.LawInputs` in (floats, quantised on entry) and
:class:`~flight_sw.law.LawOutputs` out (the fixed-point values, exactly, as floats). docs/fixed_point.md
has the Q-format table and why each range was chosen.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import law, law_cycle
from .errors import ParamError
from .law import LawInputs, LawOutputs
from .params import ParamTable

__all__ = ["DEFAULT_WORD_BITS", "FixedCoefficients", "FixedState", "LawInputs", "LawOutputs", "QFormat",
           "QUANTITIES", "SATURATION_SIGNALS", "design", "effective_coefficients", "formats", "initial_state",
           "quantise_design", "step"]

DEFAULT_WORD_BITS = 32
ACCUMULATOR_BITS = 64
MIN_WORD_BITS, MAX_WORD_BITS = 8, 32


@dataclass(frozen=True)
class Quantity:
    """A declared fixed-point quantity: its range exponent I (range ±2^I), unit and reason."""

    name: str
    kind: str  # "signal" or "coefficient"
    range_exp: int
    unit: str
    why: str


#: Every quantity of the fixed-point law. Ranges are physics (or the declared parameter ranges);
#: the word length sets the resolution.
QUANTITIES: tuple[Quantity, ...] = (
    Quantity("angle", "signal", 1, "rad",
             "θ_m, θ_c, e, θ_LR and its filter, x, ω_FB, the magnitude limit: |e| ≤ |θ_c| + |θ_m| "
             "≤ 1.5 rad (θ_m's wire range is ±1 rad)"),
    Quantity("rate", "signal", 3, "rad/s",
             "Δθ_m/T, the rate accumulator θ̇_high and the estimator filters: ±8 rad/s is 10× the "
             "largest body rate of a diverging run before |α| reaches 1 rad"),
    Quantity("command", "signal", 2, "rad",
             "u = K_F·(x − ω_FB), the bending filter and δc: |u| ≤ K_F·(mag limit + |ω_FB|); the "
             "bucket limit (≤ 0.2 rad) follows the filter"),
    Quantity("dv", "signal", 4, "ft/s", "ΔV_N input: the wire range ±16 ft/s per cycle"),
    Quantity("delta", "signal", -3, "rad", "δ_m input: the wire range ±0.125 rad"),
    Quantity("biquad", "coefficient", 3, "-",
             "biquad b0..b2, a1, a2: |a1| < 2, |a2| < 1 for a stable section; the unit-DC lead "
             "section's b0 stays below 8 for every published design"),
    Quantity("k_f", "coefficient", 4, "-", "declared range 0.05–10"),
    Quantity("kfb", "coefficient", 2, "s", "declared range 0–2"),
    Quantity("kv_lr", "coefficient", 5, "rad/(ft/s)", "declared range ±20"),
    Quantity("kd_lr", "coefficient", 6, "rad/rad", "declared range ±50"),
    Quantity("c_v", "coefficient", 1, "1/ft", "declared range ±1"),
    Quantity("c_d", "coefficient", 4, "1/s", "declared range ±10"),
    Quantity("inv_t", "coefficient", 7, "1/s", "1/T = 100 for the 10 ms cycle"),
)
_BY_NAME = {q.name: q for q in QUANTITIES}
if tuple(q.name for q in QUANTITIES) != law_cycle.QUANTITY_ORDER:  # pragma: no cover - a guard for the next edit
    raise ImportError("flight_sw.law_fixed: QUANTITIES and law_cycle.QUANTITY_ORDER (its Q_* rows) differ")

#: Saturation counters, one per signal that can clamp (the order of ``FixedState.saturations``; the
#: arithmetic's ``law_cycle.X_*``).
SATURATION_SIGNALS: tuple[str, ...] = law_cycle.SATURATION_SIGNALS


@dataclass(frozen=True)
class QFormat:
    """Q(I.F) in a signed word of ``word`` bits: value = raw · 2^−F with |value| < 2^I, so
    raw ∈ [−2^(I+F), 2^(I+F) − 1]. Signals use the whole word (I + F = W − 1); coefficients leave
    ``word − 1 − I − F`` guard bits unused at the top, which keeps the accumulator from overflowing."""

    name: str
    word: int
    frac_bits: int
    int_bits: int

    @property
    def lsb(self) -> float:
        """The value of one least significant bit."""
        return 2.0 ** -self.frac_bits

    @property
    def raw_max(self) -> int:
        """The largest raw word of the format."""
        return (1 << (self.int_bits + self.frac_bits)) - 1

    @property
    def raw_min(self) -> int:
        """The smallest raw word of the format."""
        return -(1 << (self.int_bits + self.frac_bits))

    @property
    def max(self) -> float:
        """The largest value the format holds."""
        return self.raw_max * self.lsb

    @property
    def guard(self) -> int:
        """Bits of the word above the integer bits (headroom), beside sign, integer and fraction."""
        return self.word - 1 - self.int_bits - self.frac_bits

    def label(self) -> str:
        """The format as text, e.g. ``Q3.28 (+1 guard)``."""
        return f"Q{self.int_bits}.{self.frac_bits}" + (f" (+{self.guard} guard)" if self.guard else "")


def guard_bits(word_bits: int) -> int:
    """Fractional bits coefficients give up so that five full-scale products fit the accumulator."""
    return max(0, 2 * word_bits + 1 - (ACCUMULATOR_BITS - 1))


def formats(word_bits: int = DEFAULT_WORD_BITS) -> dict[str, QFormat]:
    """Every quantity's Q format for one word length (the only free parameter)."""
    if not MIN_WORD_BITS <= word_bits <= MAX_WORD_BITS:
        raise ParamError(f"word length must be {MIN_WORD_BITS}-{MAX_WORD_BITS} bits, got {word_bits}")
    g = guard_bits(word_bits)
    return {q.name: QFormat(q.name, word_bits, word_bits - 1 - q.range_exp - (g if q.kind == "coefficient" else 0),
                            q.range_exp) for q in QUANTITIES}


# ---------------------------------------------------------------------------------- arithmetic


_round_shift = law_cycle.round_shift  # acc · 2^−shift, nearest, ties toward +∞ (exact for shift ≤ 0)


def quantise(values: np.ndarray | float, q: QFormat) -> tuple[np.ndarray, np.ndarray]:
    """(raw, saturated) of real ``values`` in format ``q``: nearest, ties toward +∞, clamped
    (±inf to the word's ends, NaN to 0; both counted as saturated)."""
    return law_cycle.quantise_word(values, 2.0 ** q.frac_bits, q.raw_min, q.raw_max)


def to_float(raw: np.ndarray, q: QFormat) -> np.ndarray:
    """The values of raw words of format ``q``."""
    return raw.astype(float) * q.lsb


def format_arrays(q: dict[str, QFormat]) -> tuple[np.ndarray, np.ndarray]:
    """``fmt`` (frac bits, raw min, raw max; int64) and ``fsc`` (2^F, 2^−F; float64) of the formats ``q``,
    one row per quantity in :data:`QUANTITIES` order (``law_cycle.Q_*``): what the arithmetic reads."""
    qs = [q[name] for name in law_cycle.QUANTITY_ORDER]
    fmt = np.array([(f.frac_bits, f.raw_min, f.raw_max) for f in qs], dtype=np.int64)
    # quantise() scales by 2.0 ** F, to_float() multiplies by q.lsb
    fsc = np.array([(2.0 ** f.frac_bits, f.lsb) for f in qs], dtype=np.float64)
    return fmt, fsc


# ---------------------------------------------------------------------------------- coefficients


class Biquads(NamedTuple):
    """Quantised biquad rows (raw, shape (B, nsec, 5): b0, b1, b2, a1, a2)."""

    raw: np.ndarray


@dataclass(frozen=True)
class FixedCoefficients:
    """The quantised coefficients of a batch of tables and the formats they were made for."""

    word_bits: int
    q: dict[str, QFormat]
    exact: law.LawCoefficients  # the float64 design they quantise
    theta_c: np.ndarray
    k_f: np.ndarray
    kfb: np.ndarray
    kv_lr: np.ndarray
    kd_lr: np.ndarray
    c_v: np.ndarray
    c_d: np.ndarray
    inv_t: np.ndarray
    mag_limit: np.ndarray
    bucket_limit: np.ndarray
    lr_sos: np.ndarray    # (B, 1, 5)
    est_sos: np.ndarray   # (B, 1, 5)
    bend_sos: np.ndarray  # (B, nsec, 5)

    @property
    def batch(self) -> int:
        """The number of parameter sets (batch members)."""
        return len(self.k_f)

    @property
    def T(self) -> float:
        """The sample period (s)."""
        return self.exact.T


def _coef(name: str, values: np.ndarray, q: QFormat) -> np.ndarray:
    raw, over = quantise(values, q)
    if np.any(over):
        worst = float(np.max(np.abs(np.asarray(values, dtype=float)[over])))
        raise ParamError(f"fixed-point law: coefficient {name} = {worst:.6g} does not fit {q.label()} "
                         f"(range ±{q.max:.6g}); the design cannot run on the {q.word}-bit flight computer")
    return raw


def design(tables: ParamTable | Sequence[ParamTable], T: float,
           word_bits: int = DEFAULT_WORD_BITS) -> FixedCoefficients:
    """Quantised coefficients for one table or a batch (raises :class:`ParamError` for a
    coefficient outside its format: a table the fixed-point flight computer cannot run)."""
    return quantise_design(law.design(tables, T), word_bits)


def quantise_design(exact: law.LawCoefficients, word_bits: int = DEFAULT_WORD_BITS) -> FixedCoefficients:
    """The quantisation step of :func:`design`: the float64 design ``exact`` in the formats of
    ``word_bits`` (also used on :func:`flight_sw.kernel.pack_tables`' bit-equal design of a batch)."""
    T = exact.T
    q = formats(word_bits)
    qb = q["biquad"]
    mag, _ = quantise(exact.mag_limit, q["angle"])
    bucket, _ = quantise(exact.bucket_limit, q["command"])
    theta_c, _ = quantise(exact.theta_c, q["angle"])
    return FixedCoefficients(
        word_bits=word_bits, q=q, exact=exact, theta_c=theta_c,
        k_f=_coef("k_f", exact.k_f, q["k_f"]), kfb=_coef("kfb", exact.kfb, q["kfb"]),
        kv_lr=_coef("kv_lr", exact.kv_lr, q["kv_lr"]), kd_lr=_coef("kd_lr", exact.kd_lr, q["kd_lr"]),
        c_v=_coef("c_v", exact.c_v, q["c_v"]), c_d=_coef("c_d", exact.c_d, q["c_d"]),
        inv_t=_coef("1/T", np.full(exact.batch, 1.0 / T), q["inv_t"]),
        mag_limit=mag, bucket_limit=bucket,
        lr_sos=_coef("of the load-relief low-pass", exact.lr_sos, qb),
        est_sos=_coef("of the estimator low-pass", exact.est_sos, qb),
        bend_sos=_coef("of the bending filter", exact.bend_sos, qb),
    )


def effective_coefficients(c: FixedCoefficients) -> law.LawCoefficients:
    """The quantised coefficients as real numbers, in the float law's structure (for analysis)."""
    q = c.q

    def f(raw: np.ndarray, name: str) -> np.ndarray:
        return to_float(raw, q[name])

    return law.LawCoefficients(
        T=c.T, theta_c=f(c.theta_c, "angle"), k_f=f(c.k_f, "k_f"), kfb=f(c.kfb, "kfb"),
        kv_lr=f(c.kv_lr, "kv_lr"), kd_lr=f(c.kd_lr, "kd_lr"), c_v=f(c.c_v, "c_v"), c_d=f(c.c_d, "c_d"),
        mag_limit=f(c.mag_limit, "angle"), bucket_limit=f(c.bucket_limit, "command"),
        lr_sos=f(c.lr_sos, "biquad"), est_sos=f(c.est_sos, "biquad"), bend_sos=f(c.bend_sos, "biquad"))


# ---------------------------------------------------------------------------------- the step


class FixedState(NamedTuple):
    """Raw state of the law for a batch (leading shape (B,)); filter histories (x⁻¹, x⁻², y⁻¹, y⁻²)."""

    theta_prev: np.ndarray  # angle
    rate_acc: np.ndarray    # rate: the accumulated high-frequency rate θ̇_high
    lr: np.ndarray          # (B, 1, 4) angle
    est_low: np.ndarray     # (B, 1, 4) rate
    est_high: np.ndarray    # (B, 1, 4) rate
    bend: np.ndarray        # (B, nsec, 4) command
    saturations: np.ndarray  # (B, len(SATURATION_SIGNALS)) clamp counts since the start of the run


def initial_state(c: FixedCoefficients) -> FixedState:
    """The zero state of every batch member (steady flight, filters at rest)."""
    b = c.batch
    z = np.zeros
    return FixedState(theta_prev=z(b, np.int64), rate_acc=z(b, np.int64), lr=z((b, 1, 4), np.int64),
                      est_low=z((b, 1, 4), np.int64), est_high=z((b, 1, 4), np.int64),
                      bend=z((b, c.bend_sos.shape[1], 4), np.int64),
                      saturations=z((b, len(SATURATION_SIGNALS)), np.int64))


def columns(c: FixedCoefficients) -> tuple:
    """The scalar coefficients (raw, (B,) each) in ``law_cycle.F_*`` order."""
    return (c.theta_c, c.k_f, c.kfb, c.kv_lr, c.kd_lr, c.c_v, c.c_d, c.inv_t, c.mag_limit, c.bucket_limit)


def state_words(st: FixedState) -> np.ndarray:
    """(B, fixed_state_size(nsec)) int64: the state in the layout of ``law_cycle`` (a new array)."""
    b = st.theta_prev.shape[0]
    return np.concatenate([st.theta_prev[:, None], st.rate_acc[:, None], st.lr.reshape(b, 4),
                           st.est_low.reshape(b, 4), st.est_high.reshape(b, 4), st.saturations,
                           st.bend.reshape(b, -1)], axis=1).astype(np.int64, copy=False)


def state_of(w: np.ndarray) -> FixedState:
    """The :class:`FixedState` of state words ``w`` (B, n) (views)."""
    b = w.shape[0]
    hist = lambda i: w[:, i:i + 4].reshape(b, 1, 4)  # noqa: E731
    return FixedState(theta_prev=w[:, law_cycle.SF_THETA_PREV], rate_acc=w[:, law_cycle.SF_RATE_ACC],
                      lr=hist(law_cycle.SF_LR), est_low=hist(law_cycle.SF_EST_LOW),
                      est_high=hist(law_cycle.SF_EST_HIGH),
                      bend=w[:, law_cycle.SF_BEND:].reshape(b, -1, 4),
                      saturations=w[:, law_cycle.SF_SAT:law_cycle.SF_SAT + law_cycle.N_SAT])


def step(state: FixedState, inp: LawInputs, c: FixedCoefficients) -> tuple[FixedState, LawOutputs]:
    """One control cycle in fixed point (pure: returns the new state and the outputs):
    ``law_cycle.fixed_values`` on the batch (coefficients and state with the batch as their trailing
    axis; the inputs broadcast to it)."""
    fmt, fsc = format_arrays(c.q)
    w = state_words(state)
    inputs = (np.broadcast_to(np.asarray(v, dtype=float), (c.batch,)) for v in inp)
    dc, e, theta_lr, omega_fb, y, mag_limited, bucket_limited = law_cycle.fixed_values(
        columns(c), c.lr_sos[:, 0].T, c.est_sos[:, 0].T, c.bend_sos.transpose(1, 2, 0), fmt, fsc, w.T, *inputs)
    return state_of(w), LawOutputs(delta_c=dc, error=e, theta_lr=theta_lr, omega_fb=omega_fb, filter_out=y,
                                   mag_limited=mag_limited, bucket_limited=bucket_limited)
