"""The closed loop on the representative vehicle: every published design is stable, load relief
works, and the transient is repeatable."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PUBLISHED_POINTS, point_table

from acldt_opt.analysis.cases import CASE_NUMBERS
from acldt_opt.analysis.cycle_map import closed_loop_eigenvalues
from acldt_opt.analysis.transient import TransientConfig, simulate


@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_published_point_is_stable_with_finite_max_alpha(vehicle, n, point):
    pm, table = point_table(vehicle, n, point)
    radius = np.max(np.abs(closed_loop_eigenvalues(pm, table)))
    assert radius < 1.0, f"closed loop unstable: largest root {radius:.6f}"
    res = simulate(pm, table, TransientConfig())
    assert not res.diverged[0]
    assert 0.05 < res.max_alpha_deg[0] < 5.0


@pytest.mark.parametrize("n", CASE_NUMBERS)
def test_zeroing_the_load_relief_gains_increases_max_alpha(vehicle, n):
    pm, with_lr = point_table(vehicle, n, "initial")
    _, without = point_table(vehicle, n, "initial", kv_lr=0.0, kd_lr=0.0)
    res = simulate(pm, [with_lr, without], TransientConfig(noise=False))
    assert res.max_alpha_deg[1] > 1.1 * res.max_alpha_deg[0]


def test_unstable_design_is_reported_as_diverged(vehicle):
    pm, table = point_table(vehicle, 3, "initial", k_f=0.3)  # too little gain for the unstable airframe
    radius = np.max(np.abs(closed_loop_eigenvalues(pm, table)))
    assert radius > 1.0
    res = simulate(pm, table, TransientConfig(noise=False))
    assert res.diverged[0] and res.max_alpha_deg[0] == np.inf


def test_noise_on_with_a_fixed_seed_is_bit_repeatable(vehicle):
    pm, table = point_table(vehicle, 4, "final")
    a = simulate(pm, table, TransientConfig(seed=11), record=True)
    b = simulate(pm, table, TransientConfig(seed=11), record=True)
    c = simulate(pm, table, TransientConfig(seed=12), record=True)
    assert a.max_alpha_deg.tobytes() == b.max_alpha_deg.tobytes()
    for k in a.history:
        assert a.history[k].tobytes() == b.history[k].tobytes(), k
    assert not np.array_equal(a.history["theta_m"], c.history["theta_m"])


def test_batch_matches_single_runs(vehicle):
    pm, t1 = point_table(vehicle, 3, "initial")
    _, t2 = point_table(vehicle, 3, "final")
    batch = simulate(pm, [t1, t2], TransientConfig())
    for j, t in enumerate((t1, t2)):
        single = simulate(pm, t, TransientConfig())
        # the same arithmetic in a batch of two (numpy's reductions may order sums differently)
        assert batch.max_alpha_deg[j] == pytest.approx(single.max_alpha_deg[0], rel=1e-10)


def test_noise_and_quantisation_change_max_alpha_only_slightly(vehicle):
    pm, table = point_table(vehicle, 3, "initial")
    clean = simulate(pm, table, TransientConfig(noise=False, quantise=False)).max_alpha_deg[0]
    noisy = simulate(pm, table, TransientConfig()).max_alpha_deg[0]
    assert clean != noisy
    assert noisy == pytest.approx(clean, rel=0.02)
