"""Robust design (docs/robustness.md "Robust design", ROB-8 … ROB-13): the off-nominal constraint
sets, the feasibility phase, the robust optimisation against the nominal-only one, the command line
and its JSON, the report section. Noise off (the analytic loop) everywhere: deterministic and fast."""

from __future__ import annotations

import json

import numpy as np
import pytest

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.analysis.conditions import (
    NOMINAL,
    condition_names,
    constraint_set_names,
    get_constraint_set,
    load_constraint_sets,
    offnominal_constraints,
)
from acldt_opt.analysis.margins import constraint_met
from acldt_opt.analysis.robust_evaluator import RobustEvaluator
from acldt_opt.analysis.transient import TransientConfig
from acldt_opt.cli import main
from acldt_opt.errors import UsageError
from acldt_opt.optimize.feasibility import restore_feasibility
from acldt_opt.optimize.methods import make_problem, run_method
from acldt_opt.robustness.design import run_design
from plant_sim.schema import DataError

CFG = TransientConfig(noise=False)
OFF = [c for c in condition_names() if c != NOMINAL]


def _violations(each: dict) -> list[str]:
    return [f"{m} at {c}" for c, r in each.items() for m, ok in r["constraints_met"].items() if not ok]


# --- ROB-8: the off-nominal constraint values are data -------------------------------------------


def test_the_study_set_is_the_worst_case_trajectory_allowance():
    # spec §6: cases 5-6 (Q = 6000, "worst case") against cases 3-4 (Q = 4670)
    relaxed = offnominal_constraints(get_case(3).constraints, get_constraint_set("study"))
    assert relaxed.values == pytest.approx(dict(get_case(5).constraints.values), abs=1e-12)
    assert relaxed.ranges == get_case(3).constraints.ranges  # the error ranges stay the case's
    assert constraint_set_names() == ("nominal", "study")
    assert offnominal_constraints(get_case(1).constraints, get_constraint_set("nominal")) == get_case(1).constraints


def test_constraint_sets_are_validated():
    with pytest.raises(DataError, match=r"\[constraints.nominal\] is reserved"):
        load_constraint_sets("[condition.x]\nq_pct = 1.0\n[constraints.nominal]\ngml_db = 1.0\n")
    with pytest.raises(DataError, match="gml"):
        load_constraint_sets("[condition.x]\nq_pct = 1.0\n[constraints.loose]\ngml = 1.0\n")
    with pytest.raises(DataError, match="out of range"):
        load_constraint_sets("[condition.x]\nq_pct = 1.0\n[constraints.loose]\npmr_deg = 40.0\n")
    with pytest.raises(UsageError, match="known: nominal, study"):
        get_constraint_set("loose")


def test_referred_worst_margins_are_met_exactly_when_every_condition_meets_its_own():
    case = get_case(3)
    ev = RobustEvaluator(case, cfg=CFG, constraint_set="study")
    tables = [ev.table(case.point(p).params) for p in ("initial", "final")]
    for worst, each in zip(ev.margins(tables), ev.margins_each(tables)):
        for m in MARGINS:
            own = all(constraint_met(m, getattr(e, m), ev.constraints[c]) for c, e in zip(ev.conditions, each))
            assert constraint_met(m, getattr(worst, m), case.constraints) == own, m
    assert ev.constraints[NOMINAL] == case.constraints  # nominal keeps the case's own values


# --- ROB-9: the feasibility phase ------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_the_feasibility_phase_makes_every_published_start_feasible(n):
    """Each published initial point violates the nominal constraint values at some off-nominal
    condition; the phase (frequency runs only) reaches a point meeting every one at every condition."""
    problem = make_problem("sqp", n, cfg=CFG, robust="worst")
    x0 = problem.x0()
    assert not problem.frequency(x0).all_met(problem)
    phase = restore_feasibility(problem, x0)
    assert phase.feasible and phase.worst >= 0.0 and phase.start_worst < 0.0
    assert problem.count.transient == 0  # margins only
    rows = problem.excess_rows(phase.x)  # every condition against its own constraint values
    assert np.all(rows + 0.8 * problem.ranges >= -1e-9)
    each = problem.evaluator.evaluate_each(problem.design(phase.x))
    assert _violations(each) == []


def test_from_the_plain_start_the_robust_sqp_stays_infeasible():
    """What the phase is for: without it the SQP never accepts a step (its corrections cannot restore
    GML 2.1 dB short under high aero) and ends infeasible."""
    problem = make_problem("sqp", 5, cfg=CFG, robust="worst")
    res = run_design(problem, "sqp", starts=("start",), feasibility="off", max_major=3)
    assert not res.final.all_met(problem)
    assert res.extra["feasibility"] == {"ran": False}


# --- ROB-10: the robust design meets its constraints everywhere; the nominal-only one does not ------


@pytest.fixture(scope="module")
def case5_designs():
    nominal = make_problem("sqp", 5, cfg=CFG)
    rn = run_method(nominal, "sqp")
    robust = make_problem("sqp", 5, cfg=CFG, robust="worst")
    rr = run_design(robust, "sqp", starts=("start",), max_major=6)
    return robust, rn, rr


def test_the_robust_design_meets_the_constraints_at_every_condition(case5_designs):
    robust, _, rr = case5_designs
    assert rr.extra["feasibility"]["ran"] and rr.extra["feasibility"]["feasible"]
    each = robust.evaluator.evaluate_each(robust.design(rr.final.x))
    assert set(each) == set(condition_names())
    for c, r in each.items():
        for m, ok in r["constraints_met"].items():
            v, cons = r["margins"][m], robust.evaluator.constraints[c]
            assert ok and constraint_met(m, v, cons), f"{m} at {c}: {v}"
    # the cost it minimised is the worst Max alpha_eff over the conditions
    assert rr.final.cost == pytest.approx(max(r["max_alpha_eff_deg"] for r in each.values()), rel=1e-9)
    assert np.isfinite(rr.final.cost)  # not diverged


def test_the_nominal_only_design_violates_them_somewhere(case5_designs):
    robust, rn, _ = case5_designs
    assert rn.final.all_met(make_problem("sqp", 5, cfg=CFG))  # it meets the nominal constraints ...
    each = robust.evaluator.evaluate_each(robust.design(rn.final.x))
    assert each[NOMINAL]["all_constraints_met"]
    assert any(f.endswith(tuple(OFF)) for f in _violations(each))  # ... but not off-nominal


def test_the_result_reports_the_true_start_and_every_start(case5_designs):
    robust, _, rr = case5_designs
    np.testing.assert_array_equal(rr.initial.x, robust.x0())  # not the feasibility phase's end
    assert [s["start"] for s in rr.extra["starts"]] == ["start"] and rr.extra["chosen_start"] == "start"
    assert rr.evaluations["frequency"] >= rr.extra["feasibility"]["frequency_runs"]


def test_the_acldt_runs_from_the_feasibility_phase_too():
    problem = make_problem("acldt", 5, cfg=CFG, robust="worst")
    res = run_design(problem, "acldt", starts=("start",), max_major=1, basis_rule="conditioned")
    assert res.extra["feasibility"]["feasible"] and res.final.all_met(problem)


# --- ROB-11: the command line: bad input is exit 2 with a clear message --------------------------


@pytest.mark.parametrize("argv,message", [
    (["optimize", "--case", "3", "--conditions", "high_aero"], "add --robust"),
    (["optimize", "--case", "3", "--robust-cost", "nominal"], "add --robust"),
    (["optimize", "--case", "3", "--robust", "--condition", "high_aero"], "do not give --condition"),
    (["optimize", "--case", "3", "--robust", "--conditions", "sideways"], "invalid choice: 'sideways'"),
    (["optimize", "--case", "3", "--robust", "--offnominal-constraints", "loose"], "invalid choice: 'loose'"),
    (["optimize", "--case", "3", "--robust", "--starts", "anywhere"], "invalid choice: 'anywhere'"),
    (["report", "--robust-design"], "give --robustness"),
    (["report", "--robustness", "--robust-method", "acldt"], "add --robust-design"),
])
def test_robust_design_usage_errors_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_make_problem_refuses_robust_settings_without_robust():
    with pytest.raises(UsageError, match="give --robust"):
        make_problem("sqp", 3, conditions=["high_aero"])
    with pytest.raises(UsageError, match="no off-nominal condition 'sideways'"):
        make_problem("sqp", 3, robust="worst", conditions=["sideways"])


# --- ROB-12: the JSON of a robust run ----------------------------------------------------------------


def test_robust_optimize_json_names_conditions_constraints_and_per_condition_results(capsys):
    code = main(["optimize", "--case", "5", "--method", "sqp", "--robust", "--conditions", "high_aero", "low_thrust",
                 "--offnominal-constraints", "study", "--starts", "start", "--max-major", "3", "--no-noise",
                 "--json", "--quiet"])
    out = json.loads(capsys.readouterr().out)
    r = out["robust"]
    assert r["conditions"] == ["nominal", "high_aero", "low_thrust"] and r["cost"] == "worst"
    assert r["constraint_set"] == "study" and r["relaxation"]["gml"] == 0.35
    assert r["constraints"]["nominal"] == dict(get_case(5).constraints.values)
    assert r["constraints"]["high_aero"]["gml"] == pytest.approx(5.75 - 0.35)
    assert set(r["ranges"]) == set(get_case(5).constraints.values)
    for design in ("initial", "final"):
        s = r[design]
        assert set(s["per_condition"]) == set(r["conditions"])
        for e in s["per_condition"].values():
            assert set(e) >= {"max_alpha_deg", "max_alpha_eff_deg", "load_factor", "margins", "constraints_met",
                              "all_constraints_met", "closed_loop_stable"}
            assert set(e["margins"]) == set(MARGINS)
        assert s["worst_max_alpha_eff_deg"] == max(e["max_alpha_eff_deg"] for e in s["per_condition"].values())
        assert isinstance(s["not_met"], list) and s["all_constraints_met"] == (s["not_met"] == [])
    assert r["initial"]["not_met"] and r["final"]["all_constraints_met"]
    assert out["feasibility"]["ran"] and out["feasibility"]["feasible"]
    assert out["chosen_start"] == "start" and out["starts"][0]["final_all_constraints_met"]
    assert out["final"]["max_alpha_deg"] == pytest.approx(r["final"]["worst_max_alpha_eff_deg"], rel=1e-9)
    assert code == 0


# --- ROB-13: the report section: robust vs nominal-only -----------------------------------------------


def test_the_robustness_report_compares_robust_and_nominal_only_designs(tmp_path, capsys):
    code = main(["report", "--robustness", "--robust-design", "--cases", "6", "--max-major", "3", "--quiet",
                 "--out", str(tmp_path)])
    assert code == 0, capsys.readouterr().err
    md = (tmp_path / "robustness.md").read_text(encoding="utf-8")
    assert "## Robust vs nominal-only design (sqp" in md and "### Case 6" in md
    assert (tmp_path / "robust_design.png").stat().st_size > 10_000
    doc = json.loads((tmp_path / "robustness.json").read_text(encoding="utf-8"))["robust_design"]
    assert doc["conditions"] == list(condition_names()) and doc["noise"] is False
    rows = {r["design"]: r for r in doc["rows"]}
    assert list(rows) == ["initial", "nominal-only", "robust"]
    assert rows["robust"]["all_constraints_met"] and rows["robust"]["worst_excess_ranges"] >= 0.0
    assert not rows["nominal-only"]["all_constraints_met"] and rows["nominal-only"]["worst_excess_ranges"] < 0.0
    for r in rows.values():  # the table has every condition of every design
        for c in condition_names():
            assert f"| {r['design']} | {c} |" in md


def test_each_starts_record_is_its_own_not_the_whole_designs():
    """The chosen start's entry in ``starts`` gives that run's own counts and start cost, not the
    design's totals (which are overwritten on the chosen run's result after the runs)."""
    problem = make_problem("acldt", 3, cfg=CFG, robust="worst")
    res = run_design(problem, "acldt", starts=("start", "published-final"), max_major=1, basis_rule="conditioned")
    per, total = res.extra["starts"], res.evaluations
    assert [s["start"] for s in per] == ["start", "published-final"] and sum(s["chosen"] for s in per) == 1
    for s in per:
        assert 0 < s["evaluations"]["transient"] < total["transient"], s["start"]
        assert s["wall_s"] < res.wall_s
    assert sum(s["evaluations"]["transient"] for s in per) <= total["transient"]
    problem.reset()
    for s, x in zip(per, (problem.x0(), problem.x0("final"))):
        assert s["start_cost_deg"] == pytest.approx(problem.evaluate(x).cost, rel=1e-12), s["start"]
