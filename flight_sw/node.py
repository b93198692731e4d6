"""The flight-software process: a thin bus adaptor over pure modules.

Frames in become calls of :class:`~flight_sw.rate_group.RateGroup` (modes, watchdog, hold, timing),
:class:`~flight_sw.param_store.ParamStore` (upload, commit) and the law of
:func:`~flight_sw.backends.get_compiled_backend` (the compiled step of the backend where it has one, as
``fixed`` has: :data:`flight_sw.kernel.FIXED_KERNEL`); their answers become frames. The runtime (serve loop,
sending, heartbeats, process entry) is :mod:`bus_defs.node_runtime`. Requirements: docs/fsw_process.md.

Per accepted sensor set of cycle k (RUN mode): law step [→ the armed injection, docs/measure.md] →
FSW_TLM_1..6 (k) [→ FSW_TLM_MEAS (k) when injecting] → [STATUS_FSW, FAULTS_FSW when k mod 10 = 0] →
ACT_CMD (CYCLE_ECHO = k). ACT_CMD goes last: in lockstep it is
the token that lets the plant integrate to k+1, so a run's frame sequence is deterministic.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

import can
import numpy as np

from bus_defs import dbc, secoc
from bus_defs import node_runtime as rt

from .backends import get_backend, get_compiled_backend
from .config import FswConfig, config_from_args, parser
from .freshness import CounterFile
from .measurement import MeasurementPort
from .param_store import REASONS, ParamStore
from .rate_group import CYCLE_MOD, FAULT, RUN, STANDBY, Command, RateGroup
from .telemetry import SaturationMonitor

__all__ = ["FAULT", "RUN", "STANDBY", "FswConfig", "FswNode", "main"]

log = logging.getLogger("flight_sw.node")

_CMD = {name: dbc.enum_value("SIM_CTRL", "CMD", name) for name in ("RESET", "START", "STOP")}
_REALTIME = dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")
_REASON = {name: dbc.enum_value("PARAM_ACK", "REASON", name) for name in REASONS}
_ACK_OF_SET = dbc.enum_value("PARAM_ACK", "ACK_OF", "SET")
_ACK_OF_COMMIT = dbc.enum_value("PARAM_ACK", "ACK_OF", "COMMIT")
_TAG_MOD = dbc.counter_modulus("FSW_TLM_2", "CYCLE_TAG")
_WIDE_MAX = dbc.counter_modulus("FSW_TLM_4", "OVERRUNS") - 1  # 24 bits: saturates past 16.7 million


class FswNode:
    """The flight software on one bus. Drive it with :meth:`run` (or :meth:`handle`/:meth:`poll`)."""

    def __init__(self, bus: can.BusABC, cfg: FswConfig, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        # the backend's compiled step where it has one (bit for bit its numpy module), unless told otherwise
        self.law = get_backend(self.cfg.backend) if self.cfg.numpy_law else get_compiled_backend(self.cfg.backend)
        # the fast path (docs/bus.md); kernel receive times: the sensor-to-command latency starts there
        self.io = rt.FrameIO(bus, timestamps=True)
        self.out = rt.FrameSender(bus, "fsw", log, self.io)
        self.rx = dbc.Receiver("FSW")
        self.sensors = dbc.CycleAssembler("SENSORS")
        self.rate_group = RateGroup(self.cfg.rate_group())
        self.params = ParamStore(self.cfg.key, lambda t: self.law.design(t, self.cfg.period_s),
                                 CounterFile(self.cfg.state_file))
        self._pending_commit: dict | None = None  # PARAM_COMMIT awaiting its PARAM_AUTH
        self._sensor_ids = frozenset(dbc.frame_id(n) for n in dbc.cycle_set_frames("SENSORS"))
        #: SIM_CTRL acted on only when authentic and fresh (docs/security.md)
        self.commands = secoc.CommandGate(self.cfg.key, self.params.consume_freshness)
        self._run_fv = 0  # freshness of the START of the current run: binds the plant's result to it
        #: SIM_MAX_ALPHA / SIM_RESULT awaiting their SIM_RESULT_AUTH
        self.results = secoc.ResultCheck(self.cfg.key)
        self.heartbeat = rt.Heartbeat(self.cfg.heartbeat_s)
        self._law_state = None
        self.saturation = SaturationMonitor()
        self._first_sensor_stamp: float | None = None
        #: the loop-measurement injection (docs/measure.md): armed by MEAS_COMMIT + MEAS_AUTH, one run
        self.measurement = MeasurementPort(self.cfg.key, self.params.consume_freshness, self.cfg.period_s)
        self._injector = None
        #: SCHED_FIFO while a real-time run is in RUN (docs/timing.md TIME-10), below the plant's
        self.scheduling = rt.RealtimeScheduling(self.cfg.rt_priority, log)

    mode = property(lambda self: self.rate_group.mode, doc="STANDBY, RUN or FAULT")
    cycles = property(lambda self: self.rate_group.cycles, doc="law steps of the current run")
    active = property(lambda self: self.params.active, doc="the active parameter table")
    active_crc = property(lambda self: self.params.active_crc, doc="CRC-32 of the active table")
    active_txn = property(lambda self: self.params.active_txn, doc="transaction of the active table")

    timing = property(lambda self: self.rate_group.timing, doc="timing statistics of the current run")
    law_state = property(lambda self: self._law_state, doc="the law's state of the current run (None before START)")

    @property
    def faults(self) -> dbc.FaultCounters:
        """FAULTS_FSW: the receiver's counters with the rate group's STALE (frames refused by the
        cycle gate are added to STALE on the wire)."""
        return dataclasses.replace(self.rx.faults, stale=self.rate_group.stale)

    # ------------------------------------------------------------------ serving

    def run(self, stop: threading.Event) -> None:
        """Serve the bus until ``stop`` is set."""
        self.poll()
        rt.serve(self.io, stop, handle=self.handle, poll=self.poll, clock=self.clock,
                 next_due=lambda: min(self.heartbeat.due, self.rate_group.watchdog_due))

    def poll(self, now: float | None = None) -> None:
        """Time-driven work at ``now`` (default: the clock): the watchdog and the heartbeats."""
        now = self.clock() if now is None else now
        action = self.rate_group.poll(now)
        if action is not None and action.hold is not None:
            self._send_act_cmd(action.hold)  # hold the last command
        elif action is not None and action.faulted:
            self.scheduling.set(False)
            self._heartbeat(now)
        if self.heartbeat.is_due(now):
            self._heartbeat(now)

    def handle(self, msg: can.Message) -> None:
        """Check and act on one received frame; bad frames are counted and ignored."""
        got = self.rx.check(msg, self._cycle_gate if msg.arbitration_id in self._sensor_ids else None)
        if not got.accepted or got.values is None:
            return
        v = got.values
        if got.name in ("SENSORS_IMU", "SENSORS_NOZ"):
            self._sensor_frame(got)
        elif got.name == "SIM_CTRL":
            self.commands.ctrl(got.payload, v)
        elif got.name == "SIM_CTRL_FV":
            self.commands.freshness(int(v["FRESHNESS"]))
        elif got.name == "SIM_CTRL_AUTH":
            if (ctrl := self.commands.auth(int(v["AUTH_MAC"]))) is not None:
                self._sim_ctrl(int(ctrl["CMD"]), realtime=int(ctrl["SIM_MODE"]) == _REALTIME)
        elif got.name in ("SIM_MAX_ALPHA", "SIM_RESULT"):
            self.results.add(got.name, got.payload)
        elif got.name == "SIM_RESULT_AUTH":
            self._result_auth(int(v["AUTH_MAC"]))
        elif got.name == "PARAM_SET":
            txn, index = int(v["PARAM_TXN"]), int(v["PARAM_INDEX"])
            reason = self.params.set(txn, index, float(v[dbc.param_signal(index)]), in_standby=self.mode == STANDBY)
            self._ack(_ACK_OF_SET, index, txn, reason)
        elif got.name == "PARAM_COMMIT":
            self._pending_commit = dict(v)
        elif got.name == "PARAM_AUTH":
            self._param_auth(int(v["AUTH_MAC"]))
        elif got.name in ("MEAS_TONE", "MEAS_COMMIT", "MEAS_AUTH"):
            self._measurement_frame(got)

    def _cycle_gate(self, name: str, values) -> bool | None:
        """A sensor frame is used only in RUN and only for the cycle expected (docs/security.md)."""
        return self.rate_group.expects(int(values["CYCLE"])) if self.mode == RUN else None

    def _sim_ctrl(self, cmd: int, *, realtime: bool) -> None:
        if cmd == _CMD["RESET"]:
            self.rate_group.reset()
            self.measurement.disarm()
            self._heartbeat(self.clock())
        elif cmd == _CMD["START"]:
            if self.rate_group.start(self.clock(), realtime=realtime, table_loaded=self.params.coeffs is not None):
                self._run_fv = self.commands.last_released
                self._law_state = self.law.initial_state(self.params.coeffs)
                self._injector = self.measurement.start(self.params.coeffs)
                self.saturation.reset()
                self.sensors = dbc.CycleAssembler("SENSORS")
                for fid in self._sensor_ids:  # a run starts at cycle 0: the gate, not old counters, decides
                    self.rx.reset(fid)
        elif cmd == _CMD["STOP"]:
            self._stop_run()
        self.scheduling.set(self.mode == RUN and self.rate_group.realtime)

    def _result_auth(self, mac: int) -> None:
        """The plant's result ends the run only if authenticated for this run's START."""
        if self.results.auth(mac, self._run_fv) is not None:
            self._stop_run()

    def _stop_run(self) -> None:
        self.scheduling.set(False)
        if self.rate_group.stop():
            self._heartbeat(self.clock())  # final counters of the run at once

    # ------------------------------------------------------------------ the cycle

    def _sensor_frame(self, got: dbc.Received) -> None:
        assert got.values is not None
        if not self.rate_group.sensor_frame(int(got.values["CYCLE"])):
            return  # a frame of a cycle already run (e.g. a replay): counted, ignored
        if got.name == "SENSORS_IMU":
            self._first_sensor_stamp = got.timestamp
        cycle_set = self.sensors.add(got)
        if cycle_set is not None:
            self._cycle(cycle_set)

    def _cycle(self, cs: dbc.CycleSet) -> None:
        t0 = self.clock()
        k = int(cs.cycle)
        if not self.rate_group.begin_cycle(k):
            return
        inputs = self.law.LawInputs(np.array([float(cs.values["THETA_M"])]), np.array([float(cs.values["DV_N"])]),
                                    np.array([float(cs.values["DELTA_M"])]))
        self._law_state, out = self.law.step(self._law_state, inputs, self.params.coeffs)
        delta_c, bucket_limited, injected = self._inject(float(out.delta_c[0]), bool(out.bucket_limited[0]))
        if self.cfg.debug_delayed(k):
            _busy_wait(self.cfg.debug_delay_ms / 1000.0)  # debug: an injected long cycle
        # lockstep publishes no wall-clock figure: no clock read for them (a system call in the guest)
        realtime = self.rate_group.realtime
        t1 = self.clock() if realtime else t0
        stamp = self._first_sensor_stamp
        latency_s = time.time() - stamp if stamp and realtime else None
        cmd = Command(k, delta_c, int(bool(out.mag_limited[0])), int(bucket_limited))
        rep = self.rate_group.end_cycle(cmd, t0, t1, latency_s)
        with self.out.batch():  # one system call for the cycle's frames
            tag = k % _TAG_MOD
            self.out.send("FSW_TLM_1", {"FSW_MODE": RUN, "MAG_LIM": cmd.mag_limited, "BUCKET_LIM": cmd.bucket_limited,
                                        "CYCLE": k, "EXEC_TIME": rep.exec_us})
            self.out.send("FSW_TLM_2", {"CYCLE_TAG": tag, "ATT_ERR": float(out.error[0]),
                                        "THETA_LR": float(out.theta_lr[0])})
            self.out.send("FSW_TLM_3", {"CYCLE_TAG": tag, "OMEGA_FB": float(out.omega_fb[0]),
                                        "BEND_OUT": float(out.filter_out[0])})
            self.out.send("FSW_TLM_4", {"CYCLE_TAG": tag, "JITTER": rep.jitter_us, "OVERRUNS": min(rep.overruns, _WIDE_MAX)})
            sat = getattr(self._law_state, "saturations", None)  # the fixed law's counters; float64 has none
            self.out.send("FSW_TLM_5", {"CYCLE_TAG": tag, **self.saturation.update(None if sat is None else sat[0])})
            self.out.send("FSW_TLM_6", {"CYCLE_TAG": tag, "LATENCY": rep.latency_us, "MAX_EXEC_TIME": rep.max_exec_us})
            if injected is not None:
                self.out.send("FSW_TLM_MEAS", {"CYCLE_TAG": tag, "INJ": injected, "LOOP_RETURN": float(out.delta_c[0])})
            if rep.heartbeat:
                self._heartbeat(t1)
            self._send_act_cmd(cmd)

    # ------------------------------------------------------------------ loop measurement (docs/measure.md)

    def _measurement_frame(self, got: dbc.Received) -> None:
        ack = self.measurement.frame(got.name, got.payload, got.values, in_standby=self.mode == STANDBY,
                                     table=self.params.active)
        if ack is not None:
            self.out.send("MEAS_ACK", ack)

    def _inject(self, delta_c: float, limited: bool) -> tuple[float, bool, float | None]:
        """(the plant's command, bucket limited, the injected value or None): δc untouched without
        an armed injection."""
        if self._injector is None:
            return delta_c, limited, None
        u, e, clipped = self._injector.step(delta_c)
        return u, limited or clipped, e

    def _send_act_cmd(self, cmd: Command) -> None:
        self.out.send("ACT_CMD", {"FSW_MODE": self.mode, "MAG_LIM": cmd.mag_limited, "BUCKET_LIM": cmd.bucket_limited,
                                  "CYCLE_ECHO": cmd.cycle % CYCLE_MOD, "DELTA_C": cmd.delta_c})

    def _heartbeat(self, now: float) -> None:
        self.out.send("STATUS_FSW", {"FSW_MODE": self.mode, "PARAM_CRC": self.active_crc,
                                     "OVERRUNS": min(self.rate_group.published_overruns, 255),
                                     "PARAM_TXN": self.active_txn})
        self.out.send("FAULTS_FSW", self.faults.as_signals())
        self.out.send("SEC_STATUS", {"FRESHNESS": self.params.freshness, "TABLE_VERSION": self.params.version})
        self.heartbeat.sent(now, running=self.mode == RUN)

    # ------------------------------------------------------------------ parameter upload

    def _ack(self, of: int, index: int, txn: int, reason: str, crc: int = 0) -> None:
        code = _REASON[reason]
        self.out.send("PARAM_ACK", {"REASON": code, "ACK": int(reason == "OK"), "ACK_OF": of,
                                    "PARAM_INDEX": index, "PARAM_TXN": txn & 0xFF, "TABLE_CRC": crc})

    def _param_auth(self, mac: int) -> None:
        """PARAM_AUTH: answer the PARAM_COMMIT just before it (a lone PARAM_AUTH is ignored)."""
        c, self._pending_commit = self._pending_commit, None
        if c is None:
            return
        res = self.params.commit(int(c["PARAM_COUNT"]), freshness=int(c["FRESHNESS"]),
                                 version=int(c["TABLE_VERSION"]), rollback=bool(c["ROLLBACK"]), mac=mac,
                                 in_standby=self.mode == STANDBY)
        if res.reason == "OK":
            log.info("fsw: parameter table 0x%08X (version %d, txn %d) active", res.crc, self.params.version, res.txn)
        elif res.reason in ("NOT_AUTHENTICATED", "STALE_FRESHNESS", "ROLLBACK"):
            log.warning("fsw: parameter commit refused: %s", res.reason)
        self._ack(_ACK_OF_COMMIT, 0, res.txn, res.reason, res.crc)
        if res.reason == "OK":
            self._heartbeat(self.clock())  # echo the new CRC at once


def _busy_wait(seconds: float) -> None:
    """Spend ``seconds`` of wall time on the CPU, as a long law step would (not a sleep)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def main(argv: list[str] | None = None, prog: str = "python -m flight_sw") -> int:
    """Run the flight-software process until SIGTERM/SIGINT; exit status 0 on a clean stop, 2 on bad input."""
    args = parser(prog).parse_args(argv)

    def build() -> Callable[[can.BusABC], FswNode]:
        cfg = config_from_args(args)
        return lambda bus: FswNode(bus, cfg)

    return rt.run_process(prog, args, build, node="FSW")
