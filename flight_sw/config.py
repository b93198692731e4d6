"""Settings of the flight-software process and its command line (``python -m flight_sw``)."""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus_defs import node_runtime
from bus_defs.keyring import KeyRing, as_ring, resolve_ring

from .backends import backend_names, check_backend
from .freshness import default_state_path
from .rate_group import RateGroupConfig

__all__ = ["FSW_BACKEND", "FswConfig", "config_from_args", "parser"]

#: the law the flight-software process runs unless told otherwise: the fixed-point one it would fly
FSW_BACKEND = "fixed"


@dataclass(frozen=True)
class FswConfig:
    """Rate-group and protocol settings (seconds).

    :ivar period_s, lockstep_watchdog_s, realtime_watchdog_factor, hold_cycles: those of
        :class:`flight_sw.rate_group.RateGroupConfig` (the launcher passes the vehicle's T).
    :ivar heartbeat_s: STATUS/FAULTS period when not running.
    :ivar key: the bench key (:mod:`flight_sw.upload`; required), or the key ring over the key file
        (:class:`bus_defs.keyring.KeyRing`: ``acldt key rotate`` is then taken at a RESET); held as a key
        ring (bytes: a ring of that one key). Not in the ``repr``.
    :ivar backend: the control law's numeric backend (:mod:`flight_sw.backends`), ``fixed`` by default.
    :ivar state_file: where the freshness value and table version persist (:mod:`flight_sw.freshness`;
        ``None``: in memory only, for tests).
    :ivar numpy_law: run the backend's readable numpy module instead of its compiled step
        (:data:`flight_sw.backends.COMPILED`; the same numbers bit for bit, slower: for comparisons).
    :ivar debug_delay_cycle, debug_delay_ms: debug only, from the command line (never from the bus):
        cycle k's step takes ``debug_delay_ms`` longer (a busy wait), to test overrun detection.
    :ivar debug_delay_every: debug: every cycle from ``debug_delay_cycle`` on is delayed (a latency
        the loop measurement must see, docs/measure.md).
    :ivar rt_priority: SCHED_FIFO priority during a real-time run, 0: none (the process default is
        :data:`bus_defs.node_runtime.FSW_RT_PRIORITY`; docs/timing.md TIME-10).
    """

    period_s: float = 0.01
    lockstep_watchdog_s: float = 2.0
    realtime_watchdog_factor: float = 1.5
    hold_cycles: int = 5
    heartbeat_s: float = 0.1
    key: bytes | KeyRing = field(default=b"", repr=False)  # a KeyRing after __post_init__
    backend: str = FSW_BACKEND
    state_file: Path | None = None
    numpy_law: bool = False
    debug_delay_cycle: int | None = None
    debug_delay_ms: float = 15.0
    debug_delay_every: bool = False
    rt_priority: int = 0

    def __post_init__(self) -> None:
        check_backend(self.backend)
        if not self.key:
            raise ValueError("the flight software needs a commit key (FswConfig.key)")
        object.__setattr__(self, "key", as_ring(self.key))  # every holder reads its current key at each use
        if self.debug_delay_cycle is not None and self.debug_delay_cycle < 0:
            raise ValueError(f"--debug-delay-cycle must be a cycle number >= 0, not {self.debug_delay_cycle}")
        if not 0.0 <= self.debug_delay_ms <= 1000.0:
            raise ValueError(f"--debug-delay-ms must be within 0..1000 ms, not {self.debug_delay_ms:g}")
        if not 0 <= self.rt_priority <= 99:
            raise ValueError(f"--rt-priority must be within 0..99, not {self.rt_priority}")
        self.rate_group()  # checks the period and the hold cycles

    def debug_delayed(self, k: int) -> bool:
        """Whether cycle ``k``'s step gets the debug delay."""
        first = self.debug_delay_cycle
        return first is not None and (k == first or (self.debug_delay_every and k >= first))

    def debug_delay(self, k: int) -> None:
        """Debug: spend ``debug_delay_ms`` of wall time on the CPU in cycle ``k`` if it is delayed
        (:meth:`debug_delayed`), as a long law step would (not a sleep)."""
        if self.debug_delayed(k):
            end = time.perf_counter() + self.debug_delay_ms / 1000.0
            while time.perf_counter() < end:
                pass

    def rate_group(self) -> RateGroupConfig:
        """The rate group's part of the settings."""
        return RateGroupConfig(self.period_s, self.lockstep_watchdog_s, self.realtime_watchdog_factor,
                               self.hold_cycles)


def parser(prog: str = "python -m flight_sw") -> argparse.ArgumentParser:
    """The process's command line: the bus arguments, ``-v`` and the rate-group settings."""
    p = argparse.ArgumentParser(prog=prog, description="The flight-software process on the CAN bus "
                                "(10 ms rate group, parameter upload, STATUS/FAULTS).")
    node_runtime.add_node_arguments(p, "log mode changes", rt_priority=node_runtime.FSW_RT_PRIORITY)
    p.add_argument("--period", type=float, default=0.01, metavar="S", help="autopilot cycle T (default 0.01)")
    p.add_argument("--lockstep-watchdog", type=float, default=2.0, metavar="S",
                   help="lockstep: seconds without a sensor set that count as one missed cycle (default 2)")
    p.add_argument("--hold-cycles", type=int, default=5, metavar="N",
                   help="missed cycles with the last command held before FAULT (default 5)")
    p.add_argument("--backend", choices=backend_names(), default=FSW_BACKEND,
                   help=f"numeric backend of the control law (default {FSW_BACKEND})")
    p.add_argument("--numpy-law", action="store_true",
                   help="step the backend's numpy reference instead of its compiled step (the same numbers, "
                   "slower; for timing comparisons)")
    p.add_argument("--debug-delay-cycle", type=int, metavar="K",
                   help="debug: make cycle K's law step take --debug-delay-ms longer (busy wait; default off)")
    p.add_argument("--debug-delay-ms", type=float, default=15.0, metavar="MS",
                   help="debug: the injected delay (default 15 ms)")
    p.add_argument("--debug-delay-every", action="store_true",
                   help="debug: delay every cycle from --debug-delay-cycle on, not only that one")
    add_security_arguments(p)
    return p


def add_security_arguments(p: argparse.ArgumentParser) -> None:
    """``--key-file``, ``--insecure-bench-key`` and ``--state-file`` (docs/security.md)."""
    g = p.add_argument_group("security (docs/security.md)")
    g.add_argument("--key-file", type=Path, default=None, metavar="FILE",
                   help="the bench's secret commit key (default: $ACLDT_BENCH_KEY, else bench.key in "
                   "$ACLDT_STATE_DIR or the checkout's .acldt/; `acldt key path` prints it; "
                   "make one with `acldt key init`; `acldt key rotate` is taken at the next RESET)")
    g.add_argument("--insecure-bench-key", action="store_true",
                   help="accept commits signed with the PUBLISHED default key (tests only: anyone on the bus can "
                   "then upload a table)")
    g.add_argument("--state-file", type=Path, default=None, metavar="FILE",
                   help="persisted freshness value and table version (default: $ACLDT_FSW_STATE, else "
                   "fsw_counters.json in $ACLDT_STATE_DIR or the checkout's .acldt/)")


def config_from_args(args: argparse.Namespace) -> FswConfig:
    """The settings of parsed arguments (``ValueError`` on bad ones, also a missing or public key)."""
    key = resolve_ring(args.key_file, insecure=args.insecure_bench_key)
    return FswConfig(period_s=args.period, lockstep_watchdog_s=args.lockstep_watchdog,
                     hold_cycles=args.hold_cycles, key=key, backend=args.backend,
                     state_file=args.state_file if args.state_file is not None else default_state_path(),
                     numpy_law=args.numpy_law, debug_delay_cycle=args.debug_delay_cycle,
                     debug_delay_ms=args.debug_delay_ms, debug_delay_every=args.debug_delay_every,
                     rt_priority=args.rt_priority)
