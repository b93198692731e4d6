"""Jobs on a shared guest, seen from the host: submit, stream, wait, cancel.

A :class:`Job` is a command running on a shared guest's bus. Its stdout and stderr are two files that grow
while it runs (:attr:`Job.stdout_path`, :attr:`Job.stderr_path`); :meth:`Job.stream` copies them to
this process's file descriptors as they grow and returns the exit status. :class:`FolderJob` is the
client end of the agent's protocol (:mod:`acldt_opt.bus_host.uml.agent`): a job folder in the shared guest's state
folder, a lease renewed by a thread of this process, a cancel file, a status file written last, all
on the project's one file transport (:mod:`bus_defs.mailbox`).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import secrets
import select
import shutil
import signal
import termios
import threading
import time
import tty
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from acldt_opt.bus_host.uml.guest import _Signalled, _terminating_signals_raise
from acldt_opt.bus_host.uml.kernel import EXIT_TIMEOUT, VcanError
from bus_defs.mailbox import Flag, read_text, write_atomic

__all__ = ["DEFAULT_LEASE_S", "FolderJob", "Job", "attach", "new_job_id"]

#: A job whose client has not renewed its lease for this long is killed (override:
#: ``BUS_DEFS_BENCH_LEASE_S``). The client renews it every :data:`_LEASE_RENEW_S`.
DEFAULT_LEASE_S = 5.0
_LEASE_RENEW_S = 0.5
_POLL_S = 0.01  # output poll while output flows; backs off to _IDLE_POLL_S while there is none
_IDLE_POLL_S = 0.05
#: After a cancel (Ctrl-C, SIGTERM), how long the client waits for the exit status.
_CANCEL_WAIT_S = 6.0
_PUNCH_AFTER = 4 << 20  # give the relayed part of an output file back to the disk past 4 MiB


def new_job_id() -> str:
    return f"{time.time_ns():x}-{os.getpid()}-{secrets.token_hex(3)}"


def lease_seconds() -> float:
    raw = os.environ.get("BUS_DEFS_BENCH_LEASE_S", "")
    try:
        value = float(raw) if raw else DEFAULT_LEASE_S
    except ValueError:
        raise VcanError(f"BUS_DEFS_BENCH_LEASE_S={raw!r} is not a number of seconds") from None
    if not 1.0 <= value <= 3600:
        raise VcanError(f"BUS_DEFS_BENCH_LEASE_S={raw!r}: use 1 to 3600 seconds")
    return value


def _punch_hole(fd: int, length: int) -> None:
    """Free the first ``length`` bytes of a file on disk (it keeps its size; reads give zeros)."""
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.fallocate(fd, 0x01 | 0x02, ctypes.c_longlong(0), ctypes.c_longlong(length))  # KEEP_SIZE|PUNCH_HOLE


class _Tail:
    """Copies what is appended to a file to a file descriptor."""

    def __init__(self, path: Path, dst: int | None) -> None:
        self.path, self.dst = path, dst
        self.file = None
        self.offset = 0
        self.punched = 0
        self.broken = False  # the reader of dst went away

    def pump(self) -> bool:
        """Copy what is new; True if there was something."""
        if self.file is None:
            try:  # read-write: punching a hole needs it
                self.file = open(self.path, "r+b", buffering=0)  # noqa: SIM115 - closed in close()
            except PermissionError:
                self.file = open(self.path, "rb", buffering=0)  # noqa: SIM115
            except FileNotFoundError:
                return False
        moved = False
        while chunk := self.file.read(1 << 16):
            moved = True
            self.offset += len(chunk)
            if self.dst is not None and not self.broken:
                self.broken = not _write_all(self.dst, chunk)
        if moved and self.offset - self.punched > _PUNCH_AFTER:
            _punch_hole(self.file.fileno(), self.offset & ~0xFFF)
            self.punched = self.offset & ~0xFFF
        return moved

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


def _write_all(fd: int, data: bytes) -> bool:
    """Write all of ``data``; False if the reader went away (a closed pipe)."""
    view = memoryview(data)
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            time.sleep(0.005)
        except OSError:
            return False
    return True


class Job:
    """A command running on a shared guest's bus.

    Attributes: ``id``, ``argv``, ``stdout_path``, ``stderr_path`` (files that grow while it runs),
    ``returncode`` (``None`` while it runs; then the exit status: the command's, 128+N after signal
    N, 127 not found, 126 not executable).
    """

    id: str
    argv: list[str]
    stdout_path: Path
    stderr_path: Path
    returncode: int | None = None

    def poll(self) -> int | None:  # pragma: no cover - abstract
        """The command's exit status once it has ended, else None (does not wait)."""
        raise NotImplementedError

    def cancel(self, sig: int = signal.SIGTERM) -> None:  # pragma: no cover - abstract
        """Send ``sig`` to the command's process group (SIGKILL follows a few seconds later)."""
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - abstract
        """Forget the job: kill it if it still runs, delete its output files."""
        raise NotImplementedError

    def __enter__(self) -> Job:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait for the exit status; ``None`` if ``timeout`` seconds passed first (it keeps running)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while (rc := self.poll()) is None:
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(_POLL_S)
        return rc

    def stream(
        self,
        out: int | None = 1,
        err: int | None = 2,
        *,
        timeout: float | None = None,
        on_timeout: Callable[[float], None] | None = None,
    ) -> int:
        """Copy stdout/stderr to ``out``/``err`` as they grow until the job ends; its exit status.

        ``timeout``: SIGKILL the job after so many seconds, call ``on_timeout(timeout)``, return
        :data:`EXIT_TIMEOUT`. Ctrl-C (``KeyboardInterrupt``) sends SIGINT to the job and SIGTERM
        or SIGHUP (as raised by the caller's handler) the same signal; the job's last output is
        copied, then the exception goes on.
        """
        tails = [_Tail(self.stdout_path, out), _Tail(self.stderr_path, err)]
        deadline = None if timeout is None else time.monotonic() + timeout
        piped, pause = False, _POLL_S
        try:
            while (rc := self.poll()) is None:
                if deadline is not None and time.monotonic() >= deadline:
                    self.cancel(signal.SIGKILL)
                    self._drain_until_done(tails, _CANCEL_WAIT_S)
                    if on_timeout is not None:
                        on_timeout(float(timeout or 0.0))
                    return EXIT_TIMEOUT
                if any([t.pump() for t in tails]):
                    pause = _POLL_S
                else:
                    time.sleep(pause)
                    pause = min(pause * 1.5, _IDLE_POLL_S)
                if tails[0].broken and not piped:  # `... | head`: as natively, the writer gets SIGPIPE
                    piped = True
                    self.cancel(signal.SIGPIPE)
            for t in tails:
                t.pump()
            return rc
        except BaseException as exc:
            sig = getattr(exc, "signum", signal.SIGINT if isinstance(exc, KeyboardInterrupt) else None)
            if sig is not None:
                self.cancel(sig)
                self._drain_until_done(tails, _CANCEL_WAIT_S)
            raise
        finally:
            for t in tails:
                t.close()

    def _drain_until_done(self, tails: Sequence[_Tail], seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            done = self.poll() is not None
            for t in tails:
                t.pump()
            if done:
                return
            time.sleep(_POLL_S)


class FolderJob(Job):
    """The client end of a job on a User-Mode Linux shared guest (one folder in its state folder)."""

    def __init__(
        self,
        jobs_dir: Path,
        argv: Sequence[str],
        *,
        env: Mapping[str, str],
        cwd: str,
        tty_size: os.terminal_size | None = None,
        lease_s: float | None = None,
        alive: Callable[[], str | None] | None = None,
    ) -> None:
        """Write the job folder (then rename it into ``jobs_dir``: the agent sees it whole).

        ``alive`` returns ``None`` while the shared guest lives, else why not (checked once a second
        while waiting: a shared guest that dies under a job is a :class:`VcanError`).
        """
        self.id = new_job_id()
        self.argv = list(argv)
        self.folder = jobs_dir / self.id
        self.stdout_path, self.stderr_path = self.folder / "stdout", self.folder / "stderr"
        self.lease_s = lease_seconds() if lease_s is None else lease_s
        self._alive = alive
        self._checked = time.monotonic()
        self._stop = threading.Event()
        self._input_seq = 0
        self._cancel = Flag(self.folder / "cancel")
        spec = {"argv": self.argv, "env": dict(env), "cwd": cwd, "lease_s": self.lease_s,
                "tty": None if tty_size is None else {"rows": tty_size.lines, "cols": tty_size.columns},
                "client_pid": os.getpid(), "submitted": time.time()}
        tmp = jobs_dir / f".{self.id}"
        tmp.mkdir(mode=0o700)
        try:
            (tmp / "job.json").write_text(json.dumps(spec))
            for name in ("stdout", "stderr", "lease"):
                (tmp / name).touch()
            if tty_size is not None:
                (tmp / "in").mkdir()
            tmp.rename(self.folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._lease = threading.Thread(target=self._renew_lease, name="bus_defs-bench-lease", daemon=True)
        self._lease.start()

    def _renew_lease(self) -> None:
        while not self._stop.wait(_LEASE_RENEW_S):
            with contextlib.suppress(OSError):
                os.utime(self.folder / "lease")

    def poll(self) -> int | None:
        """The exit status the agent wrote into the job folder, else None (does not wait)."""
        if self.returncode is not None:
            return self.returncode
        with contextlib.suppress(ValueError):
            if (status := read_text(self.folder / "status")) is not None:
                self.returncode = int(status.strip())
                return self.returncode
        if self._alive is not None and time.monotonic() - self._checked >= 1.0:
            self._checked = time.monotonic()
            why = self._alive() if self.folder.exists() else "its job folder was removed"
            if why is not None and (self.folder / "status").exists():
                return self.poll()  # it finished just now
            if why is not None:
                raise VcanError(f"the shared guest stopped while {self.argv[0]} ran ({why})")
        return None

    def cancel(self, sig: int = signal.SIGTERM) -> None:
        """Ask the agent to send ``sig`` to the job (a ``cancel`` file in the job folder)."""
        with contextlib.suppress(OSError):
            self._cancel.set(f"{int(sig)}\n")

    def close(self) -> None:
        """Kill a job that is still running and wait briefly for the agent to confirm it."""
        if self.returncode is None and self.folder.exists() and not (self.folder / "status").exists():
            self.cancel(signal.SIGKILL)
            with contextlib.suppress(VcanError):
                self.wait(timeout=_CANCEL_WAIT_S)
        self._stop.set()
        shutil.rmtree(self.folder, ignore_errors=True)

    # -- a terminal ------------------------------------------------------------------------

    def send_input(self, data: bytes, *, winch: os.terminal_size | None = None) -> None:
        """Terminal jobs: ``data`` for the job's terminal (or, with ``winch``, its new size)."""
        self._input_seq += 1
        name = f"{self._input_seq:010d}" + (".winch" if winch is not None else "")
        write_atomic(self.folder / "in" / name, data if winch is None else f"{winch.lines} {winch.columns}",
                     durable=False)  # terminal input: worthless after a crash

    def stream_terminal(
        self, timeout: float | None = None, on_timeout: Callable[[float], None] | None = None
    ) -> int:
        """The job has a terminal: this process's terminal (fd 0/1) is connected to it, raw, until
        the job ends; the window size follows SIGWINCH. Returns the exit status."""
        tail = _Tail(self.stdout_path, 1)
        saved = termios.tcgetattr(0)
        resized = threading.Event()
        previous = signal.signal(signal.SIGWINCH, lambda *_: resized.set()) if _main_thread() else None
        deadline = None if timeout is None else time.monotonic() + timeout
        hung_up, pause = False, _POLL_S
        try:
            tty.setraw(0)
            while (rc := self.poll()) is None:
                if deadline is not None and time.monotonic() >= deadline:
                    self.cancel(signal.SIGKILL)
                    self._drain_until_done([tail], _CANCEL_WAIT_S)
                    termios.tcsetattr(0, termios.TCSADRAIN, saved)
                    if on_timeout is not None:
                        on_timeout(float(timeout or 0.0))
                    return EXIT_TIMEOUT
                if resized.is_set():
                    resized.clear()
                    with contextlib.suppress(OSError):
                        self.send_input(b"", winch=os.get_terminal_size(1))
                if tail.pump():
                    pause = 0.0
                ready, _, _ = select.select([] if hung_up else [0], [], [], pause)
                pause = min(max(pause * 1.5, _POLL_S), _IDLE_POLL_S)
                if ready:
                    pause = _POLL_S  # a keystroke: its echo is due
                    try:
                        data = os.read(0, 4096)
                    except OSError:  # EIO: the terminal is gone
                        data = b""
                    if data:
                        self.send_input(data)
                    else:  # our terminal hung up: so does the job's
                        hung_up = True
                        self.cancel(signal.SIGHUP)
            tail.pump()
            return rc
        except BaseException as exc:
            sig = getattr(exc, "signum", None)
            self.cancel(signal.SIGHUP if sig is None else sig)  # the terminal is gone
            self._drain_until_done([tail], _CANCEL_WAIT_S)
            raise
        finally:
            tail.close()
            termios.tcsetattr(0, termios.TCSADRAIN, saved)
            if previous is not None:
                signal.signal(signal.SIGWINCH, previous)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def attach(
    job: FolderJob,
    *,
    terminal: bool,
    timeout: float | None,
    on_timeout: Callable[[float], None] | None = None,
) -> int:
    """Connect this process to ``job`` until it ends (its output to fds 1/2, or this terminal to
    its terminal), then forget it; its exit status. SIGTERM/SIGHUP are passed to the job and then
    delivered here as usual; Ctrl-C sends it SIGINT and raises ``KeyboardInterrupt``."""
    try:
        with _terminating_signals_raise():
            if terminal:
                return job.stream_terminal(timeout, on_timeout=on_timeout)
            return job.stream(timeout=timeout, on_timeout=on_timeout)
    except _Signalled as exc:  # the job has been told; die the way the signal meant
        job.close()
        signal.raise_signal(exc.signum)
        raise SystemExit(128 + exc.signum) from None
    finally:
        job.close()
