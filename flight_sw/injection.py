"""The loop-measurement injection point: an additive test signal at the margins' break point δc.

The stability margins (``acldt_opt.analysis.margins``) break the loop at the law's output δc: the
plant's input is u, the law answers r = −L·u. The injection adds e(k) there, so the plant receives

    u(k) = lim_B( r(k) + e(k) )          (the bucket limiter still protects the actuator)

and L = −R/U at each test frequency (docs/measure.md). It is armed only by an authenticated
MEAS_COMMIT in STANDBY (:mod:`bus_defs.measure_ctrl`), for one run, and refused when the tones'
amplitudes sum to more than :data:`HEADROOM` of the table's bucket limit (the worst-case peak of
the test signal keeps half the limiter's range for the loop's own response). Disarmed, nothing of
this runs: the law's δc goes out untouched.

Signals (:class:`InjectionConfig`): ``DWELL`` — a sum of up to :data:`MAX_TONES` sines
aᵢ·sin(2π·pᵢ(k)/2³²), each phase pᵢ(k) = pᵢ(0) + k·incᵢ exact in 32-bit turns (the injected
frequency is that of the integer increment, :func:`injected_omega`); ``CHIRP`` — one sine whose
increment grows geometrically from tone 0's to tone 1's over the run (a logarithmic sweep: equal time
per octave), in integers: inc ← inc + (inc·g + 2³¹) >> 32 with g = round((ω₁/ω₀)^(1/N) − 1)·2³²),
fixed at arming. Both fade in over ``ramp_cycles`` with a raised cosine (sin²).

Arithmetic follows the law: the float64 backend computes e in float64 from the same integer
phases; the fixed-point backend computes it in integers (:class:`FixedSine`), declared formats:
phase Q0.32 (unsigned turns), sine and envelope Q1.30 (a quarter-wave table of 2¹⁰ + 1 entries,
linear interpolation, the law's rounding rule), amplitude in the law's command format (Q2.29 at
32 bits), products exact in 64 bits, one rounding to the command format per sum, then the
saturation of the word and the bucket limit — e is bit-exact on every machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from bus_defs.measure_ctrl import MAX_RUN_CYCLES

from . import law_fixed
from .law_fixed import FixedCoefficients, QFormat

__all__ = ["HEADROOM", "MAX_RUN_CYCLES", "MAX_TONES", "SIGNALS", "FixedSine", "InjectionConfig", "Injector",
           "Tone", "check", "injected_omega", "phase_increment", "phase_turns"]

#: The injection signals, in the DBC's MEAS_SIGNAL order.
SIGNALS: Final = ("OFF", "DWELL", "CHIRP")
#: Tones of one dwell (MEAS_TONE.TONE_INDEX has 5 bits).
MAX_TONES: Final = 32
#: The tones' amplitudes may sum to at most this fraction of the bucket limit.
HEADROOM: Final = 0.5
#: The longest fade-in (MEAS_COMMIT.RAMP has 8 bits).
MAX_RAMP_CYCLES: Final = 255

TURN_BITS: Final = 32
_TURN: Final = 1 << TURN_BITS
SINE_FRAC: Final = 30   # sine and envelope: Q1.30
_TABLE_BITS: Final = 10  # quarter-wave entries
_FRAC_BITS: Final = TURN_BITS - 2 - _TABLE_BITS  # interpolation bits below the table index
#: sin(π/2 · i/2¹⁰) in Q1.30, i = 0 … 2¹⁰ (+ one repeat, so that index + 1 always exists)
_QUARTER: Final = np.concatenate([np.floor(np.sin(np.arange((1 << _TABLE_BITS) + 1) * (math.pi / 2)
                                                  / (1 << _TABLE_BITS))
                                           * (1 << SINE_FRAC) + 0.5), [1 << SINE_FRAC]]).astype(np.int64)


@dataclass(frozen=True)
class Tone:
    """One tone as on the wire: frequency (rad/s), amplitude (rad), phase at cycle 0 (rad)."""

    omega: float
    amplitude: float
    phase: float = 0.0


@dataclass(frozen=True)
class InjectionConfig:
    """What a measurement commit arms: the signal, its tones, the fade-in and the run length (cycles)."""

    signal: str
    tones: tuple[Tone, ...]
    ramp_cycles: int
    run_cycles: int


def phase_increment(omega: float, T: float) -> int:
    """The 32-bit phase increment per cycle of frequency ``omega`` (rad/s): round(ωT/2π · 2³²)."""
    return int(math.floor(omega * T / (2.0 * math.pi) * _TURN + 0.5)) % _TURN


def injected_omega(omega: float, T: float) -> float:
    """The frequency the injection actually runs for a requested ``omega``: its increment's."""
    return phase_increment(omega, T) * 2.0 * math.pi / (_TURN * T)


def phase_turns(phase: float) -> int:
    """A starting phase (rad) as 32-bit turns: the wire's 2π/256 steps, exactly."""
    return (int(math.floor(phase / (2.0 * math.pi) * 256 + 0.5)) % 256) << (TURN_BITS - 8)


def chirp_growth(inc0: int, inc1: int, cycles: int) -> int:
    """The chirp's growth per cycle in Q0.32: the increment goes from ``inc0`` to ``inc1`` in ``cycles``."""
    return int(math.floor(((inc1 / inc0) ** (1.0 / cycles) - 1.0) * _TURN + 0.5))


def check(config: InjectionConfig, bucket_limit: float, T: float) -> str:
    """"OK" or the DBC's MEAS_REASON label of why ``config`` may not run with this bucket limit."""
    n = len(config.tones)
    if config.signal not in SIGNALS or not 1 <= config.run_cycles <= MAX_RUN_CYCLES \
            or not 0 <= config.ramp_cycles <= min(MAX_RAMP_CYCLES, config.run_cycles - 1):
        return "BAD_CONFIG"
    if config.signal == "OFF":
        return "OK" if n == 0 else "BAD_CONFIG"
    if (config.signal == "DWELL" and not 1 <= n <= MAX_TONES) or (config.signal == "CHIRP" and n != 2):
        return "BAD_CONFIG"
    nyquist = math.pi / T
    if any(not 0.0 < t.omega < nyquist or phase_increment(t.omega, T) == 0 for t in config.tones):
        return "BAD_FREQUENCY"
    amplitudes = [t.amplitude for t in config.tones]
    if config.signal == "CHIRP" and amplitudes[1] != 0.0:
        return "BAD_CONFIG"  # a chirp's amplitude is tone 0's
    if any(not (a >= 0.0) for a in amplitudes) or sum(amplitudes) > HEADROOM * bucket_limit:
        return "OVER_HEADROOM"
    return "OK"


class FixedSine:
    """sin(2π·p/2³²) of 32-bit phases in Q1.30, in integers: quadrant, table, interpolation."""

    @staticmethod
    def of(phase: np.ndarray) -> np.ndarray:
        p = np.asarray(phase, dtype=np.int64) & (_TURN - 1)
        quadrant = p >> (TURN_BITS - 2)
        within = p & ((1 << (TURN_BITS - 2)) - 1)
        within = np.where(quadrant & 1, (1 << (TURN_BITS - 2)) - within, within)  # mirror in 2nd and 4th
        idx = within >> _FRAC_BITS
        frac = within & ((1 << _FRAC_BITS) - 1)
        lo = _QUARTER[idx]
        value = lo + law_fixed._round_shift((_QUARTER[idx + 1] - lo) * frac, _FRAC_BITS)
        return np.where(quadrant >= 2, -value, value)


class Injector:
    """The armed injection of one run, for the law backend of ``coeffs``: :meth:`step` gives the
    plant's input u and the injected e of the next cycle from the law's δc (floats; exact binary
    fractions of the command format for the fixed-point law)."""

    def __init__(self, config: InjectionConfig, T: float, coeffs: Any) -> None:
        self.config = config
        self.k = 0
        # the compiled law's coefficients (flight_sw.kernel.FixedKernelCoefficients) wrap the reference's
        coeffs = getattr(coeffs, "coeffs", coeffs)
        self._fixed = isinstance(coeffs, FixedCoefficients)
        self._inc = np.array([phase_increment(t.omega, T) for t in config.tones], dtype=np.int64)
        self._phase = np.array([phase_turns(t.phase) for t in config.tones], dtype=np.int64)
        if self._fixed:
            q: QFormat = coeffs.q["command"]
            self._q = q
            self._amp = law_fixed.quantise(np.array([t.amplitude for t in config.tones]), q)[0]
            self._limit = int(coeffs.bucket_limit[0])
        else:
            self._amp_f = np.array([t.amplitude for t in config.tones])
            self._limit_f = float(coeffs.bucket_limit[0])
        if config.signal == "CHIRP":  # one sine: tone 0's amplitude, the increment swept to tone 1's
            self._sweep_inc, inc1 = int(self._inc[0]), int(self._inc[1])
            self._growth = chirp_growth(self._sweep_inc, inc1, config.run_cycles)
            self._inc, self._phase = self._inc[:1], self._phase[:1]
            if self._fixed:
                self._amp = self._amp[:1]
            else:
                self._amp_f = self._amp_f[:1]

    def _phases(self) -> np.ndarray:
        """The tones' phases of cycle k (and the chirp's increment advanced to the next cycle)."""
        if self.config.signal != "CHIRP":
            return (self._phase + self.k * self._inc) & (_TURN - 1)
        p = self._phase.copy()
        self._phase = (self._phase + self._sweep_inc) & (_TURN - 1)
        self._sweep_inc += (self._sweep_inc * self._growth + (1 << (TURN_BITS - 1))) >> TURN_BITS
        return p

    def _envelope_turns(self) -> int | None:
        """The fade-in's phase in turns (sin² of it is the envelope), None once faded in."""
        ramp = self.config.ramp_cycles
        return None if self.k >= ramp else (self.k << (TURN_BITS - 2)) // ramp

    def step(self, delta_c: float) -> tuple[float, float, bool]:
        """(u, e, limited) of the next cycle: u = lim_B(δc + e); ``limited`` when the limiter clipped."""
        phases = self._phases()
        env = self._envelope_turns()
        self.k += 1
        if self._fixed:
            return self._step_fixed(delta_c, phases, env)
        e = float(np.sum(self._amp_f * np.sin(phases * (2.0 * math.pi / _TURN))))
        if env is not None:
            e *= math.sin(env * (2.0 * math.pi / _TURN)) ** 2
        total = delta_c + e
        u = min(max(total, -self._limit_f), self._limit_f)
        return u, e, u != total

    def _step_fixed(self, delta_c: float, phases: np.ndarray, env: int | None) -> tuple[float, float, bool]:
        q = self._q
        acc = int(np.sum(self._amp * FixedSine.of(phases)))  # exact: |a| < 2^28, |sin| ≤ 2^30, ≤ 32 terms
        e = int(law_fixed._round_shift(np.int64(acc), SINE_FRAC))
        if env is not None:
            s = int(FixedSine.of(np.array([env]))[0])
            e = int(law_fixed._round_shift(np.int64(e * int(law_fixed._round_shift(np.int64(s * s), SINE_FRAC))),
                                           SINE_FRAC))
        e = min(max(e, q.raw_min), q.raw_max)
        dc = int(round(delta_c * (1 << q.frac_bits)))  # the law's δc is a command-format value, exactly
        total = min(max(dc + e, q.raw_min), q.raw_max)
        u = min(max(total, -self._limit), self._limit)
        return u * q.lsb, e * q.lsb, u != dc + e
