"""``acldt evaluate --rrd/--csv``: one judged design recorded — the transient and the frequency
response — into a Rerun recording and/or CSV files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..analysis.evaluator import Evaluation, InProcessEvaluator
from ..analysis.plots import loop_curves
from . import csv_export
from .frequency import log_frequency_response
from .transient import log_transient


def record_evaluation(ev: Evaluation, evaluator: InProcessEvaluator, *, rec: Any = None,
                      csv_dir: Path | None = None) -> list[Path]:
    """Log ``ev`` (evaluated with ``record=True``) to ``rec`` and/or write CSV into ``csv_dir``;
    the CSV files written."""
    table = evaluator.table(ev.params)
    curves = loop_curves(evaluator.engine, table)
    if rec is not None:
        log_transient(rec, ev.transient, delta_limit_rad=evaluator.pm.act_lim)
        log_frequency_response(rec, evaluator.engine, table, ev.margins, evaluator.case, curves=curves)
    written = []
    if csv_dir is not None:
        written = [csv_export.write_transient_csv(csv_dir / "transient.csv", ev.transient),
                   csv_export.write_frequency_csv(csv_dir / "frequency.csv", curves),
                   csv_export.write_margins_csv(csv_dir / "margins.csv", ev.margins, evaluator.case)]
    return written
