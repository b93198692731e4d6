"""Monte Carlo campaigns: dispersions as data, per-draw seeds, Dask = serial, streaming and resume, the CLI."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
from conftest import default_sigint

from acldt_opt.analysis.cases import case_plant, get_case
from acldt_opt.cli import main
from acldt_opt.robustness.campaign import run_campaign
from acldt_opt.robustness.dispersion import dispersed_plant, draw, load_dispersions
from acldt_opt.robustness.montecarlo import CampaignSpec, evaluate_draws, summarise, wilson
from plant_sim.schema import DataError

TIMING = ("build_ms", "margins_ms", "transient_ms")


def _spec(vehicle, runs, seed=11, case=1):
    c = get_case(case)
    return CampaignSpec(case=case, point="final", design=dict(c.point("final").params), runs=runs, seed=seed,
                        vehicle=vehicle, dispersions=load_dispersions())


def _numbers(cols):
    """The result columns without the timings, sorted by draw (NaN-safe: as repr strings)."""
    order = sorted(range(len(cols["draw"])), key=lambda i: cols["draw"][i])
    return {k: [repr(v[i]) for i in order] for k, v in cols.items() if k not in TIMING}


def test_a_draw_depends_only_on_seed_and_index():
    data = load_dispersions()
    assert draw(data, 5, 3, 7) == draw(data, 5, 3, 7)
    assert draw(data, 5, 3, 7) != draw(data, 5, 4, 7) != draw(data, 6, 3, 7)


def test_a_draw_reruns_alone(vehicle):
    spec = _spec(vehicle, runs=6)
    assert _numbers(evaluate_draws(spec, [4])) == _numbers({k: v[4:5]
                                                            for k, v in evaluate_draws(spec, range(6)).items()})


def test_dispersed_plant_applies_the_draw(vehicle):
    nominal = case_plant(get_case(3), vehicle)
    f = {"thrust": 1.02, "c_na": 0.9, "q": 1.05, "mode_freq_3": 1.1, "mode_gain_3": 2.0, "mode_zeta_3": 0.5,
         "actuator_omega": 0.95, "sensor_noise": 1.5, "delay_steps": 2}
    pm = dispersed_plant(nominal, f)
    assert pm.f == pytest.approx(1.02 * nominal.f)
    assert pm.n_alpha == pytest.approx(0.9 * 1.05 * nominal.n_alpha)
    assert pm.w[2] == pytest.approx(1.1 * nominal.w[2]) and pm.w[1] == nominal.w[1]
    assert pm.gm[2] == pytest.approx(nominal.gm[2] / 2) and pm.z[2] == pytest.approx(nominal.z[2] / 2)
    assert pm.act_w == pytest.approx(0.95 * nominal.act_w)
    assert pm.vehicle.imu.theta_noise_rad == pytest.approx(1.5 * nominal.vehicle.imu.theta_noise_rad)
    assert pm.vehicle.timing.computation_delay_s == pytest.approx(2 * nominal.vehicle.timing.rk4_step_s)
    with pytest.raises(DataError, match="3 RK4 steps.*exceeds the sample period"):
        dispersed_plant(nominal, {"delay_steps": 3})


def test_dispersions_file_is_validated():
    good = "clip_sigma = 3.0\n[spread.thrust]\ndist = 'normal'\npct = 1.0\n"
    assert load_dispersions(good, "d.toml").spread["thrust"].pct == 1.0
    with pytest.raises(DataError, match=r"d.toml \[spread\]: unknown table\(s\) 'thrusts'"):
        load_dispersions(good.replace("thrust]", "thrusts]"), "d.toml")
    with pytest.raises(DataError, match="'dist' must be one of 'normal', 'uniform'"):
        load_dispersions(good.replace("normal", "gauss"), "d.toml")
    with pytest.raises(DataError, match="p_1_step \\+ p_2_steps = 1.2 must be at most 1"):
        load_dispersions(good + "[computation_delay]\np_1_step = 0.6\np_2_steps = 0.6\n", "d.toml")


def test_wilson_interval():
    lo, hi = wilson(0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.036994, abs=1e-5)  # the textbook value (z = 1.96)
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(1 - hi) and lo == pytest.approx(0.236593, abs=1e-5)


@pytest.mark.campaign
def test_campaign_on_a_local_dask_cluster_equals_serial(vehicle):
    spec = _spec(vehicle, runs=200)
    serial = run_campaign(spec, None, scheduler="serial", quiet=True)
    local = run_campaign(spec, None, workers=2, chunk=25, quiet=True)
    assert sorted(local["draw"]) == list(range(200))
    assert _numbers(local) == _numbers(serial)


@pytest.mark.campaign
def test_campaign_on_an_external_scheduler_equals_serial(vehicle):
    from distributed import LocalCluster

    spec = _spec(vehicle, runs=16, seed=3)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote = run_campaign(spec, None, scheduler=cluster.scheduler_address, chunk=4, quiet=True)
    assert _numbers(remote) == _numbers(run_campaign(spec, None, scheduler="serial", quiet=True))


RESUME_RUNS = 600



def _parts(out):
    return sorted(out.glob("part-*.parquet"))


@pytest.mark.campaign
def test_an_interrupted_campaign_resumes_with_nothing_lost_or_repeated(vehicle, tmp_path):
    out = tmp_path / "mc.parquet"
    # 600 draws: ~11 s here, long enough that a stalled poll (a clean CI run once saw 120 draws, 2 s,
    # finish before three parts were seen) still interrupts the campaign midway
    argv = ["montecarlo", "--case", "1", "--point", "final", "--runs", str(RESUME_RUNS), "--seed", "11", "--chunk", "5",
            "--scheduler", "serial", "--out", str(out), "--quiet"]
    p = subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", *argv], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, preexec_fn=default_sigint)
    deadline = time.monotonic() + 90
    while len(_parts(out)) < 3 and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    assert p.wait(timeout=60) == 130, p.stderr.read()
    kept = pq.read_table(out).column("draw").to_pylist()
    assert 15 <= len(kept) < RESUME_RUNS and len(kept) % 5 == 0  # whole chunks only
    assert main([*argv[:-1], "--resume", "--quiet"]) == 0
    got = pq.read_table(out).to_pydict()
    assert sorted(got["draw"]) == list(range(RESUME_RUNS))  # nothing lost, nothing repeated
    assert _numbers(got) == _numbers(run_campaign(_spec(vehicle, RESUME_RUNS), None, scheduler="serial", quiet=True))
    assert main(argv) == 2  # the folder holds results: --resume or another --out


def test_resume_refuses_a_different_campaign(tmp_path, capsys):
    out = tmp_path / "mc.parquet"
    base = ["montecarlo", "--case", "1", "--runs", "3", "--scheduler", "serial", "--out", str(out), "--quiet"]
    assert main([*base, "--seed", "1"]) == 0
    assert main([*base, "--seed", "2", "--resume"]) == 2
    assert "different campaign (differs in seed)" in capsys.readouterr().err


def test_montecarlo_json_and_draw(capsys):
    assert main(["montecarlo", "--case", "1", "--runs", "6", "--seed", "4", "--scheduler", "serial", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["runs"] == 6
    assert set(out["percentiles"]) == {"max_alpha_eff_deg", "max_alpha_deg", "gml", "pmr", "gmh", "pmb", "gmb"}
    assert set(out["p_violation"]) == {"gml", "pmr", "gmh", "pmb", "all"}
    assert all(v["interval"] == "wilson" and 0 <= v["ci95"][0] <= v["ci95"][1] <= 1
               for v in out["p_violation"].values())
    worst = out["worst"][0]
    assert main(["montecarlo", "--case", "1", "--draw", str(worst["draw"]), "--seed", "4"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert math.isclose(one["max_alpha_eff_deg"], worst["max_alpha_eff_deg"], rel_tol=0, abs_tol=0)


def test_summary_counts_violations():
    cols = {"draw": [1, 0], "max_alpha_eff_deg": [0.5, math.inf], "max_alpha_deg": [0.5, math.inf],
            "diverged": [False, True], **{m: [1.0, math.nan] for m in ("gml", "pmr", "gmh", "pmb", "gmb")},
            "met_gml": [True, False], "met_pmr": [True, True], "met_gmh": [True, True], "met_pmb": [True, True],
            "all_met": [True, False], "build_ms": [1, 1], "margins_ms": [1, 1], "transient_ms": [1, 1]}
    s = summarise(cols, 1, 9)
    assert s["p_violation"]["gml"]["count"] == 1 and s["p_violation"]["pmr"]["count"] == 0
    assert s["diverged"] == 1 and s["worst"][0]["draw"] == 0 and s["worst"][0]["max_alpha_eff_deg"] is None
    assert s["percentiles"]["gml"]["n"] == 1
