"""``acldt report --robustness``: every case's designs under the off-nominal conditions (spec §7)."""

from __future__ import annotations

import argparse
import json
import sys

from ..analysis.cases import CASE_NUMBERS
from ..robust.offnominal import robustness_markdown, robustness_plot, robustness_rows
from . import common


def cmd_robustness_report(args: argparse.Namespace) -> int:
    """Write robustness.md, robustness.png and robustness.json into ``--out``."""
    out = common.output_folder(args.out, "the output folder")
    cases = sorted(set(args.cases)) if args.cases else list(CASE_NUMBERS)

    def progress(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    rows = robustness_rows(cases, common.vehicle_of(args), progress=progress)
    md = out / "robustness.md"
    md.write_text(robustness_markdown(rows) + "\n", encoding="utf-8")
    (out / "robustness.json").write_text(json.dumps({"rows": rows}, indent=1), encoding="utf-8")
    png = robustness_plot(rows, out / "robustness.png")
    print(f"wrote {md}, {png} and {out / 'robustness.json'}")
    return 0
