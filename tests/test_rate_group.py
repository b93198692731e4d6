"""The flight software's rate group without any bus: modes, watchdog, hold, stale cycles, timing.

Requirements: docs/fsw_process.md (FSWP-1, -3, -4, -7, -8).
"""

from __future__ import annotations

import math

import pytest

from flight_sw.rate_group import CYCLE_MOD, FAULT, RUN, STANDBY, Command, RateGroup, RateGroupConfig

T = 0.01
CFG = RateGroupConfig(period_s=T, lockstep_watchdog_s=0.5, realtime_watchdog_factor=1.5, hold_cycles=3)


def _running(realtime: bool = False, now: float = 100.0) -> RateGroup:
    rg = RateGroup(CFG)
    assert rg.start(now, realtime=realtime, table_loaded=True)
    return rg


def _cycle(rg: RateGroup, k: int, t0: float, exec_s: float = 1e-4, dc: float = 0.01):
    assert rg.begin_cycle(k)
    return rg.end_cycle(Command(k, dc, 0, 1), t0, t0 + exec_s, latency_s=2 * exec_s)


def test_modes_standby_run_standby_and_fault_left_only_by_reset() -> None:
    rg = RateGroup(CFG)
    assert rg.mode == STANDBY
    assert not rg.start(0.0, realtime=False, table_loaded=False)  # no committed table
    assert rg.mode == STANDBY
    assert rg.start(0.0, realtime=False, table_loaded=True) and rg.mode == RUN
    assert not rg.start(0.0, realtime=False, table_loaded=True)  # START in RUN: ignored
    assert rg.stop() and rg.mode == STANDBY and rg.watchdog_due == math.inf
    assert not rg.stop()  # STOP in STANDBY: nothing to do
    rg.start(0.0, realtime=False, table_loaded=True)
    for i in range(CFG.hold_cycles + 1):
        rg.poll(0.5 * (i + 1) + 0.01)
    assert rg.mode == FAULT
    assert not rg.stop() and rg.mode == FAULT  # STOP does not leave FAULT
    assert not rg.start(10.0, realtime=False, table_loaded=True) and rg.mode == FAULT
    assert not rg.begin_cycle(0)  # no law step in FAULT
    rg.reset()
    assert rg.mode == STANDBY
    rg.start(20.0, realtime=False, table_loaded=True)
    rg.reset()  # RESET during RUN
    assert rg.mode == STANDBY and rg.watchdog_due == math.inf


def test_no_law_step_outside_run() -> None:
    rg = RateGroup(CFG)
    assert not rg.begin_cycle(0)
    assert rg.sensor_frame(0)  # frames are collected (nothing is stale before a run)
    assert rg.poll(1e9) is None  # no watchdog in STANDBY


def test_the_watchdog_holds_the_last_command_then_faults() -> None:
    rg = _running(now=100.0)
    assert rg.poll(100.49) is None  # START grace: the first set is awaited 0.5 s
    _cycle(rg, 0, 100.2, dc=0.0123)
    assert rg.watchdog_due == pytest.approx(100.7)
    now = 100.2
    for i in range(CFG.hold_cycles):
        now += 0.5
        assert rg.poll(now - 1e-6) is None
        action = rg.poll(now)
        assert action is not None and not action.faulted
        assert action.hold == Command(0, 0.0123, 0, 1)
        assert rg.mode == RUN and rg.stale == i + 1
    now += 0.5
    action = rg.poll(now)
    assert action is not None and action.faulted and action.hold is None
    assert rg.mode == FAULT and rg.stale == CFG.hold_cycles + 1
    assert rg.poll(now + 100) is None  # no more commands in FAULT


def test_a_fresh_cycle_ends_the_hold() -> None:
    rg = _running(now=0.0)
    _cycle(rg, 0, 0.0)
    assert rg.poll(0.6) is not None and rg.missed == 1
    _cycle(rg, 1, 0.7)
    assert rg.missed == 0 and rg.poll(0.8) is None


def test_realtime_watchdog_is_one_and_a_half_periods() -> None:
    rg = _running(realtime=True, now=0.0)
    _cycle(rg, 0, 1.0)
    assert rg.watchdog_due == pytest.approx(1.0 + 1.5 * T)


def test_stale_replayed_and_older_cycles_are_counted_and_not_run() -> None:
    rg = _running()
    _cycle(rg, 5, 0.0)
    assert not rg.sensor_frame(5) and not rg.sensor_frame(4)  # replay, older
    assert rg.sensor_frame(6)
    assert not rg.begin_cycle(5) and not rg.begin_cycle(3)
    assert rg.stale == 4 and rg.cycles == 1
    assert rg.begin_cycle(6)


def test_the_cycle_counter_wraps() -> None:
    rg = _running()
    _cycle(rg, CYCLE_MOD - 1, 0.0)
    assert rg.sensor_frame(0) and rg.begin_cycle(0)
    assert rg.timing.overruns == 0


def test_a_skipped_cycle_and_a_long_execution_are_overruns() -> None:
    rg = _running(realtime=True)
    _cycle(rg, 0, 0.0)
    rep = _cycle(rg, 2, 0.02)  # cycle 1 skipped: a slip
    assert rep.overruns == 1
    rep = _cycle(rg, 3, 0.03, exec_s=0.015)  # longer than T
    assert rep.overruns == 2 and rg.timing.overruns == 2 and rg.published_overruns == 2


def test_realtime_timing_exec_latency_jitter() -> None:
    rg = _running(realtime=True)
    first = _cycle(rg, 0, 1.0, exec_s=0.002)
    assert first.jitter_us == 0.0
    assert first.exec_us == pytest.approx(2000.0) and first.latency_us == pytest.approx(4000.0)
    rep = _cycle(rg, 1, 1.0125, exec_s=0.001)
    assert rep.jitter_us == pytest.approx(2500.0)
    assert rep.max_exec_us == pytest.approx(2000.0)
    assert rg.timing.exec_us == pytest.approx([2000.0, 1000.0])
    assert rg.timing.jitter_us == pytest.approx([0.0, 2500.0])


def test_latency_defaults_to_the_execution_time_without_a_receive_stamp() -> None:
    rg = _running(realtime=True)
    assert rg.begin_cycle(0)
    rep = rg.end_cycle(Command(0, 0.0, 0, 0), 1.0, 1.003, latency_s=None)
    assert rep.latency_us == rep.exec_us


def test_lockstep_publishes_no_wall_clock_figure() -> None:
    rg = _running(realtime=False)
    _cycle(rg, 0, 0.0)
    rep = _cycle(rg, 2, 0.5, exec_s=0.02)  # a slip and an overrun, counted ...
    assert rg.timing.overruns == 2
    assert (rep.exec_us, rep.latency_us, rep.jitter_us, rep.overruns, rep.max_exec_us) == (0, 0, 0, 0, 0)
    assert rg.published_overruns == 0  # ... but not published


def test_heartbeat_every_tenth_cycle() -> None:
    rg = _running()
    beats = [_cycle(rg, k, 0.01 * k).heartbeat for k in range(21)]
    assert [k for k, b in enumerate(beats) if b] == [0, 10, 20]


def test_start_resets_the_run_statistics() -> None:
    rg = _running(realtime=True)
    _cycle(rg, 0, 0.0)
    _cycle(rg, 2, 0.02)
    rg.stop()
    rg.start(5.0, realtime=False, table_loaded=True)
    assert rg.cycles == 0 and rg.timing.overruns == 0 and rg.last_cycle is None and not rg.realtime
    assert rg.begin_cycle(0)  # any cycle is fresh after START


@pytest.mark.parametrize("kw", [{"period_s": 0.0}, {"hold_cycles": -1}], ids=["period", "hold"])
def test_bad_settings_are_refused(kw: dict) -> None:
    with pytest.raises(ValueError):
        RateGroupConfig(**kw)


def test_the_cycle_gate_expects_cycle_0_then_the_next_cycle_only() -> None:
    rg = RateGroup()
    assert not rg.expects(0)  # STANDBY: no sensor frame is wanted
    rg = _running()
    assert rg.expects(0) and not rg.expects(1) and not rg.expects(500)
    _cycle(rg, 0, 100.0)
    assert rg.expects(1) and not rg.expects(0) and not rg.expects(2) and not rg.expects(CYCLE_MOD - 1)
    rt = _running(realtime=True)
    _cycle(rt, 0, 100.0)
    hold = rt.cfg.hold_cycles
    assert rt.expects(1) and rt.expects(1 + hold) and not rt.expects(2 + hold) and not rt.expects(0)
    _cycle(rg, 1, 100.01)
    for k in range(2, CYCLE_MOD + 5):  # the gate follows the 16-bit wrap
        assert rg.expects(k % CYCLE_MOD)
        _cycle(rg, k % CYCLE_MOD, 100.0 + 0.01 * k)
