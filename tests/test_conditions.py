"""Off-nominal conditions (spec §7) and Max α_eff (spec §4): data, exact application, the evaluator, the CLI."""

from __future__ import annotations

import json

import pytest

from acldt_opt.analysis.cases import case_plant, get_case
from acldt_opt.analysis.conditions import (
    condition_names,
    get_condition,
    load_conditions,
    load_factor,
    off_nominal_plant,
)
from acldt_opt.analysis.evaluator import InProcessEvaluator, evaluate
from acldt_opt.analysis.transient import TransientConfig
from acldt_opt.cli import main
from acldt_opt.errors import UsageError
from plant_sim.schema import DataError

#: the spec's table (§7), typed in here independently of the data file: quantity -> percent
SPEC = {
    "high_thrust": {"f": 5, "m": -2.5, "iyy": -2.5, "l_cg": 1.5, "v": 5, "q": 10},
    "low_thrust": {"f": -5, "m": 2.5, "iyy": 2.5, "l_cg": -1.5, "v": -5, "q": -10},
    "high_aero": {"q": 10, "c_n": 10, "l_cp": 10},
    "low_aero": {"q": -10, "c_n": -10, "l_cp": -10},
}


def _quantities(pm):
    return {"f": pm.f, "m": pm.m, "iyy": pm.iyy, "l_cg": pm.l_cg, "v": pm.v, "q": pm.condition.q_psf,
            "c_n": pm.n_alpha / pm.condition.q_psf, "l_cp": pm.l_cp}


def test_the_four_conditions_and_nominal_are_known():
    assert condition_names() == ("nominal", *SPEC)


@pytest.mark.parametrize("case_n", [3, 5])  # Q = 4670 (airframe aero) and Q = 6000 (the condition's own aero)
@pytest.mark.parametrize("name", list(SPEC))
def test_each_condition_applies_exactly_the_spec_percentages(vehicle, name, case_n):
    nominal = case_plant(get_case(case_n), vehicle)
    off = off_nominal_plant(nominal, name)
    nom_q, off_q = _quantities(nominal), _quantities(off)
    # C_Na also follows the change of speed as the vehicle says: (V'/V)**k (docs/vehicle.md)
    k = vehicle.airframe.cna_speed_exponent
    assert k < 0  # the fitted vehicle has one: the check below is not vacuous
    mach = (1 + SPEC[name].get("v", 0) / 100) ** k
    for key, base in nom_q.items():
        expected = base * (1 + SPEC[name].get(key, 0) / 100) * (mach if key == "c_n" else 1.0)
        assert off_q[key] == pytest.approx(expected, rel=1e-12), key
    # the cg moves along the body by Δl_cg, so the IMU (fixed to the structure) ends Δl_cg nearer it
    assert off.l_imu == pytest.approx(nominal.l_imu - (off.l_cg - nominal.l_cg), rel=1e-12)
    # nothing else changes: modes, actuator, IMU sensors, timing, the nozzle
    assert off.twd_inertia != 0 and (off.m_n, off.j_n, off.l_n) == (nominal.m_n, nominal.j_n, nominal.l_n)
    assert (off.w == nominal.w).all() and (off.gm == nominal.gm).all()
    assert off.vehicle.imu == nominal.vehicle.imu and off.vehicle.timing == nominal.vehicle.timing


def test_nominal_is_the_nominal_plant(vehicle):
    pm = case_plant(get_case(3), vehicle)
    assert off_nominal_plant(pm, "nominal") is pm
    assert load_factor(pm, pm) == 1.0


def test_load_factor_is_the_spec_ratio(vehicle):
    pm = case_plant(get_case(3), vehicle)
    off = off_nominal_plant(pm, "high_aero")
    lcp, lcg = pm.l_cp, pm.l_cg
    expected = 1.1 * 1.1 * (1 + 1.1 * lcp / lcg) / (1 + lcp / lcg)
    assert load_factor(off, pm) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("name", ["high_thrust", "low_thrust"])
def test_a_thrust_conditions_load_factor_weights_the_stated_primes_not_the_mach_response(vehicle, name):
    """Spec §4's weighting with the primes of spec §7's table (Q' ±10 %, C'_Na unchanged), as the
    study weighted its tables; the flown normal load (normal_load_factor) has the Mach response in it."""
    from acldt_opt.analysis.conditions import normal_load_factor

    pm = case_plant(get_case(3), vehicle)
    off = off_nominal_plant(pm, name)
    q, v, lcg = (1 + SPEC[name]["q"] / 100), (1 + SPEC[name]["v"] / 100), 1 + SPEC[name]["l_cg"] / 100
    stated = q * (1 + pm.l_cp / (lcg * pm.l_cg)) / (1 + pm.l_cp / pm.l_cg)
    assert load_factor(off, pm) == pytest.approx(stated, rel=1e-12)
    mach = v ** vehicle.airframe.cna_speed_exponent
    assert normal_load_factor(off, pm) == pytest.approx(stated * mach, rel=1e-12)
    assert abs(mach - 1.0) > 0.02  # the two differ on this vehicle


def test_a_vehicle_without_a_mach_response_flies_the_stated_changes_only(vehicle):
    """cna_speed_exponent defaults to 0 (a vehicle file written before it): C_Na' = C_Na·(1 + stated)."""
    import dataclasses

    v0 = dataclasses.replace(vehicle, airframe=dataclasses.replace(vehicle.airframe, cna_speed_exponent=0.0))
    pm = case_plant(get_case(3), v0)
    off = off_nominal_plant(pm, "high_thrust")
    assert off.n_alpha == pytest.approx(pm.n_alpha * 1.1, rel=1e-12)


def test_the_flight_software_is_told_the_conditions_thrust_and_mass_properties_only(vehicle):
    """ROB-3: the table's c_D follows the thrust acceleration F/M of a thrust condition (c_V = M·l_cp /
    (I + M·l_cp·l_IMU) does not move: M and I change together); an aerodynamic condition's table is the
    nominal one; the design parameters are unchanged; a dispersed plant (``plant=``) is not told."""
    case = get_case(3)
    design = case.point("initial").params
    nom = InProcessEvaluator(case, vehicle)
    base = nom.table(design)
    for name in SPEC:
        off = InProcessEvaluator(case, vehicle, condition=name, engine=nom.engine)
        t = off.table(design)
        assert off.pm is not nom.pm and off.nominal_pm.f == nom.pm.f
        assert t.replace(c_v=base.c_v, c_d=base.c_d) == base  # only the estimator coefficients differ
        fm = (1 + SPEC[name].get("f", 0) / 100) / (1 + SPEC[name].get("m", 0) / 100)
        assert t.c_d == pytest.approx(base.c_d * fm, rel=1e-12), name
        assert t.c_v == pytest.approx(base.c_v, rel=1e-12), name
        assert (t == base) == (fm == 1.0), name
        assert off.as_told(base) == t and nom.as_told(t) == base
        dispersed = InProcessEvaluator(case, vehicle, plant=off.pm, engine=nom.engine)
        assert dispersed.table(design) == base


def test_off_nominal_evaluation_reports_alpha_eff(vehicle):
    case = get_case(1)
    cfg = TransientConfig(noise=False)
    ev = evaluate(InProcessEvaluator(case, vehicle, cfg, condition="high_aero"), case.point("final").params)
    j = ev.to_json()
    assert j["condition"] == "high_aero"
    assert j["max_alpha_eff_deg"] == pytest.approx(ev.load_factor * j["max_alpha_deg"])
    assert ev.load_factor > 1.2
    nominal = evaluate(InProcessEvaluator(case, vehicle, cfg), case.point("final").params).to_json()
    assert nominal["max_alpha_eff_deg"] == nominal["max_alpha_deg"]
    assert nominal["margins"] != j["margins"]
    # an aero condition states its C_Na: the weighted load is the flown one
    assert j["load_factor"] == ev.load_factor == pytest.approx(j["normal_load_factor"], rel=1e-12)
    # a thrust condition: the JSON names both, the flown load with the Mach response (1.05**k) in it
    hot = evaluate(InProcessEvaluator(case, vehicle, cfg, condition="high_thrust"), case.point("final").params)
    h = hot.to_json()
    assert h["normal_load_factor"] == pytest.approx(h["load_factor"] * 1.05 ** vehicle.airframe.cna_speed_exponent,
                                                    rel=1e-12)
    assert h["normal_load_factor"] < h["load_factor"]


def test_condition_file_is_validated():
    with pytest.raises(DataError, match=r"\[condition.x\].*'q_pct' = 80.0 is out of range"):
        load_conditions("[condition.x]\nq_pct = 80.0\n", "f.toml")
    with pytest.raises(DataError, match="unknown key.*'thrust'"):
        load_conditions("[condition.x]\nthrust = 5.0\n", "f.toml")
    with pytest.raises(DataError, match="reserved"):
        load_conditions("[condition.nominal]\nq_pct = 1.0\n", "f.toml")
    with pytest.raises(UsageError, match="no off-nominal condition 'hot'.*high_thrust"):
        get_condition("hot")


def test_evaluate_condition_on_the_command_line(capsys):
    rc = main(["evaluate", "--case", "1", "--point", "final", "--no-noise", "--condition", "low_thrust", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["condition"] == "low_thrust"
    assert out["max_alpha_eff_deg"] is not None and out["max_alpha_eff_deg"] != out["max_alpha_deg"]
    main(["evaluate", "--case", "1", "--point", "final", "--no-noise", "--condition", "low_thrust"])
    text = capsys.readouterr().out
    assert "(flight software told its thrust, mass, pitch inertia)" in text
    assert "as the condition states, spec §4; the flown normal load's" in text


def test_unknown_condition_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--case", "1", "--condition", "hot"])
    assert exc.value.code == 2
    assert "invalid choice: 'hot'" in capsys.readouterr().err


def test_sil_refuses_an_off_nominal_condition(capsys):
    assert main(["sil", "--case", "1", "--condition", "high_aero"]) == 2
    assert "SIM_CTRL.CONDITION lists only NOMINAL" in capsys.readouterr().err


def test_robustness_report_table_and_plot(tmp_path, capsys):
    assert main(["report", "--robustness", "--cases", "1", "--out", str(tmp_path), "--quiet"]) == 0
    md = (tmp_path / "robustness.md").read_text()
    assert (tmp_path / "robustness.png").stat().st_size > 10_000
    rows = json.loads((tmp_path / "robustness.json").read_text())["rows"]
    assert [(r["point"], r["condition"]) for r in rows] == [(p, c) for p in ("initial", "final")
                                                            for c in condition_names()]
    for r in rows:
        nominal = next(x for x in rows if x["point"] == r["point"] and x["condition"] == "nominal")
        assert r["pct_max_alpha_eff_deg"] == pytest.approx(
            100 * (r["max_alpha_eff_deg"] / nominal["max_alpha_eff_deg"] - 1))
        assert r["d_pmr"] == pytest.approx(r["pmr"] - nominal["pmr"])
    assert "| final | high_aero |" in md and "Max α_eff (deg)" in md
