"""``acldt sil`` (one transient through the CAN bus) and ``acldt plant`` / ``acldt fsw`` (the two bus
processes alone).

``acldt sil`` checks its arguments here, then re-executes itself on the bus — natively where the
kernel has vcan, otherwise inside one User-Mode Linux guest (one log line says which) — and runs
:func:`acldt_opt.bench.sil.run_sil` there. Exit status 0 for a valid run, 1 for an invalid one or a
bench that could not run, 2 for a usage error.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
from pathlib import Path

from bus_defs import config as bus_config
from bus_defs.state import STATE_HELP
from flight_sw.backends import COMPILED
from flight_sw.config import FSW_BACKEND
from flight_sw.upload import default_key_path, load_key

from ..analysis.cases import get_case
from ..bench import observers
from ..bench.launcher import already_on_bus, on_bus
from ..bench.load import MAX_LATE_FRACTION
from ..bench.load import describe as describe_load
from ..bench.sil import SilRun, run_sil
from ..bench.tuner import SilResult
from ..bus_host.host_watch import HostScheduling
from ..bus_host.observe import tx_packets
from ..errors import BenchError, UsageError
from ..record.model import ModelRun
from . import common


def _progress(quiet: bool):
    def say(line: str) -> None:
        if not quiet:
            print(f"acldt sil: {line}", file=sys.stderr, flush=True)
    return say


def _fsw_debug(args: argparse.Namespace) -> tuple[str, ...]:
    """The FSW process's debug arguments (command line only: nothing on the bus reaches them)."""
    out = ("--numpy-law",) if args.fsw_numpy_law else ()
    if args.debug_delay_cycle is None:
        return out
    return out + ("--debug-delay-cycle", str(args.debug_delay_cycle), "--debug-delay-ms", repr(args.debug_delay_ms))


def _fsw_step(args: argparse.Namespace) -> str:
    """How the FSW process steps its law: ``compiled`` (the backend's compiled step) or ``numpy``."""
    return "compiled" if args.backend in COMPILED and not args.fsw_numpy_law else "numpy"


def _run_here(args: argparse.Namespace) -> int:
    """On the bus: the run and its report."""
    case = get_case(args.case)
    design, point = common.design_of(args, case)
    run = SilRun(case=case.number, point=point, design=design, bus=bus_config.BusConfig.from_args(args),
                 mode=args.mode, noise=not args.no_noise, seed=args.seed, backend=args.backend,
                 vehicle_path=args.vehicle, candump=Path(args.candump) if args.candump else None,
                 compare=not args.no_compare, node_output=not args.json, lockstep_timeout=args.lockstep_timeout,
                 repeat=args.repeat, fsw_debug=_fsw_debug(args),
                 progress_timeout=args.progress_timeout, start_timeout=args.start_timeout,
                 rrd=Path(args.rrd) if args.rrd else None, spawn=args.spawn, connect=args.connect,
                 serve=common.serve_of(args), forward=Path(args.forward_frames) if args.forward_frames else None,
                 key_file=args.key_file, state_file=args.state_file, watch_bus=args.watch_bus,
                 max_late_fraction=args.max_late / 100.0, tuner_nice=args.tuner_nice,
                 fifo=args.rt_scheduling == "fifo")
    before = tx_packets(run.bus.channel)
    try:
        result, in_process = run_sil(run, _progress(args.quiet))
    except BenchError as exc:
        print(f"acldt sil: error: {exc}", file=sys.stderr)
        return 1
    after = tx_packets(run.bus.channel)
    _report(args, case.number, point, result, in_process, _bus_count(args, run.bus.channel, result, before, after))
    return 0 if result.valid else 1


def _bus_count(args: argparse.Namespace, channel: str, r: SilResult, before: int | None, after: int | None) -> dict:
    """The bench's count (what it sent: each 10 ms frame once a cycle; all the bus carried during the
    run, by the interface's tx_packets) and, with ``--candump``, what the capture holds against it."""
    out: dict = {"channel": channel, "frames": None if before is None or after is None else after - before,
                 "each_10ms_frame": r.cycles}
    if args.candump:
        counts = observers.capture_counts(args.candump)
        out["candump"] = {"frames": sum(counts.values()), **observers.completeness(counts, r.cycles)}
    return out


def _report(args: argparse.Namespace, case: int, point: str, r: SilResult, in_process: float | None,
            bus: dict) -> None:
    out = {"case": case, "point": point, "backend": args.backend, "fsw_step": _fsw_step(args), **r.to_json(),
           "bus": bus}
    if in_process is not None:
        out["in_process_wire_max_alpha_deg"] = in_process
        hexes = [run["max_alpha_deg_hex"] for run in r.runs] or [r.max_alpha_deg_hex()]
        # the figure the bus computed equals the twin's to the last bit (an invalid run's too: an attack
        # reported must not have changed it); bit_exact: that, and the run valid
        out["max_alpha_equals_in_process"] = all(h == float.hex(in_process) for h in hexes)
        out["bit_exact"] = r.valid and out["max_alpha_equals_in_process"]
    if args.json:
        print(json.dumps(out, indent=2))
        return
    deg = r.max_alpha_deg
    print(f"acldt sil: case {case}, point {point}, {r.mode}, {args.backend} law ({_fsw_step(args)} step): "
          f"{'valid' if r.valid else 'INVALID'} ({r.reason})")
    print(f"Max alpha: {'-' if deg is None else f'{deg:.10f} deg ({float.hex(deg)})'}, {r.cycles} cycles, "
          f"table CRC 0x{r.table_crc:08X}, {r.wall_s:.2f} s wall")
    if in_process is not None:
        print(f"in-process (wire) Max alpha: {in_process:.10f} deg; bit-exact: {'yes' if out['bit_exact'] else 'NO'}")
    print("frames seen" + ("" if args.watch_bus or args.rrd or args.spawn or args.connect or args.serve
                           else " (the tuner's kernel filters pass only what it "
                           "consumes; --watch-bus for every frame)") + ": "
          + ", ".join(f"{k} {v}" for k, v in r.frame_counts.items()))
    carried = "" if bus["frames"] is None else f"; {bus['channel']} carried {bus['frames']} frames during the run"
    print(f"bus: the bench sent each of its {len(observers.cyclic_frames(measurement=False))} 10 ms frames "
          f"{r.cycles} times "
          f"(once a cycle){carried}")
    if "candump" in bus:
        c = bus["candump"]
        print(f"candump {args.candump}: {c['frames']} frames; {observers.describe(c)}")
    errors = "; ".join(f"{k}: " + ", ".join(f"{s} {n}" for s, n in v.items()) for k, v in r.e2e_errors.items())
    print(f"E2E errors seen by the tuner: {errors or 'none'}")
    if r.recording:
        rec = r.recording
        print(f"recording: {rec['forwarded']} frames forwarded to the recorder on the host" if "forwarded" in rec else
              f"recording: {rec['frames']} frames, {rec['events']} events"
              + (f", decoded and written after the run ({rec['convert_s']:.1f} s)" if rec["after_run"] else ", live"))
    for node, faults in r.node_faults.items():
        print(f"FAULTS_{node}: " + ", ".join(f"{k} {v}" for k, v in faults.items() if not k.startswith("E2E")))
    if r.load and r.mode == "realtime":
        print(f"load: {describe_load(r.load)}; tuner CPU {r.load['tuner_cpu_s']:.2f} s")
    if r.host and r.mode == "realtime":
        h = r.host
        print("host: " + (f"guest {h['scheduling']}; {h['guest_wait_ms']:g} ms waiting for a host CPU, "
                          f"{h['steal_ms']:g} ms stolen by the hypervisor, worst 100 ms {h['worst_window_ms']:g} ms"
                          if h.get("measured") else f"not measured ({h.get('why')})"))
    for key, s in (r.timing or {}).items():
        if key == "overruns":
            print(f"overruns: flight software {s['fsw']}, plant {s['plant']}")
        elif s.get("n"):
            print(f"{key}: mean {s['mean']:.1f}, p50 {s['p50']:.1f}, p99 {s['p99']:.1f}, max {s['max']:.1f} "
                  f"(n {s['n']})")
    if r.saturation:
        sat = r.saturation
        print(f"fixed-point saturations: {sat['total']}" + (f", first {sat['first']}, signals "
                                                           f"{', '.join(sat['signals'])}" if sat["total"] else ""))


def _argv_again(args: argparse.Namespace, channel: str, host=None) -> list[str]:
    """The ``acldt sil`` arguments of ``args`` again (paths made absolute), to re-execute on the bus;
    with ``host`` (the recording made here) the frames are forwarded to it instead of recorded there."""
    out = common.bench_argv(args, channel)
    out += ["--repeat", str(args.repeat), "--lockstep-timeout", repr(args.lockstep_timeout),
            "--start-timeout", repr(args.start_timeout), "--max-late", repr(args.max_late)]
    out += ["--tuner-nice", str(args.tuner_nice)] if args.tuner_nice is not None else []
    out += ["--rt-scheduling", args.rt_scheduling]
    if args.candump:
        out += ["--candump", str(Path(args.candump).resolve())]
    out += common.recording_argv(args, host)
    out += [flag for flag, on in (("--json", args.json), ("--no-noise", args.no_noise),
                                  ("--no-compare", args.no_compare), ("--quiet", args.quiet),
                                  ("--fsw-numpy-law", args.fsw_numpy_law), ("--watch-bus", args.watch_bus)) if on]
    return out


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # the finally-blocks stop every process


def cmd_sil(args: argparse.Namespace) -> int:
    """``acldt sil``: one transient through the bus (plant + flight software on vcan, a guest booted
    where the kernel has none). Exit 0 if the run is valid, 1 if not or the bench could not run, 2 for
    bad input."""
    if args.condition != "nominal":
        raise UsageError(f"acldt sil: --condition {args.condition}: the bus's SIM_CTRL.CONDITION lists only "
                         "NOMINAL (the plant node refuses others); evaluate off-nominal conditions in "
                         "process with acldt evaluate --condition")
    cfg = bus_config.BusConfig.from_args(args)
    if cfg.interface != "socketcan":
        raise UsageError(f"acldt sil runs on SocketCAN (vcan), not {cfg.interface!r}")
    signal.signal(signal.SIGTERM, _terminate)
    if already_on_bus(cfg.channel):
        return _run_here(args)
    # check what can be checked before a guest boots: the design, the vehicle, the capture file
    common.design_of(args)
    common.vehicle_of(args)
    if args.candump:
        common.output_file(args.candump, "--candump")
    common.recording_target(args)
    load_key(args.key_file or default_key_path())  # before a guest boots: no usable key is bad input (exit 2)
    if args.debug_delay_cycle is not None and (args.debug_delay_cycle < 0 or not 0 <= args.debug_delay_ms <= 1000):
        raise UsageError("--debug-delay-cycle needs a cycle >= 0 and --debug-delay-ms 0..1000")
    vcan_log = logging.getLogger("acldt_opt.bus_host.vcan")  # its one line says native or guest
    if not logging.getLogger().handlers and not vcan_log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        vcan_log.addHandler(handler)
        vcan_log.setLevel(logging.INFO)
    from acldt_opt.bus_host.vcan import VcanError

    # the recording is made here, from the frames the bench forwards (the guest has no network: REC-14)
    design, point = common.design_of(args)
    host = common.host_recording(args, f"sil_case{args.case}_{point}_{args.mode}", wall_time=args.mode == "realtime",
                                 model=ModelRun(args.case, design, noise=not args.no_noise, seed=args.seed,
                                                backend=args.backend, vehicle_path=args.vehicle))
    try:
        with host or contextlib.nullcontext():
            return on_bus([sys.executable, "-m", "acldt_opt.cli", "sil", *_argv_again(args, cfg.channel, host)],
                          cfg.channel, timeout=args.timeout,
                          realtime=args.mode == "realtime" and HostScheduling(fifo=args.rt_scheduling == "fifo"))
    except VcanError as exc:
        print(f"acldt sil: error: {exc}", file=sys.stderr)
        return 1


def plant_main(argv: list[str]) -> int:
    """``acldt plant``: the plant process alone with ``argv`` (``python -m plant_sim``); its exit code."""
    from plant_sim.node import main

    return main(argv, prog="acldt plant")


def fsw_main(argv: list[str]) -> int:
    """``acldt fsw``: the flight-software process alone with ``argv`` (``python -m flight_sw``); its exit
    code."""
    from flight_sw.node import main

    return main(argv, prog="acldt fsw")


def _positive_int(text: str) -> int:
    n = int(text)
    if not 1 <= n <= 1000:
        raise argparse.ArgumentTypeError(f"must be 1..1000, not {n}")
    return n


def _percent(text: str) -> float:
    x = float(text)
    if not 0 <= x <= 100:
        raise argparse.ArgumentTypeError(f"must be 0..100, not {text}")
    return x


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sil`` subcommand to ``sub``."""
    s = sub.add_parser("sil", help="one transient through the CAN bus (plant + flight software processes on vcan)",
                       epilog=STATE_HELP)
    common.add_case(s)
    common.add_design(s)
    s.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    s.add_argument("--candump", metavar="FILE.log", help="capture the bus with candump -L into FILE.log")
    common.add_recording(s, "every frame on the bus, decoded with the DBC, beside the in-process run of the design",
                         bus=True)
    common.add_json(s)
    common.add_noise(s)
    common.add_vehicle(s)
    common.add_condition(s)
    common.add_backend(s, FSW_BACKEND)
    s.add_argument("--repeat", type=_positive_int, default=1, metavar="N",
                   help="N back-to-back 5 s transients with the same processes and table, reported as one "
                        "(cycles and overruns summed, timing over all; e.g. --mode realtime --repeat 6: 30 s)")
    s.add_argument("--fsw-numpy-law", action="store_true",
                   help="the FSW process steps the backend's numpy reference instead of its compiled step "
                   "(the same numbers, slower; for timing comparisons)")
    s.add_argument("--debug-delay-cycle", type=int, metavar="K",
                   help="debug: the FSW process makes cycle K of each run take --debug-delay-ms longer")
    s.add_argument("--debug-delay-ms", type=float, default=15.0, metavar="MS", help="debug: the delay (default 15)")
    s.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    s.add_argument("--watch-bus", action="store_true",
                   help="the tuner receives every frame during a run (counts and E2E statistics of the whole bus; "
                   "costs the one-CPU guest ~17 wake-ups a cycle). Default: only what it consumes (docs/bus.md)")
    s.add_argument("--no-compare", action="store_true", help="lockstep: skip the in-process wire evaluation")
    s.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="plant: seconds to wait for a cycle's ACT_CMD before the run is invalid (default 5)")
    s.add_argument("--progress-timeout", type=float, default=20.0, metavar="S",
                   help="tuner: seconds without TRUTH before the run is invalid (default 20)")
    s.add_argument("--max-late", type=_percent, default=100 * MAX_LATE_FRACTION, metavar="PCT",
                   help="real time: a run with more than PCT %% of its commands late is invalid, its reason "
                        f"saying the load it saw (default {100 * MAX_LATE_FRACTION:g}; docs/timing.md)")
    s.add_argument("--tuner-nice", type=int, choices=range(20), default=None, metavar="N",
                   help="the tuner's (and recorder's) niceness once the nodes run, 0..19 (default: 19 in real "
                        "time, 0 in lockstep; docs/timing.md)")
    s.add_argument("--rt-scheduling", choices=("fifo", "normal"), default="fifo",
                   help="real time: the nodes run under SCHED_FIFO, the plant above the flight software, and a "
                        "guest booted for the run under SCHED_FIFO on the host pinned to one CPU (fifo, the "
                        "default), or all under the normal policy (docs/timing.md TIME-10, TIME-11)")
    s.add_argument("--start-timeout", type=float, default=180.0, metavar="S",
                   help="seconds to wait for both processes' first heartbeat (default 180: their imports take "
                        "over a minute in a guest on a loaded host; a node that exits ends the wait at once)")
    s.add_argument("--timeout", type=float, default=900.0, metavar="S",
                   help="whole command, guest boot included (default 900)")
    s.add_argument("--key-file", type=Path, default=None, metavar="FILE",
                   help="the bench's secret commit key (default: $ACLDT_BENCH_KEY, else bench.key in "
                   "$ACLDT_STATE_DIR or the checkout's .acldt/; `acldt key path` prints it; "
                   "`acldt key init` makes one)")
    s.add_argument("--state-file", type=Path, default=None, metavar="FILE",
                   help="the flight software's persisted freshness/version counters (default: "
                   "$ACLDT_FSW_STATE, else fsw_counters.json in $ACLDT_STATE_DIR or the checkout's .acldt/)")
    bus_config.add_bus_arguments(s)
    s.set_defaults(func=cmd_sil)
