"""The calibrated default vehicle is held to its fit (issue 4).

* Golden values (``tests/golden/calibrated_vehicle_results.toml``, regenerated on purpose with
  ``tools/regen_calibration_golden.py``): the five margins and the linear-loop Max α of the ten
  published sets must not move — any change of the physics, the margins or the vehicle shows here.
* The residuals against the published values stay what the calibration achieved (docs/vehicle.md).
* The fitted parameters sit inside their physical bounds.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from acldt_opt.analysis.cases import MARGINS
from acldt_opt.vehicle.calibrate import ALPHA_TOL_REL, FIT_PARAMS, TOLERANCE, evaluate_vehicle

GOLDEN = Path(__file__).parent / "golden" / "calibrated_vehicle_results.toml"


@pytest.fixture(scope="module")
def results(vehicle):
    return {(p.case, p.point): p for p in evaluate_vehicle(vehicle)}


@pytest.fixture(scope="module")
def golden():
    return {(g["case"], g["point"]): g for g in tomllib.loads(GOLDEN.read_text())["points"]}


def test_golden_margins_and_max_alpha_are_reproduced(results, golden):
    assert set(results) == set(golden)
    for key, p in results.items():
        for name in (*MARGINS, "max_alpha_deg"):
            assert p.computed[name] == pytest.approx(golden[key][name], rel=1e-6, abs=1e-6), (key, name)


def test_residuals_stay_within_what_the_calibration_achieved(results):
    """Bounds: the worst residual of each quantity in docs/vehicle.md's table, rounded up."""
    worst = {"gml": 0.0, "pmr": 0.0, "gmh": 0.0, "pmb": 0.0, "gmb": 0.0, "max_alpha_deg": 0.0}
    for p in results.values():
        for m in MARGINS:
            if m in p.published:
                worst[m] = max(worst[m], abs(p.computed[m] - p.published[m]))
        a = p.computed["max_alpha_deg"]
        worst["max_alpha_deg"] = max(worst["max_alpha_deg"], abs(a / p.published["max_alpha_deg"] - 1))
    for m, bound in ACHIEVED.items():
        assert worst[m] <= bound, (m, worst[m], bound)


def test_fitted_parameters_sit_inside_their_bounds(vehicle):
    for p in FIT_PARAMS:
        v = p.get(vehicle)
        assert p.lo <= v <= p.hi and math.isfinite(v), p.path


def test_targets_are_declared_as_in_the_issue():
    assert TOLERANCE == {"gml": 0.3, "pmr": 1.5, "gmh": 0.3, "pmb": 3.0, "gmb": 0.5}
    assert ALPHA_TOL_REL == 0.10


# The worst absolute error per quantity that the committed calibration achieves, rounded up (dB, deg,
# fraction of Max α on the linear loop; docs/calibration_report.md: 0.12, 0.69, 0.12, 1.41, 0.04 and
# 4.4 %). Each is well inside the issue's target (0.3 dB, 1.5°, 0.3 dB, 3°, 0.5 dB, 10 %).
ACHIEVED = {"gml": 0.15, "pmr": 0.8, "gmh": 0.15, "pmb": 1.6, "gmb": 0.06, "max_alpha_deg": 0.05}
