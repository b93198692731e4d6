"""The flight-software process: the 10 ms rate group on the CAN bus around the pure control law.

Bus I/O only; the law is :func:`flight_sw.law.step` (float64 backend). The transport is
configuration: :class:`FswNode` takes any python-can bus (SocketCAN in the process, ``virtual`` in
unit tests). Requirements and fault responses: docs/fsw_process.md.

Per accepted sensor set of cycle k (RUN mode): law step → FSW_TLM_1..4 (k) → [STATUS_FSW,
FAULTS_FSW when k mod 10 = 0] → ACT_CMD (CYCLE_ECHO = k). ACT_CMD goes last: in lockstep it is
the token that lets the plant integrate to k+1, so every frame of a cycle is causally ordered and a
run's frame sequence is deterministic.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import can
import numpy as np

from bus_defs import config as bus_config
from bus_defs import dbc

from .backends import DEFAULT_BACKEND, backend_names, check_backend, get_backend
from .params import PARAMS, ParamError, ParamTable, check_value, make_table
from .upload import commit_mac, key_from_env

__all__ = ["FswConfig", "FswNode", "main"]

log = logging.getLogger("flight_sw.node")

STANDBY: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "STANDBY")
RUN: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "RUN")
FAULT: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "FAULT")
_MODE_NAMES: Final = {STANDBY: "STANDBY", RUN: "RUN", FAULT: "FAULT"}

_CMD = {name: dbc.enum_value("SIM_CTRL", "CMD", name) for name in ("RESET", "START", "STOP")}
_REALTIME: Final = dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")
_REASON = {
    name: dbc.enum_value("PARAM_ACK", "REASON", name)
    for name in ("OK", "BAD_INDEX", "OUT_OF_RANGE", "NOT_FINITE", "NOT_IN_STANDBY", "INCOMPLETE_TABLE",
                 "BAD_CRC", "NOT_AUTHENTICATED")
}
_ACK_OF_SET: Final = dbc.enum_value("PARAM_ACK", "ACK_OF", "SET")
_ACK_OF_COMMIT: Final = dbc.enum_value("PARAM_ACK", "ACK_OF", "COMMIT")
_CYCLE_MOD: Final = dbc.counter_modulus("SENSORS_IMU", "CYCLE")
_TAG_MOD: Final = dbc.counter_modulus("FSW_TLM_2", "CYCLE_TAG")
_US: Final = 1e6


@dataclass(frozen=True)
class FswConfig:
    """Rate-group and protocol settings (all times in seconds).

    :ivar period_s: the autopilot cycle T (the launcher passes the vehicle's).
    :ivar lockstep_watchdog_s: lockstep: wall time without a sensor set that counts as one missed
        cycle (lockstep has no wall-clock period; generous so that a loaded machine never trips it).
    :ivar realtime_watchdog_factor: real time: a missed cycle is declared after this many periods.
    :ivar hold_cycles: missed cycles during which the last command is held (re-sent); one more
        and the FSW goes to FAULT.
    :ivar heartbeat_s: STATUS/FAULTS period when not running.
    :ivar key: the parameter-commit key (:mod:`flight_sw.upload`).
    """

    period_s: float = 0.01
    lockstep_watchdog_s: float = 0.5
    realtime_watchdog_factor: float = 1.5
    hold_cycles: int = 5
    heartbeat_s: float = 0.1
    key: bytes = b""
    backend: str = DEFAULT_BACKEND  # the control law's numeric backend (flight_sw.backends)

    def __post_init__(self) -> None:
        check_backend(self.backend)
        if not self.period_s > 0:
            raise ValueError(f"period must be positive, got {self.period_s}")
        if self.hold_cycles < 0:
            raise ValueError(f"hold_cycles must be >= 0, got {self.hold_cycles}")


@dataclass
class TimingStats:
    """Rate-group timing of the current run (microseconds)."""

    exec_us: list[float]
    latency_us: list[float]
    jitter_us: list[float]
    overruns: int = 0
    max_exec_us: float = 0.0


class FswNode:
    """The flight software on one bus. Drive it with :meth:`run` (or :meth:`handle`/:meth:`poll`)."""

    def __init__(self, bus: can.BusABC, cfg: FswConfig | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.cfg = cfg if cfg is not None else FswConfig(key=key_from_env())
        self.key = self.cfg.key or key_from_env()
        self.clock = clock
        self.law = get_backend(self.cfg.backend)
        self.tx = dbc.Encoder()
        self.rx = dbc.Receiver("FSW")
        self.sensors = dbc.CycleAssembler("SENSORS")
        self.mode = STANDBY
        self.realtime = False
        self.active: ParamTable | None = None
        self.active_crc = 0
        self.active_txn = 0
        self._coeffs = None
        self._staged: dict[int, float] = {}
        self._staged_txn: int | None = None
        self._law = None
        self._last_cycle: int | None = None
        self._held = (0.0, 0, 0)  # δc, mag-limited flag, bucket-limited flag
        self._missed = 0
        self._watchdog_due = math.inf
        self._next_heartbeat = 0.0
        self._last_start: float | None = None
        self._first_sensor_stamp: float | None = None
        self.cycles = 0
        self.timing = TimingStats([], [], [])

    # ------------------------------------------------------------------ main loop

    def run(self, stop: threading.Event) -> None:
        """Serve the bus until ``stop`` is set."""
        self.poll()
        while not stop.is_set():
            now = self.clock()
            wait = min(self._next_heartbeat, self._watchdog_due) - now
            msg = self.bus.recv(timeout=min(max(wait, 0.0), 0.05))
            if msg is not None:
                self.handle(msg)
            self.poll()

    def poll(self) -> None:
        """Time-driven work: the watchdog and the heartbeats."""
        now = self.clock()
        if self.mode == RUN and now >= self._watchdog_due:
            self._missed_cycle(now)
        if now >= self._next_heartbeat:
            self._heartbeat(now)

    def _watchdog_s(self) -> float:
        if self.realtime:
            return self.cfg.realtime_watchdog_factor * self.cfg.period_s
        return self.cfg.lockstep_watchdog_s

    def _missed_cycle(self, now: float) -> None:
        self._missed += 1
        self.rx.faults.stale += 1
        if self._missed > self.cfg.hold_cycles:
            log.warning("fsw: no sensor set for %d cycles: FAULT", self._missed)
            self._set_mode(FAULT)
            self._watchdog_due = math.inf
            self._heartbeat(now)
            return
        dc, mag, bucket = self._held
        self._send_act_cmd(self._last_cycle or 0, dc, mag, bucket)  # hold the last command
        self._watchdog_due = now + self._watchdog_s()

    def _set_mode(self, mode: int) -> None:
        if mode != self.mode:
            log.info("fsw: %s -> %s", _MODE_NAMES[self.mode], _MODE_NAMES[mode])
        self.mode = mode

    # ------------------------------------------------------------------ frames in

    def handle(self, msg: can.Message) -> None:
        """Check and act on one received frame; bad frames are counted and ignored."""
        got = self.rx.check(msg)
        if not got.accepted or got.values is None:
            return
        v = got.values
        name = got.name
        if name in ("SENSORS_IMU", "SENSORS_NOZ"):
            if self.mode == RUN and self._last_cycle is not None and not self._newer(int(v["CYCLE"])):
                self.rx.faults.stale += 1  # a frame of a cycle already run (e.g. a replay): ignore
                return
            if name == "SENSORS_IMU":
                self._first_sensor_stamp = got.timestamp
            cycle_set = self.sensors.add(got)
            if cycle_set is not None and self.mode == RUN:
                self._cycle(cycle_set)
        elif name == "SIM_CTRL":
            self._sim_ctrl(v)
        elif name == "SIM_RESULT":
            if self.mode == RUN:
                self._end_run()
        elif name == "PARAM_SET":
            self._param_set(v)
        elif name == "PARAM_COMMIT":
            self._param_commit(v)

    def _newer(self, k: int) -> bool:
        assert self._last_cycle is not None
        step = (k - self._last_cycle) % _CYCLE_MOD
        return 0 < step < _CYCLE_MOD // 2

    def _sim_ctrl(self, v: dict) -> None:
        cmd = int(v["CMD"])
        if cmd == _CMD["RESET"]:
            self._set_mode(STANDBY)
            self._watchdog_due = math.inf
            self._heartbeat(self.clock())
        elif cmd == _CMD["START"]:
            if self.mode != STANDBY or self._coeffs is None:
                log.warning("fsw: START ignored (mode %s, %s)", _MODE_NAMES[self.mode],
                            "table loaded" if self._coeffs is not None else "no parameter table")
                return
            self.realtime = int(v["SIM_MODE"]) == _REALTIME
            self._law = self.law.initial_state(self._coeffs)
            self._last_cycle = None
            self._held = (0.0, 0, 0)
            self._missed = 0
            self._last_start = None
            self.cycles = 0
            self.timing = TimingStats([], [], [])
            self.sensors = dbc.CycleAssembler("SENSORS")
            self._set_mode(RUN)
            self._watchdog_due = self.clock() + max(self._watchdog_s(), 0.5)
        elif cmd == _CMD["STOP"]:
            if self.mode == RUN:
                self._end_run()

    def _end_run(self) -> None:
        self._set_mode(STANDBY)
        self._watchdog_due = math.inf
        self._heartbeat(self.clock())  # final counters of the run at once

    # ------------------------------------------------------------------ the rate group

    def _cycle(self, cs: dbc.CycleSet) -> None:
        t0 = self.clock()
        k = int(cs.cycle)
        if self._last_cycle is not None:
            step = (k - self._last_cycle) % _CYCLE_MOD
            if step == 0 or step >= _CYCLE_MOD // 2:  # same or older cycle: stale, ignore
                self.rx.faults.stale += 1
                return
            if step > 1:
                self.timing.overruns += 1  # a cycle slipped
        assert self._coeffs is not None and self._law is not None
        inputs = self.law.LawInputs(np.array([float(cs.values["THETA_M"])]), np.array([float(cs.values["DV_N"])]),
                               np.array([float(cs.values["DELTA_M"])]))
        self._law, out = self.law.step(self._law, inputs, self._coeffs)
        t1 = self.clock()
        dc = float(out.delta_c[0])
        mag, bucket = int(bool(out.mag_limited[0])), int(bool(out.bucket_limited[0]))
        exec_us = (t1 - t0) * _US
        jitter_us = 0.0 if self._last_start is None else ((t0 - self._last_start) - self.cfg.period_s) * _US
        latency_us = exec_us
        if self._first_sensor_stamp:
            latency_us = max(0.0, (time.time() - self._first_sensor_stamp) * _US)
        self._last_start = t0
        if exec_us > self.cfg.period_s * _US:
            self.timing.overruns += 1
        tm = self.timing
        tm.exec_us.append(exec_us)
        tm.latency_us.append(latency_us)
        tm.jitter_us.append(jitter_us)
        tm.max_exec_us = max(tm.max_exec_us, exec_us)
        # Lockstep frames carry no wall-clock figure: the same inputs give the same frames.
        rt = self.realtime
        tag = k % _TAG_MOD
        self._send("FSW_TLM_1", {"FSW_MODE": RUN, "MAG_LIM": mag, "BUCKET_LIM": bucket, "CYCLE": k,
                                 "EXEC_TIME": exec_us if rt else 0, "LATENCY": latency_us if rt else 0})
        self._send("FSW_TLM_2", {"CYCLE_TAG": tag, "ATT_ERR": float(out.error[0]),
                                 "THETA_LR": float(out.theta_lr[0])})
        self._send("FSW_TLM_3", {"CYCLE_TAG": tag, "OMEGA_FB": float(out.omega_fb[0]),
                                 "BEND_OUT": float(out.filter_out[0])})
        self._send("FSW_TLM_4", {"CYCLE_TAG": tag, "JITTER": jitter_us if rt else 0,
                                 "OVERRUNS": min(tm.overruns, 65535) if rt else 0,
                                 "MAX_EXEC_TIME": tm.max_exec_us if rt else 0})
        if k % 10 == 0:
            self._heartbeat(t1)
        self._send_act_cmd(k, dc, mag, bucket)
        self._held = (dc, mag, bucket)
        self._last_cycle = k
        self._missed = 0
        self.cycles += 1
        self._watchdog_due = t0 + self._watchdog_s()

    def _send_act_cmd(self, k: int, dc: float, mag: int, bucket: int) -> None:
        self._send("ACT_CMD", {"FSW_MODE": self.mode, "MAG_LIM": mag, "BUCKET_LIM": bucket,
                               "CYCLE_ECHO": k % _CYCLE_MOD, "DELTA_C": dc})

    # ------------------------------------------------------------------ frames out

    def _send(self, name: str, values: dict) -> None:
        try:
            self.bus.send(self.tx.message(name, values, saturate=True))
        except dbc.EncodeError as exc:  # e.g. NaN telemetry of a diverging run: skip the frame
            log.warning("fsw: %s not sent: %s", name, exc)
        except can.CanError as exc:
            log.warning("fsw: send %s failed: %s", name, exc)

    def _heartbeat(self, now: float) -> None:
        overruns = min(self.timing.overruns, 255) if self.realtime else 0
        self._send("STATUS_FSW", {"FSW_MODE": self.mode, "PARAM_CRC": self.active_crc,
                                  "OVERRUNS": overruns, "PARAM_TXN": self.active_txn})
        self._send("FAULTS_FSW", self.rx.faults.as_signals())
        # In RUN the heartbeat is cycle-driven (every 10th cycle); the wall clock only fills a stall.
        self._next_heartbeat = now + (3 * self.cfg.heartbeat_s if self.mode == RUN else self.cfg.heartbeat_s)

    # ------------------------------------------------------------------ parameter upload

    def _ack(self, of: int, index: int, txn: int, reason: str, crc: int = 0) -> None:
        code = _REASON[reason]
        self._send("PARAM_ACK", {"REASON": code, "ACK": int(code == _REASON["OK"]), "ACK_OF": of,
                                 "PARAM_INDEX": index, "PARAM_TXN": txn & 0xFF, "TABLE_CRC": crc})

    def _param_set(self, v: dict) -> None:
        txn, index = int(v["PARAM_TXN"]), int(v["PARAM_INDEX"])
        value = float(v[dbc.param_signal(index)])
        if self.mode != STANDBY:
            self._ack(_ACK_OF_SET, index, txn, "NOT_IN_STANDBY")
            return
        if txn != self._staged_txn:  # a new transaction starts a new staged table
            self._staged = {}
            self._staged_txn = txn
        if index >= len(PARAMS):
            reason = "BAD_INDEX"
        elif not math.isfinite(value):
            reason = "NOT_FINITE"
        else:
            try:
                check_value(PARAMS[index].name, value)
                reason = "OK"
            except ParamError:
                reason = "OUT_OF_RANGE"
        if reason == "OK":
            self._staged[index] = value
        else:
            self._staged.pop(index, None)
        self._ack(_ACK_OF_SET, index, txn, reason)

    def _param_commit(self, v: dict) -> None:
        count, crc, mac = int(v["PARAM_COUNT"]), int(v["TABLE_CRC"]), int(v["AUTH_MAC"])
        txn = self._staged_txn if self._staged_txn is not None else 0
        complete = count == len(PARAMS) and set(self._staged) == set(range(count))
        computed = dbc.param_table_crc([self._staged[i] for i in range(count)]) if complete else 0
        if self.mode != STANDBY:
            reason = "NOT_IN_STANDBY"
        elif mac != commit_mac(self.key, txn, count, crc):
            reason = "NOT_AUTHENTICATED"
        elif not complete:
            reason = "INCOMPLETE_TABLE"
        elif computed != crc:
            reason = "BAD_CRC"
        else:
            try:
                table = make_table({PARAMS[i].name: self._staged[i] for i in range(count)})
                coeffs = self.law.design(table, self.cfg.period_s)
                reason = "OK"
            except (ParamError, ValueError):
                reason = "OUT_OF_RANGE"
        if reason == "OK":
            self.active, self._coeffs = table, coeffs
            self.active_crc, self.active_txn = computed, txn
            log.info("fsw: parameter table 0x%08X (txn %d) active", computed, txn)
        self._ack(_ACK_OF_COMMIT, 0, txn, reason, computed)
        if reason == "OK":
            self._heartbeat(self.clock())  # echo the new CRC at once


# ---------------------------------------------------------------------- process entry point


def _parser(prog: str = "python -m flight_sw") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="The flight-software process on the CAN bus "
                                "(10 ms rate group, parameter upload, STATUS/FAULTS).")
    bus_config.add_bus_arguments(p)
    p.add_argument("--period", type=float, default=0.01, metavar="S", help="autopilot cycle T (default 0.01)")
    p.add_argument("--lockstep-watchdog", type=float, default=0.5, metavar="S",
                   help="lockstep: seconds without a sensor set that count as one missed cycle (default 0.5)")
    p.add_argument("--hold-cycles", type=int, default=5, metavar="N",
                   help="missed cycles with the last command held before FAULT (default 5)")
    p.add_argument("--backend", choices=backend_names(), default=DEFAULT_BACKEND,
                   help=f"numeric backend of the control law (default {DEFAULT_BACKEND})")
    p.add_argument("-v", "--verbose", action="store_true", help="log mode changes")
    return p


def main(argv: list[str] | None = None, prog: str = "python -m flight_sw") -> int:
    """Run the flight-software process until SIGTERM/SIGINT; exit status 0 on a clean stop."""
    args = _parser(prog).parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(name)s: %(message)s", stream=sys.stderr)
    try:
        cfg = FswConfig(period_s=args.period, lockstep_watchdog_s=args.lockstep_watchdog,
                        hold_cycles=args.hold_cycles, key=key_from_env(),
                        backend=args.backend)
        bus = bus_config.open_bus(bus_config.BusConfig.from_args(args))
        bus_config.enlarge_receive_buffer(bus)
    except (ValueError, can.CanError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    try:
        FswNode(bus, cfg).run(stop)
    finally:
        bus.shutdown()
    return 0
