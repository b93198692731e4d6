"""Starting and stopping the bench's processes, and running a command where the bus is.

:func:`processes` starts the nodes (and ``candump``) each in its own process group and stops them
all, whatever happens; :func:`on_bus` re-executes a command on the bus (natively where the kernel has
vcan, otherwise inside one User-Mode Linux guest) unless it is already running there.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Final

from ..bus_host.host_watch import HostScheduling
from ..errors import BenchError

ON_BUS_MARKER: Final = "ACLDT_SIL_ON_BUS"


def already_on_bus(channel: str) -> bool:
    """True inside a command that :func:`on_bus` started for ``channel``."""
    return os.environ.get(ON_BUS_MARKER) == channel


def on_bus(argv: Sequence[str], channel: str, timeout: float | None, *,
           realtime: bool | HostScheduling = False) -> int:
    """Run ``argv`` where ``channel`` exists (host vcan, or one UML guest); its exit status.
    ``realtime``: a guest runs under SCHED_FIFO on the host (or the scheduling given), its stalls
    recorded (docs/timing.md TIME-11)."""
    from acldt_opt.bus_host.vcan import run_on_vcan

    env = dict(os.environ, **{ON_BUS_MARKER: channel})
    return run_on_vcan(list(argv), channel=channel, env=env, timeout=timeout, realtime=realtime)


def die_with_parent() -> None:  # pragma: no cover - runs in the child
    """In a child: get SIGTERM when the driver dies, whatever kills it (no orphans)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


#: how a bench names its node processes to a person
NODE_NAMES: Final = {"plant": "the plant", "fsw": "the flight software"}


def node_exited(procs: dict[str, subprocess.Popen]) -> Callable[[], str | None]:
    """A check for :meth:`~acldt_opt.bench.tuner.TunerClient.wait_nodes`: which node process of
    ``procs`` has exited, and how (``None`` while both run)."""
    def check() -> str | None:
        for name, proc in procs.items():
            if name in NODE_NAMES and proc.poll() is not None:
                return f"{NODE_NAMES[name]} exited with status {proc.returncode}"
        return None
    return check


@contextlib.contextmanager
def processes(commands: list[tuple[str, list[str], Any]]) -> Iterator[dict[str, subprocess.Popen]]:
    """Start each (name, argv, stdout) in its own process group; stop them all on exit."""
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name, argv, stdout in commands:
            procs[name] = subprocess.Popen(argv, stdout=stdout, start_new_session=True,
                                           preexec_fn=die_with_parent)
            if name in ("candump", "tap"):  # it must hear the run's first frame
                _wait_for_socket(procs[name], name)
        yield procs
    finally:
        for proc in procs.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        for proc in procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def settle_capture(path: Path, quiet_s: float = 0.5, timeout: float = 10.0) -> None:
    """Let candump write out what is still queued on its socket (under load it lags the bus):
    wait until the capture file has stopped growing for ``quiet_s``, at most ``timeout``."""
    end = time.monotonic() + timeout
    size, since = -1, time.monotonic()
    while time.monotonic() < end:
        now_size = path.stat().st_size if path.exists() else 0
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.05)


def _wait_for_socket(proc: subprocess.Popen, name: str = "candump", timeout: float = 10.0) -> None:
    """Wait until ``proc`` (``name``: candump, the tap) holds a socket, so that it sees the first frame of
    the run."""
    deadline = time.monotonic() + timeout
    fd_dir = Path(f"/proc/{proc.pid}/fd")
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError):
            if any(os.readlink(fd).startswith("socket:") for fd in fd_dir.iterdir()):
                time.sleep(0.05)  # socket → bind
                return
        time.sleep(0.01)
    if proc.poll() is not None:
        raise BenchError(f"{name} exited at once (status {proc.returncode})")
