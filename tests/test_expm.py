"""The project's matrix exponential agrees with SciPy's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm as scipy_expm

from acldt_opt.analysis._expm import expm
from plant_sim.linear import linearise


@pytest.mark.parametrize("t", [0.0, 1e-4, 0.005, 0.01, 1.0])
def test_expm_of_the_plant_matches_scipy(pm_nominal, t):
    a = linearise(pm_nominal).a * t
    np.testing.assert_allclose(expm(a), scipy_expm(a), rtol=1e-11, atol=1e-11 * max(1.0, np.abs(scipy_expm(a)).max()))


def test_expm_of_random_and_nilpotent_matrices():
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1.0, 30.0):
        a = rng.normal(0, scale, (12, 12))
        ref = scipy_expm(a)
        np.testing.assert_allclose(expm(a), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    nil = np.diag(np.ones(4), 1)
    np.testing.assert_allclose(expm(nil)[0], [1, 1, 1 / 2, 1 / 6, 1 / 24], rtol=1e-14)
