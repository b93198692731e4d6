"""The picture of a loop measurement: the measured points over the analytic Bode and Nichols curves.

:func:`draw_measurement` draws the analytic loop with its margins marked
(:func:`acldt_opt.analysis.plots.draw_bode_nichols`),
the bench model's curve (the same engine on the plant as the bench integrates it, dashed) and each
measured point (with its 1-σ bar) and measured crossing over them; it returns what it drew.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.cases import Case
from ..analysis.margins import MarginEngine, Margins
from ..analysis.plots import draw_bode_nichols, loop_curves
from .estimate import MeasuredPoint

__all__ = ["draw_measurement", "measurement_picture"]

_MEASURED = "tab:cyan"


def _phase_on_curve(points: list[MeasuredPoint], curves: dict[str, np.ndarray]) -> np.ndarray:
    """Each point's ∠L on the branch (± k·360°) of the analytic curve at its frequency."""
    ph = np.array([np.degrees(np.angle(p.L)) for p in points])
    ref = np.interp([p.omega for p in points], curves["omega"], curves["phase_deg"])
    return ph + 360.0 * np.round((ref - ph) / 360.0)


def draw_measurement(fig: Any, engine: MarginEngine, bench: MarginEngine, table: Any, analytic: Margins,
                     measured: Margins, points: list[MeasuredPoint], case: Case, title: str) -> dict[str, Any]:
    """Draw the measurement into ``fig``; returns the analytic drawing's dict plus ``points`` (the
    plotted (ω, gain, phase) rows) and ``bench_curves``."""
    drawn = draw_bode_nichols(fig, engine, table, analytic, case, title)
    ax_g, ax_p, ax_n = drawn["axes"]
    bench_curves = loop_curves(bench, table)
    ax_g.semilogx(bench_curves["omega"], bench_curves["gain_db"], "--", color="0.45", lw=0.9,
                  label="bench model (RK4 plant)")
    pts = sorted(points, key=lambda p: p.omega)
    om = np.array([p.omega for p in pts])
    gain = np.array([p.gain_db for p in pts])
    phase = _phase_on_curve(pts, drawn["curves"])
    ax_g.errorbar(om, gain, yerr=[p.sigma_db for p in pts], fmt="D", ms=4, color=_MEASURED, ecolor=_MEASURED,
                  zorder=6, label="measured (1 σ)")
    ax_p.errorbar(om, phase, yerr=[p.sigma_deg for p in pts], fmt="D", ms=4, color=_MEASURED, ecolor=_MEASURED,
                  zorder=6)
    ax_n.plot([-180.0 + p.phase_deg for p in pts], gain, "D", ms=4, color=_MEASURED, zorder=6, label="measured")
    for crossings in measured.crossings.values():
        for c in crossings:
            ax_g.plot(c.omega, c.gain_db, "x", color="navy", ms=8, mew=2, zorder=7)
            ax_n.plot(-180.0 + c.phase_deg, c.gain_db, "x", color="navy", ms=8, mew=2, zorder=7)
    ax_g.plot([], [], "x", color="navy", ms=8, mew=2, label="measured crossings / GMB peak")
    ax_g.legend(loc="lower left", fontsize=7)
    ax_n.legend(loc="lower left", fontsize=8)
    drawn.update(points=np.column_stack([om, gain, phase]), bench_curves=bench_curves)
    return drawn


def measurement_picture(out: str | Path, **kwargs: Any) -> Path:
    """Write :func:`draw_measurement`'s picture to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 8.5))
    draw_measurement(fig, **kwargs)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
