"""``acldt record``: attach the bus → Rerun recorder to a bus and record what passes.

Like ``acldt sil`` it re-executes itself where the bus is (natively where the kernel has vcan,
otherwise in a User-Mode Linux guest — then only what runs in that guest is on its bus). It stops
after ``--duration`` seconds, at the first ``SIM_RESULT`` with ``--until-result``, or on Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import time

from bus_defs import config as bus_config
from bus_defs.tap import count_frames, idle_priority, tap

from ..bench import observers
from ..bench.launcher import already_on_bus, on_bus
from ..bus_host.observe import tx_packets
from ..errors import UsageError
from . import common


def _record_here(args: argparse.Namespace) -> int:
    import can

    from ..errors import BenchError
    from ..record.bus import BusRecording

    if args.forward_frames:
        return _forward_here(args)
    priority = idle_priority() if args.after_run else None
    try:
        rec = BusRecording("record", rrd=args.rrd, spawn=args.spawn, connect=args.connect,
                           serve=common.serve_of(args), after_run=args.after_run)
    except BenchError as exc:
        print(f"acldt record: error: {exc}", file=sys.stderr)
        return 1
    cfg = bus_config.BusConfig.from_args(args)
    bus = bus_config.open_bus(cfg)
    bus_config.enlarge_receive_buffer(bus)
    done = _Until(args.until_result)
    seen = observers.FrameCounter()
    before = tx_packets(cfg.channel)
    notifier = can.Notifier(bus, [rec.listener, done, seen], timeout=0.1)
    end = time.monotonic() + args.duration if args.duration else None
    _say_recording(args, f", keeping the frames to decode them at the end ({priority})" if priority else "")
    try:
        while (end is None or time.monotonic() < end) and not done.seen:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        notifier.stop()
        after = tx_packets(cfg.channel)
        _drain(bus, [rec.listener, done, seen], until=time.time())
        bus.shutdown()
        summary = rec.finish()
    print(f"acldt record: {summary['frames']} frames, {summary['events']} events"
          + (f" -> {args.rrd}" if args.rrd else ""), file=sys.stderr)
    print(f"acldt record: {_seen_line(cfg.channel, seen, before, after, done.cycles)}", file=sys.stderr)
    return 0


def _drain(bus, listeners, until: float) -> None:
    """Hand the listeners what is still queued on the socket once recording stopped: every frame
    received by the time ``until`` (wall clock, the frames' timestamps), waiting up to 0.1 s for one
    (a frame the interface counted may reach the socket a moment later), 2 s at most."""
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and (msg := bus.recv(timeout=0.1)) is not None and msg.timestamp <= until:
        for listener in listeners:
            listener(msg)


def _seen_line(channel: str, seen: observers.FrameCounter, before: int | None, after: int | None,
               cycles: int | None) -> str:
    """Frames seen against the bus's count (tx_packets while recording) and, after a whole run
    (its START and its SIM_RESULT seen), each 10 ms frame against the run's cycles."""
    if before is None or after is None:
        text = f"saw {seen.total} frames (the interface's frame count is not readable here)"
    else:
        carried = after - before
        lost = carried - seen.total
        text = (f"saw {seen.total} of the {carried} frames {channel} carried while recording (tx_packets)"
                + (f": {lost} LOST" if lost > 0 else ": none lost"))
    if cycles is not None:
        text += "; " + observers.describe(observers.completeness(seen.by_id, cycles))
    return text


def _say_recording(args: argparse.Namespace, how: str) -> None:
    print("acldt record: recording" + (f" for {args.duration:g} s" if args.duration else "")
          + (" until SIM_RESULT" if args.until_result else "") + how + " (Ctrl-C stops)", file=sys.stderr, flush=True)


def _forward_here(args: argparse.Namespace) -> int:
    """On the bus for a recording on the host: the tap alone (bus_defs.tap), at idle priority, until
    ``--duration`` or SIM_RESULT (each batch's frames looked at), or SIGTERM / Ctrl-C; then what it saw
    against the bus's count, as a recording here says it."""
    from bus_defs.rawcan import CAN_FRAME, RawFrame

    priority = idle_priority()
    cfg = bus_config.BusConfig.from_args(args)
    done, seen = _Until(args.until_result), observers.FrameCounter()
    end = time.monotonic() + args.duration if args.duration else None
    counts: dict[str, int | None] = {"before": tx_packets(cfg.channel), "after": None}

    def ended(now: bool) -> bool:
        if now and counts["after"] is None:  # the bus's count when the tap decides to stop (it drains after)
            counts["after"] = tx_packets(cfg.channel)
        return now

    def batch(frames: memoryview, n: int) -> bool:
        for can_id, dlc, data in CAN_FRAME.iter_unpack(frames[:n * CAN_FRAME.size]):
            msg = RawFrame(can_id, data[:dlc], 0.0)
            seen(msg)
            done(msg)
        return ended(done.seen)

    _say_recording(args, f", forwarding the frames to the recorder on the host ({priority})")
    try:
        tap(cfg.channel, args.forward_frames, on_batch=batch,
            stop=lambda: ended(end is not None and time.monotonic() >= end))
    except KeyboardInterrupt:
        ended(True)
    print(f"acldt record: forwarded {count_frames(args.forward_frames)} frames to the recorder on the host",
          file=sys.stderr)
    print(f"acldt record: {_seen_line(cfg.channel, seen, counts['before'], counts['after'], done.cycles)}",
          file=sys.stderr)
    return 0


class _Until:
    """A listener that notes the first SIM_RESULT frame with a good E2E CRC (``--until-result``: stop
    there) and, if the run's START was seen before it, the run's CYCLES (what each 10 ms frame is
    compared with, summed over the runs whose START it saw)."""

    def __init__(self, active: bool) -> None:
        from bus_defs import dbc
        from bus_defs.database import frame_info

        self.active = active
        self.result_id = dbc.frame_id("SIM_RESULT")
        self.ctrl_id = dbc.frame_id("SIM_CTRL")
        self.data_id = frame_info("SIM_RESULT").data_id
        self.ctrl_data_id = frame_info("SIM_CTRL").data_id
        self.started = False
        self.seen = False
        self.cycles: int | None = None

    def __call__(self, msg) -> None:  # python-can accepts a callable as a listener
        from bus_defs import dbc, e2e

        if msg.is_extended_id or len(msg.data) != 8 or msg.arbitration_id not in (self.result_id, self.ctrl_id):
            return
        data = bytes(msg.data)
        if msg.arbitration_id == self.ctrl_id:
            if e2e.verify_crc(data, self.ctrl_data_id):
                self.started = dbc.enum_label("SIM_CTRL", "CMD", int(dbc.decode("SIM_CTRL", data)["CMD"])) == "START"
            return
        if self.seen or not e2e.verify_crc(data, self.data_id):
            return
        if self.started:  # a run's result (a STOP after it asks for the same result again: not counted)
            self.cycles = (self.cycles or 0) + int(dbc.decode("SIM_RESULT", data)["CYCLES"])
            self.started = False
        self.seen = self.active


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_record(args: argparse.Namespace) -> int:
    """``acldt record``: record a bus into Rerun until ``--duration`` or SIM_RESULT (on the bus, a guest
    booted where the kernel has no vcan). Exit 0, 1 if the recording could not start, 2 for bad input."""
    cfg = bus_config.BusConfig.from_args(args)
    if not (common.records(args) or args.forward_frames):  # (forwarding: the recording is the host's)
        raise UsageError("give --rrd FILE, --spawn, --connect URL or --serve")
    if args.duration is None and not args.until_result:
        raise UsageError("give --duration S or --until-result (or both)")
    common.recording_target(args)
    signal.signal(signal.SIGTERM, _terminate)
    if cfg.interface != "socketcan" or already_on_bus(cfg.channel):
        return _record_here(args)
    host = common.host_recording(args, "record")  # made here from the forwarded frames (REC-14)
    argv = ["--can-channel", cfg.channel, *common.recording_argv(args, host)]
    argv += ["--duration", repr(args.duration)] if args.duration is not None else []
    argv += ["--until-result"] if args.until_result else []
    argv += ["--after-run"] if args.after_run and host is None else []  # (forwarded: the host decodes as they come)
    with host or contextlib.nullcontext():
        return on_bus([sys.executable, "-m", "acldt_opt.cli", "record", *argv], cfg.channel, timeout=args.timeout)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``record`` subcommand to ``sub``."""
    r = sub.add_parser("record", help="attach the bus → Rerun recorder to a bus (every frame, decoded with the DBC)")
    common.add_recording(r, "every frame on the bus", bus=True)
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
