"""The ACLDT (spec §5) piece by piece: the inner loop on a linear problem, the termination rule on
scripted cost sequences, the minor-loop acceptance rule, the MLPL bounds, and one whole run on a
real case (few major loops, to keep CI fast)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from acldt_opt.errors import OptionsError
from acldt_opt.optimize.acldt import (
    LOAD_RELIEF_GAINS,
    STUDY_BASIS_RULE,
    AcldtOptions,
    Termination,
    admissible_bases,
    conditioned_basis,
    inner_loop,
    linear_optimiser,
    lp_bounds,
    met_within,
    minor_accept,
    run_acldt,
    start_bases,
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
    res = run_acldt(P, options=AcldtOptions(max_major=3), log=lines.append)  # the default: one run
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
    # accepted minor loops give (more met) or (as many, lower cost); a major loop may end worse only
    # by its last minor loop, one with as many constraints met and no lower cost that is kept
    # (equal_not_lower="keep"), which the termination rule then judges
    _, res, _ = case1_run
    rank = [(-row["constraints_met"], row["max_alpha_deg"]) for row in res.history]
    for k, (a, b) in enumerate(itertools.pairwise(rank), start=1):
        minors = [r for r in res.trace if r["major"] == k and r["minor"] is not None]
        assert all(r["outcome"] != "rejected: fewer constraints met" or r is minors[-1] for r in minors)
        if b > a:
            assert b[0] == a[0] and minors[-1]["outcome"] == "rejected: Max alpha not lower"


def test_the_trace_has_every_minor_and_major_loop_with_predicted_and_achieved_changes(case1_run):
    P, res, _ = case1_run
    majors = [r for r in res.trace if r["minor"] is None]
    assert [r["major"] for r in majors] == list(range(1, len(res.history)))
    assert majors[-1]["decision"] == res.stop_reason
    for r in res.trace:
        if r["minor"] is None:
            continue
        assert 1 <= r["minor"] <= 6 and r["mlpl_pct"] == pytest.approx(1 + r["minor"])
        assert len(r["basis"]) == len(P.margins)
        assert set(r["predicted"]) == set(r["achieved"]) == {"max_alpha", *P.margins}
        assert set(r["bounds_hit"]) <= set(r["step_pct"]) | set(P.names)
        assert all(b in ("MLPL up", "MLPL down", "absx_up", "absx_lo") for b in r["bounds_hit"].values())
    accepted = [r for r in res.trace if r["minor"] is not None and r["outcome"] == "accepted"]
    assert accepted and all(r["achieved"]["max_alpha"] < 0 for r in accepted)


def test_the_basis_rule_takes_the_best_conditioned_set_without_the_load_relief_gains():
    names = ["k_f", "zero", "pole1", "kv_lr", "kd_lr"]
    # k_f and zero move the two margins identically (collinear); kv_lr and kd_lr are the strongest
    A = np.array([[1.0, 1.0, 0.2, 5.0, 4.0], [1.0, 1.0, -0.9, -5.0, 4.0]])
    B = conditioned_basis(names, A, np.ones(5, bool))
    assert not {names[j] for j in B} & set(LOAD_RELIEF_GAINS)
    assert names[B[1]] == "pole1" and names[B[0]] in ("k_f", "zero")
    # an unusable variable (its perturbed run diverged) is never chosen
    B2 = conditioned_basis(names, A, np.array([True, True, False, True, True]))
    assert B2 == [0, 1]


def test_admissible_bases_are_every_nonsingular_set_without_the_gains_best_conditioned_first():
    names = ["k_f", "zero", "pole1", "kv_lr", "kd_lr"]
    A = np.array([[1.0, 1.0, 0.2, 5.0, 4.0], [1.0, 1.0, -0.9, -5.0, 4.0]])  # k_f, zero collinear
    sets = admissible_bases(names, A, np.ones(5, bool))
    assert sets[0] == conditioned_basis(names, A, np.ones(5, bool))
    assert sorted(map(tuple, sets)) == [(0, 2), (1, 2)]  # {k_f, zero} is singular; no gain anywhere
    q = [np.linalg.svd(A[:, c], compute_uv=False)[-1] for c in sets]
    assert q == sorted(q, reverse=True)


def test_the_load_relief_gains_step_floors_are_the_largest_magnitude_of_the_published_designs():
    # the rule of acldt.toml (docs/optimizer.md choice 10): not a per-case setting, the data's own size
    from acldt_opt.analysis.cases import get_case

    P = Problem(2)
    for g in LOAD_RELIEF_GAINS:
        biggest = max(abs(pt.params[g]) for n in range(1, 7) for pt in get_case(n).points.values())
        assert P.floor[P.names.index(g)] == pytest.approx(biggest, rel=1e-3), g


@pytest.fixture(scope="module")
def every_basis_run():
    P = Problem(1)
    heard: list[dict] = []
    res = run_acldt(P, options=AcldtOptions(max_major=2, search="every"), history=heard)
    return P, res, heard


def test_the_default_is_one_run_from_the_studys_basis_rule(every_basis_run):
    # ACLDT as the study ran it (docs/optimizer.md, "ACLDT as the study ran it"): one run, its initial
    # basis the best-conditioned set without the load-relief gains at the first linearisation
    P, every, _ = every_basis_run
    assert (AcldtOptions().search, AcldtOptions().basis_rule) == ("single", STUDY_BASIS_RULE)
    assert STUDY_BASIS_RULE == "conditioned"
    heard: list[dict] = []
    res = run_acldt(P, options=AcldtOptions(max_major=2), history=heard)
    s = res.extra["search"]
    assert (s["name"], s["runs"], s["project_extension"], s["basis_rule"]) == ("single", 1, False, "conditioned")
    assert s["label"].startswith("single (study basis rule: ")
    assert "basis_starts" not in res.extra and "chosen_basis_start" not in res.extra
    # one run: its rows only, untagged, one per major loop after the start
    assert heard == res.history and all("start" not in row for row in heard)
    assert s["major_loops"] == len(res.history) - 1 == sum(r["minor"] is None for r in res.trace)
    rule = [P.names[j] for j in start_bases(P, P.x0())[0]]
    assert s["initial_basis"] == rule == res.trace[0]["basis"] and not set(rule) & set(LOAD_RELIEF_GAINS)
    # the every-basis search's first start is this very run (its best-conditioned basis), and the
    # search keeps a final no worse than it
    first = every.extra["basis_starts"][0]
    assert first["basis"] == rule and first["major_loops"] == s["major_loops"]
    assert float.hex(first["final_max_alpha_deg"]) == float.hex(res.final.cost)
    assert first["evaluations"] == res.evaluations
    assert every.final.cost <= res.final.cost
    # deterministic: the same run again is the same run
    again = run_acldt(P, options=AcldtOptions(max_major=2))
    assert float.hex(again.final.cost) == float.hex(res.final.cost) and again.evaluations == res.evaluations
    np.testing.assert_array_equal(again.final.x, res.final.x)
    assert again.trace == res.trace


@pytest.mark.parametrize("options,message", [
    ({"basis_rule": "every"}, "search='every'"),
    ({"search": "all"}, "'single' or 'every'"),
    ({"search": "every", "basis_rule": "data"}, "left at its default with search='every'"),
])
def test_search_and_basis_rule_refuse_what_they_cannot_do(options, message):
    with pytest.raises(OptionsError, match=message):
        AcldtOptions(**options)


def test_every_basis_runs_acldt_once_from_each_admissible_basis_and_keeps_the_best(every_basis_run):
    P, res, heard = every_basis_run
    starts = res.extra["basis_starts"]
    assert len(starts) >= 10  # case 1: 4 constraints, 6 variables other than the gains (15 sets)
    # named as the project's extension, with its runs and the winning run's major loops
    s, k = res.extra["search"], res.extra["chosen_basis_start"]
    assert (s["name"], s["project_extension"], s["runs"], s["chosen_run"]) == ("every", True, len(starts), k)
    assert s["label"] == f"every (project extension: {len(starts)} bases, best kept)"
    assert s["major_loops"] == starts[k - 1]["major_loops"] == len(res.history) - 1
    assert s["major_loops_all_runs"] == sum(st["major_loops"] for st in starts)
    assert s["chosen_run_evaluations"] == starts[k - 1]["evaluations"] and s["initial_basis"] == starts[k - 1]["basis"]
    assert len({tuple(st["basis"]) for st in starts}) == len(starts)
    assert all(not set(st["basis"]) & set(LOAD_RELIEF_GAINS) for st in starts)
    met = [st["final_max_alpha_deg"] for st in starts if st["all_constraints_met"]]
    chosen = starts[res.extra["chosen_basis_start"] - 1]
    assert chosen["all_constraints_met"] and chosen["final_max_alpha_deg"] == min(met) == res.final.cost
    assert res.final.all_met(P)
    # each start is a whole single-basis run: the same run alone ends where the search's did
    alone = run_acldt(P, options=AcldtOptions(max_major=2), basis=chosen["basis"])
    assert float.hex(alone.final.cost) == float.hex(res.final.cost)
    assert alone.evaluations == chosen["evaluations"]
    # the evaluations are the whole search's: every start plus the first linearisation
    for k in ("frequency", "transient"):
        assert res.evaluations[k] > sum(st["evaluations"][k] for st in starts)
    # the caller's history heard every start's rows, tagged; the result's history is the chosen run's
    assert {row["start"] for row in heard} == set(range(1, len(starts) + 1))
    assert [r for r in heard if r["start"] == res.extra["chosen_basis_start"]] == [
        {**r, "start": res.extra["chosen_basis_start"]} for r in res.history]


def test_inner_loop_to_the_constraint_restores_a_margin_inside_its_range_and_keeps_its_best_iterate():
    A, x0, _h0, excess, calls = _linear(h0=(-0.02, 0.5, -0.01))
    m, n = A.shape
    args = (A, list(range(m)), np.full(m, 0.05), _scale, np.full(n, -1e9), np.full(n, 1e9), np.ones(n, bool))
    h0 = np.array([-0.02, 0.5, -0.01])  # both violated margins inside their ranges
    x, h, *_ = inner_loop(excess, x0, h0, *args, AcldtOptions(inner_target="constraint"))
    np.testing.assert_allclose(h, [0.0, 0.5, 0.0], atol=1e-12)  # back on the constraints
    x_r, h_r, *_ = inner_loop(excess, x0, h0, *args, AcldtOptions(inner_target="range"))
    np.testing.assert_array_equal(x_r, x0)  # the range target leaves them on the edge's side
    # a margin function the Newton step makes worse: the inner loop returns its start
    worse = lambda xx: h0 - 3.0 * np.abs(A @ (xx - x0))  # noqa: E731
    x_w, h_w, *_ = inner_loop(worse, x0, h0, *args, AcldtOptions(inner_target="constraint"))
    np.testing.assert_array_equal(x_w, x0)
    np.testing.assert_array_equal(h_w, h0)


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


# --- the six cases (slow; the brentq refinement opt-in: -m optin; `acldt report` shows the same) ----------------------


def _study_target(case: int) -> float:
    """The issue's target: the study's improvement minus 5 points (cases 5-6, no published final: 45 %)."""
    from acldt_opt.analysis.cases import get_case

    pts = get_case(case).points
    z0 = pts["initial"].published.get("max_alpha_deg")
    z1 = pts["final"].published.get("max_alpha_deg") if "final" in pts else None
    return 45.0 if z1 is None else 100.0 * (z0 - z1) / z0 - 5.0


class _SixCases:
    """ACLDT on every case, per margin refinement and search (``single``: as the study ran it, the
    default; ``every``: the project's every-basis search), run once when first asked for."""

    def __init__(self) -> None:
        self.runs: dict[tuple[str, str, int], tuple] = {}

    def __getitem__(self, key: tuple[str, str, int]):
        from acldt_opt.analysis.cases import get_case
        from acldt_opt.analysis.evaluator import InProcessEvaluator

        if key not in self.runs:
            refine, search, n = key
            P = Problem(get_case(n), evaluator=InProcessEvaluator(get_case(n), None, refine=refine))
            self.runs[key] = (P, run_acldt(P, options=AcldtOptions(search=search)))
        return self.runs[key]


@pytest.fixture(scope="module")
def six_cases():
    """ACLDT on every case, one run (as the study ran it, ~3 s for the six cases) and from every
    admissible initial basis (~40 s), on both margin refinements (the batched one ACLDT runs on, and
    the brentq reference, ~11 min, opt-in)."""
    return _SixCases()


slow = pytest.mark.optin  # ~11 min: -m optin


@pytest.mark.slow
@pytest.mark.parametrize("search", ["single", "every"])
@pytest.mark.parametrize("refine", ["batch", pytest.param("scalar", marks=slow)])
def test_six_cases_improve_by_the_study_minus_five_points_with_every_constraint_met(six_cases, refine, search):
    for n in range(1, 7):
        P, res = six_cases[refine, search, n]
        improvement = 100.0 * (res.initial.cost - res.final.cost) / res.initial.cost
        assert res.final.all_met(P), (refine, search, n)
        assert improvement >= _study_target(n), (refine, search, n, improvement)
        if search == "every":  # the search is no worse than the study's one run on any case
            assert res.final.cost <= six_cases[refine, "single", n][1].final.cost, (refine, n)


@pytest.mark.slow
def test_the_alternative_load_relief_beats_the_conventional_on_every_pair(six_cases):
    # the study: 6-13 % on each pair of otherwise equal cases (1/2, 3/4, 5/6); here the project's
    # every-basis search reaches the far family of alternative designs (docs/optimizer.md)
    for conv, alt in ((1, 2), (3, 4), (5, 6)):
        zc, za = (six_cases["batch", "every", n][1].final.cost for n in (conv, alt))
        assert za < zc, (conv, alt, zc, za)


@pytest.mark.slow
@pytest.mark.parametrize("search", ["single", "every"])
def test_the_modern_optimiser_ends_below_acldt_on_at_least_four_of_six_cases(six_cases, search):
    from acldt_opt.optimize.methods import make_problem
    from acldt_opt.report import MODERN_OPTIONS
    from acldt_opt.robustness.design import run_design

    lower = fewer = 0
    for n in range(1, 7):
        problem = make_problem("sqp", n)
        res = run_design(problem, "sqp", starts=("start",), **MODERN_OPTIONS)  # as the report runs it
        a = six_cases["batch", search, n][1]
        assert res.final.all_met(problem), n
        lower += res.final.cost < a.final.cost
        fewer += res.evaluations["transient"] < a.evaluations["transient"]
    # on 4 of 6 against both: the project's every-basis search (15-21 runs, the best kept) and ACLDT as
    # the study ran it (one run), not cases 1 and 2 on issue 23's vehicle as refitted at 6f6f692. One run
    # is a draw between two families of designs; from the study's basis it now reaches the far one on
    # cases 1 and 2 (on one BLAS thread and on two), which the SQP, a local method from the published
    # start, does not (before that refit it ended below the one run on 6 of 6; docs/optimizer.md, OPZ-11)
    assert lower >= 4, (search, lower)
    if search == "every":  # the search spends 15-21 runs' transients; the study's one run is ~SQP's cost
        assert fewer == 6


@slow
def test_six_case_finals_are_similar_on_both_margin_refinements(six_cases):
    # the rules take the margins off the edges of their error ranges: a 2e-8 change no longer
    # re-rolls the final by -19 %...+27 % (docs/optimizer.md); within 10 % on every case (the search)
    for n in range(1, 7):
        a, b = six_cases["scalar", "every", n][1].final.cost, six_cases["batch", "every", n][1].final.cost
        assert abs(a - b) / min(a, b) < 0.10, (n, a, b)
