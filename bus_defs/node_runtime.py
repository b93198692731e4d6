"""What every bus process shares: arguments, logging, signals, the serve loop, sending, heartbeats.

The plant (:mod:`plant_sim.node`) and the flight software (:mod:`flight_sw.node`) are thin
adaptors between the bus and their pure modules; this module is the runtime around them, once.
It knows no physics and no control law. The transport is python-can's :class:`can.BusABC`
(SocketCAN in the processes, ``virtual`` in unit tests).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Protocol

import can

from . import config as bus_config
from . import dbc, secoc
from .cycle_auth import CycleSigner, authenticator_of
from .rawcan import CAN_EFF_FLAG, CAN_RTR_FLAG, FrameIO, exact_filters  # noqa: F401 (flags re-exported)

__all__ = ["FSW_RT_PRIORITY", "MAX_WAIT_S", "PLANT_RT_PRIORITY", "FrameIO", "FrameSender", "Heartbeat", "Node",
           "RealtimeScheduling", "Stopped", "add_node_arguments", "quiet_collector", "receive_filters", "run_process",
           "serve", "stop_event", "wait_frames"]

#: The serve loop never blocks longer than this in one ``recv`` (so a stop is seen promptly).
MAX_WAIT_S = 0.05
#: SCHED_FIFO priorities of a real-time run (:class:`RealtimeScheduling`): the plant owns time, so it
#: runs first when both are ready; both above every normal process (the tuner, the recorder).
PLANT_RT_PRIORITY = 60
FSW_RT_PRIORITY = 50


class Node(Protocol):
    """A bus process's node: ``run(stop)`` serves the bus until ``stop`` is set."""

    def run(self, stop: threading.Event) -> None: ...


def add_node_arguments(parser: argparse.ArgumentParser, verbose_help: str, rt_priority: int = 0) -> None:
    """The bus arguments (``--can-interface``, ``--can-channel``, …), ``--rt-priority`` (default
    ``rt_priority``) and ``-v/--verbose``."""
    bus_config.add_bus_arguments(parser)
    parser.add_argument("--rt-priority", type=int, default=rt_priority, choices=range(0, 100), metavar="P",
                        help=f"SCHED_FIFO priority 1..99 during a real-time run, 0: none (default {rt_priority}; "
                             "docs/timing.md)")
    parser.add_argument("-v", "--verbose", action="store_true", help=verbose_help)


class RealtimeScheduling:
    """A real-time run under ``SCHED_FIFO`` at ``priority``, every other moment under the policy
    the process started with (docs/timing.md TIME-10).

    In the one-CPU guest the two nodes share the CPU with the tuner, the recorder and the kernel's
    own work; under the default policy a node woken at its deadline may wait for the scheduler's
    wake-up granularity behind a busy process. Under ``SCHED_FIFO`` a woken node runs at once, the
    plant (higher priority) before the flight software, and neither is ever preempted by a normal
    process. Only real-time runs change policy: lockstep needs no deadline, and a node spinning under
    ``SCHED_FIFO`` would starve the rest (the kernel's real-time throttling still leaves 5 %).

    Without the privilege (``EPERM``: not root, no ``CAP_SYS_NICE``, or an ``RLIMIT_RTPRIO`` too low)
    the run goes on under the normal policy and :attr:`refused` says so (logged once).
    """

    def __init__(self, priority: int, logger: logging.Logger) -> None:
        if not 0 <= priority <= 99:
            raise ValueError(f"real-time priority must be 0..99, got {priority}")
        self.priority = priority
        self.log = logger
        self.active = False
        self.refused = False
        self._normal = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) \
            if hasattr(os, "sched_getscheduler") else None

    def set(self, realtime: bool) -> None:
        """Enter (``realtime``) or leave the real-time policy; no system call when nothing changes."""
        want = realtime and self.priority > 0 and self._normal is not None and not self.refused
        if want == self.active:
            return
        try:
            if want:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
            else:
                os.sched_setscheduler(0, self._normal[0], os.sched_param(self._normal[1]))
            self.active = want
        except OSError as exc:
            self.refused = True
            self.log.warning("SCHED_FIFO %d refused (%s): the real-time run goes on under the normal policy",
                             self.priority, exc)


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(name)s: %(message)s", stream=sys.stderr)


def stop_event() -> threading.Event:
    """An event set by SIGTERM, SIGINT or SIGHUP (the serve loop's stop)."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def receive_filters(node: str | None) -> list[dict]:
    """python-can ``can_filters`` that let through only the DBC's data frames ``node`` receives
    (every DBC frame for ``None``): one exact 11-bit match per identifier, with the 29-bit and the
    remote flag in the mask, so that unknown identifiers, 29-bit and remote frames are dropped by
    the kernel (SocketCAN ``CAN_RAW_FILTER``) and never reach user space. CAN FD frames never reach
    a classic socket either (no ``CAN_RAW_FD_FRAMES``)."""
    names = [n for n in dbc.frame_names()
             if node is None or node in dbc.message(n).receivers]
    # "extended": False puts CAN_EFF_FLAG into the mask (python-can's pack_filters) and tells the
    # software filter of interfaces without a kernel (``virtual``) the same
    return exact_filters(dbc.frame_id(n) for n in names)


def run_process(prog: str, args: argparse.Namespace, build: Callable[[], Callable[[can.BusABC], Node]],
                errors: tuple[type[Exception], ...] = (), *, node: str | None = None) -> int:
    """The body of a bus process's ``main``: exit 0 after a clean stop, 2 on bad input.

    :param build: checks the configuration (raising ``ValueError`` or one of ``errors`` on bad
        input) and returns the node's constructor, called with the opened bus.
    :param node: the DBC node: the bus gets its :func:`receive_filters` (in the kernel on SocketCAN).
    """
    setup_logging(args.verbose)
    try:
        make_node = build()
        bus = bus_config.open_bus(bus_config.BusConfig.from_args(args))
        bus_config.enlarge_receive_buffer(bus)
        if node is not None:
            bus.set_filters(receive_filters(node))
    except (ValueError, can.CanError, *errors) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    stop = stop_event()
    node_obj = make_node(bus)
    quiet_collector()
    try:
        node_obj.run(stop)
    finally:
        bus.shutdown()
    report_counters(prog, node_obj)
    return 0


def quiet_collector() -> None:
    """Move every object alive now (modules, the DBC, numba and numpy) out of the garbage
    collector's reach (``gc.freeze``): a full collection then scans only what the loop allocates,
    instead of pausing a cycle for tens of milliseconds over the whole heap (docs/timing.md)."""
    gc.collect()
    gc.freeze()


def report_counters(prog: str, node_obj: object) -> None:
    """One line on stderr after a clean stop: the node's exact receive counters (the FAULTS frames
    saturate at 255; a long campaign reads its figures here)."""
    faults = getattr(node_obj, "faults", None)
    if faults is None:
        rx = getattr(node_obj, "rx", None)
        faults = getattr(rx, "faults", None)
    if faults is not None and dataclasses.is_dataclass(faults):
        seen = getattr(getattr(node_obj, "rx", None), "seen", None)
        print(f"{prog}: receive counters {json.dumps({**dataclasses.asdict(faults), 'seen': seen})}",
              file=sys.stderr, flush=True)


def serve(bus: can.BusABC | FrameIO, stop: threading.Event, *, handle: Callable[[can.Message], None],
          poll: Callable[[float], None], next_due: Callable[[], float],
          clock: Callable[[], float] = time.monotonic) -> None:
    """Receive until the next timed event (``next_due()``, at most :data:`MAX_WAIT_S`), hand each
    frame to ``handle``, then ``poll(now)`` the timed work; until ``stop`` is set.

    One clock read per frame or timeout (a system call in the guest): ``now`` is read after
    ``handle`` and serves both ``poll`` and the next wait. Frames come through the fast path
    (:class:`bus_defs.rawcan.FrameIO`; pass one to share it with the node's own waits)."""
    io = bus if isinstance(bus, FrameIO) else FrameIO(bus)
    now = clock()
    while not stop.is_set():
        msg = io.recv(min(max(next_due() - now, 0.0), MAX_WAIT_S))
        if msg is not None:
            handle(msg)
        now = clock()
        poll(now)


class Stopped(Exception):
    """A node's run was stopped: its stop event set during :func:`wait_frames` (or, raised by the
    node itself, a STOP/RESET arrived)."""


def wait_frames(io: FrameIO, deadline: float, *, handle: Callable[[can.Message], None], clock: Callable[[], float],
                done: Callable[[], bool] | None = None, stop: threading.Event | None = None,
                idle: Callable[[float], None] | None = None, now: float | None = None) -> bool:
    """Handle frames until ``deadline`` (False); True as soon as ``done()`` holds after a frame.

    ``stop`` set: :class:`Stopped`. ``idle(now)`` runs before each wait (e.g. a heartbeat that fell
    due during a stall). ``now``: the clock, if just read (one read per frame: a system call in the
    guest; the answer is not followed by one)."""
    now = clock() if now is None else now
    while True:
        if now >= deadline:
            return False
        if stop is not None and stop.is_set():
            raise Stopped
        if idle is not None:
            idle(now)
        msg = io.recv(min(deadline - now, MAX_WAIT_S))
        if msg is not None:
            handle(msg)
            if done is not None and done():
                return True
        now = clock()


class FrameSender:
    """Encode (saturating to the DBC ranges, with E2E counter and CRC) and send frames by name,
    through the fast path (:class:`bus_defs.rawcan.FrameIO`: one ``send`` per frame on SocketCAN).

    A value that cannot be encoded (e.g. NaN of a diverging run) skips the frame; a failed send is
    logged; neither stops the node.
    """

    def __init__(self, bus: can.BusABC, who: str, logger: logging.Logger, io: FrameIO | None = None) -> None:
        self.bus = bus
        self.io = io if io is not None else FrameIO(bus)
        self.who = who
        self.log = logger
        self.encoder = dbc.Encoder()
        self._ids: dict[str, int] = {}

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """The frames sent inside go out together at the end (one ``sendmmsg``: see
        :meth:`bus_defs.rawcan.FrameIO.batch`); a failed send is logged, as for one frame."""
        try:
            with self.io.batch():
                yield
        except can.CanError as exc:
            self.log.warning("%s: send failed: %s", self.who, exc)

    def send(self, name: str, values: dict) -> bytes | None:
        """Send frame ``name``; its payload, or ``None`` when it could not be encoded or sent
        (inside :meth:`batch`: when it could not be encoded)."""
        try:
            payload = self.encoder.encode(name, values, saturate=True)
            self.io.send(self._ids[name] if name in self._ids else self._ids.setdefault(name, dbc.frame_id(name)),
                         payload)
            return payload
        except dbc.EncodeError as exc:
            self.log.warning("%s: %s not sent: %s", self.who, name, exc)
        except can.CanError as exc:
            self.log.warning("%s: send %s failed: %s", self.who, name, exc)
        return None


    def send_group(self, signer: CycleSigner, run_freshness: int, cycle: int,
                   frames: Iterable[tuple[str, dict]], flags: int = 0) -> list[bytes] | None:
        """Send ``frames`` (the ones ``signer``'s authenticator covers, of cycle ``cycle``), then that
        authenticator (docs/security.md); their payloads, or None when one could not be sent (then no
        authenticator goes out: the receiver uses nothing of the cycle)."""
        payloads = [self.send(name, values) for name, values in frames]
        if any(p is None for p in payloads):
            return None
        sent = [p for p in payloads if p is not None]
        mac = signer.mac(run_freshness, cycle, sent, flags)
        fields = {signer.cycle_signal: cycle & 0xFFFF, "AUTH_MAC": mac}
        if signer.optional:
            fields["MEAS"] = flags & 1
        return sent if self.send(signer.auth_frame, fields) is not None else None

    def send_report(self, key: bytes, auth_frame: str, run_freshness: int, frames: Iterable[tuple[str, dict]]) -> None:
        """Send a run's report ``frames`` then their 64-bit authenticator ``auth_frame``, bound to the
        run by its START's freshness (:func:`bus_defs.secoc.report_mac`)."""
        payloads = [self.send(name, values) for name, values in frames]
        if all(p is not None for p in payloads):
            mac = secoc.report_mac(key, auth_frame, run_freshness, payloads)  # type: ignore[arg-type]
            self.send(auth_frame, {"AUTH_MAC": mac})

    def send_answer(self, name: str, values: dict, mac_of: Callable[[bytes], int]) -> bytes | None:
        """Send the answer ``name`` (PARAM_ACK, MEAS_ACK, MEAS_PLANT_ACK), then its 64-bit authenticator
        (the DBC's, e.g. PARAM_ACK_AUTH) with ``mac_of(the answer's payload)``: the tuner trusts an
        answer only with it (docs/security.md). The answer's payload, or None when it was not sent."""
        auth = authenticator_of(name)
        if auth is None:
            raise ValueError(f"{name} has no authenticator in the DBC (attribute Authenticates)")
        payload = self.send(name, values)
        if payload is not None:
            self.send(auth, {"AUTH_MAC": mac_of(payload)})
        return payload


class Heartbeat:
    """When STATUS/FAULTS are next due: every ``period_s`` when idle; while running the heartbeat is
    cycle-driven and the wall clock only fills a stall (``stall_factor`` periods)."""

    def __init__(self, period_s: float = 0.1, stall_factor: float = 3.0) -> None:
        self.period_s = period_s
        self.stall_factor = stall_factor
        self.due = 0.0

    def sent(self, now: float, *, running: bool) -> None:
        self.due = now + (self.stall_factor * self.period_s if running else self.period_s)

    def is_due(self, now: float) -> bool:
        return now >= self.due
