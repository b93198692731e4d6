"""The plant process: owns simulated time and runs the 5 s wind transient on the CAN bus.

Physics is not here: the cycle loop :class:`plant_sim.run.PlantRun` (IMU sample, truth, ZOH of δc
with the computation delay, RK4 at the 5 ms step, Max α, divergence) is the very one the in-process
evaluator runs, with a batch of 1. This module is the bus I/O and the run control around it; the
serve loop, sending and heartbeats are :mod:`bus_defs.node_runtime`. The transport is
configuration: :class:`PlantNode` takes any python-can bus. Requirements: docs/plant_process.md.

Lockstep cycle k: [STATUS_PLANT, FAULTS_PLANT when k mod 10 = 0] → TRUTH_1..9 (state k) →
SENSORS_IMU, SENSORS_NOZ (k) → wait for ACT_CMD with CYCLE_ECHO = k (timeout: run invalid) →
integrate t_k → t_k+1 holding δc(k−1) for the computation delay, then δc(k) → Max |α| over the two
5 ms step ends. After the last cycle: STATUS_PLANT (STOPPED) → SIM_MAX_ALPHA → SIM_RESULT.

Real time: cycle k starts at the absolute due time base + k·T (one base tick, no drift); the
sensors go out at once, and the ACT_CMD echoing k must arrive within the frame deadline (80 % of T
of wall time, leaving the rest of the frame for the integration); it takes effect at t_k + d of
simulated time, the same computation delay as everywhere else. A command missing the deadline is
counted (STALE) and the previous one stays held for the whole cycle. (Waiting only d of wall time
would make every command late when d is shorter than the flight software's response time.)
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import can
import numpy as np

from bus_defs import dbc, secoc
from bus_defs import node_runtime as rt
from bus_defs.measure_ctrl import MAX_RUN_CYCLES, MeasureGate, MeasureRequest

from .imu import ImuSampler, SensorConfig
from .kernel import CompiledCycle
from .run import PlantRun, Truth
from .schema import DataError
from .vehicle import PlantModel, Vehicle, default_vehicle, load_vehicle, plant_model, with_rk4_step
from .wind import DESIGN_WIND, RampWind

__all__ = ["PlantNode", "RunRecord", "main", "parser"]

log = logging.getLogger("plant_sim.node")

_STATE = {n: dbc.enum_value("STATUS_PLANT", "PLANT_STATE", n)
          for n in ("IDLE", "READY", "RUNNING", "STOPPED", "TIMEOUT", "FAULT")}
_CMD = {n: dbc.enum_value("SIM_CTRL", "CMD", n) for n in ("RESET", "START", "STOP")}
_ACT_CMD_ID = dbc.frame_id("ACT_CMD")
_REALTIME: Final = dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")
_NOMINAL: Final = dbc.enum_value("SIM_CTRL", "CONDITION", "NOMINAL")
_CYCLE_MOD: Final = dbc.counter_modulus("SENSORS_IMU", "CYCLE")
_TAG_MOD: Final = dbc.counter_modulus("TRUTH_2", "CYCLE_TAG")


class _Abort(Exception):
    """A SIM_CTRL STOP/RESET arrived during a run (or the node is being stopped)."""


@dataclass
class RunRecord:
    """What the plant knows about the current/last run (also for tests driving the node)."""

    case: int = 0
    point: int = 0
    condition: int = _NOMINAL
    noise: int = 1
    seed: int = 1
    sim_mode: int = 0
    cycles: int = 0
    max_alpha_rad: float = 0.0
    valid: bool = False
    late_commands: int = 0
    overruns: int = 0
    lateness_s: list[float] = field(default_factory=list)


def run_record_of_sim_ctrl(v: dict) -> RunRecord:
    """A RESET's SIM_CTRL signals: what the plant is to fly and echo."""
    return RunRecord(case=int(v["CASE_NUM"]), point=int(v["POINT"]), condition=int(v["CONDITION"]),
                     noise=int(v["NOISE"]), seed=int(v["SEED"]), sim_mode=int(v["SIM_MODE"]))


def status_plant_signals(state: int, info: RunRecord, cycle: int) -> dict:
    """STATUS_PLANT: the state, the loaded run (echo of the RESET) and the cycle."""
    return {"PLANT_STATE": state, "SIM_MODE": info.sim_mode, "NOISE": info.noise, "POINT": info.point,
            "CASE_NUM": info.case, "CONDITION": info.condition, "CYCLE": cycle % _CYCLE_MOD,
            "OVERRUNS": min(info.overruns, 255), "LATE_CMDS": min(info.late_commands, 255)}


def truth_frames(k: int, T: float, tr: Truth) -> list[tuple[str, dict]]:
    """TRUTH_1..9 of state k (batch member 0)."""
    tag = k % _TAG_MOD
    q = [float(v) for v in tr.q[0]]
    return [
        ("TRUTH_1", {"CYCLE": k % _CYCLE_MOD, "SIM_TIME": round(k * T * 1e6) / 1e6}),
        ("TRUTH_2", {"CYCLE_TAG": tag, "ALPHA": float(tr.alpha[0]), "ALPHA_W": tr.alpha_w}),
        ("TRUTH_3", {"CYCLE_TAG": tag, "THETA": float(tr.theta[0]), "THETA_DOT": float(tr.theta_dot[0])}),
        ("TRUTH_4", {"CYCLE_TAG": tag, "GAMMA": float(tr.gamma[0]), "DELTA": float(tr.delta[0])}),
        ("TRUTH_5", {"CYCLE_TAG": tag, "DELTA_DOT": float(tr.delta_dot[0]),
                     "DELTA_C_APPLIED": float(tr.delta_c_applied[0])}),
        ("TRUTH_6", {"CYCLE_TAG": tag, "Q1": q[0], "Q2": q[1]}),
        ("TRUTH_7", {"CYCLE_TAG": tag, "Q3": q[2], "Q4": q[3]}),
        ("TRUTH_8", {"CYCLE_TAG": tag, "Q5": q[4], "Q6": q[5]}),
        ("TRUTH_9", {"CYCLE_TAG": tag, "Q7": q[6]}),
    ]


class PlantNode:
    """The plant on one bus. ``run(stop)`` serves it; ``handle(msg)`` acts on one frame."""

    def __init__(self, bus: can.BusABC, pm: PlantModel, *, wind: RampWind = DESIGN_WIND,
                 lockstep_timeout_s: float = 5.0, divergence_alpha_rad: float = 1.0,
                 heartbeat_s: float = 0.1, clock: Callable[[], float] = time.monotonic, key: bytes,
                 freshness_file: Path | None = None, rt_priority: int = 0) -> None:
        self.bus = bus
        self.pm = pm
        self.wind = wind
        self.lockstep_timeout_s = lockstep_timeout_s
        self.divergence_alpha_rad = divergence_alpha_rad
        self.clock = clock
        self.cycle_model = CompiledCycle(pm, wind)  # the in-process kernel's cycle (docs/kernel.md)
        self.T = self.cycle_model.T
        self.delay_s = pm.vehicle.timing.computation_delay_s
        self.rt_deadline_s = 0.8 * self.T  # real time: wall-clock deadline of the command in a frame
        self.n_cycles = int(round(wind.duration_s / self.T))
        self.io = rt.FrameIO(bus)  # the fast path: one system call per frame (docs/bus.md)
        self.out = rt.FrameSender(bus, "plant", log, self.io)
        self.rx = dbc.Receiver("PLANT")
        #: SCHED_FIFO during a real-time run (docs/timing.md TIME-10): above the flight software's
        self.scheduling = rt.RealtimeScheduling(rt_priority, log)
        self.heartbeat = rt.Heartbeat(heartbeat_s)
        self.state = _STATE["IDLE"]
        self.run_info = RunRecord()
        self._cycle = 0
        self._stop: threading.Event | None = None
        self._pending_start: int | None = None
        self._latest_cmd: tuple[int, float] | None = None  # (echo, δc) of the newest ACT_CMD
        if not key:
            raise ValueError("the plant needs the bench key (docs/security.md)")
        self.key = key
        #: SIM_CTRL acted on only when authentic and fresh (docs/security.md)
        freshness = secoc.LastFreshness(freshness_file)  # one counter for run control and measurements
        self.commands = secoc.CommandGate(key, freshness.accept)
        #: a measurement run (docs/measure.md): no wind, RUN_CYCLES cycles; armed for one START
        self.measure_gate = MeasureGate(key, freshness.accept)
        self.measure_cycles: int | None = None
        self._run_fv = 0  # freshness of the START of the last run: its result is bound to it
        self._run_cycles: int | None = None  # the measurement run the pending START runs

    # ------------------------------------------------------------------ serving

    def run(self, stop: threading.Event) -> None:
        """Serve the bus until ``stop`` is set: run control while idle, a transient on START."""
        self._stop = stop
        self._heartbeat(self.clock())
        rt.serve(self.io, stop, handle=self.handle, poll=self._poll, next_due=lambda: self.heartbeat.due,
                 clock=self.clock)

    def _poll(self, now: float) -> None:
        if self._pending_start is not None:
            mode, self._pending_start = self._pending_start, None
            self._run_transient(mode)
            now = self.clock()
        if self.heartbeat.is_due(now):
            self._heartbeat(now)

    def handle(self, msg: can.Message, *, running: bool = False) -> None:
        """Check and act on one frame (``running``: a STOP/RESET aborts the transient)."""
        gate = self._act_cmd_gate if msg.arbitration_id == _ACT_CMD_ID and not msg.is_extended_id else None
        got = self.rx.check(msg, gate)
        if not got.accepted or got.values is None:
            return
        v = got.values
        if got.name == "ACT_CMD":
            self._latest_cmd = (int(v["CYCLE_ECHO"]), float(v["DELTA_C"]))
        elif got.name == "SIM_CTRL":
            self.commands.ctrl(got.payload, v)
        elif got.name == "SIM_CTRL_FV":
            self.commands.freshness(int(v["FRESHNESS"]))
        elif got.name == "SIM_CTRL_AUTH":
            if (ctrl := self.commands.auth(int(v["AUTH_MAC"]))) is not None:
                self._sim_ctrl(dict(ctrl), running)
        elif got.name in ("MEAS_TONE", "MEAS_COMMIT", "MEAS_AUTH"):
            self._measurement_frame(got)

    def _act_cmd_gate(self, name: str, values) -> bool | None:
        """ACT_CMD is used only during a run and only if it echoes a cycle newer than the last
        command taken and not after the current one (a replay, a held re-send or a frame of another
        run is refused before it can touch the receiver's state: docs/security.md)."""
        if self.state != _STATE["RUNNING"]:
            return None
        echo = int(values["CYCLE_ECHO"])
        behind = (self._cycle - echo) % _CYCLE_MOD  # 0: the current cycle
        if self._latest_cmd is None:
            return behind <= min(self._cycle, _CYCLE_MOD // 2)  # a run starts at cycle 0
        if behind >= _CYCLE_MOD // 2:
            return False  # ahead of the plant
        return 0 < (echo - self._latest_cmd[0]) % _CYCLE_MOD < _CYCLE_MOD // 2

    def _sim_ctrl(self, v: dict, running: bool) -> None:
        cmd = int(v["CMD"])
        if running and cmd in (_CMD["STOP"], _CMD["RESET"]):
            raise _Abort
        if cmd == _CMD["RESET"]:
            self._reset(run_record_of_sim_ctrl(v))
        elif cmd == _CMD["START"]:
            if self.state == _STATE["READY"]:
                self._pending_start = int(v["SIM_MODE"])
                self._run_cycles, self.measure_cycles = self.measure_cycles, None  # used up by this run
                self._run_fv = self.commands.last_released
            else:
                log.warning("plant: START ignored in state %s", self.state)
        elif cmd == _CMD["STOP"] and self.state in (_STATE["STOPPED"], _STATE["TIMEOUT"]):
            self._send_result()  # the result again, on demand

    def _reset(self, info: RunRecord) -> None:
        self.run_info = info
        self.measure_cycles = None  # RESET disarms a measurement run
        self._cycle = 0
        if info.condition != _NOMINAL:
            log.error("plant: condition %d not available (this plant flies %s only)",
                      info.condition, self.pm.condition.name)
            self.run_info = RunRecord()  # nothing loaded (CASE_NUM 0); the DBC lists no such condition
            self.state = _STATE["FAULT"]
        else:
            self.state = _STATE["READY"]
        self._heartbeat(self.clock())

    # ------------------------------------------------------------------ the transient

    def _serve_until(self, deadline: float, want_echo: int | None = None, now: float | None = None) -> bool:
        """Handle frames until ``deadline``; with ``want_echo``, return True as soon as an ACT_CMD
        echoing that cycle has arrived. ``now``: the clock, if just read (one read per frame: a
        system call in the guest; the answer is not followed by one)."""
        now = self.clock() if now is None else now
        while True:
            if now >= deadline:
                return False
            if self._stop is not None and self._stop.is_set():
                raise _Abort
            if self.heartbeat.is_due(now):  # only during a stall: runs are cycle-driven
                self._heartbeat(now)
            msg = self.io.recv(min(deadline - now, rt.MAX_WAIT_S))
            if msg is not None:
                self.handle(msg, running=True)
                if want_echo is not None and self._latest_cmd is not None and self._latest_cmd[0] == want_echo:
                    return True
            now = self.clock()

    def _run_transient(self, sim_mode: int) -> None:
        info = self.run_info
        info.sim_mode = sim_mode
        realtime = sim_mode == _REALTIME
        imu = ImuSampler(self.pm, SensorConfig(quantise=True, noise=bool(info.noise), seed=info.seed))
        cycle_model, n_cycles = self._run_model()
        run = PlantRun(cycle_model, imu, 1, self.divergence_alpha_rad)
        self._latest_cmd = None
        self.rx.reset(_ACT_CMD_ID)  # the cycle gate, not an old run's counters, decides
        self.state = _STATE["RUNNING"]
        end_state = _STATE["STOPPED"]
        info.valid = False
        self.scheduling.set(realtime)
        base = self.clock() + (2 * self.T if realtime else 0.0)
        log.info("plant: run start (%s)", "real time" if realtime else "lockstep")
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                for k in range(n_cycles):
                    self._cycle = k
                    dc = self._exchange(run, base + k * self.T if realtime else None)
                    if dc is None:
                        end_state = _STATE["TIMEOUT"]
                        return
                    run.advance(dc)
                    info.cycles = k + 1
                    info.max_alpha_rad = float(run.max_alpha[0])
                    if run.all_diverged():
                        log.warning("plant: diverged at cycle %d: run invalid", k)
                        return  # info.valid stays False: a diverged run has no Max α
            info.valid = True
        except _Abort:
            log.warning("plant: run stopped at cycle %d", self._cycle)
            end_state = _STATE["STOPPED"]
        finally:
            self.scheduling.set(False)
            self.state = end_state
            self._cycle = info.cycles
            if self._stop is None or not self._stop.is_set():
                self._heartbeat(self.clock())
                self._send_result()

    def _exchange(self, run: PlantRun, due: float | None) -> np.ndarray | None:
        """Cycle k's frames out (real time: at ``due``), then the command of cycle k (None: timeout)."""
        k, info = run.k, self.run_info
        if due is not None:
            self._serve_until(due)
            late = self.clock() - due
            info.lateness_s.append(late)
            if late > self.T:
                info.overruns += 1
        th_m, dv, d_m = run.sample()
        with self.out.batch():  # one system call for the cycle's frames
            if k % 10 == 0:
                self._heartbeat(self.clock())
            for name, values in truth_frames(k, self.T, run.truth()):
                self.out.send(name, values)
            self.out.send("SENSORS_IMU", {"CYCLE": k % _CYCLE_MOD, "THETA_M": float(th_m[0]), "DV_N": float(dv[0])})
            self.out.send("SENSORS_NOZ", {"CYCLE": k % _CYCLE_MOD, "DELTA_M": float(d_m[0])})
        echo = k % _CYCLE_MOD
        if due is not None:
            if not self._answered(echo) and not self._serve_until(due + self.rt_deadline_s, want_echo=echo):
                info.late_commands += 1
                self.rx.faults.stale += 1
            return np.array([self._latest_cmd[1]]) if self._latest_cmd is not None else run.dc_prev
        if not self._answered(echo) and not self._await_command(echo):
            log.error("plant: no ACT_CMD for cycle %d within %g s: run invalid", k, self.lockstep_timeout_s)
            self.rx.faults.stale += 1
            return None
        assert self._latest_cmd is not None
        return np.array([self._latest_cmd[1]])

    def _await_command(self, echo: int) -> bool:
        """Lockstep: wait for the ACT_CMD echoing ``echo`` up to the lockstep timeout. The clock is
        first read only if the first wait brings no answer (the timeout then counts from there: at
        most one wait, ~60 ms, later than from the call), so an answered cycle costs no clock read."""
        msg = self.io.recv(rt.MAX_WAIT_S)
        if msg is not None:
            self.handle(msg, running=True)
            if self._answered(echo):
                return True
        now = self.clock()
        return self._serve_until(now + self.lockstep_timeout_s, echo, now)

    def _answered(self, echo: int) -> bool:
        return self._latest_cmd is not None and self._latest_cmd[0] == echo

    # ------------------------------------------------------------------ loop measurement (docs/measure.md)

    def _measurement_frame(self, got: dbc.Received) -> None:
        v = got.values
        assert v is not None
        if got.name == "MEAS_TONE":
            self.measure_gate.tone(got.payload, v)
        elif got.name == "MEAS_COMMIT":
            self.measure_gate.commit(got.payload, v)
        elif (req := self.measure_gate.auth(int(v["AUTH_MAC"]))) is not None:
            reason = req if isinstance(req, str) else self._arm(req)
            cycles = 0 if isinstance(req, str) else min(req.run_cycles, 65535)
            signal = 0 if isinstance(req, str) or not 0 <= req.signal <= 2 else req.signal
            self.out.send("MEAS_PLANT_ACK", {"MEAS_REASON": dbc.enum_value("MEAS_PLANT_ACK", "MEAS_REASON", reason),
                                             "MEAS_SIGNAL": signal, "ARMED": int(self.measure_cycles is not None),
                                             "RUN_CYCLES": cycles})

    def _arm(self, req: MeasureRequest) -> str:
        """Arm (or, with signal OFF, disarm) a wind-free run of ``req.run_cycles`` cycles."""
        if self.state == _STATE["RUNNING"]:
            return "NOT_IN_STANDBY"
        if not 0 <= req.signal <= 2 or not 1 <= req.run_cycles <= MAX_RUN_CYCLES:
            self.measure_cycles = None
            return "BAD_CONFIG"
        self.measure_cycles = req.run_cycles if req.signal != 0 else None
        return "OK"

    def _run_model(self) -> tuple[CompiledCycle, int]:
        """The cycle model and length of the run starting: the design wind's, or a measurement run's
        (the same plant with a zero wind, as long as armed)."""
        cycles, self._run_cycles = self._run_cycles, None
        if cycles is None:
            return self.cycle_model, self.n_cycles
        half = cycles * self.T / 2.0
        return CompiledCycle(self.pm, RampWind(peak_deg=0.0, rise_s=half, fall_s=half)), cycles

    # ------------------------------------------------------------------ frames out

    def _heartbeat(self, now: float) -> None:
        self.out.send("STATUS_PLANT", status_plant_signals(self.state, self.run_info, self._cycle))
        self.out.send("FAULTS_PLANT", self.rx.faults.as_signals())
        self.heartbeat.sent(now, running=self.state == _STATE["RUNNING"])

    def _send_result(self) -> None:
        """SIM_MAX_ALPHA (Max α, the binary64 as is), then SIM_RESULT with the CRC of that frame
        (no value frame sent: CRC 0, which the tuner refuses) — docs/bus.md."""
        info = self.run_info
        value = self.out.send("SIM_MAX_ALPHA", {"MAX_ALPHA": info.max_alpha_rad})
        check = dbc.payload_crc32(value) if value is not None else 0
        result = self.out.send("SIM_RESULT", {"VALID": int(info.valid), "PLANT_STATE": self.state,
                                              "CYCLES": min(info.cycles, 65535), "MAX_ALPHA_CRC": check})
        if value is not None and result is not None:  # bound to the run by its START's freshness
            self.out.send("SIM_RESULT_AUTH", {"AUTH_MAC": secoc.result_mac(self.key, self._run_fv, value, result)})


# ---------------------------------------------------------------------- process entry point


def parser(prog: str = "python -m plant_sim") -> argparse.ArgumentParser:
    """The process's command line: the bus arguments, ``-v``, the vehicle and the run limits."""
    p = argparse.ArgumentParser(prog=prog, description="The plant process on the CAN bus: vehicle, "
                                "actuator, IMU, wind, RK4; SENSORS and TRUTH every 10 ms; run control.")
    rt.add_node_arguments(p, "log run control", rt_priority=rt.PLANT_RT_PRIORITY)
    p.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
    p.add_argument("--condition", metavar="NAME", help="flight condition of the vehicle, e.g. q4670 "
                   "(default: the vehicle's first)")
    p.add_argument("--rk4-step", type=float, default=None, metavar="S",
                   help="integrate with this RK4 step (seconds) instead of the vehicle file's; it must "
                   "divide the cycle and the computation delay (acldt measure: 0.00125)")
    p.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="lockstep: seconds to wait for the ACT_CMD of a cycle before the run is invalid")
    p.add_argument("--divergence-alpha", type=float, default=1.0, metavar="RAD",
                   help="|alpha| that ends a run as diverged (default 1 rad)")
    g = p.add_argument_group("security (docs/security.md)")
    g.add_argument("--key-file", type=Path, default=None, metavar="FILE",
                   help="the bench's secret key (default: $ACLDT_BENCH_KEY or ~/.config/acldt/bench.key)")
    g.add_argument("--insecure-bench-key", action="store_true",
                   help="accept commands signed with the PUBLISHED default key (tests only)")
    g.add_argument("--state-file", type=Path, default=None, metavar="FILE",
                   help="the last accepted command freshness value (default: $ACLDT_PLANT_STATE or "
                   "~/.local/state/acldt/plant_freshness.json)")
    return p


def default_state_path() -> Path:
    """``$ACLDT_PLANT_STATE``, else ``~/.local/state/acldt/plant_freshness.json``."""
    if os.environ.get("ACLDT_PLANT_STATE"):
        return Path(os.environ["ACLDT_PLANT_STATE"])
    base = Path(os.environ["XDG_STATE_HOME"]) if os.environ.get("XDG_STATE_HOME") else Path.home() / ".local" / "state"
    return base / "acldt" / "plant_freshness.json"


def main(argv: list[str] | None = None, prog: str = "python -m plant_sim") -> int:
    """Run the plant process until SIGTERM/SIGINT; exit status 0 on a clean stop, 2 on bad input."""
    args = parser(prog).parse_args(argv)

    def build() -> Callable[[can.BusABC], PlantNode]:
        vehicle: Vehicle = load_vehicle(args.vehicle) if args.vehicle else default_vehicle()
        if args.rk4_step is not None:
            vehicle = with_rk4_step(vehicle, args.rk4_step, "--rk4-step")
        pm = plant_model(vehicle, args.condition or vehicle.conditions[0].name)
        key = secoc.resolve_key(args.key_file, insecure=args.insecure_bench_key)
        state = args.state_file if args.state_file is not None else default_state_path()
        secoc.LastFreshness(state)  # a damaged file stops the start here, with its message
        return lambda bus: PlantNode(bus, pm, lockstep_timeout_s=args.lockstep_timeout,
                                     divergence_alpha_rad=args.divergence_alpha, key=key, freshness_file=state,
                                     rt_priority=args.rt_priority)

    return rt.run_process(prog, args, build, errors=(DataError,), node="PLANT")
