"""The plant process: owns simulated time and runs the 5 s wind transient on the CAN bus.

Physics is not here: the cycle loop :class:`plant_sim.run.PlantRun` (IMU sample, truth, ZOH of δc
with the computation delay, RK4 at the 5 ms step, Max α, divergence) is the very one the in-process
evaluator runs, with a batch of 1. This module is the bus I/O around it: the frames in reach their
input ports (:class:`bus_defs.ports.InputPorts`, one per frame the DBC has PLANT receive), which call
the run control (:class:`plant_sim.run_control.RunControl`); the frames out are :mod:`plant_sim.frames`;
the serve loop, sending and heartbeats are :mod:`bus_defs.node_runtime`. Requirements: docs/plant_process.md.

Lockstep cycle k: [heartbeats when k mod 10 = 0] → TRUTH_1..9, TRUTH_AUTH → SENSORS_IMU, SENSORS_NOZ,
SENSORS_AUTH → wait for the ACT_CMD echoing k that its ACT_AUTH vouches for (docs/security.md; timeout:
run invalid) → integrate t_k → t_k+1 (δc(k−1) for the computation delay, then δc(k)) → Max |α|. After
the last cycle: STATUS_PLANT → SIM_MAX_ALPHA, SIM_RESULT, PLANT_REPORT, PLANT_REPORT_2 (the vehicle
flown) → SIM_RESULT_AUTH.

Real time (docs/plant_process.md PLANT-7): cycle k starts at base + k·T; the command echoing k must
arrive within 0.8·T of wall time and takes effect at t_k + d; a later one is late (the previous held).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Final

import can
import numpy as np

from bus_defs import dbc, keyring, secoc
from bus_defs import node_runtime as rt
from bus_defs.measure_ctrl import MeasureGate, answer_mac
from bus_defs.ports import InputPorts

from .config import VehicleSlot, default_state_path, parser, settings_from_args
from .cycle_link import CycleLink
from .frames import CYCLE_MOD, RunRecord, cycle_frames, meas_plant_ack, status_plant_signals
from .imu import ImuSampler, SensorConfig
from .kernel import CompiledCycle
from .run import PlantRun
from .run_control import ABORT, HEARTBEAT, RESULT, STATE, RunControl
from .schema import DataError
from .vehicle import PlantModel
from .wind import DESIGN_WIND, RampWind

__all__ = ["PlantNode", "RunRecord", "default_state_path", "main", "parser"]

log = logging.getLogger("plant_sim.node")

_ACT_CMD_ID = dbc.frame_id("ACT_CMD")
_REALTIME: Final = dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")


class PlantNode:
    """The plant on one bus. ``run(stop)`` serves it; ``handle(msg)`` acts on one frame."""

    def __init__(self, bus: can.BusABC, pm: PlantModel, *, wind: RampWind = DESIGN_WIND,
                 lockstep_timeout_s: float = 5.0, divergence_alpha_rad: float = 1.0,
                 heartbeat_s: float = 0.1, clock: Callable[[], float] = time.monotonic, key: bytes | keyring.KeyRing,
                 freshness_file: Path | None = None, rt_priority: int = 0,
                 vehicle_slot: VehicleSlot | None = None) -> None:
        self.bus = bus
        self.wind = wind
        self.lockstep_timeout_s = lockstep_timeout_s
        self.divergence_alpha_rad = divergence_alpha_rad
        self.clock = clock
        self.cycle_model = CompiledCycle(pm, wind)  # the in-process kernel's cycle (docs/kernel.md)
        self.T = self.cycle_model.T
        self.rt_deadline_s = 0.8 * self.T  # real time: wall-clock deadline of the command in a frame
        self.n_cycles = int(round(wind.duration_s / self.T))
        self.io = rt.FrameIO(bus)  # the fast path: one system call per frame (docs/bus.md)
        self.out = rt.FrameSender(bus, "plant", log, self.io)
        #: SCHED_FIFO during a real-time run (docs/timing.md TIME-10): above the flight software's
        self.scheduling = rt.RealtimeScheduling(rt_priority, log)
        self.heartbeat = rt.Heartbeat(heartbeat_s)
        self.control = RunControl(pm, self.cycle_model, self.n_cycles, vehicle_slot)  # PLANT-14: the slot
        self._stop: threading.Event | None = None
        self.keys = keyring.as_ring(key)  # every MAC uses its current key (:attr:`key`); a RESET may rotate it
        #: SIM_CTRL acted on only when authentic and fresh (docs/security.md)
        freshness = secoc.LastFreshness(freshness_file)  # one counter for run control and measurements
        self.commands = secoc.CommandGate(keyring.command_keys(self.keys), freshness.accept)
        #: a measurement run (docs/measure.md): no wind, RUN_CYCLES cycles; armed for one START
        self.measure_gate = MeasureGate(self.keys, freshness.accept)
        self.link = CycleLink(self.keys)  # the run's authenticated frames: commands in, cycle frames and result out
        self._running = False  # a frame handled during the transient: a STOP/RESET aborts it
        #: the input ports: every frame the DBC has PLANT receive, bound to its handler (docs/plant_process.md PLANT-12)
        self.ports = InputPorts("PLANT", {
            "ACT_CMD": self.link.command_frame,
            "ACT_AUTH": lambda g: self.control.take_command(self.link.command_auth(g, self.rx.confirm)),
            "SIM_CTRL": lambda g: self.commands.ctrl(g.payload, g.values),
            "SIM_CTRL_FV": lambda g: self.commands.freshness(int(g.values["FRESHNESS"])),
            "SIM_CTRL_AUTH": self._on_sim_ctrl_auth,
            "MEAS_TONE": lambda g: self.measure_gate.tone(g.payload, g.values),
            "MEAS_COMMIT": lambda g: self.measure_gate.commit(g.payload, g.values),
            "MEAS_AUTH": self._on_meas_auth,
        }, gates={name: lambda _, values: self.control.act_cmd_gate(int(values["CYCLE_ECHO"]))
                  for name in ("ACT_CMD", "ACT_AUTH")})
        self.rx = self.ports.rx

    key = property(lambda self: self.keys.current, doc="the bench key now (the result's MAC)")
    pm = property(lambda self: self.control.pm, doc="what the plant flies (a RESET may hand over another)")
    state = property(lambda s: s.control.state, lambda s, v: setattr(s.control, "state", v), doc="PLANT_STATE")
    run_info = property(lambda self: self.control.info, doc="the loaded (or last) run")
    measure_cycles = property(lambda self: self.control.measure_cycles, doc="the measurement run armed (None: none)")

    # ------------------------------------------------------------------ serving

    def run(self, stop: threading.Event) -> None:
        """Serve the bus until ``stop`` is set: run control while idle, a transient on START."""
        self._stop = stop
        self._heartbeat(self.clock())
        rt.serve(self.io, stop, handle=self.handle, poll=self._poll, next_due=lambda: self.heartbeat.due,
                 clock=self.clock)

    def _poll(self, now: float) -> None:
        if (mode := self.control.take_start()) is not None:
            self._run_transient(mode)
            now = self.clock()
        self._heartbeat_if_due(now)

    def handle(self, msg: can.Message, *, running: bool = False) -> None:
        """Check one frame and hand it to its port (``running``: a STOP/RESET aborts the transient)."""
        self._running = running
        self.ports.receive(msg)

    def _on_sim_ctrl_auth(self, got: dbc.Received) -> None:
        if (ctrl := self.commands.auth(int(got.values["AUTH_MAC"]))) is None:  # type: ignore[index]
            return
        keyring.take_released_key(self.keys, self.commands.last_key, log)  # a RESET's rotated key
        action = self.control.command(dict(ctrl), self.commands.last_released, running=self._running)
        if action == ABORT:
            raise rt.Stopped  # a STOP/RESET during the run
        if action == HEARTBEAT:
            self._heartbeat(self.clock())
        elif action == RESULT:
            self._send_result()  # the result again, on demand

    def _on_meas_auth(self, got: dbc.Received) -> None:
        """MEAS_AUTH: arm (or refuse) the measurement run, answered with MEAS_PLANT_ACK(_AUTH) (docs/measure.md)."""
        mac = int(got.values["AUTH_MAC"])  # type: ignore[index]
        if (req := self.measure_gate.auth(mac)) is not None:
            reason = req if isinstance(req, str) else self.control.arm(req)
            ack = meas_plant_ack(req, reason, armed=self.control.measure_cycles is not None)
            self.out.send_answer("MEAS_PLANT_ACK", ack, lambda p: answer_mac(self.keys, "MEAS_PLANT_ACK_AUTH", mac, p))

    # ------------------------------------------------------------------ the transient

    def _serve_until(self, deadline: float, want_echo: int | None = None, now: float | None = None) -> bool:
        """Handle frames until ``deadline``; with ``want_echo``, return True as soon as an ACT_CMD
        echoing that cycle has arrived (``now``: the clock, if just read; heartbeats: in a stall only)."""
        done = None if want_echo is None else lambda: self.control.answered(want_echo)
        return rt.wait_frames(self.io, deadline, handle=lambda m: self.handle(m, running=True), clock=self.clock,
                              now=now, done=done, stop=self._stop, idle=self._heartbeat_if_due)

    def _run_transient(self, sim_mode: int) -> None:
        info = self.control.begin(sim_mode)
        realtime = sim_mode == _REALTIME
        imu = ImuSampler(self.control.pm, SensorConfig(quantise=True, noise=bool(info.noise), seed=info.seed))
        cycle_model, n_cycles = self.control.run_model(self.T)
        run = PlantRun(cycle_model, imu, 1, self.divergence_alpha_rad)
        self.rx.reset(_ACT_CMD_ID)  # the cycle gate, not an old run's counters, decides
        self.link.start(self.control.run_fv)  # commands of this run only: bound to its START
        end_state = STATE["STOPPED"]
        self.scheduling.set(realtime)
        base = self.clock() + (2 * self.T if realtime else 0.0)
        log.info("plant: run start (%s)", "real time" if realtime else "lockstep")
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                for k in range(n_cycles):
                    self.control.cycle = k
                    dc = self._exchange(run, base + k * self.T if realtime else None)
                    if dc is None:
                        end_state = STATE["TIMEOUT"]
                        return
                    run.advance(dc)
                    info.cycles, info.max_alpha_rad = k + 1, float(run.max_alpha[0])
                    if run.all_diverged():
                        log.warning("plant: diverged at cycle %d: run invalid", k)
                        return  # info.valid stays False: a diverged run has no Max α
            info.valid = True
        except rt.Stopped:  # a STOP/RESET, or the node is being stopped
            log.warning("plant: run stopped at cycle %d", self.control.cycle)
            end_state = STATE["STOPPED"]
        finally:
            self.scheduling.set(False)
            self.control.finish(end_state)
            if self._stop is None or not self._stop.is_set():
                self._heartbeat(self.clock())
                self._send_result()

    def _exchange(self, run: PlantRun, due: float | None) -> np.ndarray | None:
        """Cycle k's frames out (real time: at ``due``), then the command of cycle k (None: timeout)."""
        k, info, control = run.k, self.run_info, self.control
        if due is not None:
            self._serve_until(due)
            info.note_lateness(self.clock() - due, self.T)
        sample = run.sample()
        with self.out.batch():  # one system call for the cycle's frames
            if k % 10 == 0:
                self._heartbeat(self.clock())
            self.link.send_cycle(self.out, k, cycle_frames(k, self.T, run.truth(), sample))
        echo = k % CYCLE_MOD
        if due is not None:
            if not control.answered(echo) and not self._serve_until(due + self.rt_deadline_s, want_echo=echo):
                info.late_commands += 1  # the previous command stays held
                self.rx.faults.stale += 1
        elif not control.answered(echo) and not self._await_command(echo):
            log.error("plant: no ACT_CMD for cycle %d within %g s: run invalid", k, self.lockstep_timeout_s)
            self.rx.faults.stale += 1
            return None
        return np.array([control.latest_cmd[1]]) if control.latest_cmd is not None else run.dc_prev

    def _await_command(self, echo: int) -> bool:
        """Lockstep: wait for the ACT_CMD echoing ``echo`` up to the lockstep timeout. The clock is
        first read only if the first wait brings no answer (the timeout then counts from there: at
        most one wait, ~60 ms, later than from the call), so an answered cycle costs no clock read."""
        msg = self.io.recv(rt.MAX_WAIT_S)
        if msg is not None:
            self.handle(msg, running=True)
            if self.control.answered(echo):
                return True
        now = self.clock()
        return self._serve_until(now + self.lockstep_timeout_s, echo, now)

    # ------------------------------------------------------------------ frames out
    def _heartbeat_if_due(self, now: float) -> None:
        if self.heartbeat.is_due(now):
            self._heartbeat(now)

    def _heartbeat(self, now: float) -> None:
        self.link.send_heartbeat(self.out, status_plant_signals(self.state, self.run_info, self.control.cycle),
                                 self.rx.faults, self.commands.last_released)
        self.heartbeat.sent(now, running=self.state == STATE["RUNNING"])

    def _send_result(self) -> None:
        self.link.send_result(self.out, self.run_info, self.state, self.control.vehicle_crc)


def main(argv: list[str] | None = None, prog: str = "python -m plant_sim") -> int:
    """Run the plant process until SIGTERM/SIGINT; exit status 0 on a clean stop, 2 on bad input."""
    args = parser(prog).parse_args(argv)

    def build() -> Callable[[can.BusABC], PlantNode]:
        pm, settings = settings_from_args(args)
        return lambda bus: PlantNode(bus, pm, **settings)

    return rt.run_process(prog, args, build, errors=(DataError,), node="PLANT")
