"""The modern optimiser (``acldt_opt.optimize.modern``): its pieces, and a short run on a real case."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from acldt_opt.analysis.margins import Crossing, Margins
from acldt_opt.optimize.modern import ModernOptions, ScaledModel, crossing_signature, run_modern, window_peaks
from acldt_opt.optimize.problem import Problem


def test_window_peaks_take_the_largest_value_of_each_window():
    a = np.array([[0.1, 0.3, 0.2, 0.5, 0.4, 0.0, 0.9]])
    np.testing.assert_array_equal(window_peaks(a, 3), [[0.3, 0.5, 0.9]])
    np.testing.assert_array_equal(window_peaks(np.array([1.0, np.inf, 0.0]), 2), [np.inf, 0.0])


def test_the_epigraph_is_exact_the_largest_window_peak_is_max_alpha():
    rng = np.random.default_rng(1)
    a = np.abs(rng.normal(size=(4, 500)))
    assert np.array_equal(window_peaks(a, 25).max(axis=1), a.max(axis=1))


def test_crossing_signature_changes_when_a_crossing_appears():
    c = Crossing(1.0, 6.0, 0.0)
    m1 = Margins(6.0, 30.0, -6.0, 70.0, -12.0, crossings={"gml": [c], "pmr": [c], "gmh": [c], "pmb": [c]})
    m2 = dataclasses.replace(m1, crossings={**m1.crossings, "gml": [c, c]})
    m3 = dataclasses.replace(m1, pmb_gain_stabilised=True, crossings={**m1.crossings, "pmb": []})
    assert crossing_signature(m1) != crossing_signature(m2) != crossing_signature(m3)


def test_options_are_checked():
    with pytest.raises(ValueError, match="method"):
        ModernOptions(method="nelder-mead")
    with pytest.raises(ValueError, match="model"):
        ModernOptions(model="noisy")
    assert ModernOptions().step == 1e-3 and ModernOptions(model="default").step == 1e-2


@pytest.fixture(scope="module")
def problem3():
    return Problem(3)


def test_scaled_variables_round_trip_and_respect_the_bounds(problem3):
    P = problem3
    x0 = P.x0()
    model = ScaledModel(P, x0, ModernOptions(), lambda s: None)
    u = np.linspace(-0.3, 0.3, len(x0))
    np.testing.assert_allclose(model.u(model.x(u)), u, rtol=1e-12, atol=1e-12)
    lo, hi = model.u_bounds()
    np.testing.assert_allclose(model.x(lo), P.lo)
    np.testing.assert_allclose(model.x(hi), P.hi)
    assert model.cfg.noise is False and model.cfg.quantise is False  # the smooth model
    # the model's peak is the noise-free Max α of the initial design, to a few 1e-3 deg
    assert model.Z0 == pytest.approx(P.evaluate(x0).cost, abs=0.01)


def test_smooth_model_gradients_agree_over_step_sizes(problem3):
    # the reason for the smooth model: its finite differences do not depend on the step
    P = problem3
    x0 = P.x0()
    g = []
    for step in (1e-3, 3e-3):
        model = ScaledModel(P, x0, ModernOptions(fd_rel=step), lambda s: None)
        J = model.peaks_jac(np.zeros(len(x0)))
        i = int(np.argmax(model.peaks(np.zeros(len(x0)))))
        g.append(J[i])
    np.testing.assert_allclose(g[0], g[1], rtol=0.05, atol=2e-3)


def test_a_short_run_meets_every_constraint_and_improves(problem3):
    P = problem3
    rows = []
    res = run_modern(P, options=ModernOptions(maxiter=6), progress=rows.append)
    assert res.final.all_met(P)
    assert res.final.cost < res.initial.cost
    assert res.history[0]["iteration"] == 0 and len(rows) == len(res.history)
    # one batch of n + 1 transients per iteration at most, plus line-search points and the final checks
    n = len(P.names)
    iters = len(res.history) - 1
    assert res.evaluations["transient"] <= (iters + 2) * (n + 1) + 6
    js = res.to_json(P)
    assert js["final"]["all_constraints_met"] and math.isfinite(js["final"]["max_alpha_deg"])


@pytest.mark.slow
@pytest.mark.optin  # ~40 s; the report command proves the same on four of six cases (OPZ-11)
def test_modern_beats_acldt_on_case_4_with_fewer_transient_runs():
    # case 4 (the alternative load relief, as case 2 was until the refit at 6f6f692, where case 2's one
    # run reaches the far family of designs and the SQP does not: docs/optimizer.md OPZ-11)
    from acldt_opt.optimize.acldt import AcldtOptions, run_acldt

    P = Problem(4)
    a = run_acldt(P, options=AcldtOptions(basis_rule="conditioned"))  # one ACLDT run against one SQP run
    b = run_modern(P)
    assert b.final.all_met(P) and a.final.all_met(P)
    assert b.final.cost < a.final.cost
    assert b.evaluations["transient"] < a.evaluations["transient"]


def test_the_relative_tolerance_stops_before_spending_sensitivities_on_small_gains(problem3):
    # a loose tolerance stops at the first accepted step that gains less than it, without the
    # gradient batch at the new point: at most n + 1 transients per recorded iterate plus the start
    P = problem3
    loose = run_modern(P, options=ModernOptions(rtol=0.2))
    assert loose.stop_reason.startswith("converged")
    assert loose.final.all_met(P) and loose.final.cost < loose.initial.cost
    n = len(P.names)
    assert loose.evaluations["transient"] <= (len(loose.history) + 1) * (n + 1) + 6
    tight = run_modern(P, options=ModernOptions(rtol=0.0, maxiter=8))
    assert tight.evaluations["transient"] > loose.evaluations["transient"]
