"""The robustness report (spec §7): each case's initial and final design under nominal and the four
off-nominal conditions — Max α_eff and every margin, with the change from nominal — as a table and a plot.

Noise is off (the study compares analytic results with noise off); the flight software's table stays
the nominal one under every condition (:mod:`acldt_opt.analysis.conditions`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from plant_sim.vehicle import Vehicle

from ..analysis.cases import MARGINS, get_case, margin_symbol
from ..analysis.conditions import NOMINAL, condition_names, published_offnominal
from ..analysis.evaluator import InProcessEvaluator, evaluate
from ..analysis.offnominal_study import OffNominalCell, case_cells, study_trends
from ..analysis.transient import TransientConfig


def _change(v: float | None, nom: float | None) -> tuple[float | None, float | None]:
    """(absolute change, percent change) from nominal; percent relative to |nominal|."""
    if v is None or nom is None:
        return None, None
    return v - nom, (100.0 * (v - nom) / abs(nom) if nom else None)


def robustness_rows(cases: Sequence[int], vehicle: Vehicle | None = None,
                    progress: Callable[[str], None] | None = None) -> list[dict]:
    """One row per (case, point, condition): Max α, Max α_eff, margins, constraints met, and each one's
    change from the same design's nominal row (``d_*`` absolute, ``pct_*`` percent)."""
    cfg = TransientConfig(noise=False)
    rows = []
    for n in cases:
        case = get_case(n)
        nominal_ev = InProcessEvaluator(case, vehicle, cfg)
        for point, dp in case.points.items():
            base = None
            for cond in condition_names():
                ev = nominal_ev if cond == NOMINAL else InProcessEvaluator(case, vehicle, cfg, condition=cond)
                e = evaluate(ev, dp.params, point=point)
                row = {"case": n, "point": point, "condition": cond,
                       "max_alpha_deg": None if e.diverged else e.max_alpha_deg,
                       "max_alpha_eff_deg": None if e.diverged else e.max_alpha_eff_deg,
                       **e.margins.as_dict(), "constraints_met": dict(e.constraints_met)}
                base = base or row
                for k in ("max_alpha_eff_deg", *MARGINS):
                    row[f"d_{k}"], row[f"pct_{k}"] = _change(row[k], base[k])
                rows.append(row)
            if progress:
                mine = rows[-len(condition_names()):]
                progress(f"robustness: case {n} {point}: Max alpha_eff change from nominal: "
                         + ", ".join(f"{r['condition']} " + ("-" if r["pct_max_alpha_eff_deg"] is None
                                                             else f"{r['pct_max_alpha_eff_deg']:+.1f} %")
                                     for r in mine[1:]))
    return rows


def _cell(v: float | None, d: float | None, pct: float | None, digits: int = 3) -> str:
    if v is None:
        return "none"
    if d is None or pct is None:
        return f"{v:.{digits}f}" if d is None else f"{v:.{digits}f} ({d:+.2f})"
    return f"{v:.{digits}f} ({d:+.2f}, {pct:+.1f} %)"


def robustness_markdown(rows: Sequence[dict]) -> str:
    """Per case, a table: design × condition → Max α_eff and the five margins, each with its change."""
    out = ["# Robustness: off-nominal conditions (spec §7)", "",
           "Each cell: value (change from the same design at nominal: absolute, percent of |nominal|). "
           "Max α_eff is Max α scaled by the normal-load ratio (spec §4). Noise off; the flight software's "
           "estimator (c_V, c_D) is derived from the condition's thrust, mass and inertia (what it is told), the "
           "design is flown unchanged. `*`: a constraint not met.", ""]
    for n in sorted({r["case"] for r in rows}):
        case_rows = [r for r in rows if r["case"] == n]
        margins = [m for m in MARGINS if any(r[m] is not None for r in case_rows)]
        out += [f"## Case {n}", "",
                "| design | condition | Max α_eff (deg) | "
                + " | ".join(f"{m.upper()} ({margin_symbol(m)})" for m in margins) + " |",
                "|---|---|---|" + "---|" * len(margins)]
        for r in case_rows:
            cells = [_cell(r["max_alpha_eff_deg"], r["d_max_alpha_eff_deg"], r["pct_max_alpha_eff_deg"], 4)]
            for m in margins:
                star = "" if r["constraints_met"].get(m, True) else " *"
                d, p = (None, None) if r["condition"] == NOMINAL else (r[f"d_{m}"], r[f"pct_{m}"])
                cells.append(_cell(r[m], d, p) + star)
            if r["condition"] == NOMINAL:
                cells[0] = _cell(r["max_alpha_eff_deg"], None, None, 4)
            out.append(f"| {r['point']} | {r['condition']} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def study_comparison(rows: Sequence[dict]) -> list[dict]:
    """The final designs of the cases the study gives off-nominal tables for (cases 3-4), each cell
    beside the study's (:func:`~acldt_opt.analysis.offnominal_study.case_cells`, nominal row included):
    per case ``cells`` (condition, quantity, ours, study, error, target, met, left) and ``trends`` (the
    trends both of the study's tables show, and whether ours does)."""
    pub = published_offnominal()
    out = []
    for n in sorted(pub):
        mine = {r["condition"]: r for r in rows if r["case"] == n and r["point"] == "final"}
        if set(mine) != set(pub[n]):
            continue
        values = {c: {"max_alpha_eff": r["max_alpha_eff_deg"], **{m: r[m] for m in MARGINS}} for c, r in mine.items()}
        out.append({"case": n, "cells": [_cell_row(c) for c in case_cells(n, values, nominal=True)],
                    "trends": [{"trend": t, "shown": ok} for t, ok in study_trends(values)]})
    return out


def _cell_row(c: OffNominalCell) -> dict:
    quantity = "max_alpha_eff_change_pct" if c.quantity == "max_alpha_eff" else c.quantity
    return {"condition": c.condition, "quantity": quantity, "ours": c.computed, "study": c.published,
            "error": c.error, "target": c.tolerance, "met": c.met, "left": c.left}


def study_markdown(comparison: Sequence[dict]) -> str:
    """The study comparison as tables: per case, condition × quantity → ours / study (error), ✓ within
    the target (1 dB, 2°, 10 points of Max α_eff change), ∅ a cell left out of the fit (no vehicle
    obeying spec §1 can meet it; the reason below); then the trends and the counts."""
    out = ["## Against the study's off-nominal tables (final designs of cases 3-4)", "",
           "Each cell: ours / the study's (error). Margins by value (target 1 dB, 2°); Max α_eff by its "
           "change from the same design at nominal, in percent (target 10 points). ✓ within the target; "
           "∅ a cell no vehicle obeying spec §1 can meet (reasons below the tables), left out of the fit.", ""]
    reasons: dict[str, str] = {}
    for case in comparison:
        n = case["case"]
        qs = ["max_alpha_eff_change_pct", *MARGINS]
        out += [f"### Case {n}", "", "| condition | Max α_eff change (%) | "
                + " | ".join(f"{m.upper()} ({margin_symbol(m)})" for m in MARGINS) + " |",
                "|---|" + "---|" * len(qs)]
        by = {(c["condition"], c["quantity"]): c for c in case["cells"]}
        for cond in dict.fromkeys(c["condition"] for c in case["cells"]):
            cells = []
            for q in qs:
                c = by[(cond, q)]
                if c["ours"] is None:
                    cells.append(f"none / {c['study']:.2f}")
                    continue
                mark = " ∅" if c["left"] else (" ✓" if c["met"] else "")
                if c["left"]:
                    reasons[f"{cond} {q.upper()}"] = c["left"]
                if cond == NOMINAL and q == "max_alpha_eff_change_pct":
                    cells.append("—")
                    continue
                cells.append(f"{c['ours']:.2f} / {c['study']:.2f} ({c['error']:+.2f}){mark}")
            out.append(f"| {cond} | " + " | ".join(cells) + " |")
        off = [c for c in case["cells"] if c["condition"] != NOMINAL]
        m_cells = [c for c in off if c["quantity"] != "max_alpha_eff_change_pct"]
        a_cells = [c for c in off if c["quantity"] == "max_alpha_eff_change_pct"]
        out += ["", f"Margins within target: {sum(c['met'] for c in m_cells)} of {len(m_cells)}; Max α_eff change "
                f"within 10 points: {sum(c['met'] for c in a_cells)} of {len(a_cells)}. "
                "Trends the study's tables agree on: "
                + "; ".join(f"{t['trend']} {'✓' if t['shown'] else '✗'}" for t in case["trends"]) + ".", ""]
    m_all = [c for case in comparison for c in case["cells"]
             if c["condition"] != NOMINAL and c["quantity"] != "max_alpha_eff_change_pct"]
    a_all = [c for case in comparison for c in case["cells"]
             if c["condition"] != NOMINAL and c["quantity"] == "max_alpha_eff_change_pct"]
    out += [f"**All:** margins {sum(c['met'] for c in m_all)} of {len(m_all)} within 1 dB / 2° (target: 90 %); "
            f"Max α_eff change {sum(c['met'] for c in a_all)} of {len(a_all)} within 10 points (target: 7 of 8).", ""]
    if reasons:
        out += ["Cells left out of the fit:", ""] + [f"* {k}: {v}." for k, v in reasons.items()] + [""]
    return "\n".join(out)


def robustness_plot(rows: Sequence[dict], path: Path) -> Path:
    """Three panels: Max α_eff change (%), GML change (dB), PMR change (deg), per design and condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    conds = [c for c in condition_names() if c != NOMINAL]
    designs = sorted({(r["case"], r["point"]) for r in rows}, key=lambda d: (d[0], d[1] != "initial"))
    labels = [f"{c}{'i' if p == 'initial' else 'f'}" for c, p in designs]
    fig, axes = plt.subplots(3, 1, figsize=(max(6.0, 0.8 * len(designs) + 3), 9), sharex=True)
    x = np.arange(len(designs))
    width = 0.8 / len(conds)
    for ax, (key, title) in zip(axes, (("pct_max_alpha_eff_deg", "Max α_eff change (%)"),
                                       ("d_gml", "GML change (dB)"), ("d_pmr", "PMR change (deg)"))):
        for j, cond in enumerate(conds):
            vals = []
            for d in designs:
                r = next(r for r in rows if (r["case"], r["point"]) == d and r["condition"] == cond)
                vals.append(np.nan if r[key] is None else r[key])
            ax.bar(x + (j - (len(conds) - 1) / 2) * width, vals, width, label=cond.replace("_", " "))
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(ncol=4, fontsize=8)
    axes[0].set_title("off-nominal conditions vs nominal (i: initial, f: final design)")
    axes[-1].set_xticks(x, labels)
    axes[-1].set_xlabel("case and design")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
