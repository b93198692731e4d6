"""The loop measurement on the bus in real time (docs/measure.md): ``acldt measure --mode realtime`` in
one User-Mode Linux guest — case 4 final, float64, without and with the timing suite's debug delay on
every cycle.

The report gives the sensor-to-command latency, the phase it costs at each 0 dB crossover and the
delay margin that remains; with every command on time the margins are lockstep's (the in-process twin
of the lockstep run, which ``tests/test_measure_vcan.py`` holds equal to the bus's to the last bit); a
2 ms debug delay on every cycle raises the latency by about 2 ms and the latency's phase by ω·2 ms. A
host too loaded for real time (more than 20 % of the commands late) skips the quantitative real-time
checks, as the timing suite does.
"""

from __future__ import annotations

import math

import pytest
from measure_driver import CASE_4_FINAL, SHORT, measure_on_bus, twin

from acldt_opt.bus_host import uml, vcan
from acldt_opt.measure.runner import TOLERANCE

BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
pytestmark = [pytest.mark.vcan, pytest.mark.realtime, pytest.mark.slow,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")]
DELAY_MS = 2.0
RT = (*CASE_4_FINAL, "--mode", "realtime", "--backend", "float64", *SHORT)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    delayed = (*RT, "--debug-delay-cycle", "0", "--debug-delay-ms", str(DELAY_MS), "--debug-delay-every")
    return measure_on_bus(tmp_path_factory.mktemp("measure_rt"), {"rt": RT, "rt_delay": delayed}, realtime=True)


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
        lock = twin("float64", short=True)  # the lockstep run's twin: equal to the bus's (test_measure_vcan)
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
