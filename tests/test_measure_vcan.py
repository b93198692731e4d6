"""The loop measurement on the bus (docs/measure.md): ``acldt measure`` in one User-Mode Linux guest —
case 4 final in lockstep with the process's default (fixed-point) law and with float64, and in real
time without and with the timing suite's debug delay on every cycle.

Lockstep: the measured margins are within the stated tolerance of ``acldt evaluate`` (GMB of the bench
model, docs/measure.md), and equal to the last bit to the in-process twin of the same run
(:func:`acldt_opt.measure.runner.measure_in_process`) — so the ten-point test in process is the bus's.
Real time: the report gives the sensor-to-command latency, the phase it costs at each 0 dB crossover
and the delay margin that remains; a 2 ms debug delay on every cycle raises the latency by about 2 ms
and the latency's phase by ω·2 ms. A host too loaded for real time (more than 20 % of the commands
late) skips the quantitative real-time checks, as the timing suite does.
"""

from __future__ import annotations

import json
import math
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import run_on_vcan
from acldt_opt.measure.runner import MEASURE_RK4_STEP_S, TOLERANCE, measure_in_process

ROOT = Path(__file__).resolve().parent.parent
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
pytestmark = [pytest.mark.vcan, pytest.mark.realtime, pytest.mark.slow,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")]
DELAY_MS = 2.0
SHORT = ("--settle", "3", "--window", "5")  # 800 cycles: enough for the crossings, not for GMB (docs/measure.md)
RT = ("--mode", "realtime", "--backend", "float64", *SHORT)


def _acldt(*args: str) -> str:
    return " ".join(shlex.quote(a) for a in (sys.executable, "-m", "acldt_opt.cli", *args))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    d = tmp_path_factory.mktemp("measure")
    base = ("measure", "--case", "4", "--point", "final", "--json", "--quiet")
    jobs = {"fixed": base, "float64": (*base, "--backend", "float64", *SHORT), "rt": (*base, *RT),
            "rt_delay": (*base, *RT, "--debug-delay-cycle", "0", "--debug-delay-ms", str(DELAY_MS),
                         "--debug-delay-every")}
    cmd = "; ".join(f"{_acldt(*args)} > {d / name}.json 2> {d / name}.err" for name, args in jobs.items())
    run_on_vcan(["sh", "-c", cmd], cwd=ROOT, timeout=1500, realtime=True)
    out = {}
    for name in jobs:
        text = (d / f"{name}.json").read_text()
        out[name] = json.loads(text) if text.strip() else {"error": (d / f"{name}.err").read_text()[-2000:]}
    return out


def _evaluate(backend: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "acldt_opt.cli", "evaluate", "--case", "4", "--point", "final",
                           "--json", "--backend", backend], capture_output=True, text=True, cwd=ROOT, timeout=300)
    return json.loads(proc.stdout)["margins"]


def test_acldt_measure_case_4_final_gives_the_margins_of_acldt_evaluate_within_tolerance(runs) -> None:
    """The issue's criterion, as typed: the process's default law (fixed), the default plan."""
    backend = "fixed"
    r = runs[backend]
    assert "margins" in r, r
    print(json.dumps({k: r[k] for k in ("margins", "analytic", "difference", "difference_bench_model")}, indent=1))
    evaluate = _evaluate(backend)
    assert set(r["margins"]) == set(evaluate) == set(MARGINS)
    assert r["analytic"] == pytest.approx(evaluate, abs=1e-9)  # the analytic column is acldt evaluate's
    for m in ("gml", "gmh", "gmb"):  # all five (the plant at the measurement's 1.25 ms RK4 step)
        assert abs(r["margins"][m] - evaluate[m]) <= TOLERANCE["gain_db"], m
    for m in ("pmr", "pmb"):
        assert abs(r["margins"][m] - evaluate[m]) <= TOLERANCE["phase_deg"], m
    assert r["plant_rk4_step_s"] == MEASURE_RK4_STEP_S and all(r["within_tolerance"].values()), r["within_tolerance"]
    assert not r["warnings"] and r["record"]["limited_cycles"] == 0 and r["record"]["late_commands"] == 0


@pytest.mark.parametrize("backend", ["fixed", "float64"])
def test_the_bus_measurement_equals_its_in_process_twin_to_the_last_bit(runs, backend) -> None:
    options = {} if backend == "fixed" else {"settle_s": 3.0, "window_s": 5.0}
    (twin,) = measure_in_process([(4, "final", dict(get_case(4).point("final").params))], backend=backend,
                                 plan_options=options)
    got = runs[backend]["margins"]
    want = twin.measured.as_dict()
    assert {m: float.hex(got[m]) for m in MARGINS} == {m: float.hex(want[m]) for m in MARGINS}


def _realtime_ok(r: dict) -> None:
    assert "margins" in r, r.get("error")
    late = r["record"]["late_commands"]
    if late > 0.2 * r["record"]["cycles_recorded"]:
        pytest.skip(f"host too loaded for real time: {late} of {r['record']['cycles_recorded']} commands late")


def test_the_real_time_measurement_reports_latency_its_phase_and_the_remaining_delay_margin(runs) -> None:
    r = runs["rt"]
    assert "margins" in r, r.get("error")
    d = r["delay"]
    assert set(d["latency_ms"]) == {"p50", "p99", "max"} and d["model_crossovers"]
    for c in d["crossovers"] + d["model_crossovers"]:  # the conversion: ω·τ and the margin left beyond the model's d
        for q in ("p50", "p99"):
            assert c["latency_phase_deg"][q] == pytest.approx(math.degrees(c["rad_s"] * d["latency_ms"][q] / 1e3))
        assert c["remaining_delay_margin_ms"] == pytest.approx(c["delay_margin_ms"] - d["latency_ms"]["p99"])
    _realtime_ok(r)
    assert d["crossovers"]  # PMR and the first bending pair's 0 dB crossings
    assert 0 < d["latency_ms"]["p50"] < 8.0  # before the plant's deadline
    assert d["effective_delay_ms"] > -0.1  # a late command is held a cycle: only ever more delay
    if r["record"]["late_commands"] == 0:  # commands on time take effect at t_k: the loop is lockstep's
        lock = runs["float64"]["margins"]
        for m in ("pmr", "pmb"):
            assert abs(r["margins"][m] - lock[m]) <= TOLERANCE["phase_deg"], m
        for m in ("gml", "gmh"):
            assert abs(r["margins"][m] - lock[m]) <= TOLERANCE["gain_db"], m


def test_a_debug_delay_on_every_cycle_shows_up_as_its_latency_and_the_phase_it_costs(runs) -> None:
    base, slow = runs["rt"], runs["rt_delay"]
    _realtime_ok(base)  # a host too loaded for real time skips: the delayed run cannot be judged either
    _realtime_ok(slow)
    extra = slow["delay"]["latency_ms"]["p50"] - base["delay"]["latency_ms"]["p50"]
    assert 0.6 * DELAY_MS < extra < 2.0 * DELAY_MS, extra
    for c0, c1 in zip(base["delay"]["crossovers"], slow["delay"]["crossovers"]):
        gained = c1["latency_phase_deg"]["p50"] - c0["latency_phase_deg"]["p50"]
        assert gained == pytest.approx(math.degrees(c1["rad_s"] * extra / 1e3), rel=0.05, abs=0.2)


@pytest.mark.optin  # ~15 min in the guest
@pytest.mark.parametrize("backend", ["float64", "fixed"])
def test_the_ten_points_on_the_bus_equal_their_in_process_twins(tmp_path, backend) -> None:
    """MEAS-7 for all ten published points, in one bench: the bus's measured margins are the in-process
    twin's to the last bit (so MEAS-6, measured in process, holds on the bus)."""
    out = tmp_path / "ten.json"
    run_on_vcan([sys.executable, str(ROOT / "tests" / "measure_driver.py"), backend, str(out)], cwd=ROOT, timeout=7200)
    bus = json.loads(out.read_text())
    twins = measure_in_process([(r["case"], r["point"], dict(get_case(r["case"]).point(r["point"]).params))
                                for r in bus], backend=backend)
    for r, t in zip(bus, twins, strict=True):
        want = t.measured.as_dict()
        assert {m: float.hex(r["margins"][m]) for m in MARGINS} == {m: float.hex(want[m]) for m in MARGINS}, r["case"]
