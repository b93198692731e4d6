"""The 10 ms rate group of the flight software, pure: modes, watchdog, hold-last-command, timing.

Modelled on F Prime's ``Svc/ActiveRateGroup``: the rate group is driven by explicit events and
times (a sensor frame of cycle k, a complete set, START/STOP/RESET, ``poll(now)``) and answers with
what the node must send. It reads no clock and touches no bus; the node module
(:mod:`flight_sw.node`) reads the clock, runs the law and encodes the frames.

Modes (the values are the DBC's ``STATUS_FSW.FSW_MODE``):

* STANDBY — at start, after RESET, after STOP or the plant's SIM_RESULT during RUN;
* RUN — after START in STANDBY with a committed table: one law step per complete sensor set;
* FAULT — after ``hold_cycles + 1`` missed cycles in RUN; left only by RESET.

Watchdog: in RUN a missed cycle is declared when no sensor set arrived for ``lockstep_watchdog_s``
(lockstep) or ``realtime_watchdog_factor · T`` (real time); it is counted as STALE and the last
command is held (re-sent) — ``hold_cycles`` times, then FAULT.

Timing (microseconds, real time only; lockstep publishes zeros so that the same inputs give the
same frames): EXEC_TIME = trigger → δc computed, LATENCY = first sensor frame received → δc
computed, JITTER = start-to-start period − T, OVERRUNS = EXEC_TIME > T or a skipped cycle.
Requirements: docs/fsw_process.md.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Final

from bus_defs import dbc

__all__ = ["CYCLE_MOD", "FAULT", "MODE_NAMES", "RUN", "STANDBY", "Command", "CycleReport", "RateGroup",
           "RateGroupConfig", "TimingStats", "WatchdogAction"]

log = logging.getLogger("flight_sw.rate_group")

STANDBY: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "STANDBY")
RUN: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "RUN")
FAULT: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "FAULT")
MODE_NAMES: Final = {STANDBY: "STANDBY", RUN: "RUN", FAULT: "FAULT"}
#: The cycle counter k is 16 bits on the wire (SENSORS_IMU.CYCLE, ACT_CMD.CYCLE_ECHO).
CYCLE_MOD: Final = dbc.counter_modulus("SENSORS_IMU", "CYCLE")  # the sensor frames' cycle counter
#: START: the first sensor set is awaited at least this long (the plant's first cycle).
START_GRACE_S: Final = 0.5
_US: Final = 1e6


@dataclass(frozen=True)
class RateGroupConfig:
    """Rate-group settings (seconds).

    :ivar period_s: the autopilot cycle T.
    :ivar lockstep_watchdog_s: lockstep: wall time without a sensor set that counts as one missed cycle
        (2 s: long enough that a CPU hog beside the bench never fires it, docs/timing.md TIME-2).
    :ivar realtime_watchdog_factor: real time: a missed cycle is declared after this many periods.
    :ivar hold_cycles: missed cycles with the last command held; one more and the mode is FAULT.
    """

    period_s: float = 0.01
    lockstep_watchdog_s: float = 2.0  # a loaded one-CPU guest stalls a bench process for 0.1-0.6 s
    realtime_watchdog_factor: float = 1.5
    hold_cycles: int = 5

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"period must be positive, got {self.period_s}")
        if self.hold_cycles < 0:
            raise ValueError(f"hold_cycles must be >= 0, got {self.hold_cycles}")


@dataclass
class TimingStats:
    """Rate-group timing of the current run (microseconds)."""

    exec_us: list[float] = field(default_factory=list)
    latency_us: list[float] = field(default_factory=list)
    jitter_us: list[float] = field(default_factory=list)
    overruns: int = 0
    max_exec_us: float = 0.0


@dataclass(frozen=True)
class Command:
    """The content of one ACT_CMD: δc of cycle ``cycle`` and the limiter flags (0/1)."""

    cycle: int
    delta_c: float
    mag_limited: int
    bucket_limited: int


@dataclass(frozen=True)
class WatchdogAction:
    """What :meth:`RateGroup.poll` asks for: re-send ``hold``, or (``faulted``) report FAULT at once."""

    hold: Command | None = None
    faulted: bool = False


@dataclass(frozen=True)
class CycleReport:
    """Timing telemetry of one cycle as published (zeros in lockstep) and whether a heartbeat is due."""

    cycle: int
    exec_us: float
    latency_us: float
    jitter_us: float
    overruns: int
    max_exec_us: float
    heartbeat: bool


class RateGroup:
    """Mode machine, watchdog, hold and timing statistics of the 10 ms rate group."""

    def __init__(self, cfg: RateGroupConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else RateGroupConfig()
        self.mode: int = STANDBY
        self.realtime = False
        self.stale = 0  # STALE of FAULTS_FSW: missed cycles and frames/sets of cycles already run
        self.watchdog_due = math.inf
        self._begin_run(False)

    def _begin_run(self, realtime: bool) -> None:
        self.realtime = realtime
        self.last_cycle: int | None = None
        self.held = Command(0, 0.0, 0, 0)
        self.missed = 0
        self.cycles = 0
        self.timing = TimingStats()
        self._last_start: float | None = None

    def watchdog_s(self) -> float:
        """Wall time without a sensor set that is one missed cycle, in the current run's mode."""
        if self.realtime:
            return self.cfg.realtime_watchdog_factor * self.cfg.period_s
        return self.cfg.lockstep_watchdog_s

    def _set_mode(self, mode: int) -> None:
        if mode != self.mode:
            log.info("fsw: %s -> %s", MODE_NAMES[self.mode], MODE_NAMES[mode])
        self.mode = mode

    # ------------------------------------------------------------------ run control

    def start(self, now: float, *, realtime: bool, table_loaded: bool) -> bool:
        """START: RUN from STANDBY with a committed table (else ignored: False)."""
        if self.mode != STANDBY or not table_loaded:
            log.warning("fsw: START ignored (mode %s, %s)", MODE_NAMES[self.mode],
                        "table loaded" if table_loaded else "no parameter table")
            return False
        self._begin_run(realtime)
        self._set_mode(RUN)
        self.watchdog_due = now + max(self.watchdog_s(), START_GRACE_S)
        return True

    def stop(self) -> bool:
        """STOP or the plant's SIM_RESULT: RUN → STANDBY (True: send the final counters at once)."""
        if self.mode != RUN:
            return False
        self.reset()
        return True

    def reset(self) -> None:
        """RESET: STANDBY from any mode (the only way out of FAULT)."""
        self._set_mode(STANDBY)
        self.watchdog_due = math.inf

    # ------------------------------------------------------------------ sensor sets

    def _newer(self, k: int) -> bool:
        assert self.last_cycle is not None
        step = (k - self.last_cycle) % CYCLE_MOD
        return 0 < step < CYCLE_MOD // 2

    def expects(self, k: int) -> bool:
        """Whether a sensor frame of cycle ``k`` may be used (the node's cycle gate, RUN only).

        The first set of a run is cycle 0 (the plant starts every run there); then the cycle after
        the last one run (or in real time, up to ``hold_cycles`` cycles further: a slip). The set
        being assembled may be completed: ``k`` = the last cycle + 1 while its other frame is
        awaited. Anything else — a replay, a frame of another run — is refused before it can touch
        the receiver's state."""
        if self.mode != RUN:
            return False
        if self.last_cycle is None:
            return k == 0 if not self.realtime else (k % CYCLE_MOD) <= self.cfg.hold_cycles
        step = (k - self.last_cycle) % CYCLE_MOD
        return 1 <= step <= (1 + self.cfg.hold_cycles if self.realtime else 1)

    def sensor_frame(self, k: int) -> bool:
        """A sensor frame of cycle ``k`` arrived: False (counted STALE) if that cycle already ran."""
        if self.mode == RUN and self.last_cycle is not None and not self._newer(k):
            self.stale += 1
            return False
        return True

    def begin_cycle(self, k: int) -> bool:
        """A complete sensor set of cycle ``k``: True if the law is to run (RUN, a newer cycle).

        A set of the same or an older cycle is counted STALE; a skipped cycle is an overrun (slip).
        """
        if self.mode != RUN:
            return False
        if self.last_cycle is not None:
            step = (k - self.last_cycle) % CYCLE_MOD
            if step == 0 or step >= CYCLE_MOD // 2:
                self.stale += 1
                return False
            if step > 1:
                self.timing.overruns += 1
        return True

    def end_cycle(self, command: Command, t0: float, t1: float, latency_s: float | None) -> CycleReport:
        """The law of ``command.cycle`` ran from ``t0`` to ``t1`` (the first sensor frame was
        received ``latency_s`` before ``t1``, if known): book the timing, arm the watchdog."""
        exec_us = (t1 - t0) * _US
        jitter_us = 0.0 if self._last_start is None else ((t0 - self._last_start) - self.cfg.period_s) * _US
        latency_us = exec_us if latency_s is None else max(0.0, latency_s * _US)
        self._last_start = t0
        tm = self.timing
        if exec_us > self.cfg.period_s * _US:
            tm.overruns += 1
        tm.exec_us.append(exec_us)
        tm.latency_us.append(latency_us)
        tm.jitter_us.append(jitter_us)
        tm.max_exec_us = max(tm.max_exec_us, exec_us)
        self.held = command
        self.last_cycle = command.cycle
        self.missed = 0
        self.cycles += 1
        self.watchdog_due = t0 + self.watchdog_s()
        rt = self.realtime  # lockstep frames carry no wall-clock figure
        return CycleReport(command.cycle, exec_us if rt else 0.0, latency_us if rt else 0.0,
                           jitter_us if rt else 0.0, tm.overruns if rt else 0, tm.max_exec_us if rt else 0.0,
                           heartbeat=command.cycle % 10 == 0)

    @property
    def published_overruns(self) -> int:
        """OVERRUNS of STATUS_FSW: the run's count in real time, 0 in lockstep."""
        return self.timing.overruns if self.realtime else 0

    # ------------------------------------------------------------------ time

    def poll(self, now: float) -> WatchdogAction | None:
        """The watchdog at time ``now``: hold the last command, or FAULT after too many misses."""
        if self.mode != RUN or now < self.watchdog_due:
            return None
        self.missed += 1
        self.stale += 1
        if self.missed > self.cfg.hold_cycles:
            log.warning("fsw: no sensor set for %d cycles: FAULT", self.missed)
            self._set_mode(FAULT)
            self.watchdog_due = math.inf
            return WatchdogAction(faulted=True)
        self.watchdog_due = now + self.watchdog_s()
        held = self.held
        return WatchdogAction(hold=Command(self.last_cycle or 0, held.delta_c, held.mag_limited,
                                           held.bucket_limited))
