"""Booting a User-Mode Linux guest with a vcan bus and running one command in it.

A command that needs a SocketCAN ``vcan`` bus on a host kernel without CAN runs inside a
User-Mode Linux (UML) guest: Debian's ``linux.uml`` kernel, run as an ordinary process, whose
root file system is the host's ``/`` (``hostfs``). The guest's init is the shell script of
:func:`acldt_opt.bus_host.uml.script.init_script`, written into a private temporary folder; it mounts the
guest's own ``/proc``, ``/sys``, ``/dev/pts`` and ``/dev/shm`` (guest-only mounts: the host's
mount table is never touched), loads the CAN modules, creates the vcan link, runs the command with
exactly the caller's environment and working folder, writes its exit status to a regular file on
hostfs (FIFOs do not work through hostfs), syncs and halts. ``linux.uml`` itself always exits 0,
so that file is how the status comes back.

The guest's consoles carry the command's output back: ``con0`` (``/dev/tty0``) is the command's
stdout, ``con1`` (``/dev/tty1``) its stderr; both go to pipes that this module relays to the
caller's file descriptors 1 and 2. When the caller sits at a terminal (stdin and stdout are
TTYs) the terminal itself is handed to the guest instead, so an interactive shell works.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import secrets
import select
import shutil
import signal
import subprocess
import tempfile
import termios
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acldt_opt.bus_host.host_watch import HOST_TIMELINE_ENV, LOCKSTEP, HostScheduling, HostTimeline
from acldt_opt.bus_host.uml.kernel import EXIT_TIMEOUT, UmlKernel, VcanError, check_guest_tools, find_uml
from acldt_opt.bus_host.uml.reaper import Reaper
from acldt_opt.bus_host.uml.script import init_script
from acldt_opt.bus_host.uml.shim import cpu_needs_shim, shim_missing_message, xstate_shim

__all__ = ["DEFAULT_MEM", "GUEST_ENV_MARKER", "prepare", "run_in_guest"]

#: Guest memory (``mem=``); override with the ``BUS_DEFS_UML_MEM`` environment variable.
DEFAULT_MEM = "1024M"

#: Marker exported into the guest's environment: the bus already exists, do not re-launch.
GUEST_ENV_MARKER = "BUS_DEFS_VCAN_GUEST"

#: After the guest has written the exit status, how long it may take to halt before it is killed.
_HALT_GRACE_S = 10.0

_ENV_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _guest_tmpdir_for_uml(folder: Path) -> str:
    """Where linux.uml keeps its (deleted-on-create) memory file: tmpfs if possible."""
    try:
        for line in Path("/proc/mounts").read_text().splitlines():
            parts = line.split()
            if (
                len(parts) >= 4
                and parts[1:3] == ["/dev/shm", "tmpfs"]
                and "noexec" not in parts[3].split(",")
                and os.access("/dev/shm", os.W_OK | os.X_OK)
            ):
                return "/dev/shm"
    except OSError:
        pass
    return str(folder)


def _relay(src: int, dst: int) -> None:
    """Copy everything from pipe ``src`` to ``dst`` until EOF."""
    try:
        while True:
            data = os.read(src, 65536)
            if not data:
                return
            view = memoryview(data)
            while view:
                try:
                    written = os.write(dst, view)
                except BlockingIOError:
                    time.sleep(0.005)
                    continue
                except OSError:
                    return  # the caller closed its output: drop the rest
                view = view[written:]
    finally:
        os.close(src)


class _Signalled(BaseException):
    """SIGTERM or SIGHUP arrived while a guest was running."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def _terminating_signals_raise() -> Iterator[None]:
    """While the guest runs, turn SIGTERM/SIGHUP into :class:`_Signalled` so the guest is cleaned up."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        raise _Signalled(signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextlib.contextmanager
def _terminal_restored(fds: Sequence[int]) -> Iterator[None]:
    """UML puts its console fds in raw, non-blocking mode; give the caller its terminal back."""
    saved_attrs: dict[int, list[Any]] = {}
    saved_flags: dict[int, int] = {}
    for fd in fds:
        with contextlib.suppress(OSError):
            saved_flags[fd] = fcntl.fcntl(fd, fcntl.F_GETFL)
        if os.isatty(fd):
            with contextlib.suppress(termios.error):
                saved_attrs[fd] = termios.tcgetattr(fd)
    try:
        yield
    finally:
        for fd, attrs in saved_attrs.items():
            with contextlib.suppress(termios.error, OSError):
                termios.tcsetattr(fd, termios.TCSADRAIN, attrs)
        for fd, flags in saved_flags.items():
            with contextlib.suppress(OSError):
                fcntl.fcntl(fd, fcntl.F_SETFL, flags)


def _same_terminal(a: int, b: int) -> bool:
    try:
        return os.isatty(a) and os.isatty(b) and os.fstat(a).st_rdev == os.fstat(b).st_rdev
    except OSError:
        return False


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


class _Guest:
    """One linux.uml process in its own session, waited for without being reaped early.

    The kernel's process group (it forks I/O helpers and one stub process per guest address
    space) is killed while the kernel is still an unreaped zombie, so the group id cannot have
    been reused by then.
    """

    def __init__(
        self,
        cmdline: Sequence[str],
        *,
        env: Mapping[str, str],
        log: Path,
        stdin: int | None,
        pass_fds: Sequence[int],
        host: HostScheduling | None = None,
    ) -> None:
        host = host.resolved() if host is not None else None  # the CPU chosen here, not in the child
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(
                list(cmdline),
                stdin=stdin,
                stdout=out,
                stderr=subprocess.STDOUT,
                pass_fds=tuple(pass_fds),
                env=dict(env),
                start_new_session=True,
                preexec_fn=host.preexec if host is not None and host.applies() else None,
            )
        try:
            self._pidfd: int | None = os.pidfd_open(self.proc.pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def exited(self, wait_s: float) -> bool:
        """Wait up to ``wait_s`` seconds; True once the kernel process has exited (not yet reaped)."""
        if self._pidfd is not None:
            ready, _, _ = select.select([self._pidfd], [], [], max(wait_s, 0.0))
            return bool(ready)
        deadline = time.monotonic() + max(wait_s, 0.0)
        while True:
            info = os.waitid(os.P_PID, self.proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            if info is not None:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def stop(self) -> None:
        """SIGKILL the whole group (a no-op for members already gone), reap the kernel, close up."""
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None
        deadline = time.monotonic() + 5
        while _group_alive(self.proc.pid) and time.monotonic() < deadline:
            time.sleep(0.02)


def _group_alive(pgid: int) -> bool:
    """True while a non-zombie process of process group ``pgid`` exists."""
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()
        if len(fields) > 2 and fields[0] != "Z" and int(fields[2]) == pgid:
            return True
    return False


def prepare() -> UmlKernel:
    """Everything a guest needs, checked without booting one: kernel, modules, tools, shim.

    Raises :class:`VcanError` saying what to install.
    """
    kernel = find_uml()
    check_guest_tools()
    if xstate_shim() is None and cpu_needs_shim():
        raise VcanError(shim_missing_message())
    return kernel


def run_in_guest(
    argv: Sequence[str],
    *,
    channel: str,
    cwd: str,
    env: Mapping[str, str],
    timeout: float | None,
    on_timeout: Callable[[float], None] | None = None,
    host: HostScheduling | None = None,
) -> int:
    """Boot a UML guest with ``channel`` up, run ``argv`` in it, return the command's exit status.

    ``timeout`` (seconds) covers the whole guest, boot included; on expiry the guest is killed,
    ``on_timeout(timeout)`` is called and :data:`EXIT_TIMEOUT` returned. Ctrl-C kills the guest
    before ``KeyboardInterrupt`` propagates; SIGTERM/SIGHUP kill it and are then re-delivered.
    ``host`` (real-time work): the guest runs under that scheduling on the host, and a
    :class:`~acldt_opt.bus_host.host_watch.HostTimeline` of the host's stalls is written for the
    command to read (its path in ``$ACLDT_HOST_TIMELINE``; docs/timing.md TIME-11).
    Raises :class:`VcanError` when the guest cannot be started or fails before running the command.
    """
    try:
        return _run_in_guest(argv, channel=channel, cwd=cwd, env=env, timeout=timeout, on_timeout=on_timeout,
                             host=host)
    except _Signalled as exc:  # the guest is gone by now: die the way the signal meant
        signal.raise_signal(exc.signum)
        raise SystemExit(128 + exc.signum) from None


@dataclass
class _Launch:
    """The file descriptors handed to linux.uml and the pipes to relay, for one guest."""

    interactive: bool
    child_fds: list[int] = field(default_factory=list)  # closed once linux.uml started
    pending: list[tuple[int, int]] = field(default_factory=list)  # (pipe read end, destination fd)
    relays: list[threading.Thread] = field(default_factory=list)
    stdin: int | None = subprocess.DEVNULL
    consoles: list[str] = field(default_factory=list)
    stderr_line: int | None = 1
    term_size: os.terminal_size | None = None

    def pipe_to(self, dst: int) -> int:
        r, w = os.pipe()
        self.pending.append((r, dst))
        self.child_fds.append(w)
        return w

    def set_up_consoles(self) -> None:
        if not self.interactive:
            self.consoles = [f"con0=null,fd:{self.pipe_to(1)}", f"con1=null,fd:{self.pipe_to(2)}"]
            return
        # The terminal itself is the guest's console: line discipline, ^C, job control inside.
        self.stdin = None  # inherit fd 0
        tty_out = os.dup(1)
        self.child_fds.append(tty_out)
        self.consoles = [f"con0=fd:0,fd:{tty_out}"]
        if _same_terminal(1, 2):
            self.stderr_line = None
        else:
            self.consoles.append(f"con1=null,fd:{self.pipe_to(2)}")
        with contextlib.suppress(OSError):
            self.term_size = os.get_terminal_size(1)

    def started(self) -> None:
        """linux.uml runs: drop our copies of its fds and start relaying its output."""
        while self.child_fds:
            os.close(self.child_fds.pop())
        while self.pending:
            r, dst = self.pending.pop()
            t = threading.Thread(target=_relay, args=(r, dst), name="bus_defs-uml-relay", daemon=True)
            t.start()
            self.relays.append(t)

    def close(self) -> None:
        for fd in self.child_fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        for r, _dst in self.pending:  # never handed to a relay thread
            with contextlib.suppress(OSError):
                os.close(r)
        for t in self.relays:
            t.join(timeout=2)


def _guest_env(env: Mapping[str, str], channel: str) -> dict[str, str]:
    guest_env = {k: v for k, v in env.items() if _ENV_NAME_RE.fullmatch(k) and "\0" not in v}
    guest_env[GUEST_ENV_MARKER] = channel
    return guest_env


def _guest_mem() -> str:
    mem = os.environ.get("BUS_DEFS_UML_MEM", DEFAULT_MEM)
    if not re.fullmatch(r"\d+[KMG]?", mem):
        raise VcanError(f"BUS_DEFS_UML_MEM={mem!r} is not a size such as 1024M")
    return mem


def _kernel_cmdline(
    kernel: UmlKernel, folder: Path, init: Path, consoles: Sequence[str], umid: str | None = None
) -> list[str]:
    return [
        str(kernel.binary),
        f"umid={umid or f'bus_defs-{os.getpid()}-{secrets.token_hex(3)}'}",
        f"uml_dir={folder}",
        f"mem={_guest_mem()}",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        f"init={init}",
        "con=null",
        *consoles,
        "ssl=null",
        "quiet",
        "loglevel=0",
    ]


def _uml_env(folder: Path, shim: Path | None) -> dict[str, str]:
    uml_env = dict(os.environ)
    uml_env["TMPDIR"] = _guest_tmpdir_for_uml(folder)
    if shim is not None:
        uml_env["LD_PRELOAD"] = " ".join(filter(None, [str(shim), uml_env.get("LD_PRELOAD", "")]))
    return uml_env


def _wait(guest: _Guest, folder: Path, timeout: float | None) -> bool:
    """Wait for the guest to halt; False if ``timeout`` expired first (the guest is then stopped)."""
    status_path, failed_path = folder / "status", folder / "setup-failed"
    deadline = None if timeout is None else time.monotonic() + timeout
    reported_at: float | None = None
    while not guest.exited(0.25 if deadline is None else min(0.25, deadline - time.monotonic())):
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            guest.stop()
            return False
        if status_path.exists() or failed_path.exists():
            reported_at = reported_at or now
            if now - reported_at > _HALT_GRACE_S:
                break  # the guest reported but does not halt: stop() below
    guest.stop()
    return True


def _outcome(folder: Path, guest: _Guest) -> int:
    """The command's exit status as the guest reported it, or :class:`VcanError` saying why not."""
    log_path, status_path, failed_path = folder / "linux.uml.log", folder / "status", folder / "setup-failed"
    if failed_path.exists():
        step_name = failed_path.read_text(errors="replace").strip()
        details = _tail(folder / "setup.log") or _tail(log_path)
        raise VcanError(
            f"the User-Mode Linux guest could not set up the bus ({step_name})"
            + (f":\n{details}" if details else "")
        )
    try:
        return int(status_path.read_text().strip())
    except (OSError, ValueError):
        details = _tail(log_path)
        hint = ""
        if "ptrace set fp regs failed" in details:
            hint = "\n" + shim_missing_message()
        raise VcanError(
            "the User-Mode Linux guest stopped without reporting the command's exit status "
            f"(linux.uml exit {guest.proc.returncode})" + (f":\n{details}" if details else "") + hint
        ) from None


def _run_in_guest(
    argv: Sequence[str],
    *,
    channel: str,
    cwd: str,
    env: Mapping[str, str],
    timeout: float | None,
    on_timeout: Callable[[float], None] | None,
    host: HostScheduling | None = None,
) -> int:
    kernel = prepare()
    shim = xstate_shim()
    for bad in ("/proc", "/sys", "/dev"):
        if cwd == bad or cwd.startswith(bad + "/"):
            raise VcanError(f"cannot run in {cwd}: inside the guest, {bad} is the guest's own")
    launch = _Launch(interactive=os.isatty(0) and os.isatty(1))
    guest_env = _guest_env(env, channel)
    _guest_mem()  # a bad size is an error before anything is created
    folder = Path(tempfile.mkdtemp(prefix="bus_defs-vcan-"))
    guest: _Guest | None = None
    timeline: HostTimeline | None = None
    if host is not None:
        guest_env[HOST_TIMELINE_ENV] = str(folder / "host_timeline")
    reaper = Reaper(folder)  # kills the guest and removes the folder if we are killed (even SIGKILL)
    try:
        if re.search(r"\s", str(folder)):
            raise VcanError(f"the temporary folder {folder} contains white space; set TMPDIR to a plain path")
        launch.set_up_consoles()
        modroot = folder / "modroot" / "lib" / "modules"
        modroot.mkdir(parents=True)
        (modroot / kernel.version).symlink_to(kernel.module_dir)
        init = folder / "init.sh"
        init.write_text(
            init_script(kernel=kernel, channel=channel, argv=argv, cwd=cwd, env=guest_env, folder=folder,
                        interactive=launch.interactive, stderr_line=launch.stderr_line,
                        term_size=launch.term_size)
        )
        init.chmod(0o755)
        cmdline = _kernel_cmdline(kernel, folder, init, launch.consoles)
        with _terminal_restored((0, 1, 2) if launch.interactive else ()), _terminating_signals_raise():
            # a lockstep guest is pinned to one host CPU too (LOCKSTEP: 2-3x faster than left to roam)
            guest = _Guest(cmdline, env=_uml_env(folder, shim), log=folder / "linux.uml.log",
                           stdin=launch.stdin, pass_fds=launch.child_fds, host=host if host is not None else LOCKSTEP)
            reaper.guest_started(guest.proc.pid)
            if host is not None:
                timeline = HostTimeline(guest.proc.pid, folder / "host_timeline").start()
            launch.started()
            if not _wait(guest, folder, timeout):
                if on_timeout is not None:
                    on_timeout(float(timeout or 0.0))
                return EXIT_TIMEOUT
        for t in launch.relays:
            t.join(timeout=10)
        return _outcome(folder, guest)
    finally:
        if timeline is not None:
            timeline.stop()
        if guest is not None:
            guest.stop()
        launch.close()
        shutil.rmtree(folder, ignore_errors=True)
        reaper.done()
