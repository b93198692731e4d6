"""The margins the study did not have (docs/true_margins.md, TRU-*): true gain margins over the
whole frequency range, the delay margin and the symmetric disk margin, each checked independently
on the exact sampled closed loop's eigenvalues."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from acldt_opt.analysis.cases import CASE_NUMBERS, get_case
from acldt_opt.analysis.evaluator import InProcessEvaluator
from acldt_opt.analysis.margins import constraints_met
from acldt_opt.analysis.true_margins import GainLoop, true_margins, warnings

POINTS = [(n, p) for n in CASE_NUMBERS for p in ("initial", "final") if p in get_case(n).points]


@pytest.fixture(scope="module")
def results():
    out = {}
    for n, p in POINTS:
        case = get_case(n)
        ev = InProcessEvaluator(case)
        table = ev.table(case.point(p).params)
        out[(n, p)] = (ev, table, ev.margins([table])[0], true_margins(ev.engine, table))
    return out


@pytest.mark.parametrize("n,point", POINTS)
def test_true_gain_margins_put_the_closed_loop_on_the_stability_boundary(results, n, point):
    ev, table, _, tm = results[(n, point)]
    loop = GainLoop(ev.engine, table)
    assert loop.radius(1.0) < 1.0
    for db in (tm.gain_up_db, tm.gain_down_db):
        k = 10 ** (db / 20)
        assert loop.radius(k * (1 - 1e-3) if db > 0 else k * (1 + 1e-3)) < 1.0  # just inside: stable
        assert loop.radius(k * (1 + 1e-3) if db > 0 else k * (1 - 1e-3)) > 1.0  # just beyond: unstable
    assert tm.gain_up_db > 0 > tm.gain_down_db


@pytest.mark.parametrize("n,point", POINTS)
def test_the_disk_margin_is_where_a_perturbed_loop_has_a_root_on_the_unit_circle(results, n, point):
    """Independent check: the critical perturbation f = −1/L(ω*) lies on the disk's boundary, and the
    closed loop with its gain multiplied by that complex f has an eigenvalue at e^{jω*T}."""
    ev, table, _, tm = results[(n, point)]
    d = tm.disk
    L = complex(ev.engine.loop(table, np.array([d.omega]))[0])
    f = -1.0 / L
    delta = (f - 1) / (f + 1)
    assert abs(delta) == pytest.approx(d.alpha / 2, rel=1e-9)
    lam = GainLoop(ev.engine, table).eigenvalues(f)
    target = cmath.exp(1j * d.omega * ev.engine.T)
    assert np.min(np.abs(lam - target)) < 1e-6
    # the guaranteed ranges follow from α
    assert d.gain_db[1] == pytest.approx(20 * math.log10((1 + d.alpha / 2) / (1 - d.alpha / 2)))
    assert d.phase_deg == pytest.approx(math.degrees(2 * math.atan(d.alpha / 2)))


@pytest.mark.parametrize("n,point", POINTS)
def test_the_delay_margin_puts_the_delayed_loop_through_minus_one(results, n, point):
    ev, table, _, tm = results[(n, point)]
    w, tau = tm.delay_omega, tm.delay_margin_s
    L = complex(ev.engine.loop(table, np.array([w]))[0]) * cmath.exp(-1j * w * tau)
    assert abs(L + 1) < 1e-6
    assert 0.030 < tau < 0.060  # tens of milliseconds on every published point


def test_first_order_designs_lose_stability_to_bending_mode_2_before_the_rigid_gmh(results):
    for point in ("initial", "final"):
        _, _, m, tm = results[(2, point)]
        assert tm.gain_up_omega == pytest.approx(122.7, abs=1.0)  # the second bending mode
        assert 5.0 < tm.gain_up_db < -m.gmh
        assert any("GMH" in w for w in warnings(m, constraints_met(m, get_case(2).constraints), tm))


def test_the_first_bending_pair_sets_the_delay_margin_of_the_fourth_order_designs(results):
    for n, p in POINTS:
        if get_case(n).filter_order == 4:
            tm = results[(n, p)][3]
            assert 60.0 < tm.delay_omega < 80.0, (n, p)  # the first bending pair, 67.7–67.9 rad/s
