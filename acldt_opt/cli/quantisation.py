"""``acldt quantisation``: the word-length study of one design (docs/fixed_point.md)."""

from __future__ import annotations

import argparse
import json

from flight_sw import law_fixed

from ..analysis.cases import MARGINS, get_case
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.quantisation import WordLengthRow, WordLengthStudy, word_length_study
from ..errors import UsageError
from . import common

DEFAULT_BITS = "12..32"


def parse_bits(text: str) -> list[int]:
    """``A..B`` (every word length from A to B) or ``A,B,C``; each within the fixed law's limits."""
    lo, hi = law_fixed.MIN_WORD_BITS, law_fixed.MAX_WORD_BITS
    try:
        if ".." in text:
            a, b = (int(x) for x in text.split("..", 1))
            bits = list(range(a, b + 1))
        else:
            bits = [int(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(f"--bits: expected A..B or a comma list of word lengths, got {text!r}") from None
    bad = [b for b in bits if not lo <= b <= hi]
    if not bits or bad:
        raise UsageError(f"--bits: word lengths must be {lo}-{hi} bits, got {text!r}")
    return sorted(set(bits))


def _cell(v: float | None, fmt: str, width: int = 11) -> str:
    return f"{'-' if v is None else format(v, fmt):>{width}}"


def row_text(r: WordLengthRow) -> str:
    """One word length of the study as a table row (or why it does not fit)."""
    if not r.fits:
        return f"{r.bits:>4}  does not fit: {r.reason}"
    errs = "".join(_cell(r.margin_errors[m], "+.2e") for m in MARGINS)
    alpha = "diverged" if r.max_alpha_deg is None else f"{r.max_alpha_deg:.4f}"
    rel = None if r.max_alpha_deg is None else 100 * r.alpha_rel_error
    return (f"{r.bits:>4}{alpha:>10}{_cell(rel, '+.3f', 10)}{errs}{_cell(r.dc_error_open_loop, '.2e')}"
            f"{_cell(r.dc_error_closed_loop, '.2e')}{r.saturations:>6}{'yes' if r.within_tolerance else 'NO':>5}")


def study_text(study: WordLengthStudy) -> str:
    """The word-length study as a table: header, one row per word length, the bits needed."""
    head = (f"{'bits':>4}{'Max a deg':>10}{'err %':>10}" + "".join(f"{'d' + m.upper():>11}" for m in MARGINS)
            + f"{'dc open':>11}{'dc closed':>11}{'sat':>6}{'ok':>5}")
    need = study.bits_needed()
    tail = (f"bits needed (Max alpha within 0.5 %, gains within 0.1 dB, phases within 0.5 deg at this "
            f"and every longer word studied): {need if need is not None else 'none of those studied'}")
    return "\n".join([head, *(row_text(r) for r in study.rows), tail])


def cmd_quantisation(args: argparse.Namespace) -> int:
    """``acldt quantisation``: the fixed-point law's word-length study against float64 (text or
    ``--json``, ``--out`` a figure). Exit 0, 2 for bad input."""
    case = get_case(args.case)
    design, point = common.design_of(args, case)
    bits = parse_bits(args.bits)
    out = common.output_file(args.out, "--out") if args.out else None
    evaluator = InProcessEvaluator(case, common.vehicle_of(args), common.config_of(args))
    table = evaluator.table(design)
    study = word_length_study(evaluator.engine, table, evaluator.cfg, bits)
    if args.json:
        print(json.dumps({"case": case.number, "point": point, "params": design,
                          "reference": {"backend": "float64", "max_alpha_deg": study.reference_max_alpha_deg,
                                        "margins": study.reference_margins},
                          "bits_needed": study.bits_needed(), "rows": [r.to_json() for r in study.rows]},
                         indent=2, default=lambda v: None))
    else:
        cfg = evaluator.cfg
        print(f"case {case.number}, point {point}: fixed-point law per word length against float64 "
              f"(Max alpha {study.reference_max_alpha_deg:.4f} deg); noise "
              f"{f'on (seed {cfg.seed:d})' if cfg.noise else 'off'}; margin errors in dB / deg, dc errors in rad")
        print(study_text(study))
    if out:
        from ..analysis.quantisation_plot import word_length_plot

        print(f"wrote {word_length_plot(study, f'case {case.number} {point}: word-length study', out)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``quantisation`` subcommand to ``sub``."""
    q = sub.add_parser("quantisation", help="word-length study: Max alpha, margins and dc error of the "
                       "fixed-point law per word length, against float64")
    common.add_case(q)
    common.add_design(q)
    common.add_noise(q)
    common.add_vehicle(q)
    q.add_argument("--bits", default=DEFAULT_BITS, metavar="A..B|A,B,..",
                   help=f"word lengths to study (default {DEFAULT_BITS})")
    common.add_json(q)
    q.add_argument("--out", metavar="FILE.png", help="also write the study as a figure; its folder must exist")
    q.set_defaults(func=cmd_quantisation)
