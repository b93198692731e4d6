"""The robust evaluator: the worst case over the nominal and the four off-nominal conditions behind
the one Evaluator interface (docs/robustness.md, ROB-7)."""

from __future__ import annotations

import numpy as np
import pytest

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.analysis.conditions import condition_names
from acldt_opt.analysis.evaluator import InProcessEvaluator
from acldt_opt.analysis.robust_evaluator import RobustEvaluator
from acldt_opt.analysis.transient import TransientConfig

CFG = TransientConfig(noise=False)


@pytest.fixture(scope="module")
def case3():
    case = get_case(3)
    robust = RobustEvaluator(case, cfg=CFG)
    members = {c: InProcessEvaluator(case, cfg=CFG, condition=c) for c in condition_names()}
    return case, robust, members, robust.table(case.point("final").params)


def test_margins_are_the_worst_over_the_conditions(case3):
    _, robust, members, table = case3
    worst = robust.margins([table])[0].as_dict()
    each = {c: ev.margins([ev.as_told(table)])[0].as_dict() for c, ev in members.items()}
    for m in MARGINS:
        values = [e[m] for e in each.values()]
        expect = min(values) if m in ("gml", "pmr", "pmb") else max(values)
        assert worst[m] == expect, m
    assert worst["gml"] < each["nominal"]["gml"]  # an off-nominal condition is worse than nominal


def test_the_worst_case_cost_is_the_largest_max_alpha_eff(case3):
    _, robust, members, table = case3
    eff = [ev.load_factor * ev.transients([ev.as_told(table)]).max_alpha_deg[0] for ev in members.values()]
    assert robust.transients([table]).max_alpha_deg[0] == max(eff)
    hist = robust.transients([table], record=True).history["alpha"]
    assert np.max(hist) == pytest.approx(max(eff) * np.pi / 180, rel=1e-2)  # 10 ms history vs 5 ms grid


def test_each_condition_flies_the_table_its_flight_software_is_told(case3):
    """The robust evaluator's table is the nominal one; each condition flies it with the estimator
    coefficients it is told (ROB-3): its own table of the same design, not the nominal one."""
    case, robust, members, table = case3
    design = case.point("final").params
    assert table == members["nominal"].table(design)
    for c, ev in members.items():
        assert ev.as_told(table) == ev.table(design), c
    told = {c: ev.margins([ev.table(design)])[0].as_dict() for c, ev in members.items()}
    flown_nominal = members["high_thrust"].margins([table])[0].as_dict()
    assert flown_nominal != told["high_thrust"]  # the difference is not nil, so the test can fail
    assert robust.margins_each([table])[0][robust.conditions.index("high_thrust")].as_dict() == told["high_thrust"]
    assert robust.closed_loop_radius(table) == max(ev.closed_loop_radius(ev.table(design)) for ev in members.values())
