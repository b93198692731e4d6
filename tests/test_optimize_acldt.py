"""The ACLDT (spec §5) piece by piece: the inner loop on a linear problem, the termination rule on
scripted cost sequences, the minor-loop acceptance rule, the MLPL bounds, and one whole run on a
real case (few major loops, to keep CI fast)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from acldt_opt.optimize.acldt import (
    AcldtOptions,
    Termination,
    inner_loop,
    linear_optimiser,
    lp_bounds,
    met_within,
    minor_accept,
    run_acldt,
)
from acldt_opt.optimize.problem import Point, Problem, Sensitivities

# --- the inner loop on a linear problem -----------------------------------------------------------


def _linear(m: int = 3, n: int = 6, seed: int = 0, h0=(-0.02, 0.5, -0.01)):
    """h(x) = h0 + A·(x − x0): a linear 'margin excess' with a well-conditioned basis 0..m-1
    (default h0: two margins violated, just, one met with room)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, n))
    A[:, :m] += 3.0 * np.eye(m)
    x0 = rng.uniform(1.0, 2.0, n)
    calls = []

    def excess(x):
        calls.append(x.copy())
        return h0 + A @ (x - x0)

    h0 = np.array(h0, dtype=float)[:m]
    return A, x0, h0, excess, calls


def _scale(x):
    return np.maximum(np.abs(x), 1e-3)


def test_inner_loop_on_a_linear_problem_converges_in_one_step():
    A, x0, h0, excess, calls = _linear()
    m, n = A.shape
    opts = AcldtOptions()
    x, h, _B, _r, log = inner_loop(
        excess,
        x0,
        h0,
        A,
        list(range(m)),
        np.zeros(m),
        _scale,
        np.full(n, -1e9),
        np.full(n, 1e9),
        np.ones(n, bool),
        opts,
    )
    assert log.iterations == 1 and len(calls) == 1
    # violated margins driven onto their constraints (ΔM = constraint − margin), the met one held
    np.testing.assert_allclose(h, [0.0, 0.5, 0.0], atol=1e-12)
    assert met_within(h, np.zeros(m)).all() and not log.loosened
    # only basic variables moved
    np.testing.assert_array_equal(x[m:], x0[m:])


def test_inner_loop_in_equality_mode_puts_every_margin_on_its_constraint():
    A, x0, h0, excess, _ = _linear(h0=(-0.002, 0.05, -0.001))
    m, n = A.shape
    _x, h, *_ = inner_loop(
        excess,
        x0,
        h0,
        A,
        list(range(m)),
        np.zeros(m),
        _scale,
        np.full(n, -1e9),
        np.full(n, 1e9),
        np.ones(n, bool),
        AcldtOptions(constraints="equality"),
    )
    np.testing.assert_allclose(h, 0.0, atol=1e-12)


def test_inner_loop_caps_the_step_keeps_its_direction_and_loosens_after_four_iterations():
    A, x0, h0, excess, calls = _linear(h0=(-50.0, 0.5, 0.0))  # far outside: capped steps cannot close it
    m, n = A.shape
    _x, h, _B, r, log = inner_loop(
        excess,
        x0,
        h0,
        A,
        list(range(m)),
        np.full(m, 0.05),
        _scale,
        np.full(n, -1e9),
        np.full(n, 1e9),
        np.ones(n, bool),
        AcldtOptions(),
    )
    assert log.iterations == 4
    steps = np.diff(np.vstack([x0, *calls]), axis=0)
    assert np.max(np.abs(steps) / _scale(np.vstack([x0, *calls[:-1]]))) == pytest.approx(0.05)
    # the direction is the Newton direction: the margins that were on target stay there
    np.testing.assert_allclose(h[1:], [0.5, 0.0], atol=1e-9)
    # the violated margin's range is loosened to its current error for this call only
    assert log.loosened == {0: pytest.approx(-h[0])}
    assert r[0] == pytest.approx(-h[0]) and r[1] == r[2] == 0.05


def test_inner_loop_uses_a_design_variable_instead_of_the_slack_of_a_violated_margin():
    A, x0, h0, excess, _ = _linear()
    m, n = A.shape
    basis = [0, 1, n + 2]  # margin 2's slack is basic: it would not be corrected ...
    _x, h, B, *_ = inner_loop(
        excess,
        x0,
        h0,
        A,
        basis,
        np.zeros(m),
        _scale,
        np.full(n, -1e9),
        np.full(n, 1e9),
        np.ones(n, bool),
        AcldtOptions(),
    )
    assert n + 2 not in B  # ... so a design variable is pivoted in for it
    np.testing.assert_allclose(h[[0, 2]], 0.0, atol=1e-12)


# --- termination and acceptance rules -------------------------------------------------------------


def _decisions(costs, met=None, tol=0.002):
    t = Termination(tol)
    met = met or [True] * len(costs)
    return [t.update(c, m) for c, m in zip(costs, met)]


def test_termination_converges_when_all_met_twice_and_the_improvement_is_small():
    assert _decisions([1.0, 0.9, 0.8, 0.799]) == ["continue", "continue", "continue", "converged"]


def test_termination_allows_one_rise():
    assert _decisions([1.0, 0.9, 0.95, 0.85, 0.8]) == ["continue"] * 5


def test_termination_reverts_after_two_consecutive_rises():
    assert _decisions([1.0, 0.9, 0.95, 0.97]) == ["continue", "continue", "continue", "revert"]


def test_termination_needs_consecutive_rises():
    assert _decisions([1.0, 1.1, 0.9, 1.0, 0.8]) == ["continue"] * 5


def test_termination_keeps_going_while_constraints_are_not_met():
    # tiny improvements, but the previous major loop did not meet every constraint
    assert _decisions([1.0, 0.9999, 0.9998], met=[False, False, True]) == ["continue"] * 3
    assert _decisions([1.0, 0.9999, 0.9998], met=[False, True, True]) == ["continue", "continue", "converged"]


def test_termination_a_rise_is_not_convergence():
    assert _decisions([1.0, 1.0001]) == ["continue", "continue"]


@pytest.mark.parametrize(
    "old,new,accept",
    [
        ((3, 0.5), (4, 0.9), True),  # more constraints met: continue, whatever the cost
        ((4, 0.5), (4, 0.4), True),  # as many, lower cost: continue
        ((4, 0.5), (4, 0.5), False),  # as many, not lower: restore and leave (choice, docs/optimizer.md)
        ((4, 0.5), (4, 0.6), False),
        ((4, 0.5), (3, 0.1), False),  # fewer met: restore and leave
    ],
)
def test_minor_loop_acceptance_rule(old, new, accept):
    assert minor_accept(old[0], old[1], new[0], new[1]) is accept


def test_mlpl_bounds_follow_the_spec_and_mirror_for_negative_values():
    x = np.array([2.0, -2.0, 0.001, 1.0])
    S = np.maximum(np.abs(x), np.array([0.1, 0.1, 0.1, 0.1]))
    lo = np.array([-10, -10, -10, 0.99])
    hi = np.array([10, 10, 10, 10])
    u_lo, u_up = lp_bounds(x, S, 0.05, lo, hi, np.ones(4, bool))
    xl, xu = x + u_lo * S, x + u_up * S
    assert xu[0] == pytest.approx(2.0 * 1.05) and xl[0] == pytest.approx(2.0 / 1.05)
    assert xu[1] == pytest.approx(-2.0 / 1.05) and xl[1] == pytest.approx(-2.0 * 1.05)
    assert xl[2] < 0.0 < xu[2]  # a small value can change sign (floor 0.1)
    assert xl[3] == pytest.approx(0.99) and xu[3] == pytest.approx(1.05)  # absx_lo binds
    u_lo, u_up = lp_bounds(x, S, 0.05, lo, hi, np.array([True, False, True, True]))
    assert u_lo[1] == u_up[1] == 0.0  # a variable without usable sensitivities is frozen


# --- one call of the linear optimiser on a synthetic linear problem -------------------------------


class _LinearProblem:
    """A Problem look-alike: linear margins and a linear cost in 4 variables, 2 constraints."""

    def __init__(self):
        self.names = ("a", "b", "c", "d")
        self.margins = ("gml", "pmr")
        self.sign = np.ones(2)
        self.ranges = np.full(2, 0.05)
        self.lo = np.full(4, 0.1)
        self.hi = np.full(4, 10.0)
        self.A = np.array([[1.0, 0.2, -0.5, 0.0], [0.1, 1.0, 0.0, -0.4]])
        self.c = np.array([0.1, -0.1, -1.0, -0.8])
        self.x0 = np.ones(4)

    def scale(self, x):
        return np.maximum(np.abs(x), 0.1)

    def clip(self, x):
        return np.clip(x, self.lo, self.hi)

    def frequency(self, x):
        h = np.array([0.01, 0.02]) + self.A @ (x - self.x0)
        return Point(x=np.asarray(x, float), G=h, h=h, margins=None)


def test_one_call_lowers_the_cost_within_the_mlpl_box_and_keeps_the_constraints():
    P = _LinearProblem()
    pt = P.frequency(P.x0)
    sens = Sensitivities(x=P.x0, steps=np.full(4, 0.015), dG=P.A, dZ=P.c, usable=np.ones(4, bool))
    x, _B, log = linear_optimiser(P, pt, sens, [0, 1], 0.05, AcldtOptions())
    assert P.c @ x < P.c @ P.x0
    assert np.all(x <= P.x0 * 1.05 + 1e-12) and np.all(x >= P.x0 / 1.05 - 1e-12)
    assert met_within(P.frequency(x).h, P.ranges).all()
    assert log.lp.status == "optimal"
    # the load-relief-like variables (c, d: most beneficial) entered the basis or sit on a bound
    assert all(e.accepted for e in log.lp.exchanges)


# --- one whole run on a real case -----------------------------------------------------------------


@pytest.fixture(scope="module")
def case1_run():
    P = Problem(1)
    lines = []
    res = run_acldt(P, options=AcldtOptions(max_major=3), log=lines.append)
    return P, res, lines


def test_whole_run_meets_every_constraint_and_does_not_raise_max_alpha(case1_run):
    P, res, _ = case1_run
    assert res.final.all_met(P)
    feasible = [row["max_alpha_deg"] for row in res.history if row["constraints_met"] == len(P.margins)]
    assert res.final.cost <= min(feasible) + 1e-12
    if res.initial.all_met(P):
        assert res.final.cost <= res.initial.cost
    assert np.all(res.final.x >= P.lo) and np.all(res.final.x <= P.hi)


def test_accepted_steps_never_get_worse(case1_run):
    # each major loop starts where the last ended and accepts only (more met) or (as many, lower cost)
    _, res, _ = case1_run
    rank = [(-row["constraints_met"], row["max_alpha_deg"]) for row in res.history]
    assert all(b <= a for a, b in itertools.pairwise(rank))


def test_evaluation_counts_and_the_trace(case1_run):
    P, res, lines = case1_run
    majors = len(res.history) - 1
    n = len(P.names)
    # one frequency and one transient run per free parameter per major loop, plus the minor loops
    assert res.evaluations["transient"] >= majors * n + 1
    assert res.evaluations["transient"] <= majors * (n + 6) + 1
    assert res.evaluations["frequency"] >= res.evaluations["transient"]
    text = "\n".join(lines)
    assert "== major 1" in text and "minor 1 (MLPL 2 %)" in text and "exchange:" in text
    assert len(res.history) <= 4
