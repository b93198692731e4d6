"""The ACLDT's per-loop trace (``acldt optimize --trace``, the report's "ACLDT trace" section).

One row per minor loop and one per major-loop end, in the style of the study's appendix trace: the
basis the call started from, the inner loop, the LP's solution (relative change of every variable
and the bound it sits on: the MLPL step limit or the absolute bound), the change of Max α and of
every constrained margin the sensitivities predicted for the whole step and the change the full
runs achieved, the exchanges made and undone, and why the minor (major) loop ended. Rows are plain
dictionaries (JSON: ``Result.to_json()["trace"]``), so a report rebuilt from ``results.json`` shows
the same table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: the outcome words of a minor loop (the spec's acceptance rule, docs/optimizer.md choice 7)
ACCEPTED = "accepted"
FEWER_MET = "rejected: fewer constraints met"
NOT_LOWER = "rejected: Max alpha not lower"


def minor_row(problem: Any, major: int, minor: int, call: Any, basis: Sequence[int], start: Any,
              new: Any, sens: Any, outcome: str) -> dict[str, Any]:
    """The trace row of one minor loop: ``call`` is the linear optimiser's log, ``start`` and
    ``new`` the points before and after it, ``sens`` the major loop's sensitivities."""
    names = list(problem.names)
    cols = names + [f"s_{m}" for m in problem.margins]
    dx = new.x - start.x
    S = problem.scale(start.x)
    lp = call.lp
    exchanges = []
    for e in (lp.exchanges if lp is not None else []):
        exchanges.append({
            "entering": cols[e.entering], "direction": "up" if e.direction > 0 else "down",
            "leaving": None if e.leaving is None else cols[e.leaving], "step": float(e.step),
            "cost_gradient": float(e.cost_gradient), "undone": not e.accepted,
        })

    def finite(v: float) -> float | None:
        return float(v) if np.isfinite(v) else None

    return {
        "major": major,
        "minor": minor,
        "mlpl_pct": round(100 * call.mlpl, 6),
        "basis": [cols[j] for j in basis],
        "inner_iterations": call.inner.iterations,
        "loosened": {problem.margins[mm]: float(r) for mm, r in call.inner.loosened.items()},
        "lp_status": None if lp is None else lp.status,
        "step_pct": {n: float(100 * dx[i] / S[i]) for i, n in enumerate(names) if dx[i] != 0.0},
        "bounds_hit": {names[i]: b for i, b in call.bounds_hit.items()},
        "predicted": {"max_alpha": float(sens.dZ @ dx),
                      **{m: float(sens.dG[k] @ dx) for k, m in enumerate(problem.margins)}},
        "achieved": {"max_alpha": finite(new.cost - start.cost),
                     **{m: finite(new.G[k] - start.G[k]) for k, m in enumerate(problem.margins)}},
        "excess_after": {m: finite(new.h[k]) for k, m in enumerate(problem.margins)},
        "exchanges": exchanges,
        "verification_runs": call.verified,
        "max_alpha_deg": finite(new.cost),
        "outcome": outcome,
    }


def major_row(major: int, point_cost: float, n_met: int, decision: str, accepted: int) -> dict[str, Any]:
    """The trace row that ends a major loop: Max α carried on, minor loops accepted, the decision of
    the termination rule ("continue", "converged", "revert", "stalled", "max_major")."""
    return {"major": major, "minor": None, "max_alpha_deg": float(point_cost), "constraints_met": n_met,
            "minor_accepted": accepted, "decision": decision}


def _exchange_text(e: Mapping[str, Any]) -> str:
    arrow = "+" if e["direction"] == "up" else "-"
    out = f"{e['entering']}{arrow}"
    out += f">{e['leaving']}" if e["leaving"] else "(flip)"
    return out + ("x" if e["undone"] else "")


def _short(v: float | None, fmt: str) -> str:
    return "—" if v is None else fmt.format(v)


def trace_table(rows: Sequence[Mapping[str, Any]], margins: Sequence[str]) -> list[str]:
    """The trace as a Markdown table (one line per minor loop, one per major-loop end).

    Columns: major.minor, MLPL, the basis, inner-loop iterations (and loosened ranges), the LP's
    status and the variables it left on a bound (``+``/``-`` MLPL limit, ``^``/``_`` absolute bound),
    predicted → achieved change of Max α (deg) and of each margin, the exchanges
    (``entering±>leaving``, ``(flip)`` a bound flip, ``x`` undone), and the outcome.
    """
    mark = {"MLPL up": "+", "MLPL down": "-", "absx_up": "^", "absx_lo": "_"}
    head = ("| loop | MLPL | basis | inner | LP: status; on bounds | ΔMax α pred → got | "
            + " | ".join(f"Δ{m.upper()} pred → got" for m in margins)
            + " | exchanges (x: undone) | outcome |")
    L = [head, "|" + "---|" * (8 + len(margins))]
    for r in rows:
        if r["minor"] is None:
            L.append(f"| **{r['major']}** | | | | | Max α {r['max_alpha_deg']:.5f} | "
                     + " | ".join("" for _ in margins)
                     + f" | {r['minor_accepted']} minor loop(s) accepted | **{r['decision']}** |")
            continue
        inner = str(r["inner_iterations"])
        if r["loosened"]:
            inner += " (loosened " + ", ".join(f"{m.upper()} {v:.3f}" for m, v in r["loosened"].items()) + ")"
        hit = " ".join(f"{n}{mark[b]}" for n, b in r["bounds_hit"].items())
        pa, ga = r["predicted"], r["achieved"]
        cells = [f"{_short(pa['max_alpha'], '{:+.4f}')} → {_short(ga['max_alpha'], '{:+.4f}')}"]
        cells += [f"{_short(pa[m], '{:+.3f}')} → {_short(ga[m], '{:+.3f}')}" for m in margins]
        n_undone = sum(e["undone"] for e in r["exchanges"])
        ex = " ".join(_exchange_text(e) for e in r["exchanges"])
        L.append(f"| {r['major']}.{r['minor']} | {r['mlpl_pct']:.0f} % | {' '.join(r['basis'])} | {inner} | "
                 f"{r['lp_status']}; {hit or '—'} | " + " | ".join(cells)
                 + f" | {len(r['exchanges']) - n_undone} made, {n_undone} undone: {ex or '—'} | {r['outcome']} |")
    return L
