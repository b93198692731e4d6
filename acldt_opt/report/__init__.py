"""The six-case report (``acldt report``): running the cases (:mod:`.run`: results documents, data
only), rendering them (:mod:`.markdown`, :mod:`.plots`) and the through-the-bus section
(:mod:`.bus`). ``build_report`` writes the files from a results document, so a report can be rebuilt
from a saved ``results.json`` without re-running anything.

Imports :mod:`acldt_opt.analysis`, :mod:`acldt_opt.optimize` and :mod:`acldt_opt.robustness`
(tests/test_structure.py). docs/optimizer.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from plant_sim.vehicle import Vehicle

from .markdown import markdown
from .plots import case_plot, summary_plot
from .run import MODERN_OPTIONS, by_case, final_designs, run_cases

__all__ = ["MODERN_OPTIONS", "build_report", "final_designs", "run_cases"]


def build_report(results: Mapping[str, Any], out_dir: str | Path,
                 vehicle: Vehicle | None = None) -> tuple[Path, Path]:
    """Write ``report.md``, ``report.png`` and one ``caseN.png`` per case into ``out_dir`` from a
    results document. The final designs are re-run on the in-process evaluator (``vehicle``, default
    the packaged one; the document's noise and seed) for their Bode plots, time histories and Max α."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    modern = results.get("modern", "sqp")
    cases = by_case(results)
    finals = final_designs(results, vehicle)
    md = out / "report.md"
    png = out / "report.png"
    md.write_text(markdown(results, cases, finals, modern, png.name))
    summary_plot(cases, finals, modern, png)
    for n in sorted(cases):
        case_plot(n, cases[n], finals[n], modern, out / f"case{n}.png")
    return md, png
