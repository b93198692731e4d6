"""``acldt record``: attach the bus → Rerun recorder to a bus and record what passes.

Like ``acldt sil`` it re-executes itself where the bus is (natively where the kernel has vcan,
otherwise in a User-Mode Linux guest — then only what runs in that guest is on its bus). It stops
after ``--duration`` seconds, at the first ``SIM_RESULT`` with ``--until-result``, or on Ctrl-C.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from bus_defs import config as bus_config

from ..bench.launcher import already_on_bus, on_bus
from ..errors import UsageError
from . import common
from .sil import check_live_viewer, recording_argv


def _record_here(args: argparse.Namespace) -> int:
    import can

    from bus_defs.recorder import RecorderError, RerunRecorder, close_stream, open_stream

    from ..record.blueprint import bus_blueprint

    try:
        rec = open_stream("record", rrd=args.rrd, spawn=args.spawn, connect=args.connect, blueprint=bus_blueprint())
    except RecorderError as exc:
        print(f"acldt record: error: {exc}", file=sys.stderr)
        return 1
    recorder = RerunRecorder(rec)
    bus = bus_config.open_bus(bus_config.BusConfig.from_args(args))
    bus_config.enlarge_receive_buffer(bus)
    notifier = can.Notifier(bus, [recorder], timeout=0.1)
    end = time.monotonic() + args.duration if args.duration else None
    print("acldt record: recording" + (f" for {args.duration:g} s" if end else "")
          + (" until SIM_RESULT" if args.until_result else "") + " (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        while (end is None or time.monotonic() < end) and not (args.until_result and recorder.counts.get("SIM_RESULT")):
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        notifier.stop()
        bus.shutdown()
        recorder.stop()
        close_stream(rec)
    print(f"acldt record: {recorder.frames} frames, {recorder.events} events"
          + (f" -> {args.rrd}" if args.rrd else ""), file=sys.stderr)
    return 0


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_record(args: argparse.Namespace) -> int:
    cfg = bus_config.BusConfig.from_args(args)
    if not (args.rrd or args.spawn or args.connect):
        raise UsageError("give --rrd FILE, --spawn or --connect URL")
    if args.duration is None and not args.until_result:
        raise UsageError("give --duration S or --until-result (or both)")
    common.recording_target(args)
    signal.signal(signal.SIGTERM, _terminate)
    if cfg.interface != "socketcan" or already_on_bus(cfg.channel):
        return _record_here(args)
    check_live_viewer(args, cfg.channel)
    argv = ["--can-channel", cfg.channel, *recording_argv(args)]
    argv += ["--duration", repr(args.duration)] if args.duration is not None else []
    argv += ["--until-result"] if args.until_result else []
    return on_bus([sys.executable, "-m", "acldt_opt.cli", "record", *argv], cfg.channel, timeout=args.timeout)


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("record", help="attach the bus → Rerun recorder to a bus (every frame, decoded with the DBC)")
    common.add_recording(r, "every frame on the bus")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    r.add_argument("--until-result", action="store_true", help="stop at the first SIM_RESULT frame")
    r.add_argument("--timeout", type=float, default=900.0, metavar="S",
                   help="whole command, guest boot included (default 900)")
    bus_config.add_bus_arguments(r)
    r.set_defaults(func=cmd_record)


__all__ = ["cmd_record", "register"]
