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


def _idle_priority() -> str:
    """Lower this process (and the threads it starts) to the idle class (``SCHED_IDLE``, else nice
    19): a recorder beside a real-time run must never take the CPU the nodes need."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        os.nice(19)
        return "nice 19"


def _record_here(args: argparse.Namespace) -> int:
    import can

    from ..errors import BenchError
    from ..record.bus import BusRecording

    priority = _idle_priority() if args.after_run else None
    try:
        rec = BusRecording("record", rrd=args.rrd, spawn=args.spawn, connect=args.connect, after_run=args.after_run)
    except BenchError as exc:
        print(f"acldt record: error: {exc}", file=sys.stderr)
        return 1
    bus = bus_config.open_bus(bus_config.BusConfig.from_args(args))
    bus_config.enlarge_receive_buffer(bus)
    done = _Until(args.until_result)
    notifier = can.Notifier(bus, [rec.listener, done], timeout=0.1)
    end = time.monotonic() + args.duration if args.duration else None
    print("acldt record: recording" + (f" for {args.duration:g} s" if end else "")
          + (" until SIM_RESULT" if args.until_result else "")
          + (f", keeping the frames to decode them at the end ({priority})" if priority else "")
          + " (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        while (end is None or time.monotonic() < end) and not done.seen:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        notifier.stop()
        bus.shutdown()
        summary = rec.finish()
    print(f"acldt record: {summary['frames']} frames, {summary['events']} events"
          + (f" -> {args.rrd}" if args.rrd else ""), file=sys.stderr)
    return 0


class _Until:
    """A listener that notes the first SIM_RESULT frame with a good E2E CRC (``--until-result``)."""

    def __init__(self, active: bool) -> None:
        from bus_defs import dbc
        from bus_defs.database import frame_info

        self.active = active
        self.result_id = dbc.frame_id("SIM_RESULT")
        self.data_id = frame_info("SIM_RESULT").data_id
        self.seen = False

    def __call__(self, msg) -> None:  # python-can accepts a callable as a listener
        from bus_defs import e2e

        if (self.active and msg.arbitration_id == self.result_id and not msg.is_extended_id and len(msg.data) == 8
                and e2e.verify_crc(bytes(msg.data), self.data_id)):
            self.seen = True


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_record(args: argparse.Namespace) -> int:
    """``acldt record``: record a bus into Rerun until ``--duration`` or SIM_RESULT (on the bus, a guest
    booted where the kernel has no vcan). Exit 0, 1 if the recording could not start, 2 for bad input."""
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
    argv += ["--after-run"] if args.after_run else []
    return on_bus([sys.executable, "-m", "acldt_opt.cli", "record", *argv], cfg.channel, timeout=args.timeout)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``record`` subcommand to ``sub``."""
    r = sub.add_parser("record", help="attach the bus → Rerun recorder to a bus (every frame, decoded with the DBC)")
    common.add_recording(r, "every frame on the bus")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    r.add_argument("--until-result", action="store_true", help="stop at the first SIM_RESULT frame")
    r.add_argument("--after-run", action="store_true",
                   help="keep the frames undecoded while recording, at idle priority, and decode and write "
                        "them when it stops (beside a real-time run: docs/rerun.md)")
    r.add_argument("--timeout", type=float, default=900.0, metavar="S",
                   help="whole command, guest boot included (default 900)")
    bus_config.add_bus_arguments(r)
    r.set_defaults(func=cmd_record)


__all__ = ["cmd_record", "register"]
