"""The rule real-time tests follow on a shared host (tests/realtime_guard.py, docs/timing.md TIME-7),
on results made up for it: what passes, what skips by default, what fails on a dedicated host."""

from __future__ import annotations

import pytest
import realtime_guard
from realtime_guard import check_real_time_held

LATE_REASON = ("timing did not hold: more than 25 commands late, the result is not the design's (30 of 500 "
               "commands late, bus load 1,756 frames/s (0.9 x the bench's own 1,970), fault counters grown: "
               "PLANT STALE +32)")


def _result(late: int, runs: list[tuple[bool, str]]) -> dict:
    rows = [{"valid": v, "reason": why, "cycles": 500} for v, why in runs]
    return {"node_faults": {"PLANT": {"STALE": late}}, "cycles": 500 * len(rows),
            "valid": all(v for v, _ in runs), "reason": rows[-1]["reason"], "runs": rows}


@pytest.fixture
def quiet_host(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.setattr(realtime_guard, "host_load_per_cpu", lambda: 0.5)
    return monkeypatch


def test_a_run_on_time_passes(quiet_host) -> None:
    check_real_time_held(_result(4, [(True, "completed")] * 6))


def test_a_run_invalid_for_late_commands_is_a_real_time_miss_even_below_a_fifth_late(quiet_host) -> None:
    r = _result(34, [(True, "completed"), (True, "completed"), (False, LATE_REASON)])  # 34 of 1500: 2 %
    quiet_host.setattr(realtime_guard, "STRICT", False)
    with pytest.raises(pytest.skip.Exception, match="a run invalid: timing did not hold"):
        check_real_time_held(r)
    quiet_host.setattr(realtime_guard, "STRICT", True)
    with pytest.raises(pytest.fail.Exception, match="real time did not hold: 34 of 1500"):
        check_real_time_held(r)


def test_a_run_invalid_for_another_reason_is_not_excused(quiet_host) -> None:
    """Only the bench's own timing verdict is the host's; a faulted run is the test's to judge."""
    quiet_host.setattr(realtime_guard, "STRICT", False)
    check_real_time_held(_result(3, [(False, "flight software in FAULT")]))


def test_mostly_late_skips_by_default_and_fails_when_strict_unless_truly_overloaded(quiet_host) -> None:
    r = _result(200, [(True, "completed")])
    quiet_host.setattr(realtime_guard, "STRICT", True)
    with pytest.raises(pytest.fail.Exception):
        check_real_time_held(r)
    quiet_host.setattr(realtime_guard, "host_load_per_cpu", lambda: 2.5)
    with pytest.raises(pytest.skip.Exception, match="truly overloaded"):
        check_real_time_held(r)


def test_a_run_the_host_stalled_skips_even_when_strict_and_one_the_bench_was_late_fails(quiet_host) -> None:
    """TIME-12: the cause measured on the host decides: the host's stall is never the bench's failure."""
    host = LATE_REASON + "; cause: the host's: it stalled the guest (worst 100 ms: 64 ms waiting ...)"
    bench = LATE_REASON + "; cause: the bench's: the host gave the guest its CPU (worst 100 ms: 2 ms ...)"
    quiet_host.setattr(realtime_guard, "STRICT", True)
    with pytest.raises(pytest.skip.Exception, match="the host stalled the guest"):
        check_real_time_held(_result(30, [(True, "completed"), (False, host)]))
    with pytest.raises(pytest.fail.Exception, match="real time did not hold"):
        check_real_time_held(_result(30, [(True, "completed"), (False, bench)]))
