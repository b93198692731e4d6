"""The calibrated default vehicle is held to its fit (issues 4 and 23).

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
    """Issue 23's nominal targets (issue 4's were twice as wide)."""
    assert TOLERANCE == {"gml": 0.15, "pmr": 1.0, "gmh": 0.15, "pmb": 2.0, "gmb": 0.2}
    assert ALPHA_TOL_REL == 0.05


# The worst absolute error per quantity that the committed calibration achieves, rounded up (dB, deg,
# fraction of Max α on the linear loop; docs/calibration_report.md: 0.13, 0.79, 0.13, 1.38, 0.05 and
# 3.9 %). Each is inside the issue's target (0.15 dB, 1°, 0.15 dB, 2°, 0.2 dB, 5 %).
ACHIEVED = {"gml": 0.15, "pmr": 0.8, "gmh": 0.13, "pmb": 1.5, "gmb": 0.06, "max_alpha_deg": 0.04}


def test_calibrate_command_fits_and_reports_the_offnominal_cells(tmp_path, capsys):
    """``acldt calibrate`` (one least-squares step from the default vehicle) writes a vehicle that loads
    and a report with the published points and every off-nominal cell; bad input exits 2."""
    from acldt_opt.cli import main
    from plant_sim.vehicle import load_vehicle

    out, rep = tmp_path / "v.toml", tmp_path / "r.md"
    assert main(["calibrate", "--starts", "1", "--delays", "0", "--max-nfev", "1", "--out", str(out),
                 "--report", str(rep), "--quiet"]) == 0
    v = load_vehicle(out)
    assert v.airframe.s_ca_ft2 > 0 and "off-nominal tables" in out.read_text().splitlines()[0]
    text = rep.read_text(encoding="utf-8")
    assert "## Off-nominal cells" in text and "| 4 | low_aero | GMB |" in text and "left: no vehicle" in text
    assert main(["calibrate", "--delays", "3", "--out", str(out)]) == 2
    assert "--delays" in capsys.readouterr().err
