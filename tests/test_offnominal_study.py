"""The study's off-nominal tables against the vehicle (acldt_opt.analysis.offnominal_study; docs/vehicle.md,
"Off-nominal"): the cells, the cells left out and why, the trends, and the report beside the study's."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from acldt_opt.analysis.cases import MARGINS
from acldt_opt.analysis.conditions import published_offnominal
from acldt_opt.analysis.offnominal_study import (
    LEFT,
    OFF_ALPHA_TOL_PTS,
    OFF_TOLERANCE,
    TRENDS,
    OffNominalCell,
    case_trends,
    evaluate_offnominal,
    lowfreq_alpha_eff_change,
    study_trends,
    summary,
    trend_residuals,
)
from acldt_opt.cli import main


@pytest.fixture(scope="module")
def cells(vehicle):
    return evaluate_offnominal(vehicle)


def test_the_study_tables_are_the_shared_data():
    pub = published_offnominal()
    assert sorted(pub) == [3, 4]
    assert list(pub[3]) == ["nominal", "high_thrust", "low_thrust", "high_aero", "low_aero"]
    assert pub[3]["high_aero"]["max_alpha_eff"] == 0.5807 and pub[4]["low_thrust"]["gmb"] == -12.60


def test_every_cell_is_evaluated_once(cells):
    assert len(cells) == 2 * 4 * 6
    assert len({(c.case, c.condition, c.quantity) for c in cells}) == len(cells)
    assert all(c.computed is not None and np.isfinite(c.computed) for c in cells)
    left = [c for c in cells if c.left]
    assert {(c.condition, c.quantity) for c in left} == set(LEFT) and len(left) == 4


def test_a_cell_is_met_within_its_target():
    c = OffNominalCell(3, "high_thrust", "gmb", -11.17, -12.16)
    assert c.met and c.residual() == pytest.approx(-0.99 / OFF_TOLERANCE["gmb"])
    assert not OffNominalCell(3, "high_thrust", "pmb", 79.7, 77.6).met
    a = OffNominalCell(3, "high_aero", "max_alpha_eff", 31.4, 21.3)
    assert a.tolerance == OFF_ALPHA_TOL_PTS and not a.met
    assert OffNominalCell(3, "low_aero", "pmb", 81.15, None).residual() == 20.0


@pytest.mark.parametrize("variant", ["default", "rigid", "heavy_imu_near_cg"])
def test_the_left_gml_cells_are_out_of_reach_of_any_vehicle(vehicle, variant):
    """A literal ±10 % on Q, C_Nα and l_cp moves GML by about ∓2.5 dB on very different vehicles obeying
    spec §1 (the calibrated one, one without bending or tail-wags-dog, a heavier one with the IMU nearer the cg):
    the study's 0.0 / −0.5 dB (high aero) and −0.9 / −0.4 dB (low aero) are out of reach."""
    v = vehicle
    if variant == "rigid":
        v = dataclasses.replace(v, modes=tuple(dataclasses.replace(m, phi_nhl=0.0, sigma_nhl=0.0, phi_imu=0.0,
                                                                    sigma_imu=0.0) for m in v.modes),
                                airframe=dataclasses.replace(v.airframe, nozzle_mass_slug=0.0,
                                                             nozzle_inertia_slugft2=0.0))
    elif variant == "heavy_imu_near_cg":
        v = dataclasses.replace(v, airframe=dataclasses.replace(v.airframe, mass_slug=1.3 * v.airframe.mass_slug,
                                                                l_imu_ft=8.0))
    pub = published_offnominal()
    by = {(c.case, c.condition, c.quantity): c for c in evaluate_offnominal(v)}
    nominal = {n: by_nominal for n, by_nominal in ((n, _nominal_gml(v, n)) for n in (3, 4))}
    for n in (3, 4):
        high = by[(n, "high_aero", "gml")].computed - nominal[n]
        low = by[(n, "low_aero", "gml")].computed - nominal[n]
        assert -3.5 < high < -1.5 and 1.5 < low < 3.5, (variant, n, high, low)
        study_high = pub[n]["high_aero"]["gml"] - pub[n]["nominal"]["gml"]
        study_low = pub[n]["low_aero"]["gml"] - pub[n]["nominal"]["gml"]
        assert study_low < 0 and abs(study_low - low) > OFF_TOLERANCE["gml"]
        assert abs(study_high - high) > OFF_TOLERANCE["gml"]


def _nominal_gml(v, n):
    from acldt_opt.analysis.cases import get_case
    from acldt_opt.analysis.evaluator import InProcessEvaluator
    from acldt_opt.analysis.transient import TransientConfig

    case = get_case(n)
    ev = InProcessEvaluator(case, v, TransientConfig(noise=False), transient_model="linear")
    return ev.margins([ev.table(case.point("final").params)])[0].gml


def test_trends_and_their_residuals():
    values = {"nominal": {"max_alpha_eff": 0.44, "gmb": -11.6, "pmb": 80.0},
              "high_thrust": {"max_alpha_eff": 0.47, "gmb": -11.2, "pmb": 79.0},
              "low_thrust": {"max_alpha_eff": 0.41, "gmb": -12.4, "pmb": 82.0},
              "high_aero": {"max_alpha_eff": 0.58, "gmb": -11.8, "pmb": 81.0},
              "low_aero": {"max_alpha_eff": 0.40, "gmb": -11.8, "pmb": 81.0}}
    assert all(ok for _, ok in study_trends(values))
    values["high_thrust"]["gmb"] = -12.5
    shown = dict(study_trends(values))
    assert not shown["GMB rises with thrust"] and shown["PMB falls with thrust"]
    cells = [OffNominalCell(3, c, q, 0.0, v) for c in ("high_thrust", "low_thrust") for q, v in
             (("gmb", values[c]["gmb"]), ("pmb", values[c]["pmb"]), ("max_alpha_eff", -1.0 if c[0] == "h" else 1.0))]
    cells += [OffNominalCell(3, c, "max_alpha_eff", 0.0, 5.0 if c[0] == "h" else -5.0)
              for c in ("high_aero", "low_aero")]
    r = trend_residuals(cells)
    assert len(r) == len(TRENDS) == 6  # every trend is a hinge, the load trends too
    assert r[0] == pytest.approx(0.1 / 0.3)  # GMB 0.1 dB the wrong way
    assert r[1] == 0.0
    assert r[2] == pytest.approx(1.0) and r[3] == pytest.approx(1.0)  # loads fall 1 point with thrust both ways
    assert r[4] == r[5] == 0.0  # and rise with aero


def test_the_calibrated_vehicle_meets_what_the_calibration_achieved(cells):
    """Held to the committed calibration (docs/vehicle.md's fit table): the counts may only improve."""
    s = summary(cells)
    assert s["margins"] == 40 and s["alpha"] == 8 and s["left"] == 4
    assert s["margins_met"] >= ACHIEVED_MARGINS and s["alpha_met"] >= ACHIEVED_ALPHA
    fitted = [c for c in cells if c.quantity in MARGINS and not c.left]
    assert sum(c.met for c in fitted) >= ACHIEVED_MARGINS
    # and every trend both of the study's tables show has the study's sign, on both cases (issue 23)
    trends = case_trends(cells)
    assert sorted(trends) == [3, 4] and all(ok for n in trends for _what, ok in trends[n]), trends


ACHIEVED_MARGINS = 36
ACHIEVED_ALPHA = 8


def test_the_robustness_report_puts_ours_beside_the_study(tmp_path):
    # --mc-runs 0: the Monte Carlo section is another test's (test_montecarlo.py)
    assert main(["report", "--robustness", "--cases", "3", "4", "--mc-runs", "0", "--out", str(tmp_path),
                 "--quiet"]) == 0
    md = (tmp_path / "robustness.md").read_text(encoding="utf-8")
    assert "## Against the study's off-nominal tables" in md and "Cells left out of the fit" in md
    doc = json.loads((tmp_path / "robustness.json").read_text())
    study = {c["case"]: c for c in doc["study"]}
    assert sorted(study) == [3, 4]
    for c in study.values():
        assert len(c["cells"]) == 5 * 6 and len(c["trends"]) == len(TRENDS)
        gmb = next(x for x in c["cells"] if x["condition"] == "high_thrust" and x["quantity"] == "gmb")
        assert gmb["error"] == pytest.approx(gmb["ours"] - gmb["study"]) and gmb["target"] == 1.0
        assert all(x["left"] for x in c["cells"] if (x["condition"], x["quantity"]) in LEFT)
    # a report without cases 3-4 has no study section
    assert main(["report", "--robustness", "--cases", "1", "--out", str(tmp_path / "one"), "--quiet"]) == 0
    assert "study" not in json.loads((tmp_path / "one" / "robustness.json").read_text())


def test_the_studys_own_low_frequency_analysis_has_case_3s_loads_rise_with_thrust_by_the_mach_response(vehicle):
    """docs/vehicle.md, "The thrust conditions' normal force": spec §8's low-frequency analysis of case 3's
    final design on this vehicle moves Max α_eff the study's way under both thrust conditions, within 3
    points of its printed +6.6 % and −6.7 %, only because C_Na follows the thrust condition's change of
    speed; without that response (cna_speed_exponent 0) it moves it by under 1 %. The aerodynamic
    conditions move it the study's way either way. The full model's changes are cells of the fit."""

    pub = published_offnominal()[3]
    flat = dataclasses.replace(vehicle, airframe=dataclasses.replace(vehicle.airframe, cna_speed_exponent=0.0))
    for cond in ("high_thrust", "low_thrust"):
        ours = lowfreq_alpha_eff_change(vehicle, 3, "final", cond)
        study = 100.0 * (pub[cond]["max_alpha_eff"] / pub["nominal"]["max_alpha_eff"] - 1.0)
        assert ours * study > 0 and abs(ours - study) < 3.0 and abs(study) > 6.0, (cond, ours, study)
        assert abs(lowfreq_alpha_eff_change(flat, 3, "final", cond)) < 1.0, cond
    assert lowfreq_alpha_eff_change(vehicle, 3, "final", "high_aero") > 3.0
    assert lowfreq_alpha_eff_change(vehicle, 3, "final", "low_aero") < -3.0
    with pytest.raises(ValueError, match="conventional"):
        lowfreq_alpha_eff_change(vehicle, 4, "final", "high_thrust")
