"""One transient through the CAN bus: the plant and flight-software processes on vcan, driven by
the tuner.

:func:`node_commands` is how the bench starts its two nodes (and ``candump``); :func:`run_sil`
starts them, uploads the table and checks the CRC its authenticated answer gives, resets the plant, runs the transient,
collects Max α from the result frames and stops everything. In lockstep it also runs the in-process
wire evaluator (``TransientConfig(wire=True)``), which must agree to the last bit. It runs where
the bus is: ``acldt sil`` re-executes itself there first (:mod:`acldt_opt.bench.launcher`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus_defs import config as bus_config
from bus_defs.keyring import KeyRing
from bus_defs.node_runtime import quiet_collector, receive_filters
from bus_defs.rerun_stream import Serve
from bus_defs.tap import count_frames
from flight_sw.config import FSW_BACKEND
from flight_sw.upload import BenchKeyError, default_key_path
from plant_sim.vehicle import PlantModel, Vehicle, flown_crc, load_vehicle, plant_model, with_rk4_step

from ..analysis.cases import get_case
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.transient import TransientConfig
from ..errors import BenchError
from ..record.bus import BusRecording, run_recording
from ..record.model import ModelRun
from .launcher import node_exited, processes, settle_capture
from .load import MAX_LATE_FRACTION
from .tuner import START_TIMEOUT_S, SilResult, TunerClient, merge_runs

Progress = Callable[[str], None]


@dataclass(frozen=True)
class SilRun:
    """What one SIL run is asked to do."""

    case: int
    point: str  # "initial", "final" or "custom"
    design: Mapping[str, float]
    bus: bus_config.BusConfig
    mode: str = "lockstep"
    noise: bool = True
    seed: int = 1
    backend: str = FSW_BACKEND  # the law of the FSW process and of the in-process comparison
    vehicle_path: str | None = None
    candump: Path | None = None
    compare: bool = True  # lockstep: also run the in-process wire evaluator
    repeat: int = 1  # back-to-back runs of the same processes and table, collected as one (merge_runs)
    fsw_debug: tuple[str, ...] = ()  # debug arguments of the FSW process (e.g. --debug-delay-cycle K)
    node_output: bool = True  # let the nodes' own log lines through to the terminal
    lockstep_timeout: float = 5.0
    progress_timeout: float = 20.0
    start_timeout: float = START_TIMEOUT_S
    rrd: Path | None = None  # a Rerun recording of every frame (bus_defs.recorder)
    spawn: bool = False  # stream it to a viewer started here
    connect: str | None = None  # stream it to a viewer at this URL
    serve: Serve | None = None  # serve it from this process (--serve)
    forward: Path | None = None  # only forward the frames to this file: the recorder is the host's (record.live)
    key_file: Path | None = None  # the bench key (None: flight_sw.upload.default_key_path())
    state_file: Path | None = None  # the FSW's persisted counters (None: flight_sw.freshness default)
    watch_bus: bool = False  # the tuner receives every frame during a run (always when recording)
    max_late_fraction: float = MAX_LATE_FRACTION  # real time: more commands late than this, the run is invalid
    #: the tuner's niceness once the nodes run (None: 19 in real time, 0 in lockstep; docs/timing.md)
    tuner_nice: int | None = None
    #: the nodes run a real-time run under SCHED_FIFO (False: the normal policy; docs/timing.md TIME-10)
    fifo: bool = True


def _recording(run: SilRun, delta_limit_rad: float) -> BusRecording | None:
    """The run's bus recording here, with the model beside the bench (REC-16), or None when it records
    nothing here (a forwarded run is recorded by the host: :func:`tap_command`). In real time the
    frames are only kept during the run and recorded after it (docs/rerun.md, REC-12): the recorder
    takes no CPU the nodes need at their deadlines."""
    model = ModelRun(run.case, run.design, noise=run.noise, seed=run.seed, backend=run.backend,
                     vehicle_path=run.vehicle_path)
    return run_recording(f"sil_case{run.case}_{run.point}_{run.mode}", run.mode, rrd=run.rrd, spawn=run.spawn,
                         connect=run.connect, serve=run.serve, delta_limit_rad=delta_limit_rad, model=model)


def _lower_the_tuner(run: SilRun, say: Progress) -> None:
    """Once the nodes are started (they keep their priority): the tuner, and the recorder in its
    process, only collect, so in real time they run below the nodes (nice 19 by default) and take
    the CPU the nodes leave; the kernel keeps and timestamps the frames meanwhile (docs/timing.md)."""
    nice = run.tuner_nice if run.tuner_nice is not None else (19 if run.mode == "realtime" else 0)
    if nice > 0:
        os.nice(nice)
        say(f"the tuner runs at nice {os.nice(0)}, below the nodes")


def node_commands(bus: bus_config.BusConfig, vehicle: Vehicle, pm: PlantModel, *, vehicle_path: str | None = None,
                  rk4_step_s: float | None = None, lockstep_timeout: float = 5.0, backend: str = FSW_BACKEND,
                  fsw_debug: tuple[str, ...] = (),
                  key_file: Path | None = None, state_file: Path | None = None, fifo: bool = True,
                  vehicle_slot: Path | None = None, stdout: Any = None) -> list[tuple[str, list[str], Any]]:
    """The (name, argv, stdout) of the plant and flight-software processes of a bench (the flight
    software with the bench key file, never the public key; ``rk4_step_s``: the plant's integration
    step instead of the vehicle file's; ``fifo``: the nodes' default SCHED_FIFO priorities in
    real-time runs, else none; ``vehicle_slot``: the file through which the bench hands the plant
    another vehicle at a RESET, :class:`plant_sim.config.VehicleSlot`). What the plant so started
    flies: :func:`plant_flies`."""
    bus_args = ["--can-interface", bus.interface, "--can-channel", bus.channel]
    py = sys.executable
    key_arg = ["--key-file", str(Path(key_file or default_key_path()).resolve())]
    plant = [py, "-m", "plant_sim", *bus_args, "--condition", pm.condition.name,
             "--lockstep-timeout", repr(lockstep_timeout), *key_arg]
    if vehicle_path:
        plant += ["--vehicle", str(Path(vehicle_path).resolve())]
    if rk4_step_s is not None:
        plant += ["--rk4-step", repr(rk4_step_s)]
    if vehicle_slot is not None:
        plant += ["--vehicle-slot", str(Path(vehicle_slot).resolve())]
    fsw = [py, "-m", "flight_sw", *bus_args, "--period", repr(vehicle.timing.sample_period_s),
           "--backend", backend, *key_arg, *fsw_debug]
    if state_file is not None:
        fsw += ["--state-file", str(Path(state_file).resolve())]
    if not fifo:
        plant += ["--rt-priority", "0"]
        fsw += ["--rt-priority", "0"]
    return [("plant", plant, stdout), ("fsw", fsw, stdout)]


def plant_flies(vehicle: Vehicle, pm: PlantModel, rk4_step_s: float | None = None) -> int:
    """The vehicle CRC (:func:`plant_sim.vehicle.flown_crc`) a plant started by :func:`node_commands`
    with ``vehicle`` at ``pm``'s condition names in its results: what the tuner expects
    (:attr:`~acldt_opt.bench.tuner.TunerClient.vehicle_crc`)."""
    flown = vehicle if rk4_step_s is None else with_rk4_step(vehicle, rk4_step_s)
    return flown_crc(plant_model(flown, pm.condition.name))


def candump_command(channel: str, log_file: Any) -> tuple[str, list[str], Any]:
    # block-buffered (64 KiB): in the guest every write to the host's file system stops the guest's
    # kernel while the host writes, and a line per frame (18 a cycle) cost real time its deadline
    # (docs/timing.md); candump flushes when it is stopped (SIGTERM), before the capture is read
    return ("candump", ["stdbuf", "-o", "64K", "candump", "-L", "-r", str(16 << 20), channel], log_file)


def tap_command(channel: str, path: Path) -> tuple[str, list[str], Any]:
    """The tap that forwards every frame to ``path``, where the host's recorder follows it (REC-14)."""
    return ("tap", [sys.executable, "-m", "bus_defs.tap", "--channel", channel, "--out", str(path)], None)


def repeated_runs(client: TunerClient, run: SilRun, crc: int, say: Progress) -> SilResult:
    """``run.repeat`` back-to-back transients (RESET, START ... SIM_RESULT, STOP), merged."""
    results = []
    for i in range(run.repeat):
        say(f"resetting the plant to case {run.case} ({run.point})")
        client.reset(case=run.case, point=run.point, mode=run.mode, noise=run.noise, seed=run.seed)
        say(f"running the 5 s transient ({run.mode})" + (f", run {i + 1} of {run.repeat}" if run.repeat > 1 else ""))
        results.append(client.run(mode=run.mode, table_crc=crc, progress_timeout=run.progress_timeout,
                                  progress=say, max_late_fraction=run.max_late_fraction))
        client.sim_ctrl("STOP", mode=run.mode)
        if not results[-1].valid:
            break
    return merge_runs(results)


def run_sil(run: SilRun, progress: Progress | None = None) -> tuple[SilResult, float | None]:
    """The run, on a bus that exists; (the bus result, the in-process wire Max α or None).

    Raises :class:`~acldt_opt.bench.tuner.SilError` when the bench cannot run."""
    say = progress or (lambda _: None)
    case = get_case(run.case)
    vehicle = load_vehicle(run.vehicle_path) if run.vehicle_path else load_vehicle()
    cfg = TransientConfig(noise=run.noise, seed=run.seed, backend=run.backend)
    ev = InProcessEvaluator(case, vehicle, cfg)
    table = ev.table(run.design)
    key_file = run.key_file or default_key_path()
    try:
        key = KeyRing(key_file)  # its newest key; a rotation is taken at the next RESET
    except BenchKeyError as exc:
        raise BenchError(str(exc)) from None
    commands = node_commands(run.bus, vehicle, ev.pm, vehicle_path=run.vehicle_path,
                             lockstep_timeout=run.lockstep_timeout, backend=run.backend, fsw_debug=run.fsw_debug,
                             key_file=key_file, state_file=run.state_file, fifo=run.fifo,
                             stdout=None if run.node_output else subprocess.DEVNULL)
    log_file = open(run.candump, "wb") if run.candump else None  # noqa: SIM115 - closed in finally
    if log_file is not None:
        commands.insert(0, candump_command(run.bus.channel, log_file))
    if run.forward is not None:
        commands.insert(0, tap_command(run.bus.channel, run.forward))
    recording = _recording(run, ev.pm.act_lim)
    result: SilResult | None = None
    try:
        bus = bus_config.open_bus(run.bus)
        bus.set_filters(receive_filters(None))  # the DBC's frames only (in the kernel: docs/security.md)
        try:
            say(f"starting the plant and the flight software ({run.backend} law) on {run.bus.channel}")
            with processes(commands) as procs:
                _lower_the_tuner(run, say)
                client = TunerClient(bus, key=key, listeners=[recording.listener] if recording is not None else [],
                                     watch_all=run.watch_bus)
                client.vehicle_crc = plant_flies(vehicle, ev.pm)  # a result naming another vehicle is refused
                quiet_collector()  # no full collection over the whole heap in the middle of a run
                client.wait_nodes(timeout=run.start_timeout, exited=node_exited(procs), say=say)
                say("both nodes up; uploading the parameter table")
                crc = client.upload(table)
                say(f"table 0x{crc:08X} active")
                result = repeated_runs(client, run, crc, say)
                if run.candump:
                    settle_capture(Path(run.candump))
        finally:
            bus.shutdown()
    finally:
        if log_file is not None:
            log_file.close()
        if recording is not None:
            if recording.after_run:
                say(f"recording the {recording.frames} frames kept during the run")
            done = recording.finish()
            if result is not None:
                result.recording = done
            say(f"recorded {done['frames']} frames" + (f" into {run.rrd}" if run.rrd else "")
                + (f" ({done['convert_s']:.1f} s after the run)" if done["after_run"] else ""))
            if recording.warning:
                say(f"warning: {recording.warning}")
    assert result is not None
    if run.forward is not None:
        result.recording = {"forwarded": count_frames(run.forward), "to": str(run.forward)}
        say(f"the tap forwarded {result.recording['forwarded']} frames to the recorder on the host")
    in_process = None
    if run.mode == "lockstep" and run.compare:
        say("in-process wire evaluation for the bit-exact comparison")
        wire = TransientConfig(noise=run.noise, seed=run.seed, wire=True, backend=run.backend)
        in_process = float(ev.transients([table], wire).max_alpha_deg[0])
    return result, in_process
