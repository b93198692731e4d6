"""Bringing up a SocketCAN vcan bus: natively where the host kernel can, else in a UML guest.

Every bus process opens ``can.Bus(interface="socketcan", channel="vcan0")``. Where the host
kernel has SocketCAN (and we may create links) the bus is a host ``vcan`` link. On a kernel
without CAN the same command runs, unchanged, inside a User-Mode Linux guest whose root is the
host's ``/`` (see :mod:`bus_defs.uml`): same files, same virtual environment, same output;
the only visible difference is one log line on the ``bus_defs.vcan`` logger.

Public API:

* :func:`native_vcan_available` - can the host kernel give us a vcan bus?
* :func:`ensure_vcan` / :func:`remove_vcan` - create / delete a host vcan link.
* :func:`run_on_vcan` - run a command where the bus exists (host, the persistent bench's guest,
  or a guest of its own); returns its status.
* :class:`Bench` - the persistent bench of a channel: ``up()``, ``down()``, ``alive()``,
  ``info()``, ``submit(argv, env, cwd) -> Job`` (``wait``, ``cancel``, ``stream``, ``returncode``,
  ``stdout_path``, ``stderr_path``).
* :func:`vcan_main` - ``acldt vcan up|down|status|shell``.

``BUS_DEFS_VCAN=native|uml`` (default ``auto``) forces one path; ``BUS_DEFS_UML_MEM`` sets the
guest's memory (default 1024M).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from bus_defs import uml
from bus_defs.uml import EXIT_TIMEOUT, BenchInfo, Job, VcanError
from bus_defs.uml.bench import BOOT_TIMEOUT_S

__all__ = [
    "EXIT_TIMEOUT",
    "Bench",
    "BenchInfo",
    "Job",
    "NativeJob",
    "VcanError",
    "ensure_vcan",
    "native_vcan_available",
    "remove_vcan",
    "run_native",
    "run_on_vcan",
    "vcan_main",
]

log = logging.getLogger("bus_defs.vcan")

_ARPHRD_CAN = 280
_IFF_UP = 0x1
_CAP_NET_ADMIN = 12
_MODE_VAR = "BUS_DEFS_VCAN"


# --------------------------------------------------------------------------------------------
# Host checks
# --------------------------------------------------------------------------------------------


def _kernel_has_af_can() -> bool:
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    sock.close()
    return True


def _link(channel: str) -> Path:
    return Path("/sys/class/net") / channel


def _link_exists(channel: str) -> bool:
    return _link(channel).exists()


def _link_is_can(channel: str) -> bool:
    try:
        return int((_link(channel) / "type").read_text()) == _ARPHRD_CAN
    except (OSError, ValueError):
        return False


def _link_is_up(channel: str) -> bool:
    try:
        return bool(int((_link(channel) / "flags").read_text(), 16) & _IFF_UP)
    except (OSError, ValueError):
        return False


def _may_admin_links() -> bool:
    """True if this process has CAP_NET_ADMIN (needed to add, delete or raise links)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> _CAP_NET_ADMIN & 1)
    except (OSError, ValueError):
        pass
    return os.geteuid() == 0


def _vcan_driver_loaded(try_modprobe: bool) -> bool:
    if Path("/sys/module/vcan").exists():
        return True
    if try_modprobe and shutil.which("modprobe"):
        try:
            subprocess.run(["modprobe", "-q", "vcan"], capture_output=True, timeout=30, check=False)
        except (OSError, subprocess.SubprocessError):
            return False
    return Path("/sys/module/vcan").exists()


def native_vcan_available(channel: str | None = None) -> bool:
    """True if the host kernel can provide a vcan bus to this process.

    That is: the kernel has SocketCAN (``AF_CAN`` raw sockets) and either ``channel`` already
    exists as an up CAN link, or we hold ``CAP_NET_ADMIN`` and the ``vcan`` driver is loaded or
    can be loaded with ``modprobe vcan``. It never creates a link.
    """
    if not _kernel_has_af_can():
        return False
    if channel is not None and _link_is_can(channel) and _link_is_up(channel):
        return True
    return _may_admin_links() and _vcan_driver_loaded(try_modprobe=True)


def _ip(*args: str) -> None:
    if shutil.which("ip") is None:
        raise VcanError(
            "the 'ip' command is missing: install the package iproute2 (sudo apt-get install iproute2)"
        )
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise VcanError(f"`ip {' '.join(args)}` failed: {proc.stderr.strip() or f'exit {proc.returncode}'}")


def ensure_vcan(channel: str = "vcan0") -> None:
    """Make sure a host vcan link ``channel`` exists and is up (``ip link add ... type vcan``).

    Idempotent. Raises :class:`VcanError` where the host cannot (no SocketCAN, no vcan driver,
    or no permission to create links); :func:`run_on_vcan` then uses the UML guest instead.
    """
    uml.check_channel(channel)
    if _link_exists(channel):
        if not _link_is_can(channel):
            raise VcanError(f"network interface {channel} exists but is not a CAN interface")
        if not _link_is_up(channel):
            if not _may_admin_links():
                raise VcanError(
                    f"{channel} is down and bringing it up needs root: sudo ip link set up {channel}"
                )
            _ip("link", "set", "up", channel)
        return
    if not _kernel_has_af_can():
        raise VcanError(
            f"the host kernel ({platform.release()}) has no SocketCAN, so no native {channel}; "
            "run bus commands through `acldt vcan shell -- CMD` (or run_on_vcan), which use a "
            "User-Mode Linux guest"
        )
    if not _may_admin_links():
        raise VcanError(
            f"creating {channel} needs root (CAP_NET_ADMIN): sudo ip link add dev {channel} type vcan && "
            f"sudo ip link set up {channel}"
        )
    if not _vcan_driver_loaded(try_modprobe=True):
        raise VcanError(f"the host kernel ({platform.release()}) has no vcan driver (`modprobe vcan` failed)")
    _ip("link", "add", "dev", channel, "type", "vcan")
    _ip("link", "set", "up", channel)


def remove_vcan(channel: str = "vcan0") -> bool:
    """Delete the host vcan link ``channel``; False if there was none. Raises :class:`VcanError`."""
    uml.check_channel(channel)
    if not _link_exists(channel):
        return False
    if not _link_is_can(channel):
        raise VcanError(f"refusing to delete {channel}: it is not a CAN interface")
    _ip("link", "delete", "dev", channel)
    return True


# --------------------------------------------------------------------------------------------
# Running a command on the bus
# --------------------------------------------------------------------------------------------


def _in_guest(channel: str) -> bool:
    return os.environ.get(uml.GUEST_ENV_MARKER) == channel and _link_is_can(channel)


def _mode(channel: str) -> str:
    forced = os.environ.get(_MODE_VAR, "auto").strip().lower() or "auto"
    if forced not in ("auto", "native", "uml"):
        raise VcanError(f"{_MODE_VAR}={forced!r}: use auto, native or uml")
    if forced != "auto":
        return forced
    return "native" if native_vcan_available(channel) else "uml"


def _exit_status(returncode: int) -> int:
    """A signal death (-N from subprocess) as the shell reports it (128+N), as in the guest."""
    return 128 - returncode if returncode < 0 else returncode


def run_native(argv: Sequence[str], *, cwd: str, env: Mapping[str, str], timeout: float | None) -> int:
    """Run ``argv`` on the host (the native path of :func:`run_on_vcan`); return its exit status
    (127: not found, 126: not executable, 128 + n: killed by signal n, EXIT_TIMEOUT on timeout)."""
    try:
        proc = subprocess.Popen(list(argv), cwd=cwd, env=dict(env))
    except FileNotFoundError:
        log.error("vcan: command not found: %s", argv[0])
        return 127
    except PermissionError:
        log.error("vcan: permission denied: %s", argv[0])
        return 126
    try:
        return _exit_status(proc.wait(timeout=timeout))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        log.error(
            "vcan: %s did not finish within %g s; it was killed (exit status %d)",
            argv[0],
            timeout,
            EXIT_TIMEOUT,
        )
        return EXIT_TIMEOUT
    except BaseException:
        # Ctrl-C reached the child too (same process group); give it a moment, then make sure.
        try:
            proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise


def run_on_vcan(
    argv: list[str],
    *,
    channel: str = "vcan0",
    cwd: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float | None = None,
) -> int:
    """Run ``argv`` where a vcan bus named ``channel`` exists; return its exit status.

    Natively (host kernel with vcan: the link is created if needed), else on the channel's
    persistent bench if ``acldt vcan up`` started one (its guest is shared with every other command
    on the channel; a dead one is replaced first, with a WARNING), else inside a User-Mode Linux
    guest booted for this one command; exactly one INFO line on the ``bus_defs.vcan`` logger says
    which. The command's stdout and stderr go to this process's fds 1 and 2; in a guest, stdin is
    the terminal if stdin and stdout are terminals, otherwise ``/dev/null``.

    Args:
        argv: the command and its arguments (looked up on ``env["PATH"]``).
        channel: the vcan interface name.
        cwd: working folder (default: the current one).
        env: the command's complete environment (default: ``os.environ``). The guest adds
            ``BUS_DEFS_VCAN_GUEST=<channel>``.
        timeout: seconds for the whole call (in a one-shot guest, boot included). On expiry the
            command (or the one-shot guest) is killed, an error is logged and :data:`EXIT_TIMEOUT`
            (124) returned.

    Returns:
        The command's exit status; 128+N if a signal N killed it; 127 if it was not found.

    Raises:
        VcanError: no bus can be provided (e.g. ``linux.uml`` is not installed) or bad arguments.
        KeyboardInterrupt: after Ctrl-C, once the command or guest has been stopped.
    """
    if isinstance(argv, (str, bytes)) or not argv or not all(isinstance(a, str) for a in argv):
        raise VcanError(f"give the command as a non-empty list of strings, not {argv!r}")
    uml.check_channel(channel)
    if timeout is not None and not timeout > 0:
        raise VcanError(f"timeout must be a positive number of seconds, not {timeout!r}")
    folder = os.path.abspath(os.fspath(cwd) if cwd is not None else os.getcwd())
    if not os.path.isdir(folder):
        raise VcanError(f"working folder {folder} does not exist")
    environment = dict(os.environ if env is None else env)

    if _mode(channel) == "native":
        ensure_vcan(channel)
        level = logging.DEBUG if _in_guest(channel) else logging.INFO  # the launcher already said it
        log.log(level, "vcan: using the host kernel's %s (native SocketCAN)", channel)
        return run_native(argv, cwd=folder, env=environment, timeout=timeout)

    kernel = uml.prepare()  # fail before the log line if a guest cannot run here
    bench = uml.UmlBench(channel)
    if bench.wanted():  # `acldt vcan up` ran: attach to its guest (restarted if it died)
        return _run_attached(bench, argv, cwd=folder, env=environment, timeout=timeout)
    why = (
        "host kernel has no vcan"
        if os.environ.get(_MODE_VAR, "auto").lower() != "uml"
        else f"{_MODE_VAR}=uml"
    )
    log.info("vcan: %s; running inside a User-Mode Linux guest (linux.uml %s) of its own", why, kernel.version)

    def timed_out(seconds: float) -> None:
        log.error(
            "vcan: %s did not finish within %g s; the User-Mode Linux guest was killed (exit status %d)",
            argv[0],
            seconds,
            EXIT_TIMEOUT,
        )

    return uml.run_in_guest(
        argv, channel=channel, cwd=folder, env=environment, timeout=timeout, on_timeout=timed_out
    )


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(int(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {secs} s"
    return f"{minutes // 60} h {minutes % 60} min"


def _run_attached(
    bench: uml.UmlBench, argv: Sequence[str], *, cwd: str, env: Mapping[str, str], timeout: float | None
) -> int:
    """``run_on_vcan`` on the channel's persistent bench: a job on its guest, streamed here."""
    info, replaced = bench.ensure()
    if replaced:
        log.warning(
            "vcan: the persistent bench on %s had stopped (%s); started a fresh one (guest pid %s); "
            "what ran on the old one is lost", bench.channel, replaced, info.pid,
        )
    log.info("vcan: attached to the persistent bench on %s (User-Mode Linux guest pid %s, up %s)",
             bench.channel, info.pid, _duration(info.uptime_s))
    terminal = os.isatty(0) and os.isatty(1)
    size = None
    if terminal:
        try:
            size = os.get_terminal_size(1)
        except OSError:
            size = os.terminal_size((80, 24))

    def timed_out(seconds: float) -> None:
        log.error("vcan: %s did not finish within %g s; it was killed on the persistent bench (exit status %d)",
                  argv[0], seconds, EXIT_TIMEOUT)

    job = bench.submit(argv, env=env, cwd=cwd, tty_size=size)
    return uml.jobs.attach(job, terminal=terminal, timeout=timeout, on_timeout=timed_out)


# --------------------------------------------------------------------------------------------
# The persistent bench: one bus that several commands share
# --------------------------------------------------------------------------------------------


class NativeJob(Job):
    """A job on the host's own vcan (the native bench): a host process, output in two files."""

    def __init__(self, argv: Sequence[str], *, env: Mapping[str, str], cwd: str) -> None:
        self.argv = list(argv)
        self.folder = Path(tempfile.mkdtemp(prefix="bus_defs-job-"))
        self.id = self.folder.name
        self.stdout_path, self.stderr_path = self.folder / "stdout", self.folder / "stderr"
        self.proc: subprocess.Popen | None = None
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            try:
                self.proc = subprocess.Popen(self.argv, cwd=cwd, env=dict(env), stdin=subprocess.DEVNULL,
                                             stdout=out, stderr=err, start_new_session=True)
            except (FileNotFoundError, PermissionError) as exc:
                err.write(f"acldt vcan: {exc.filename or argv[0]}: {exc.strerror}\n".encode())
                self.returncode = 127 if isinstance(exc, FileNotFoundError) else 126

    def poll(self) -> int | None:
        if self.returncode is None and self.proc is not None and self.proc.poll() is not None:
            self.returncode = _exit_status(self.proc.returncode)
        return self.returncode

    def cancel(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is not None and self.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, sig)

    def close(self) -> None:
        if self.proc is not None and self.poll() is None:
            self.cancel(signal.SIGKILL)
            self.proc.wait()
        shutil.rmtree(self.folder, ignore_errors=True)


class Bench:
    """The persistent bench of one channel: a bus that outlives commands, so several share it.

    Under User-Mode Linux it is one detached guest (``acldt vcan up``) whose agent runs the jobs;
    :func:`run_on_vcan` (so ``acldt sil``, ``acldt vcan shell``, the tests) attaches to it while it
    is up. Natively it is the host's vcan link itself. Benches of different channels are separate
    guests (separate buses). State: :func:`bus_defs.uml.bench_root` ``/<channel>/``.

    >>> bench = Bench("vcan1"); bench.up()                       # doctest: +SKIP
    >>> with bench.submit(["candump", "-L", "vcan1"]) as job:    # doctest: +SKIP
    ...     job.wait(5); job.cancel(); print(job.wait(), job.stdout_path.read_text())
    """

    def __init__(self, channel: str = "vcan0", *, root: str | os.PathLike[str] | None = None) -> None:
        uml.check_channel(channel)
        self.channel = channel
        self._uml = uml.UmlBench(channel, root=root)
        self._mode: str | None = None

    @property
    def mode(self) -> str:
        """``"native"`` (the host kernel's vcan) or ``"uml"`` (a User-Mode Linux guest)."""
        if self._mode is None:
            self._mode = _mode(self.channel)
        return self._mode

    def up(self, *, persist: bool = True, timeout: float = BOOT_TIMEOUT_S) -> BenchInfo:
        """Start the bench (a dead or hung one is replaced); a no-op if it is up. ``persist=False``:
        stop it when this process ends, however it ends. Raises :class:`VcanError`."""
        if self.mode == "native":
            ensure_vcan(self.channel)
            return self.info()
        uml.prepare()
        return self._uml.up(timeout=timeout, persist=persist)[0]

    def down(self) -> bool:
        """Stop the bench (running jobs get SIGTERM, then SIGKILL); False if there was none."""
        if self.mode == "native":
            return remove_vcan(self.channel)
        return self._uml.down() is not None

    def alive(self) -> bool:
        """True if jobs can run on the bench now (a UML bench: guest there, heartbeat fresh)."""
        return self.info().alive

    def info(self) -> BenchInfo:
        if self.mode == "native":
            state = "up" if _link_is_can(self.channel) and _link_is_up(self.channel) else "absent"
            return BenchInfo(self.channel, "native", state, kernel=platform.release())
        return self._uml.info()

    def submit(
        self,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
        tty_size: os.terminal_size | None = None,
    ) -> Job:
        """Start ``argv`` on the bench's bus, in ``cwd`` (default: here) with exactly ``env``
        (default: ``os.environ``); stdin is ``/dev/null`` (UML: a terminal of ``tty_size`` if given).
        The job runs alongside any other; its :meth:`Job.close` kills it if needed and deletes its
        output. Raises :class:`VcanError` if the bench is not up."""
        if isinstance(argv, (str, bytes)) or not argv or not all(isinstance(a, str) for a in argv):
            raise VcanError(f"give the command as a non-empty list of strings, not {argv!r}")
        folder = os.path.abspath(os.fspath(cwd) if cwd is not None else os.getcwd())
        if not os.path.isdir(folder):
            raise VcanError(f"working folder {folder} does not exist")
        environment = dict(os.environ if env is None else env)
        if self.mode == "native":
            if not self.alive():
                raise VcanError(f"{self.channel} does not exist or is down: run `acldt vcan up --channel {self.channel}`")
            return NativeJob(argv, env=environment, cwd=folder)
        return self._uml.submit(argv, env=environment, cwd=folder, tty_size=tty_size)


# --------------------------------------------------------------------------------------------
# acldt vcan up|down|status|shell
# --------------------------------------------------------------------------------------------

_NO_BENCH = (
    "no persistent bench on {channel}: each bus command boots a User-Mode Linux guest of its own "
    "(its own {channel}: two commands do not see each other's frames); `acldt vcan up --channel {channel}` "
    "starts a bench that `acldt vcan shell`, `acldt sil` and every other bus command then share"
)


class _UsageError(VcanError):
    """Bad input on the command line (exit status 2)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="acldt vcan",
        description="The SocketCAN vcan bus: native, or a persistent User-Mode Linux bench that commands share.",
    )
    sub = parser.add_subparsers(dest="action", required=True, metavar="{up,down,status,shell}")

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--channel", default="vcan0", help="vcan interface name (default: vcan0)")
        return p

    add("up", "create the vcan link (natively) or start the persistent bench (a User-Mode Linux guest)")
    add("down", "delete the native vcan link, or stop the persistent bench")
    add("status", "native or User-Mode Linux, and the persistent bench: pid, uptime, heartbeat, jobs")
    shell = add("shell", "a shell (or, after --, one command) on the bus")
    shell.add_argument("-c", dest="command_string", metavar="STRING", help="run STRING with /bin/sh -c")
    shell.add_argument("--timeout", type=float, metavar="SECONDS", help="stop after this many seconds")
    shell.add_argument("--attach", action="store_true",
                       help="only on the persistent bench (an error if there is none), never a guest of its own")
    shell.add_argument("command", nargs=argparse.REMAINDER, metavar="-- CMD ...", help="the command to run")
    return parser


def _bench_line(info: BenchInfo) -> str:
    if info.state == "absent":
        return _NO_BENCH.format(channel=info.channel)
    head = f"persistent bench on {info.channel}: {info.state}"
    facts = [f"guest pid {info.pid}" if info.pid else "", f"up {_duration(info.uptime_s)}"]
    if info.heartbeat_age_s is not None:
        facts.append(f"heartbeat {info.heartbeat_age_s:.1f} s ago")
    facts.append(f"{len(info.jobs)} job(s) running" if info.state == "up" else "")
    text = f"{head} ({', '.join(f for f in facts if f)}); state {info.folder}"
    for job in info.jobs:
        text += f"\n  job pid {job.get('pid')} (running {_duration(job.get('running_s'))}):"
        text += " " + " ".join(str(a) for a in job.get("argv", []))[:120]
    if info.state in ("dead", "hung"):
        text += (f"\n  {info.reason}: the next bus command starts a fresh bench "
                 f"(`acldt vcan up` does it now, `acldt vcan down` forgets it)")
    return text


def _status(channel: str) -> int:
    kernel = platform.release()
    if _mode(channel) == "native":
        where = "inside a User-Mode Linux guest" if _in_guest(channel) else f"host kernel {kernel}"
        if _link_is_can(channel):
            state = "up" if _link_is_up(channel) else "down (`acldt vcan up` raises it)"
            print(f"vcan: native SocketCAN ({where}); {channel} exists and is {state}")
        else:
            print(
                f"vcan: native SocketCAN ({where}); {channel} does not exist yet (`acldt vcan up` creates it)"
            )
        return 0
    guest_kernel = uml.prepare()
    print(
        f"vcan: the host kernel ({kernel}) has no vcan; bus commands run inside a User-Mode Linux guest "
        f"(linux.uml {guest_kernel.version}, modules: {' '.join(name for name, _ in guest_kernel.modules)})"
        + ("; with the XSTATE shim for this CPU's AMX state" if uml.cpu_needs_shim() else "")
    )
    print(_bench_line(uml.UmlBench(channel).info()))
    return 0


def _up(channel: str) -> int:
    if _mode(channel) == "native":
        ensure_vcan(channel)
        print(f"{channel} is up (native SocketCAN, host kernel {platform.release()})")
        return 0
    uml.prepare()
    start = time.monotonic()
    info, started = uml.UmlBench(channel).up()
    if started:
        print(f"persistent bench on {channel} is up: User-Mode Linux guest pid {info.pid} "
              f"(booted in {time.monotonic() - start:.1f} s); state {info.folder}")
    else:
        print(f"persistent bench on {channel} is already up: guest pid {info.pid}, up {_duration(info.uptime_s)}")
    print(f"`acldt vcan shell`, `acldt sil` and every bus command on {channel} now run on this bus, so a second "
          f"terminal sees the same frames (e.g. `acldt vcan shell -- candump -L {channel}`); "
          f"`acldt vcan down` stops it.")
    return 0


def _down(channel: str) -> int:
    if _mode(channel) == "native":
        if _in_guest(channel):
            print(f"{channel} belongs to this User-Mode Linux guest; it goes away when the guest halts")
        elif remove_vcan(channel):
            print(f"{channel} deleted")
        else:
            print(f"{channel} does not exist; nothing to do")
        return 0
    info = uml.UmlBench(channel).down()
    if info is None:
        print(f"no persistent bench on {channel}; nothing to do")
    else:
        jobs = f"; {len(info.jobs)} running job(s) were stopped" if info.jobs else ""
        print(f"persistent bench on {channel} stopped (guest pid {info.pid}, up {_duration(info.uptime_s)}{jobs})")
    return 0


def _shell(channel: str, command: list[str], command_string: str | None, timeout: float | None,
           attach: bool) -> int:
    if command and command[0] == "--":
        command = command[1:]
    if command_string is not None and command:
        raise _UsageError("give either -c STRING or -- CMD ..., not both")
    if timeout is not None and not timeout > 0:
        raise _UsageError(f"--timeout must be a positive number of seconds, not {timeout:g}")
    if command_string is not None:
        command = ["/bin/sh", "-c", command_string]
    mode = _mode(channel)
    if attach and mode == "uml" and not uml.UmlBench(channel).wanted():
        raise VcanError(f"no persistent bench on {channel}: run `acldt vcan up --channel {channel}`")
    if attach and mode == "native" and not (_link_is_can(channel) and _link_is_up(channel)):
        raise VcanError(f"{channel} does not exist or is down: run `acldt vcan up --channel {channel}`")
    if not command:
        if mode == "uml" and not (os.isatty(0) and os.isatty(1)):
            raise _UsageError(
                "no terminal for an interactive shell in the User-Mode Linux guest; "
                "give a command: acldt vcan shell -- CMD ... (or -c STRING)"
            )
        command = [os.environ.get("SHELL") or "/bin/sh"]
    return run_on_vcan(command, channel=channel, timeout=timeout)


def vcan_main(argv: list[str] | None = None) -> int:
    """``acldt vcan up|down|status|shell [--channel NAME]``; returns the exit status.

    ``up``/``down`` create/delete a native link, or (UML fallback) start/stop the channel's
    persistent bench; ``status`` says which mode is available and how the bench is; ``shell``
    runs a shell, or the command after ``--``, on the bus (the bench's, if one is up) and returns
    its status. Exit status 2: bad input; 1: an error the message explains.
    """
    try:
        args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:  # --help or a usage error, already printed by argparse
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    if not logging.getLogger().handlers and not log.handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        try:
            uml.check_channel(args.channel)
        except VcanError as exc:
            raise _UsageError(str(exc)) from None
        if args.action == "status":
            return _status(args.channel)
        if args.action == "up":
            return _up(args.channel)
        if args.action == "down":
            return _down(args.channel)
        return _shell(args.channel, list(args.command), args.command_string, args.timeout, args.attach)
    except VcanError as exc:
        print(f"acldt vcan: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, _UsageError) else 1
    except KeyboardInterrupt:
        print("acldt vcan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(vcan_main())
