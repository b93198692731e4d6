"""The flight-software process: a thin bus adaptor over pure modules.

Frames in reach their input ports (:class:`bus_defs.ports.InputPorts`, one per frame the DBC has FSW
receive) and become calls of :class:`~flight_sw.rate_group.RateGroup` (modes, watchdog, timing),
:class:`~flight_sw.param_link.ParamLink` (upload), :class:`~flight_sw.cycle_link.CycleLink` (the
authenticated cycle frames and the run's report) and the law of :func:`~flight_sw.backends.get_compiled_backend`;
their answers become frames. The runtime is :mod:`bus_defs.node_runtime`. Requirements: docs/fsw_process.md.
A cycle k, on the sensor set its SENSORS_AUTH vouches for: law step [→ the armed injection] →
FSW_TLM_1..6 [, FSW_TLM_MEAS], FSW_TLM_AUTH → [heartbeats when k mod 10 = 0] → ACT_CMD, ACT_AUTH.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

import can
import numpy as np

from bus_defs import dbc, keyring, secoc
from bus_defs import node_runtime as rt
from bus_defs.measure_ctrl import answer_mac
from bus_defs.ports import InputPorts

from .backends import get_backend, get_compiled_backend
from .config import FswConfig, config_from_args, parser
from .cycle_link import CycleLink
from .freshness import CounterFile
from .measurement import MeasurementPort, inject
from .param_link import ParamLink
from .param_store import ParamStore
from .rate_group import FAULT, RUN, STANDBY, Command, RateGroup
from .telemetry import SaturationMonitor, cycle_telemetry

__all__ = ["FAULT", "RUN", "STANDBY", "FswConfig", "FswNode", "main"]

log = logging.getLogger("flight_sw.node")

_CMD = {name: dbc.enum_value("SIM_CTRL", "CMD", name) for name in ("RESET", "START", "STOP")}
_REALTIME = dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")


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
        self.rate_group = RateGroup(self.cfg.rate_group())
        self.params = ParamStore(self.cfg.key, lambda t: self.law.design(t, self.cfg.period_s),
                                 CounterFile(self.cfg.state_file))
        self.upload = ParamLink(self.params)  # PARAM_SET, PARAM_COMMIT + PARAM_AUTH → PARAM_ACK
        #: SIM_CTRL acted on only when authentic and fresh (docs/security.md)
        self.commands = secoc.CommandGate(keyring.command_keys(self.cfg.key), self.params.consume_freshness)
        self._run_fv = 0  # freshness of the START of the current run: binds the plant's result to it
        #: SIM_MAX_ALPHA / SIM_RESULT / PLANT_REPORT awaiting their SIM_RESULT_AUTH
        self.results = secoc.ReportCheck(self.cfg.key, "SIM_RESULT_AUTH")
        result = {n: (lambda g: self.results.add(g.name, g.payload)) for n in self.results.frames}
        self.link = CycleLink(self.cfg.key)  # the run's authenticated frames: sensors in, commands, report out
        self.heartbeat = rt.Heartbeat(self.cfg.heartbeat_s)
        self._law_state = None
        self.saturation = SaturationMonitor()
        self._first_sensor_stamp: float | None = None
        #: the loop-measurement injection (docs/measure.md): armed by MEAS_COMMIT + MEAS_AUTH, one run
        self.measurement = MeasurementPort(self.cfg.key, self.params.consume_freshness, self.cfg.period_s)
        self._injector = None
        #: SCHED_FIFO while a real-time run is in RUN (docs/timing.md TIME-10), below the plant's
        self.scheduling = rt.RealtimeScheduling(self.cfg.rt_priority, log)
        #: the input ports: every frame the DBC has FSW receive, bound to its handler (docs/fsw_process.md FSWP-17)
        self.ports = InputPorts("FSW", {
            "SENSORS_IMU": lambda g: self._sensor_frame(g, imu=True), "SENSORS_NOZ": self._sensor_frame,
            "SENSORS_AUTH": lambda g: self._cycle(self.link.sensor_auth(g, self.rx.confirm)), **result,
            "SIM_CTRL": lambda g: self.commands.ctrl(g.payload, g.values),
            "SIM_CTRL_FV": lambda g: self.commands.freshness(int(g.values["FRESHNESS"])),
            "SIM_CTRL_AUTH": self._on_sim_ctrl_auth,
            "SIM_RESULT_AUTH": lambda g: self._stop_run(self.results.auth(int(g.values["AUTH_MAC"]), self._run_fv)),
            "PARAM_SET": lambda g: self.out.send("PARAM_ACK", self.upload.set(g.values, in_standby=self.standby)),
            "PARAM_COMMIT": lambda g: self.upload.commit(g.values),
            "PARAM_AUTH": lambda g: self._param_auth(int(g.values["AUTH_MAC"])),
            "MEAS_TONE": lambda g: self.measurement.gate.tone(g.payload, g.values),
            "MEAS_COMMIT": lambda g: self.measurement.gate.commit(g.payload, g.values),
            "MEAS_AUTH": self._on_meas_auth,
        }, gates={"SENSORS_IMU": self._cycle_gate, "SENSORS_NOZ": self._cycle_gate, "SENSORS_AUTH": self._cycle_gate})
        self.rx = self.ports.rx

    mode = property(lambda self: self.rate_group.mode, doc="STANDBY, RUN or FAULT")
    standby = property(lambda self: self.rate_group.mode == STANDBY, doc="in STANDBY (uploads, measurements)")
    cycles = property(lambda self: self.rate_group.cycles, doc="law steps of the current run")
    active = property(lambda self: self.params.active, doc="the active parameter table")
    active_crc = property(lambda self: self.params.active_crc, doc="CRC-32 of the active table")
    active_txn = property(lambda self: self.params.active_txn, doc="transaction of the active table")
    timing = property(lambda self: self.rate_group.timing, doc="timing statistics of the current run")
    law_state = property(lambda self: self._law_state, doc="the law's state of the current run (None before START)")

    @property
    def faults(self) -> dbc.FaultCounters:
        """FAULTS_FSW: the receiver's counters with the rate group's STALE (and the gate's refusals)."""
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
            self.link.hold(self.out, action.hold, self.mode)  # hold the last command
        elif action is not None and action.faulted:
            self.scheduling.set(False)
            self.link.send_report(self.out, self.rate_group, self.params)  # the run ends: what flew
            self._heartbeat(now)
        if self.heartbeat.is_due(now):
            self._heartbeat(now)

    def handle(self, msg: can.Message) -> None:
        """Check one received frame and hand it to its input port; bad frames are counted and ignored."""
        self.ports.receive(msg)

    def _on_sim_ctrl_auth(self, got: dbc.Received) -> None:
        if (ctrl := self.commands.auth(int(got.values["AUTH_MAC"]))) is not None:  # type: ignore[index]
            keyring.take_released_key(self.cfg.key, self.commands.last_key, log)  # a RESET's rotated key
            self._sim_ctrl(int(ctrl["CMD"]), realtime=int(ctrl["SIM_MODE"]) == _REALTIME)

    def _on_meas_auth(self, got: dbc.Received) -> None:
        """MEAS_AUTH: the loop measurement's commit answered, MEAS_ACK + MEAS_ACK_AUTH (docs/measure.md)."""
        mac = int(got.values["AUTH_MAC"])  # type: ignore[index]
        if (ack := self.measurement.auth(mac, in_standby=self.standby, table=self.params.active)) is not None:
            self.out.send_answer("MEAS_ACK", ack, lambda p: answer_mac(self.cfg.key, "MEAS_ACK_AUTH", mac, p))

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
                self.link.start(self._run_fv)
                self._law_state = self.law.initial_state(self.params.coeffs)
                self._injector = self.measurement.start(self.params.coeffs)
                self.saturation.reset()
                for fid in self.ports.gates:  # the sensor frames: a run starts at cycle 0, the gate decides
                    self.rx.reset(fid)
        elif cmd == _CMD["STOP"]:
            self._stop_run()
        self.scheduling.set(self.mode == RUN and self.rate_group.realtime)

    def _stop_run(self, result: object = True) -> None:
        """STOP, or the plant's result (``result``: None unless authenticated for this run's START)."""
        if result is None:
            return
        self.scheduling.set(False)
        cycles = self.rate_group.cycles
        if self.rate_group.stop():
            self.link.send_report(self.out, self.rate_group, self.params, cycles=cycles)  # what flew
            self._heartbeat(self.clock())  # final counters of the run at once

    # ------------------------------------------------------------------ the cycle

    def _sensor_frame(self, got: dbc.Received, *, imu: bool = False) -> None:
        """A sensor frame of the expected cycle: a candidate until its SENSORS_AUTH (docs/security.md)."""
        assert got.values is not None and got.name is not None
        k = int(got.values["CYCLE"])
        if not self.rate_group.sensor_frame(k):
            return  # a frame of a cycle already run (e.g. a replay): counted, ignored
        if imu and self._first_sensor_stamp is None:
            self._first_sensor_stamp = got.timestamp
        self.link.sensor_frame(got)

    def _cycle(self, cs: dbc.CycleSet | None) -> None:
        """The law's cycle on an authenticated sensor set (None: nothing to run yet)."""
        if cs is None:
            return
        t0 = self.clock()
        k = int(cs.cycle)
        if not self.rate_group.begin_cycle(k):
            return
        inputs = self.law.LawInputs(np.array([float(cs.values["THETA_M"])]), np.array([float(cs.values["DV_N"])]),
                                    np.array([float(cs.values["DELTA_M"])]))
        self._law_state, out = self.law.step(self._law_state, inputs, self.params.coeffs)
        delta_c, bucket_limited, injected = inject(self._injector, float(out.delta_c[0]), bool(out.bucket_limited[0]))
        self.cfg.debug_delay(k)  # debug: an injected long cycle
        # lockstep publishes no wall-clock figure: no clock read for them (a system call in the guest)
        realtime = self.rate_group.realtime
        t1 = self.clock() if realtime else t0
        stamp = self._first_sensor_stamp
        latency_s = time.time() - stamp if stamp and realtime else None
        cmd = Command(k, delta_c, int(bool(out.mag_limited[0])), int(bucket_limited))
        rep = self.rate_group.end_cycle(cmd, t0, t1, latency_s)
        sat = getattr(self._law_state, "saturations", None)  # the fixed law's counters; float64 has none
        self.link.saturation = self.saturation.update(None if sat is None else sat[0])
        frames = cycle_telemetry(RUN, cmd, rep, out, self.link.saturation, injected)
        self._first_sensor_stamp = None
        with self.out.batch():  # one system call for the cycle's frames
            self.link.send_telemetry(self.out, k, frames, injected is not None)
            if rep.heartbeat:
                self._heartbeat(t1)
            self.link.send_command(self.out, cmd, self.mode)

    def _heartbeat(self, now: float) -> None:
        self.link.send_heartbeat(self.out, self.mode, self.params, self.rate_group.published_overruns, self.faults)
        self.heartbeat.sent(now, running=self.mode == RUN)

    # ------------------------------------------------------------------ parameter upload

    def _param_auth(self, mac: int) -> None:
        """PARAM_AUTH: answer the PARAM_COMMIT just before it (a lone PARAM_AUTH is ignored)."""
        if (answer := self.upload.auth(mac, in_standby=self.standby)) is not None:  # trusted with its authenticator
            self.out.send_answer("PARAM_ACK", answer[0], lambda p: secoc.param_ack_mac(self.cfg.key, answer[2], p))
            if answer[1]:  # the table is active: echo the new CRC at once
                self._heartbeat(self.clock())


def main(argv: list[str] | None = None, prog: str = "python -m flight_sw") -> int:
    """Run the flight-software process until SIGTERM/SIGINT; exit status 0 on a clean stop, 2 on bad input."""
    args = parser(prog).parse_args(argv)

    def build() -> Callable[[can.BusABC], FswNode]:
        cfg = config_from_args(args)
        return lambda bus: FswNode(bus, cfg)

    return rt.run_process(prog, args, build, node="FSW")
