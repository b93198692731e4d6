"""What quantisation does to the law (docs/fixed_point.md): the Q-format table, the quantised filters'
response error, replaying a recorded sensor sequence through a law, the canned inputs of the
regression goldens and the word-length study behind ``acldt quantisation``.

All of it compares the fixed-point law (:mod:`flight_sw.law_fixed`) with the float64 reference
(:mod:`flight_sw.law`) on the same table. The study runs the evaluator's compiled transient
(:func:`.kernel_transient.simulate_compiled`: the numpy ``simulate`` to rounding, its law steps bit for
bit) and replays through the fixed law's compiled step (bit for bit :mod:`flight_sw.law_fixed`;
tests/test_kernel_fixed.py), so a sweep costs milliseconds per word length.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from flight_sw import law, law_fixed
from flight_sw.backends import get_compiled_backend
from flight_sw.filters import eval_z
from flight_sw.params import ParamError, ParamTable

from .cases import MARGINS
from .kernel_transient import simulate_compiled
from .margins import MarginEngine, Margins
from .transient import TransientConfig

#: the three filters of the law, by their coefficient field
FILTERS: tuple[tuple[str, str], ...] = (("bend_sos", "bending filter D"), ("est_sos", "estimator low-pass"),
                                        ("lr_sos", "load-relief low-pass"))

#: the word-length study's tolerances (docs/fixed_point.md, FXP-7)
ALPHA_TOL_REL = 0.005
GAIN_TOL_DB = 0.1
PHASE_TOL_DEG = 0.5


# ---------------------------------------------------------------------------------- Q formats


def q_format_rows(word_bits: int = law_fixed.DEFAULT_WORD_BITS) -> list[dict[str, str]]:
    """One row per declared quantity: format, range, resolution, unit and the reason for the range."""
    q = law_fixed.formats(word_bits)
    return [{"quantity": x.name, "kind": x.kind, "format": q[x.name].label(),
             "range": f"±{2.0 ** x.range_exp:g}", "resolution": f"2^-{q[x.name].frac_bits} = {q[x.name].lsb:.3g}",
             "unit": x.unit, "why": x.why} for x in law_fixed.QUANTITIES]


def q_format_markdown(word_bits: int = law_fixed.DEFAULT_WORD_BITS) -> str:
    """The Q-format table as the Markdown docs/fixed_point.md carries (held equal by a test)."""
    keys = ("quantity", "kind", "format", "range", "resolution", "unit", "why")
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(r[k].replace("|", "\\|") for k in keys) + " |" for r in q_format_rows(word_bits)]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- filters


def response_grid(T: float, n: int = 4000, lo: float = 0.01) -> np.ndarray:
    """ω from ``lo`` to 0.999 of the Nyquist frequency, logarithmic (rad/s)."""
    return np.logspace(math.log10(lo), math.log10(0.999 * math.pi / T), n)


def filter_response_errors(table: ParamTable, T: float, word_bits: int = law_fixed.DEFAULT_WORD_BITS,
                           omega: np.ndarray | None = None) -> dict[str, tuple[float, float]]:
    """Per filter: (max |dB error|, max |degree error|) of the quantised biquads against the exact
    ones over ``omega`` (default :func:`response_grid`); raises :class:`ParamError` if they do not fit."""
    c = law_fixed.design(table, T, word_bits)
    eff = law_fixed.effective_coefficients(c)
    z = np.exp(1j * (response_grid(T) if omega is None else omega) * T)
    out = {}
    for name, label in FILTERS:
        exact, quant = eval_z(getattr(c.exact, name)[0], z), eval_z(getattr(eff, name)[0], z)
        ratio = quant / exact
        out[label] = (float(np.max(np.abs(20.0 * np.log10(np.abs(ratio))))),
                      float(np.max(np.abs(np.degrees(np.angle(ratio))))))
    return out


# ---------------------------------------------------------------------------------- replay


@dataclass
class Replay:
    """A law fed a recorded sensor sequence (open loop): δc per cycle (n, B) and, for the fixed law,
    the largest |θ̇_high| (rad/s) and the saturation counts at the end."""

    delta_c: np.ndarray
    rate_acc_max: float = 0.0
    saturations: dict[str, int] = field(default_factory=dict)


def replay(tables: ParamTable | Sequence[ParamTable], T: float, inputs: Mapping[str, np.ndarray],
           word_bits: int | None = None, compiled: bool = False) -> Replay:
    """Run the float64 law (``word_bits`` None) or the fixed-point law at ``word_bits`` over
    ``inputs`` (``theta_m``, ``dv_n``, ``delta_m``, each (n,) or (n, B)), open loop. ``compiled``: the
    fixed-point law's compiled step (``backends.get_compiled_backend("fixed")``, bit for bit
    :mod:`flight_sw.law_fixed`, which runs otherwise)."""
    fixed = word_bits is not None
    mod = (get_compiled_backend("fixed") if compiled else law_fixed) if fixed else law
    c = mod.design(tables, T, word_bits) if fixed else law.design(tables, T)
    s = mod.initial_state(c)
    n = len(inputs["theta_m"])
    dc = np.empty((n, c.batch))
    acc_max = 0
    for k in range(n):
        s, out = mod.step(s, law.LawInputs(inputs["theta_m"][k], inputs["dv_n"][k], inputs["delta_m"][k]), c)
        dc[k] = out.delta_c
        if fixed:
            acc_max = max(acc_max, int(np.max(np.abs(s.rate_acc))))
    if not fixed:
        return Replay(dc)
    sat = s.saturations.sum(axis=0)
    lsb = law_fixed.formats(word_bits)["rate"].lsb
    return Replay(dc, acc_max * lsb, {k: int(v) for k, v in zip(law_fixed.SATURATION_SIGNALS, sat)})


def canned_inputs(T: float, n: int = 600) -> dict[str, np.ndarray]:
    """The regression goldens' sensor sequence (6 s at T = 10 ms), the same for every table:

    * 0.1–1 s: a 2° attitude step (the load relief and the estimator respond);
    * 1–1.5 s: 11°, which drives the magnitude limiter and the bucket limiter into saturation (the
      step's Δθ/T also saturates the rate signal: counted);
    * 1.5–4.5 s: a 0.5° chirp in θ_m from 1 rad/s to 0.9 of the Nyquist frequency, through the
      bending filter's whole band (its notch and resonant pole pair, the first bending mode);
    * throughout: ΔV_N and δ_m sinusoids (the accumulator and the load relief);
    * 5–5.2 s: θ_m, ΔV_N and δ_m beyond their declared ranges (saturated and counted, never wrapped);
    * the rest: back to zero (the filters ring down).
    """
    t = np.arange(n) * T
    th = np.where((t >= 0.1) & (t < 1.0), math.radians(2.0), 0.0)
    th = np.where((t >= 1.0) & (t < 1.5), math.radians(11.0), th)
    w0, w1, t0, t1 = 1.0, 0.9 * math.pi / T, 1.5, 4.5
    tau = np.clip(t - t0, 0.0, t1 - t0)
    phase = w0 * tau + 0.5 * (w1 - w0) / (t1 - t0) * tau ** 2
    th = th + np.where((t >= t0) & (t < t1), math.radians(0.5) * np.sin(phase), 0.0)
    dv = 0.4 * np.sin(2.0 * math.pi * 0.7 * t) + 0.05 * np.sin(2.0 * math.pi * 9.0 * t)
    dm = math.radians(1.0) * np.sin(2.0 * math.pi * 1.3 * t) + math.radians(0.1) * np.sin(2.0 * math.pi * 17.0 * t)
    beyond = (t >= 5.0) & (t < 5.2)
    th, dv, dm = np.where(beyond, 2.5, th), np.where(beyond, -40.0, dv), np.where(beyond, 0.3, dm)
    return {"theta_m": th, "dv_n": dv, "delta_m": dm}


# ---------------------------------------------------------------------------------- the study


@dataclass
class WordLengthRow:
    """One word length of the study; ``fits`` False (with ``reason``) when a coefficient does not fit."""

    bits: int
    fits: bool
    reason: str = ""
    max_alpha_deg: float | None = None
    alpha_rel_error: float | None = None
    margins: dict[str, float | None] = field(default_factory=dict)
    margin_errors: dict[str, float | None] = field(default_factory=dict)
    dc_error_open_loop: float | None = None   # rad: max |δc_fixed − δc_float|, same sensor sequence
    dc_error_closed_loop: float | None = None  # rad: the same between the two closed loops
    saturations: int | None = None            # clamps over the closed-loop run
    within_tolerance: bool = False

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class WordLengthStudy:
    reference_max_alpha_deg: float
    reference_margins: dict[str, float | None]
    rows: list[WordLengthRow]

    def bits_needed(self) -> int | None:
        """The shortest word from which every longer one studied is within the tolerances."""
        need = None
        for row in sorted(self.rows, key=lambda r: -r.bits):
            if not row.within_tolerance:
                break
            need = row.bits
        return need


def margin_errors(a: Margins, ref: Margins) -> dict[str, float | None]:
    out = {}
    for m in MARGINS:
        x, y = getattr(a, m), getattr(ref, m)
        out[m] = (0.0 if x is None and y is None else None) if x is None or y is None else float(x - y)
    return out


def within_tolerance(alpha_rel: float, errors: Mapping[str, float | None]) -> bool:
    if not abs(alpha_rel) <= ALPHA_TOL_REL:
        return False
    for m, e in errors.items():
        tol = PHASE_TOL_DEG if m in ("pmr", "pmb") else GAIN_TOL_DB
        if e is None or not abs(e) <= tol:
            return False
    return True


def _dc_error(a: np.ndarray, b: np.ndarray) -> float:
    n = min(len(a), len(b))
    return float(np.max(np.abs(a[:n] - b[:n]))) if len(a) == len(b) else math.inf


def study_row(engine: MarginEngine, table: ParamTable, cfg: TransientConfig, bits: int,
              ref: tuple[float, Margins, dict[str, np.ndarray]]) -> WordLengthRow:
    """One word length: Max α, the five margins and the δc error bounds against the float reference
    ``ref`` = (Max α, margins, the float closed loop's recorded history)."""
    pm = engine.pm
    alpha_ref, m_ref, hist = ref
    try:
        law_fixed.design(table, engine.T, bits)
    except ParamError as exc:
        return WordLengthRow(bits=bits, fits=False, reason=str(exc))
    fx_engine = MarginEngine(pm, engine.bands, sp=engine.sp, refine=engine.refine, backend="fixed", word_bits=bits)
    m = fx_engine.margins(table)
    res = simulate_compiled(pm, table, dataclasses.replace(cfg, backend="fixed", word_bits=bits), record=True)
    alpha = float(res.max_alpha_deg[0])
    rel = alpha / alpha_ref - 1.0 if math.isfinite(alpha) else math.inf
    errs = margin_errors(m, m_ref)
    sensors = {k: hist[k][:, 0] for k in ("theta_m", "dv_n", "delta_m")}
    open_loop = replay(table, engine.T, sensors, bits, compiled=True).delta_c[:, 0]
    rp = replay(table, engine.T, {k: res.history[k][:, 0] for k in sensors}, bits, compiled=True)
    return WordLengthRow(bits=bits, fits=True, max_alpha_deg=alpha if math.isfinite(alpha) else None,
                         alpha_rel_error=rel, margins=m.as_dict(), margin_errors=errs,
                         dc_error_open_loop=_dc_error(open_loop, hist["delta_c"][:, 0]),
                         dc_error_closed_loop=_dc_error(res.history["delta_c"][:, 0], hist["delta_c"][:, 0]),
                         saturations=int(sum(rp.saturations.values())),
                         within_tolerance=within_tolerance(rel, errs))


def word_length_study(engine: MarginEngine, table: ParamTable, cfg: TransientConfig,
                      bits: Sequence[int]) -> WordLengthStudy:
    """The word-length sweep of one table: the float64 reference once, then :func:`study_row` per word."""
    float_cfg = dataclasses.replace(cfg, backend="float64", word_bits=None)
    ref_engine = MarginEngine(engine.pm, engine.bands, sp=engine.sp, refine=engine.refine)
    m_ref = ref_engine.margins(table)
    res = simulate_compiled(engine.pm, table, float_cfg, record=True)
    ref = (float(res.max_alpha_deg[0]), m_ref, res.history)
    rows = [study_row(ref_engine, table, cfg, b, ref) for b in bits]
    return WordLengthStudy(reference_max_alpha_deg=ref[0], reference_margins=m_ref.as_dict(), rows=rows)
