"""``acldt report --robustness``: every case's designs under the off-nominal conditions (spec §7), and the
Monte Carlo robustness figures of cases 3-4 under the computation-delay scenarios (docs/robustness.md)."""

from __future__ import annotations

import argparse
import json
import sys

from ..analysis.cases import CASE_NUMBERS
from ..errors import UsageError
from ..robustness.offnominal import (
    robustness_markdown,
    robustness_plot,
    robustness_rows,
    study_comparison,
    study_markdown,
)
from . import common


def cmd_robustness_report(args: argparse.Namespace) -> int:
    """Write robustness.md, robustness.png and robustness.json into ``--out``."""
    out = common.report_folder(args.out, "robustness")
    cases = sorted(set(args.cases)) if args.cases else list(CASE_NUMBERS)

    def progress(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    design = robust_design_settings(args)
    mc_cases, mc_runs, mc_delays = _montecarlo_settings(args, cases)
    rows = robustness_rows(cases, common.vehicle_of(args), progress=progress)
    md = out / "robustness.md"
    text = robustness_markdown(rows) + "\n"
    doc: dict = {"rows": rows}
    comparison = study_comparison(rows)
    if comparison:
        text += "\n" + study_markdown(comparison) + "\n"
        doc["study"] = comparison
    wrote = [md, out / "robustness.png"]
    robustness_plot(rows, out / "robustness.png")
    ok = True
    if design is not None:
        from ..robustness.design_report import robust_design_markdown, robust_design_plot, robust_design_rows

        doc["robust_design"] = robust_design_rows(cases, vehicle=common.vehicle_of(args), max_major=args.max_major,
                                                  progress=progress, **design)
        text += "\n" + robust_design_markdown(doc["robust_design"]) + "\n"
        wrote.append(robust_design_plot(doc["robust_design"], out / "robust_design.png"))
        ok = all(r["all_constraints_met"] for r in doc["robust_design"]["rows"] if r["design"] == "robust")
    if mc_cases and mc_runs:
        from ..robustness.mc_report import montecarlo_markdown, montecarlo_rows

        doc["montecarlo"] = montecarlo_rows(mc_cases, mc_runs, mc_delays, vehicle=common.vehicle_of(args),
                                            quiet=args.quiet, progress=progress)
        text += "\n" + montecarlo_markdown(doc["montecarlo"]) + "\n"
    md.write_text(text, encoding="utf-8")
    (out / "robustness.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    print(f"wrote {', '.join(map(str, wrote))} and {out / 'robustness.json'}")
    return 0 if ok else 1


def add_montecarlo_options(r: argparse.ArgumentParser) -> None:
    """The Monte Carlo section's options of ``acldt report --robustness``."""
    from ..robustness.mc_report import DEFAULT_CASES, DEFAULT_RUNS

    r.add_argument("--mc-runs", type=int, default=None, metavar="K",
                   help=f"with --robustness: draws per case of the Monte Carlo section (default {DEFAULT_RUNS}; "
                   "0 leaves the section out)")
    r.add_argument("--mc-cases", type=common.case_number, nargs="+", default=None, metavar="N",
                   help="with --robustness: the Monte Carlo section's cases (default those of "
                   f"{', '.join(map(str, DEFAULT_CASES))} among --cases)")
    r.add_argument("--mc-delay-ms", default=None, metavar="D[,D...]",
                   help="with --robustness: the Monte Carlo section's computation-delay scenarios (default 0,5,10)")


def check_montecarlo_options(args: argparse.Namespace) -> None:
    """The Monte Carlo options are a section of the robustness report: without --robustness, exit 2."""
    given = [f"--{k.replace('_', '-')}" for k in ("mc_runs", "mc_cases", "mc_delay_ms")
             if getattr(args, k, None) is not None]
    if given and not args.robustness:
        raise UsageError(f"{', '.join(given)}: the Monte Carlo section is part of the robustness report; "
                         "give --robustness with it")


def _montecarlo_settings(args: argparse.Namespace, cases: list[int]) -> tuple[list[int], int, tuple[float, ...]]:
    """(cases, draws, delays) of the Monte Carlo section; bad values are a usage error."""
    from ..robustness.mc_report import DEFAULT_CASES, DEFAULT_DELAYS_MS, DEFAULT_RUNS
    from .montecarlo import delays_of

    runs = DEFAULT_RUNS if getattr(args, "mc_runs", None) is None else args.mc_runs
    if runs < 0:
        raise UsageError(f"--mc-runs {runs}: a number of draws is 0 (no section) or more")
    given = getattr(args, "mc_cases", None)
    mc_cases = sorted(set(given)) if given else [c for c in DEFAULT_CASES if c in cases]
    text = getattr(args, "mc_delay_ms", None)
    delays = delays_of(text, common.vehicle_of(args)) if text is not None else DEFAULT_DELAYS_MS
    return mc_cases, runs, delays


def robust_design_settings(args: argparse.Namespace) -> dict | None:
    """``--robust-design`` and its settings; the settings without it are a usage error."""
    given = [f"--{k.replace('_', '-')}" for k in ("robust_method", "offnominal_constraints", "robust_cost")
             if getattr(args, k, None) is not None]
    if not getattr(args, "robust_design", False):
        if given:
            raise UsageError(f"{', '.join(given)}: these set up the robust-design comparison; add --robust-design")
        return None
    return {"method": args.robust_method or "sqp", "constraint_set": args.offnominal_constraints or "nominal",
            "cost": args.robust_cost or "worst"}
