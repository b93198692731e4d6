"""A shared guest under User-Mode Linux: one detached guest per channel, jobs through files.

``acldt vcan up`` starts a guest in a session of its own (it outlives the command) whose init runs
the agent (:mod:`acldt_opt.bus_host.uml.agent`) once the vcan link is up. Everything goes through the
channel's state folder on the host's disk (``$BUS_DEFS_BENCH_DIR``, else ``bench/`` where the state
lives, :func:`host_root`; then ``<channel>/``, mode 0700),
which the guest sees through hostfs:

* ``bench.json`` (host): channel, the guest's pid and umid, when it started, kernel version;
* ``boot/`` (host): the init script, module root, ``linux.uml`` log, the init's status files, and
  ``uml_dir`` (so nothing goes to ``~/.uml``);
* ``ready``, ``heartbeat`` (agent), ``agent.log``; ``halt`` (host: please stop);
* ``jobs/<id>/`` one folder per job (:class:`acldt_opt.bus_host.uml.jobs.FolderJob`).

A shared guest is *up* while its guest process lives and the heartbeat is fresh; *dead* once the guest is
gone (crashed, killed) or its agent ended; *hung* if the guest lives but the heartbeat is older
than :data:`STALE_S`. The lock file ``.<channel>.lock`` beside the folder serialises start, stop
and restart between processes.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from acldt_opt.bus_host.host_watch import LOCKSTEP
from acldt_opt.bus_host.uml.agent import PROTOCOL
from acldt_opt.bus_host.uml.guest import GUEST_ENV_MARKER, _guest_mem, _kernel_cmdline, _tail, _uml_env, prepare
from acldt_opt.bus_host.uml.jobs import FolderJob
from acldt_opt.bus_host.uml.kernel import SETUP_PATH, VcanError, check_channel
from acldt_opt.bus_host.uml.reaper import Reaper, group_members
from acldt_opt.bus_host.uml.script import shared_guest_init_script
from acldt_opt.bus_host.uml.shim import xstate_shim
from bus_defs.mailbox import post_json
from bus_defs.state import state_file

__all__ = ["BOOT_TIMEOUT_S", "STALE_S", "GuestInfo", "SharedGuest", "host_root"]

#: How long a shared guest may take to boot (a loaded shared machine: normally ~2 s).
BOOT_TIMEOUT_S = 120.0
#: A guest whose agent has not written its heartbeat (every 0.5 s) for this long is hung.
STALE_S = 5.0
#: ``down``: how long the guest may take to halt after the agent was asked to stop, before SIGKILL.
DOWN_GRACE_S = 10.0

_AGENT = Path(__file__).resolve().with_name("agent.py")
_ROOT_VAR = "BUS_DEFS_BENCH_DIR"
_reapers: dict[Path, Reaper] = {}  # shared guests tied to this process's life (up(persist=False))


def host_root() -> Path:
    """Where the shared guests' state folders live: ``$BUS_DEFS_BENCH_DIR``, else ``bench`` in the
    checkout's ``.acldt/`` (or in ``$ACLDT_STATE_DIR``), else ``$XDG_STATE_HOME/acldt/bench``
    (:mod:`bus_defs.state`): each checkout has its own shared guests."""
    return state_file("bench", _ROOT_VAR).absolute()


@dataclass
class GuestInfo:
    """What is known about a channel's shared guest.

    ``state``: ``"up"`` (attachable), ``"booting"``, ``"dead"`` (guest gone), ``"hung"`` (guest
    there, heartbeat stale), ``"incompatible"`` (started by a bus_defs with another job protocol),
    ``"absent"`` (no shared guest: commands boot a guest of their own).
    """

    channel: str
    mode: str  # "uml" or "native"
    state: str
    folder: Path | None = None
    protocol: int | None = None
    pid: int | None = None
    started: float | None = None  # wall clock (time.time())
    heartbeat_age_s: float | None = None
    jobs: list[dict] = field(default_factory=list)
    reason: str = ""
    kernel: str = ""

    @property
    def alive(self) -> bool:
        """True when the state is ``up``."""
        return self.state == "up"

    @property
    def uptime_s(self) -> float | None:
        """Seconds since the guest started (None if never started)."""
        return None if self.started is None else max(0.0, time.time() - self.started)


def _guest_running(pid: int | None, umid: str) -> bool:
    """True while ``pid`` is a live (not zombie) ``linux.uml`` of this umid."""
    if not pid:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return stat[stat.rfind(")") + 2] != "Z" and f"umid={umid}".encode() in cmdline.split(b"\0")


def _find_guest(umid: str, timeout: float = 10.0) -> int | None:
    """The pid of the kernel process (its session leader) of the guest ``umid``."""
    tag = f"umid={umid}".encode()
    deadline = time.monotonic() + timeout
    while True:
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            with contextlib.suppress(OSError, IndexError, ValueError):
                args = Path(entry.path, "cmdline").read_bytes().split(b"\0")
                if tag in args and not args[0].endswith(b"setsid"):
                    stat = Path(entry.path, "stat").read_text()
                    fields = stat[stat.rfind(")") + 2:].split()
                    if int(fields[3]) == int(entry.name):  # session leader: the kernel, not a helper
                        return int(entry.name)
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.01)


def _kill_guest(pid: int | None, umid: str) -> None:
    """SIGKILL every process of the guest's process group that is this umid's linux.uml."""
    if not pid:
        return
    tag = f"umid={umid}".encode()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        members = []
        for member in group_members(pid):
            with contextlib.suppress(OSError):
                if tag in Path(f"/proc/{member}/cmdline").read_bytes().split(b"\0"):
                    members.append(member)
        if not members:
            return
        for member in members:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(member, signal.SIGKILL)
        time.sleep(0.05)


class SharedGuest:
    """The persistent User-Mode Linux shared guest of one channel (see the module docstring)."""

    def __init__(self, channel: str = "vcan0", *, root: str | os.PathLike[str] | None = None) -> None:
        check_channel(channel)
        self.channel = channel
        self.root = Path(root).absolute() if root is not None else host_root()
        self.folder = self.root / channel
        self.meta, self.jobs = self.folder / "bench.json", self.folder / "jobs"
        self.boot = self.folder / "boot"

    # -- looking -----------------------------------------------------------------------------

    def wanted(self) -> bool:
        """True once ``up`` was asked for (and until ``down``): bus commands attach to it."""
        return self.meta.exists()

    def _meta(self) -> dict | None:
        try:
            meta = json.loads(self.meta.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}
        return meta if isinstance(meta, dict) else {}

    def info(self) -> GuestInfo:
        """What is known of the channel's shared guest now (absent, booting, up, stale or dead)."""
        meta = self._meta()
        info = GuestInfo(self.channel, "uml", "absent", self.folder)
        if meta is None:
            return info
        info.pid, info.started = meta.get("pid"), meta.get("started")
        info.kernel = str(meta.get("kernel", ""))
        with contextlib.suppress(OSError, ValueError):
            info.heartbeat_age_s = max(0.0, time.time() - (self.folder / "heartbeat").stat().st_mtime)
            beat = json.loads((self.folder / "heartbeat").read_text())
            info.jobs, info.protocol = list(beat.get("jobs", [])), beat.get("protocol")
        info.state, info.reason = self._judge(meta, info)
        return info

    def _judge(self, meta: dict, info: GuestInfo) -> tuple[str, str]:
        umid = str(meta.get("umid", ""))
        booting = info.started is not None and time.time() - info.started < BOOT_TIMEOUT_S
        if not meta or not umid:
            return "dead", f"{self.meta} is unreadable"
        if info.pid is None:
            starter = meta.get("started_by")
            if booting and isinstance(starter, int) and Path(f"/proc/{starter}").exists():
                return "booting", ""
            return "dead", "its start was interrupted"
        if not _guest_running(info.pid, umid):
            return "dead", f"guest pid {info.pid} is gone"
        if (self.boot / "status").exists() or (self.boot / "setup-failed").exists():
            return "dead", "its agent has ended"
        if info.heartbeat_age_s is None:
            return ("booting", "") if booting else ("hung", "no heartbeat since it booted")
        if info.heartbeat_age_s > STALE_S:
            return "hung", f"its heartbeat is {info.heartbeat_age_s:.0f} s old"
        if info.protocol is not None and info.protocol != PROTOCOL:
            return "incompatible", (f"its agent speaks job protocol {info.protocol}, this bus_defs {PROTOCOL}: "
                                    f"`acldt vcan down --channel {self.channel}` and `acldt vcan up` again")
        return "up", ""

    def alive(self) -> bool:
        """True while the shared guest is up and its agent answers."""
        return self.info().alive

    def _why_not_alive(self) -> str | None:
        """For a job's client: None while the guest exists (a stale heartbeat alone is not death)."""
        meta = self._meta() or {}
        if not _guest_running(meta.get("pid"), str(meta.get("umid", ""))):
            return "its guest is gone"
        if (self.boot / "status").exists():
            return "its agent has ended"
        return None

    # -- starting and stopping ----------------------------------------------------------------

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.root.mkdir(parents=True, exist_ok=True, mode=0o700)
        with open(self.root / f".{self.channel}.lock", "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def _compatible(self, info: GuestInfo) -> GuestInfo:
        """``info``, unless it is a shared guest this code cannot use (another protocol version): VcanError."""
        if info.state == "incompatible":
            raise VcanError(f"the shared guest on {self.channel} cannot be used: {info.reason}")
        return info

    def _current(self, timeout: float) -> GuestInfo:
        """The shared guest's info, once a booting one is ready; an incompatible one is refused."""
        info = self.info()
        if info.state == "booting":
            info = self._wait_ready(timeout)
        return self._compatible(info)

    def up(self, *, timeout: float = BOOT_TIMEOUT_S, persist: bool = True) -> tuple[GuestInfo, bool]:
        """Make sure the shared guest runs; (its info, True if this call started it).

        A dead or hung shared guest is cleaned up and replaced. ``persist=False``: the shared guest is stopped
        when this process ends, however it ends (SIGKILL included), by a reaper process.
        """
        with self._locked():
            info = self._current(timeout)
            if info.alive:
                return info, False
            self._forget(info)
            return self._start(timeout, persist), True

    def ensure(self, *, timeout: float = BOOT_TIMEOUT_S) -> tuple[GuestInfo, str | None]:
        """The attach path: (info of a live shared guest, why the previous one had to be replaced or None).

        The replacement is persistent, unless the dead shared guest was tied to this very process."""
        info = self._current(timeout)
        if info.alive:
            return info, None
        with self._locked():
            again = self._compatible(self.info())
            if again.alive:
                return again, None
            if not self.wanted():  # `down` ran meanwhile
                raise VcanError(f"the shared guest on {self.channel} was stopped")
            meta = self._meta() or {}
            tied_here = meta.get("persist") is False and meta.get("started_by") == os.getpid()
            self._forget(again)
            return self._start(timeout, persist=not tied_here), again.reason or again.state

    def down(self, *, grace: float = DOWN_GRACE_S) -> GuestInfo | None:
        """Stop the shared guest (its jobs get SIGTERM, then SIGKILL), remove its state; its last info."""
        if not self.folder.exists():
            return None
        with self._locked():
            if not self.folder.exists():
                return None
            info = self.info()
            meta = self._meta() or {}
            if _guest_running(info.pid, str(meta.get("umid", ""))):
                with contextlib.suppress(OSError):
                    (self.folder / "halt").touch()
                deadline = time.monotonic() + grace
                while _guest_running(info.pid, str(meta.get("umid", ""))) and time.monotonic() < deadline:
                    time.sleep(0.05)
                deadline = time.monotonic() + 1.0  # let attached clients read their jobs' status
                while any(self.jobs.glob("*/status")) and time.monotonic() < deadline:
                    time.sleep(0.05)
            self._forget(info)
            return info

    def _forget(self, info: GuestInfo) -> None:
        """Kill what is left of a shared guest and remove its state folder."""
        meta = self._meta() or {}
        umid = str(meta.get("umid", ""))
        _kill_guest(info.pid or (_find_guest(umid, timeout=0.0) if umid else None), umid)
        shutil.rmtree(self.folder, ignore_errors=True)
        reaper = _reapers.pop(self.folder, None)
        if reaper is not None:
            reaper.done()

    def _wait_ready(self, timeout: float) -> GuestInfo:
        deadline = time.monotonic() + timeout
        while True:
            info = self.info()
            if info.state != "booting" or time.monotonic() >= deadline:
                return info
            time.sleep(0.02)

    def _write_meta(self, meta: Mapping[str, object]) -> None:
        post_json(self.meta, dict(meta))

    def _start(self, timeout: float, persist: bool) -> GuestInfo:
        kernel = prepare()
        shim = xstate_shim()
        mem = _guest_mem()
        if re.search(r"\s", str(self.folder)):
            raise VcanError(f"the shared guest folder {self.folder} contains white space; "
                            f"set {_ROOT_VAR} to a plain path")
        self.folder.mkdir(parents=True, mode=0o700)
        self.jobs.mkdir(mode=0o700)
        modroot = self.boot / "modroot" / "lib" / "modules"
        modroot.mkdir(parents=True)
        (modroot / kernel.version).symlink_to(kernel.module_dir)
        init = self.boot / "init.sh"
        init.write_text(shared_guest_init_script(kernel=kernel, channel=self.channel, folder=self.boot,
                                          state=self.folder, agent=_AGENT))
        init.chmod(0o755)
        umid = f"bus_defs-bench-{self.channel}-{secrets.token_hex(3)}"
        meta = {"channel": self.channel, "umid": umid, "pid": None, "started": time.time(),
                "kernel": kernel.version, "mem": mem, "started_by": os.getpid(), "persist": persist}
        self._write_meta(meta)
        reaper = None if persist else Reaper(self.folder, umid)
        try:
            self._launch(_kernel_cmdline(kernel, self.boot, init, [], umid=umid), _uml_env(self.boot, shim))
            meta["pid"] = _find_guest(umid)
            if meta["pid"] is None:
                raise VcanError(self._failure("its linux.uml process did not start"))
            self._write_meta(meta)
            if reaper is not None:
                reaper.guest_started(int(meta["pid"]))  # type: ignore[arg-type]
                _reapers[self.folder] = reaper
            info = self._wait_ready(timeout)
            if not info.alive:
                raise VcanError(self._failure(info.reason or f"not ready within {timeout:g} s"))
            return info
        except BaseException:
            self._forget(self.info())
            if reaper is not None:
                reaper.done()
            raise

    def _launch(self, cmdline: Sequence[str], env: Mapping[str, str]) -> None:
        """Start linux.uml detached: ``setsid -f`` forks, so it is nobody's child here (no zombie)."""
        setsid = shutil.which("setsid", path=SETUP_PATH) or "setsid"
        pin = LOCKSTEP.resolved()  # one host CPU, the CPU chosen here (docs/vcan.md, "One host CPU a guest")
        with open(self.boot / "linux.uml.log", "ab") as log:
            subprocess.run([setsid, "-f", *cmdline], env=dict(env), stdin=subprocess.DEVNULL, stdout=log,
                           stderr=subprocess.STDOUT, check=False, timeout=30,
                           preexec_fn=pin.preexec if pin.applies() else None)

    def _failure(self, why: str) -> str:
        step = ""
        with contextlib.suppress(OSError):
            step = (self.boot / "setup-failed").read_text(errors="replace").strip()
        details = _tail(self.boot / "setup.log") if step else ""
        details = details or _tail(self.folder / "agent.log") or _tail(self.boot / "linux.uml.log")
        what = f"could not set up the bus ({step})" if step else f"did not come up: {why}"
        return f"the shared guest on {self.channel} {what}" + (f":\n{details}" if details else "")

    # -- jobs --------------------------------------------------------------------------------

    def submit(
        self,
        argv: Sequence[str],
        *,
        env: Mapping[str, str],
        cwd: str,
        tty_size: os.terminal_size | None = None,
        lease_s: float | None = None,
    ) -> FolderJob:
        """Run ``argv`` on this shared guest's bus in ``cwd`` with exactly ``env`` (plus the guest marker)."""
        if not self.alive():
            info = self.info()
            if info.state == "absent":
                raise VcanError(f"no shared guest on {self.channel}: run `acldt vcan up --channel {self.channel}`")
            raise VcanError(f"the shared guest on {self.channel} is {info.state} ({info.reason})")
        for bad in ("/proc", "/sys", "/dev"):
            if cwd == bad or cwd.startswith(bad + "/"):
                raise VcanError(f"cannot run in {cwd}: inside the guest, {bad} is the guest's own")
        job_env = {k: v for k, v in env.items() if "=" not in k and "\0" not in k + v}
        job_env[GUEST_ENV_MARKER] = self.channel
        try:
            return FolderJob(self.jobs, argv, env=job_env, cwd=cwd, tty_size=tty_size, lease_s=lease_s,
                             alive=self._why_not_alive)
        except OSError as exc:  # e.g. `down` removed the folder just now
            raise VcanError(f"could not hand the job to the shared guest on {self.channel}: {exc}") from None
