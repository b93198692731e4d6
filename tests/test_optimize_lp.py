"""The bounded modified simplex (``acldt_opt.optimize.lp``) on small problems with known optima,
compared with ``scipy.optimize.linprog`` (HiGHS)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from acldt_opt.optimize.lp import basic_solution, bounded_simplex, cost_gradients


def test_textbook_problem_with_a_slack_reaches_the_known_vertex():
    # min −x1 − 2·x2  s.t.  x1 + x2 ≤ 4 (slack s),  0 ≤ x ≤ 3   →  x = (1, 3), cost −7
    c = np.array([-1.0, -2.0, 0.0])
    E = np.array([[1.0, 1.0, 1.0]])
    z0 = np.array([0.5, 0.5, 3.0])  # interior start, slack basic
    res = bounded_simplex(c, E, z0, lo=[0, 0, 0], up=[3, 3, np.inf], basis=[2])
    assert res.status == "optimal"
    np.testing.assert_allclose(res.z, [1.0, 3.0, 0.0], atol=1e-12)
    assert c @ res.z == pytest.approx(-7.0)


def test_the_cost_gradient_is_the_studys_formula():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 6))
    c = rng.normal(size=6)
    B = [0, 2, 4]
    d = cost_gradients(c, A, B)
    dcdx = c[B]
    for i in (1, 3, 5):  # dcdx·(−A⁻¹a_i) + c_i
        assert d[i] == pytest.approx(dcdx @ (-np.linalg.solve(A[:, B], A[:, i])) + c[i])
    np.testing.assert_array_equal(d[B], 0.0)


def test_the_step_stops_where_a_basic_variable_reaches_its_bound_and_it_leaves():
    # one constraint x0 + x1 = 1, x0 basic in [0, 0.6]; moving x1 up (cost −1) drives x0 down to 0
    c = np.array([0.0, -1.0])
    E = np.array([[1.0, 1.0]])
    res = bounded_simplex(c, E, z0=[0.5, 0.5], lo=[0.0, 0.0], up=[0.6, 2.0], basis=[0])
    assert res.exchanges[0].entering == 1 and res.exchanges[0].leaving == 0
    np.testing.assert_allclose(res.z, [0.0, 1.0])
    assert res.basis == [1]


def test_a_bound_flip_keeps_the_basis():
    # x1's own bound (0.7) comes before x0's bound: x1 stays non-basic at its upper bound
    c = np.array([0.0, -1.0])
    E = np.array([[1.0, 1.0]])
    res = bounded_simplex(c, E, z0=[0.5, 0.5], lo=[0.0, 0.0], up=[1.0, 0.7], basis=[0])
    assert res.exchanges[0].leaving is None and res.basis == [0]
    np.testing.assert_allclose(res.z, [0.3, 0.7])


def _random_lp(seed: int, m: int, n: int, slack: bool):
    """A feasible LP E·z = b, lo ≤ z ≤ up with an interior start z0 and a basis."""
    rng = np.random.default_rng(seed)
    H = rng.normal(size=(m, n))
    lo = -rng.uniform(0.2, 2.0, n)
    up = rng.uniform(0.2, 2.0, n)
    x0 = lo + rng.uniform(0.3, 0.7, n) * (up - lo)
    c = rng.normal(size=n)
    if slack:  # H·x − s = −h0 with s ≥ 0: the ACLDT's inequality form, started at x = 0
        h0 = rng.uniform(0.1, 1.0, m)
        E = np.hstack([H, -np.eye(m)])
        z0 = np.concatenate([np.zeros(n), h0])
        lo = np.concatenate([lo, np.zeros(m)])
        up = np.concatenate([up, np.full(m, np.inf)])
        c = np.concatenate([c, np.zeros(m)])
        basis = list(range(n, n + m))  # the slacks: feasible at once
    else:  # z0 interior, so E·z0 = b is feasible for any non-singular basis
        E = H
        z0 = x0
        basis = [int(i) for i in rng.choice(n, m, replace=False)]
    b = E @ z0
    return c, E, b, z0, lo, up, basis


def _linprog(c, E, b, lo, up):
    bounds = [(a, None if not np.isfinite(b) else b) for a, b in zip(lo, up, strict=True)]
    r = linprog(c, A_eq=E, b_eq=b, bounds=bounds, method="highs")
    assert r.status == 0
    return r.fun


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("m,n", [(1, 3), (2, 5), (4, 7), (5, 9)])
def test_optimum_equals_linprog_on_random_equality_problems(seed, m, n):
    c, E, b, z0, lo, up, basis = _random_lp(seed, m, n, slack=False)
    res = bounded_simplex(c, E, z0, lo, up, basis)
    assert res.status == "optimal"
    np.testing.assert_allclose(E @ res.z, b, atol=1e-9)
    assert np.all(res.z >= lo - 1e-12) and np.all(res.z <= up + 1e-12)
    assert c @ res.z == pytest.approx(_linprog(c, E, b, lo, up), abs=1e-9)


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("m,n", [(4, 7), (5, 9)])
def test_optimum_equals_linprog_with_inequality_slacks(seed, m, n):
    c, E, b, z0, lo, up, basis = _random_lp(seed, m, n, slack=True)
    res = bounded_simplex(c, E, z0, lo, up, basis)
    assert res.status == "optimal"
    assert c @ res.z == pytest.approx(_linprog(c, E, b, lo, up), abs=1e-9)


def test_degenerate_start_with_a_basic_variable_on_its_bound():
    # x0 basic and already at its lower bound 0: the first exchange has a zero step
    c = np.array([0.0, -1.0, -0.5])
    E = np.array([[1.0, 1.0, 1.0]])
    res = bounded_simplex(c, E, z0=[0.0, 0.5, 0.5], lo=[0.0, 0.0, 0.0], up=[1.0, 1.0, 1.0], basis=[0])
    assert res.status == "optimal"
    assert c @ res.z == pytest.approx(_linprog(c, E, E @ [0.0, 0.5, 0.5], [0, 0, 0], [1, 1, 1]))


def test_a_refused_exchange_is_undone_and_not_invited_again():
    c, E, b, z0, lo, up, basis = _random_lp(5, 2, 5, slack=False)
    seen = []

    def verify(z):
        seen.append(z.copy())
        return len(seen) != 1  # refuse the first exchange only

    res = bounded_simplex(c, E, z0, lo, up, basis, verify=verify)
    first = res.exchanges[0]
    assert not first.accepted
    assert all(e.entering != first.entering for e in res.exchanges[1:])
    np.testing.assert_allclose(E @ res.z, b, atol=1e-9)
    assert c @ res.z <= c @ z0 + 1e-12
    assert res.status in ("optimal", "refused")


def test_basic_solution_solves_for_the_basic_variables():
    rng = np.random.default_rng(0)
    E = rng.normal(size=(2, 4))
    b = rng.normal(size=2)
    z = basic_solution(E, b, [1, 3], np.array([0.3, 99.0, -0.2, 99.0]))
    np.testing.assert_allclose(E @ z, b)
    assert z[0] == 0.3 and z[2] == -0.2


def test_a_singular_basis_is_refused():
    E = np.array([[1.0, 2.0, 1.0], [2.0, 4.0, 0.0]])
    with pytest.raises(ValueError, match="singular"):
        bounded_simplex(np.ones(3), E, np.zeros(3), -np.ones(3), np.ones(3), basis=[0, 1])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(1, 4), extra=st.integers(1, 4))
def test_property_feasible_and_never_worse_than_the_start(seed, m, extra):
    c, E, b, z0, lo, up, basis = _random_lp(seed, m, m + extra, slack=False)
    res = bounded_simplex(c, E, z0, lo, up, basis)
    np.testing.assert_allclose(E @ res.z, b, atol=1e-8)
    assert np.all(res.z >= lo - 1e-12) and np.all(res.z <= up + 1e-12)
    assert c @ res.z <= c @ z0 + 1e-12
    assert c @ res.z == pytest.approx(_linprog(c, E, b, lo, up), abs=1e-8)
