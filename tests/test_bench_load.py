"""What a run saw of the load, and the rule that a real-time run whose timing did not hold is invalid
(docs/timing.md TIME-8, docs/security.md SEC-11): :mod:`acldt_opt.bench.load` on made-up probes."""

from __future__ import annotations

import uuid

import can
import pytest

from acldt_opt.bench.load import (
    MAX_LATE_FRACTION,
    NOMINAL_FRAMES_PER_S,
    LoadProbe,
    describe,
    interface_frames,
    judge,
    load_report,
    merge_loads,
)
from bus_defs import dbc


def _probe(t: float, frames: int | None, cpu: float, crc: int = 0, saturated: int = 0) -> LoadProbe:
    faults = {"FSW": {"LOST": 0, "STALE": 1, "CRC_ERR": crc, "CTR_ERR": 0, "UNKNOWN_ID": 0, "WRONG_DLC": 0,
                      "SATURATED": saturated},
              "PLANT": {"LOST": 0, "STALE": 0, "CRC_ERR": crc // 2, "CTR_ERR": 0, "UNKNOWN_ID": 0, "WRONG_DLC": 0,
                        "SATURATED": 0}}
    return LoadProbe(t, frames, cpu, faults)


def _flooded(late: int = 40, cycles: int = 500) -> dict:
    return load_report(_probe(10.0, 1000, 1.0), _probe(15.0, 101_000, 2.5, crc=255, saturated=1),
                       late_commands=late, cycles=cycles, tuner_frames=50_000)


def test_the_nominal_rate_is_every_cyclic_frame_of_the_dbc() -> None:
    n10 = sum(1 for n in dbc.frame_names() if dbc.cycle_time(n) == 0.010)
    n100 = sum(1 for n in dbc.frame_names() if dbc.cycle_time(n) == 0.100)
    assert NOMINAL_FRAMES_PER_S == pytest.approx(100 * n10 + 10 * n100)


def test_the_report_holds_the_bus_load_late_commands_and_the_fault_counters_that_grew() -> None:
    load = _flooded()
    assert load["bus_frames"] == 100_000 and load["bus_frames_per_s"] == pytest.approx(20_000)
    assert load["tuner_frames_per_s"] == pytest.approx(10_000) and load["tuner_cpu_s"] == pytest.approx(1.5)
    assert load["late_allowed"] == pytest.approx(MAX_LATE_FRACTION * 500)
    assert load["faults_grown"] == {"FSW": {"CRC_ERR": 255, "SATURATED": 1}, "PLANT": {"CRC_ERR": 127}}
    text = describe(load)
    assert "40 of 500 commands late" in text and "bus load 20,000 frames/s" in text
    assert "FSW CRC_ERR +255 (saturated at 255)" in text and "PLANT CRC_ERR +127" in text


def test_a_real_time_run_with_too_many_late_commands_is_invalid_and_says_why() -> None:
    valid, reason = judge(True, "completed", _flooded(late=40))
    assert not valid and reason.startswith("timing did not hold: more than 25 commands late")
    assert "bus load 20,000 frames/s" in reason and "CRC_ERR" in reason
    assert judge(True, "completed", _flooded(late=25)) == (True, "completed")  # at the threshold: valid


def test_an_invalid_run_says_what_load_it_saw() -> None:
    valid, reason = judge(False, "plant reports the run invalid (STOPPED)", _flooded(late=123, cycles=124))
    assert not valid and reason.startswith("plant reports the run invalid (STOPPED) (123 of 124 commands late")


def test_without_an_interface_counter_the_bus_load_is_not_claimed() -> None:
    load = load_report(_probe(0, None, 0), _probe(5, None, 1), late_commands=0, cycles=500, tuner_frames=9000)
    assert load["bus_frames_per_s"] is None and "bus load not measured" in describe(load)
    with can.Bus(interface="virtual", channel=f"load-{uuid.uuid4().hex}") as bus:
        assert interface_frames(bus)() is None


def test_back_to_back_runs_sum_their_load() -> None:
    a, b = _flooded(late=3), _flooded(late=4)
    m = merge_loads([a, b])
    assert m["late_commands"] == 7 and m["cycles"] == 1000 and m["late_allowed"] == pytest.approx(50)
    assert m["bus_frames"] == 200_000 and m["bus_frames_per_s"] == pytest.approx(20_000)
    assert m["faults_grown"]["FSW"] == {"CRC_ERR": 510, "SATURATED": 1}
    assert merge_loads([a]) == a
