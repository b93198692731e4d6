"""Bringing up a SocketCAN vcan bus: natively where the host kernel can, else in a UML guest.

Every bus process opens ``can.Bus(interface="socketcan", channel="vcan0")``. Where the host
kernel has SocketCAN (and we may create links) the bus is a host ``vcan`` link. On a kernel
without CAN the same command runs, unchanged, inside a User-Mode Linux guest whose root is the
host's ``/`` (see :mod:`acldt_opt.bus_host.uml`): same files, same virtual environment, same output;
the only visible difference is one log line on the ``acldt_opt.bus_host.vcan`` logger.

Public API:

* :func:`native_vcan_available` - can the host kernel give us a vcan bus?
* :func:`ensure_vcan` / :func:`remove_vcan` - create / delete a host vcan link.
* :func:`run_on_vcan` - run a command where the bus exists (host, the shared guest,
  or a guest of its own); returns its status.
* :class:`BusHost` - what hosts a channel's bus (the native link, or the shared guest): ``up()``, ``down()``,
  ``alive()``, ``info()``, ``submit(argv, env, cwd) -> Job`` (``wait``, ``cancel``, ``stream``, ``returncode``,
  ``stdout_path``, ``stderr_path``).
* :func:`bus_mode`, :func:`in_guest`, :func:`link_is_can`, :func:`link_is_up` - where the bus is.

The command line ``acldt vcan up|down|status|shell`` is :mod:`acldt_opt.cli.vcan`.

``BUS_DEFS_VCAN=native|uml`` (default ``auto``) forces one path; ``BUS_DEFS_UML_MEM`` sets the
guest's memory (default 1024M).
"""

from __future__ import annotations

import contextlib
import logging
import os
import platform
import shutil
import signal
import socket
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

from acldt_opt.bus_host import uml
from acldt_opt.bus_host.host_watch import HostScheduling
from acldt_opt.bus_host.uml import EXIT_TIMEOUT, GuestInfo, Job, VcanError
from acldt_opt.bus_host.uml.shared_guest import BOOT_TIMEOUT_S

__all__ = [
    "EXIT_TIMEOUT",
    "BusHost",
    "GuestInfo",
    "Job",
    "NativeJob",
    "VcanError",
    "bus_mode",
    "duration_text",
    "ensure_vcan",
    "in_guest",
    "link_is_can",
    "link_is_up",
    "native_vcan_available",
    "remove_vcan",
    "run_native",
    "run_on_vcan",
]

log = logging.getLogger("acldt_opt.bus_host.vcan")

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


def link_is_can(channel: str) -> bool:
    try:
        return int((_link(channel) / "type").read_text()) == _ARPHRD_CAN
    except (OSError, ValueError):
        return False


def link_is_up(channel: str) -> bool:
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
    if channel is not None and link_is_can(channel) and link_is_up(channel):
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
        if not link_is_can(channel):
            raise VcanError(f"network interface {channel} exists but is not a CAN interface")
        if not link_is_up(channel):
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
    if not link_is_can(channel):
        raise VcanError(f"refusing to delete {channel}: it is not a CAN interface")
    _ip("link", "delete", "dev", channel)
    return True


# --------------------------------------------------------------------------------------------
# Running a command on the bus
# --------------------------------------------------------------------------------------------


def in_guest(channel: str) -> bool:
    return os.environ.get(uml.GUEST_ENV_MARKER) == channel and link_is_can(channel)


def bus_mode(channel: str) -> str:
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
    realtime: bool | HostScheduling = False,
) -> int:
    """Run ``argv`` where a vcan bus named ``channel`` exists; return its exit status.

    Natively (host kernel with vcan: the link is created if needed), else on the channel's
    shared guest if ``acldt vcan up`` started one (its guest is shared with every other command
    on the channel; a dead one is replaced first, with a WARNING), else inside a User-Mode Linux
    guest booted for this one command; exactly one INFO line on the ``acldt_opt.bus_host.vcan`` logger says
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
        realtime: the command runs real-time work: a one-shot guest runs on the host under
            SCHED_FIFO pinned to one CPU (where the host permits it; or as the
            :class:`~acldt_opt.bus_host.host_watch.HostScheduling` given says) and the host's stalls
            are recorded for the command (:mod:`acldt_opt.bus_host.host_watch`, docs/timing.md TIME-11).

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

    if bus_mode(channel) == "native":
        ensure_vcan(channel)
        level = logging.DEBUG if in_guest(channel) else logging.INFO  # the launcher already said it
        log.log(level, "vcan: using the host kernel's %s (native SocketCAN)", channel)
        return run_native(argv, cwd=folder, env=environment, timeout=timeout)

    kernel = uml.prepare()  # fail before the log line if a guest cannot run here
    guest = uml.SharedGuest(channel)
    if guest.wanted():  # `acldt vcan up` ran: attach to its guest (restarted if it died)
        return _run_attached(guest, argv, cwd=folder, env=environment, timeout=timeout)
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
        argv, channel=channel, cwd=folder, env=environment, timeout=timeout, on_timeout=timed_out,
        host=realtime if isinstance(realtime, HostScheduling) else HostScheduling() if realtime else None,
    )


def duration_text(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(int(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {secs} s"
    return f"{minutes // 60} h {minutes % 60} min"


def _run_attached(
    guest: uml.SharedGuest, argv: Sequence[str], *, cwd: str, env: Mapping[str, str], timeout: float | None
) -> int:
    """``run_on_vcan`` on the channel's shared guest: a job on its guest, streamed here."""
    info, replaced = guest.ensure()
    if replaced:
        log.warning(
            "vcan: the shared guest on %s had stopped (%s); started a fresh one (guest pid %s); "
            "what ran on the old one is lost", guest.channel, replaced, info.pid,
        )
    log.info("vcan: attached to the shared guest on %s (User-Mode Linux guest pid %s, up %s)",
             guest.channel, info.pid, duration_text(info.uptime_s))
    terminal = os.isatty(0) and os.isatty(1)
    size = None
    if terminal:
        try:
            size = os.get_terminal_size(1)
        except OSError:
            size = os.terminal_size((80, 24))

    def timed_out(seconds: float) -> None:
        log.error("vcan: %s did not finish within %g s; it was killed on the shared guest (exit status %d)",
                  argv[0], seconds, EXIT_TIMEOUT)

    job = guest.submit(argv, env=env, cwd=cwd, tty_size=size)
    return uml.jobs.attach(job, terminal=terminal, timeout=timeout, on_timeout=timed_out)


# --------------------------------------------------------------------------------------------
# The shared guest: one bus that several commands share
# --------------------------------------------------------------------------------------------


class NativeJob(Job):
    """A job on the host's own vcan (the native bus host): a host process, output in two files."""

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


class BusHost:
    """What hosts one channel's bus: a bus that outlives commands, so several share it.

    Under User-Mode Linux it is one detached guest (``acldt vcan up``) whose agent runs the jobs;
    :func:`run_on_vcan` (so ``acldt sil``, ``acldt vcan shell``, the tests) attaches to it while it
    is up. Natively it is the host's vcan link itself. Benches of different channels are separate
    guests (separate buses). State: :func:`acldt_opt.bus_host.uml.host_root` ``/<channel>/``.

    >>> guest = BusHost("vcan1"); guest.up()                       # doctest: +SKIP
    >>> with guest.submit(["candump", "-L", "vcan1"]) as job:    # doctest: +SKIP
    ...     job.wait(5); job.cancel(); print(job.wait(), job.stdout_path.read_text())
    """

    def __init__(self, channel: str = "vcan0", *, root: str | os.PathLike[str] | None = None) -> None:
        uml.check_channel(channel)
        self.channel = channel
        self._uml = uml.SharedGuest(channel, root=root)
        self._mode: str | None = None

    @property
    def mode(self) -> str:
        """``"native"`` (the host kernel's vcan) or ``"uml"`` (a User-Mode Linux guest)."""
        if self._mode is None:
            self._mode = bus_mode(self.channel)
        return self._mode

    def up(self, *, persist: bool = True, timeout: float = BOOT_TIMEOUT_S) -> GuestInfo:
        """Start the shared guest (a dead or hung one is replaced); a no-op if it is up. ``persist=False``:
        stop it when this process ends, however it ends. Raises :class:`VcanError`."""
        if self.mode == "native":
            ensure_vcan(self.channel)
            return self.info()
        uml.prepare()
        return self._uml.up(timeout=timeout, persist=persist)[0]

    def down(self) -> bool:
        """Stop the shared guest (running jobs get SIGTERM, then SIGKILL); False if there was none."""
        if self.mode == "native":
            return remove_vcan(self.channel)
        return self._uml.down() is not None

    def alive(self) -> bool:
        """True if jobs can run on the bus now (the shared guest: guest there, heartbeat fresh)."""
        return self.info().alive

    def info(self) -> GuestInfo:
        if self.mode == "native":
            state = "up" if link_is_can(self.channel) and link_is_up(self.channel) else "absent"
            return GuestInfo(self.channel, "native", state, kernel=platform.release())
        return self._uml.info()

    def submit(
        self,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
        tty_size: os.terminal_size | None = None,
    ) -> Job:
        """Start ``argv`` on the shared guest's bus, in ``cwd`` (default: here) with exactly ``env``
        (default: ``os.environ``); stdin is ``/dev/null`` (UML: a terminal of ``tty_size`` if given).
        The job runs alongside any other; its :meth:`Job.close` kills it if needed and deletes its
        output. Raises :class:`VcanError` if the shared guest is not up."""
        if isinstance(argv, (str, bytes)) or not argv or not all(isinstance(a, str) for a in argv):
            raise VcanError(f"give the command as a non-empty list of strings, not {argv!r}")
        folder = os.path.abspath(os.fspath(cwd) if cwd is not None else os.getcwd())
        if not os.path.isdir(folder):
            raise VcanError(f"working folder {folder} does not exist")
        environment = dict(os.environ if env is None else env)
        if self.mode == "native":
            if not self.alive():
                raise VcanError(f"{self.channel} does not exist or is down: "
                                f"run `acldt vcan up --channel {self.channel}`")
            return NativeJob(argv, env=environment, cwd=folder)
        return self._uml.submit(argv, env=environment, cwd=folder, tty_size=tty_size)
