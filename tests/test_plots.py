"""The Bode/Nichols picture of ``acldt bode`` (acldt_opt.analysis.plots): every margin marked on the
gain and the phase plot with its pass/fail verdict against the case's constraint, the five bands
named, the Nichols curve drawn as line pieces without jumps across a phase wrap."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.analysis.evaluator import InProcessEvaluator
from acldt_opt.analysis.margins import constraints_met
from acldt_opt.analysis.plots import draw_bode_nichols, split_at_wraps


def _draw(n: int, point: str):
    case = get_case(n)
    ev = InProcessEvaluator(case)
    table = ev.table(case.point(point).params)
    margins = ev.margins([table])[0]
    drawn = draw_bode_nichols(Figure(figsize=(13, 8.5)), ev.engine, table, margins, case, f"case {n} {point}")
    return drawn, constraints_met(margins, case.constraints)


@pytest.fixture(scope="module")
def failing():
    """Case 2's published initial point: PMR 27.3° against 30.05 ± 0.05 (as in the study)."""
    return _draw(2, "initial")


def test_nichols_is_drawn_as_lines_without_wrap_jumps(failing):
    drawn, _ = failing
    ax_n = drawn["axes"][2]
    lines = [ln for ln in ax_n.get_lines() if len(ln.get_xdata()) > 1]
    assert len(lines) == len(drawn["nichols_segments"]) >= 2  # the curve wraps: more than one piece
    for ln in lines:
        x = np.asarray(ln.get_xdata(), dtype=float)
        assert ln.get_linestyle() == "-" and ln.get_marker() in ("None", "", None)
        assert np.all(np.abs(np.diff(x)) <= 180.0) and np.all((x > -360.0) & (x <= 0.0))
    # nothing dropped: the pieces hold the whole wrapped curve (single-point pieces aside)
    assert sum(len(ln.get_xdata()) for ln in lines) >= len(drawn["curves"]["omega"]) - len(lines)
    crit = [ln for ln in ax_n.get_lines() if "critical point" in str(ln.get_label())]
    assert len(crit) == 1 and list(crit[0].get_xdata()) == [-180] and list(crit[0].get_ydata()) == [0]


def test_every_margin_has_a_pass_fail_label_and_a_failing_design_shows_as_failing(failing):
    drawn, met = failing
    ax_g, ax_p, _ = drawn["axes"]
    labels = ax_g.get_legend_handles_labels()[1]
    assert len(labels) == len(MARGINS)
    for name, label in zip(MARGINS, labels):
        assert label.startswith(name.upper())
        if name in met:
            assert label.endswith(": pass" if met[name] else ": FAIL"), label
        else:
            assert label.endswith(": not constrained")
    assert met["pmr"] is False and "PMR" in labels[1] and labels[1].endswith("FAIL")
    title = ax_g.get_title()
    assert "not met: " in title and "PMR" in title.split("not met: ")[1].split(", ")
    # the failing margin's annotation on the phase plot, in the fail colour
    pmr = [t for t in ax_p.texts if t.get_text().startswith("PMR")]
    assert len(pmr) == 1 and "FAIL" in pmr[0].get_text() and pmr[0].get_color() == "crimson"


def test_each_margin_is_marked_on_gain_and_phase_at_its_crossing(failing):
    drawn, _ = failing
    ax_g, ax_p, _ = drawn["axes"]
    for mark in drawn["marks"]:
        w = mark.crossing.omega
        for ax in (ax_g, ax_p):
            at = [ln for ln in ax.get_lines() if list(ln.get_xdata()) == [w] and ln.get_marker() == "o"]
            assert len(at) == 1, (mark.name, ax)
        # the marker on the gain plot sits on the loop's gain at the crossing
        gain = next(ln for ln in ax_g.get_lines() if list(ln.get_xdata()) == [w]).get_ydata()[0]
        assert gain == pytest.approx(mark.crossing.gain_db)
    names = {t.get_text() for t in ax_g.texts}
    assert {"GML", "PMR", "GMH", "PMB", "GMB"} <= names  # the band labels


def test_a_design_meeting_every_constraint_shows_no_failure():
    drawn, met = _draw(3, "final")
    assert all(met.values())
    labels = drawn["axes"][0].get_legend_handles_labels()[1]
    assert not any("FAIL" in s for s in labels) and "all constraints met" in drawn["axes"][0].get_title()


def test_split_at_wraps_cuts_only_at_jumps():
    x = np.array([-10.0, -5.0, -355.0, -350.0, -345.0])
    pieces = split_at_wraps(x, np.arange(5.0))
    assert [p[:, 0].tolist() for p in pieces] == [[-10.0, -5.0], [-355.0, -350.0, -345.0]]
