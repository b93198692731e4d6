"""The linear-loop transient (the calibration's fast evaluator) reproduces the simulation."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import point_table

from acldt_opt.analysis.linear_transient import law_state_space, max_alpha_linear
from acldt_opt.analysis.transient import TransientConfig, simulate
from flight_sw import law


@pytest.mark.parametrize("n,point", [(1, "initial"), (2, "final"), (4, "final"), (6, "initial")])
def test_linear_transient_matches_the_simulation_with_noise_off(vehicle, n, point):
    pm, table = point_table(vehicle, n, point)
    lin = max_alpha_linear(pm, table)
    sim = simulate(pm, table, TransientConfig(noise=False, quantise=False)).max_alpha_deg[0]
    assert lin == pytest.approx(sim, rel=5e-5)


def test_law_state_space_reproduces_the_step_function():
    from flight_sw.params import default_table

    table = default_table().replace(kd_lr=0.4)
    a, b, c, d = law_state_space(table, 0.01)
    coeffs = law.design(table, 0.01)
    s = law.initial_state(coeffs)
    x = np.zeros(a.shape[0])
    rng = np.random.default_rng(2)
    for _ in range(200):
        u = rng.normal(0, 1e-3, 3)
        s, out = law.step(s, law.LawInputs(*(np.array([v]) for v in u)), coeffs)
        y = c @ x + d @ u
        x = a @ x + b @ u
        assert y == pytest.approx(out.delta_c[0], rel=1e-6, abs=1e-12)


def test_unstable_design_diverges_in_the_linear_transient(vehicle):
    pm, table = point_table(vehicle, 3, "initial", k_f=0.3)
    assert max_alpha_linear(pm, table) == float("inf")
