"""The shared guest's agent: it runs inside a User-Mode Linux guest and executes jobs on its bus.

The guest's init starts it (``python -I agent.py STATE CHANNEL``) once the vcan link is up. It uses
the standard library only: it is run as a script, by path, isolated (no ``sys.path`` entry for the
project). Its file transport (atomic writes, flag files, the heartbeat, the lease watcher) is the
project's one, ``bus_defs/mailbox.py``, itself standard library only, loaded by its path
(:data:`MAILBOX_PATH`, beside this package in the source tree and in an installed one).

The job channel is the state folder ``STATE`` on the host's disk, seen through hostfs (regular
files only: FIFOs do not work through hostfs; a host file created or replaced is seen at its next
lookup, since hostfs keeps no negative or stale dentries — measured: 2-6 ms). Protocol
(docs/vcan.md, "The shared guest"):

* ``STATE/jobs/<id>/`` appears atomically (the client writes it under a dot name, then renames it).
  ``job.json`` holds ``argv``, ``env``, ``cwd``, ``lease_s`` and ``tty`` (``null`` or
  ``{"rows", "cols"}``). The agent runs the command in a session of its own, stdin ``/dev/null``,
  stdout and stderr into the folder's ``stdout`` and ``stderr`` files (hostfs writes go through to
  the host file at once, so the client streams them as they grow) — or, with ``tty``, on a
  pseudo-terminal whose output goes to ``stdout`` and whose input arrives as numbered files in
  ``in/`` (``<n>`` data, ``<n>.winch`` a new "rows cols").
* ``status`` (the exit status: the command's, 128+N after signal N, 127 not found, 126 not
  executable) is written last, atomically, after any process left in the job's session is killed.
* ``cancel`` (a signal number) from the client: the job's process group gets that signal, and
  SIGKILL after :data:`CANCEL_GRACE_S`. ``lease``: the client renews its mtime every 0.5 s; a job
  whose lease has not changed for ``lease_s`` (+1 s: hostfs shows whole seconds) is killed (its
  client is gone, even SIGKILLed), and a finished job's folder whose lease expired is removed.
* ``STATE/heartbeat`` (JSON: time, running jobs) is rewritten every :data:`HEARTBEAT_S`;
  ``STATE/ready`` once, when the agent runs. ``STATE/halt`` asks it to stop every job and return
  (the init then syncs and halts the guest).
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import json
import os
import select
import shutil
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path
from types import ModuleType

#: The job protocol's version; a client refuses a shared guest that speaks another one.
PROTOCOL = 1
POLL_S = 0.025  # how often the jobs folder is looked at (the attach latency's share)
POLICE_S = 0.1  # how often cancel files, leases and the halt request are
HEARTBEAT_S = 0.5
CANCEL_GRACE_S = 3.0  # after a cancel signal, how long before SIGKILL
HALT_GRACE_S = 2.0  # on halt: SIGTERM, then SIGKILL after this
TTY_POLL_S = 0.02  # terminal input poll (keystroke latency share)
_PR_SET_CHILD_SUBREAPER = 36


#: The file transport (bus_defs/mailbox.py): acldt_opt/bus_host/uml/agent.py → the folder holding both packages.
MAILBOX_PATH = Path(__file__).resolve().parents[3] / "bus_defs" / "mailbox.py"


def _load_mailbox() -> ModuleType:
    """``bus_defs/mailbox.py`` loaded by its path (``python -I``: the project is not importable here)."""
    spec = importlib.util.spec_from_file_location("_acldt_agent_mailbox", MAILBOX_PATH)
    if spec is None or spec.loader is None:
        raise ImportError(f"the file transport {MAILBOX_PATH} cannot be loaded")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


mailbox = _load_mailbox()


def log(message: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} agent: {message}", flush=True)


def post_status(folder: Path, status: int) -> None:
    """A job's exit status, whole (not durably: what the agent writes is worthless after a crash of the guest)."""
    mailbox.write_atomic(folder / "status", f"{status}\n", durable=False)


def exit_status(wait_status: int) -> int:
    code = os.waitstatus_to_exitcode(wait_status)
    return 128 - code if code < 0 else code


def kill_session(leader: int, sig: int = signal.SIGKILL) -> int:
    """Send ``sig`` to every process whose session or process group is ``leader``'s; how many."""
    hit = 0
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        with contextlib.suppress(OSError, ValueError, IndexError):
            stat = Path(entry.path, "stat").read_text()
            fields = stat[stat.rfind(")") + 2:].split()
            if fields[0] != "Z" and leader in (int(fields[2]), int(fields[3])):
                os.kill(int(entry.name), sig)
                hit += 1
    return hit


class Lease:
    """A client's lease, judged by the guest's monotonic clock only.

    The client renews the file's mtime every 0.5 s; the guest sees mtimes to the second, so a live
    client changes the value the guest sees at least once a second. The lease has expired when it
    has not changed for ``lease_s`` + 1 s. (Comparing the mtime, a host time, with the guest's
    wall clock would not do: that clock was measured 0.26 s behind the host's on a loaded host,
    and a clock ahead would kill live jobs.)
    """

    def __init__(self, path: Path, lease_s: float) -> None:
        self.path, self.lease_s = path, lease_s
        self.watch = mailbox.HeartbeatWatcher(lease_s + 1.0, initial=None)  # the mtime, judged by change

    def expired(self) -> bool:
        try:
            mtime = os.stat(self.path).st_mtime
        except FileNotFoundError:
            return True
        return self.watch.stale(mtime)


class TtyRelay(threading.Thread):
    """A terminal job: pty output → ``stdout`` file; ``in/`` files → pty input (and window size)."""

    def __init__(self, master: int, folder: Path) -> None:
        super().__init__(name="tty-relay", daemon=True)
        self.master, self.folder, self.stop = master, folder, threading.Event()
        self.out = open(folder / "stdout", "ab", buffering=0)  # noqa: SIM115 - closed in run()

    def _input(self) -> None:
        try:
            names = sorted(n for n in os.listdir(self.folder / "in") if not n.startswith("."))
        except OSError:
            return
        for name in names:
            path = self.folder / "in" / name
            with contextlib.suppress(OSError):
                data = path.read_bytes()
                if name.endswith(".winch"):
                    rows, cols = (int(x) for x in data.split())
                    fcntl.ioctl(self.master, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
                else:
                    view = memoryview(data)
                    while view:
                        view = view[os.write(self.master, view):]
                path.unlink()

    def run(self) -> None:
        try:
            while True:
                ready, _, _ = select.select([self.master], [], [], TTY_POLL_S)
                if ready:
                    try:
                        data = os.read(self.master, 65536)
                    except OSError:  # EIO: no process has the terminal open any more
                        return
                    if not data:
                        return
                    self.out.write(data)
                elif self.stop.is_set():
                    return
                self._input()
        finally:
            self.out.close()


class Job:
    """One running command (agent side)."""

    def __init__(self, jid: str, folder: Path, spec: dict) -> None:
        self.id, self.folder, self.spec = jid, folder, spec
        self.lease = Lease(folder / "lease", float(spec.get("lease_s", 5.0)))
        self.cancel = mailbox.Flag(folder / "cancel")  # the client's: a signal number
        self.pid = 0
        self.started = time.monotonic()
        self.cancel_sent: float | None = None
        self.relay: TtyRelay | None = None
        self.proc: subprocess.Popen | None = None

    def summary(self) -> dict:
        return {"id": self.id, "pid": self.pid, "argv": self.spec["argv"][:16],
                "running_s": round(time.monotonic() - self.started, 1),
                "tty": bool(self.spec.get("tty")), "cancelled": self.cancel_sent is not None}


def _check_spec(spec: object) -> dict:
    if not isinstance(spec, dict):
        raise ValueError("job.json is not an object")
    argv, env, cwd = spec.get("argv"), spec.get("env"), spec.get("cwd")
    if not (isinstance(argv, list) and argv and all(isinstance(a, str) for a in argv)):
        raise ValueError("argv must be a non-empty list of strings")
    if not (isinstance(env, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in env.items())):
        raise ValueError("env must map strings to strings")
    if not isinstance(cwd, str):
        raise ValueError("cwd must be a string")
    return spec


def _make_controlling_tty() -> None:  # pragma: no cover - runs in the child
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


class Agent:
    def __init__(self, state: Path, channel: str) -> None:
        self.state, self.channel = state, channel
        self.jobs_dir = state / "jobs"
        self.halt_flag = mailbox.Flag(state / "halt")
        self.beats = mailbox.Heartbeat(state / "heartbeat", {
            "time": 0.0, "protocol": PROTOCOL, "agent_pid": os.getpid(), "started": time.time(),
            "channel": channel, "jobs": []}, counter=None)
        self.running: dict[int, Job] = {}  # pid → job
        self.finished: dict[str, Lease] = {}  # status written, folder still there
        self.failed: dict[str, Lease] = {}
        self.t0 = self.beats.fields["started"]
        self.last_beat = 0.0
        self.changed = False  # a job started or ended: the heartbeat says so at once
        self.last_police = 0.0

    # -- jobs --------------------------------------------------------------------------------

    def _known(self) -> set[str]:
        return {j.id for j in self.running.values()} | set(self.finished) | set(self.failed)

    def scan(self) -> None:
        try:
            names = os.listdir(self.jobs_dir)
        except OSError:
            return
        known = self._known()
        for name in sorted(names):
            if name.startswith(".") or name in known:
                continue
            try:
                self.start(name)
            except Exception as exc:  # noqa: BLE001 - one bad job must not stop the agent
                log(f"job {name}: could not start: {exc!r}")
                self.failed[name] = Lease(self.jobs_dir / name / "lease", 5.0)
                with contextlib.suppress(OSError):
                    with open(self.jobs_dir / name / "stderr", "ab") as err:
                        err.write(f"acldt vcan: the shared guest could not start the job: {exc}\n".encode())
                    post_status(self.jobs_dir / name, 125)

    def start(self, jid: str) -> None:
        folder = self.jobs_dir / jid
        spec = _check_spec(json.loads((folder / "job.json").read_text()))
        job = Job(jid, folder, spec)
        argv, tty = spec["argv"], spec.get("tty")
        err = open(folder / "stderr", "ab", buffering=0)  # noqa: SIM115
        try:
            if tty:
                master, slave = os.openpty()
                fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", int(tty["rows"]), int(tty["cols"]), 0, 0))
                try:
                    job.proc = subprocess.Popen(argv, cwd=spec["cwd"], env=spec["env"], stdin=slave, stdout=slave,
                                                stderr=slave, start_new_session=True,
                                                preexec_fn=_make_controlling_tty)
                except BaseException:
                    os.close(master)
                    raise
                finally:
                    os.close(slave)
                job.relay = TtyRelay(master, folder)
                job.relay.start()
            else:
                with open(folder / "stdout", "ab", buffering=0) as out:
                    job.proc = subprocess.Popen(argv, cwd=spec["cwd"], env=spec["env"], stdin=subprocess.DEVNULL,
                                                stdout=out, stderr=err, start_new_session=True)
        except (FileNotFoundError, PermissionError, NotADirectoryError) as exc:
            where = "working folder" if exc.filename == spec["cwd"] else "command"
            err.write(f"acldt vcan: {where} {exc.filename or argv[0]}: {exc.strerror}\n".encode())
            err.close()
            self.failed[jid] = job.lease
            post_status(folder, 127 if isinstance(exc, FileNotFoundError) else 126)
            return
        err.close()
        job.pid = job.proc.pid
        self.running[job.pid] = job
        self.changed = True
        log(f"job {jid}: pid {job.pid}: {' '.join(argv)[:200]}")

    def finish(self, job: Job, status: int) -> None:
        # Whatever the command left behind: its process group at once (one call); a terminal
        # job's shell puts its jobs in groups of their own, so its whole session (a /proc scan).
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(job.pid, signal.SIGKILL)
        if job.relay is not None:
            kill_session(job.pid)
            job.relay.stop.set()
            job.relay.join(timeout=2)
            with contextlib.suppress(OSError):
                os.close(job.relay.master)
        if job.proc is not None:
            job.proc.returncode = status  # reaped by us, not by Popen
        with contextlib.suppress(OSError):  # the folder may be gone (client or `down` removed it)
            post_status(job.folder, status)
        self.finished[job.id] = job.lease
        self.changed = True
        log(f"job {job.id}: exit status {status}")

    def reap(self) -> None:
        """Collect every exited child: our jobs, and orphans reparented to us (we are a subreaper)."""
        while True:
            try:
                pid, wait_status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            job = self.running.pop(pid, None)
            if job is not None:
                self.finish(job, exit_status(wait_status))

    def police(self) -> None:
        """Cancel requests, expired leases, vanished folders of running jobs."""
        now = time.time()
        for job in list(self.running.values()):
            if job.cancel_sent is not None:
                if now - job.cancel_sent > CANCEL_GRACE_S:
                    kill_session(job.pid)
                continue
            sig = None
            try:
                text = job.cancel.read()
                if text is not None:
                    sig = int(text.strip() or signal.SIGTERM)
                    why = f"cancelled by its client (signal {sig})"
            except (OSError, ValueError):
                text, sig, why = "", signal.SIGTERM, "cancelled by its client"
            if text is None:
                if not job.folder.exists():
                    sig, why = signal.SIGKILL, "its folder is gone"
                elif job.lease.expired():
                    sig, why = signal.SIGKILL, f"its client's lease expired ({job.lease.lease_s:g} s)"
            if sig is not None:
                log(f"job {job.id}: {why}")
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(job.pid, sig)
                job.cancel_sent = now

    def collect_garbage(self) -> None:
        """Forget jobs whose folder the client removed; remove those whose client is gone."""
        for done in (self.finished, self.failed):
            for jid, lease in list(done.items()):
                folder = self.jobs_dir / jid
                if not folder.exists():
                    del done[jid]
                elif lease.expired():
                    shutil.rmtree(folder, ignore_errors=True)

    # -- the loop ----------------------------------------------------------------------------

    def heartbeat(self) -> None:
        now = time.time()
        self.beats.beat(time=now, jobs=[j.summary() for j in self.running.values()])
        self.last_beat, self.changed = now, False

    def halt(self) -> None:
        log("halt requested: stopping every job")
        for job in self.running.values():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(job.pid, signal.SIGTERM)
        deadline = time.monotonic() + HALT_GRACE_S
        while self.running and time.monotonic() < deadline:
            self.reap()
            time.sleep(POLL_S)
        for job in self.running.values():
            kill_session(job.pid)
        deadline = time.monotonic() + HALT_GRACE_S
        while self.running and time.monotonic() < deadline:
            self.reap()
            time.sleep(POLL_S)

    def _tick(self, woken: bool) -> bool:
        """One turn of the loop; False once a halt was asked for."""
        if woken:
            self.reap()
        self.scan()
        now = time.monotonic()
        if now - self.last_police >= POLICE_S:
            self.last_police = now
            if self.halt_flag.is_set():
                return False
            self.reap()  # in case a SIGCHLD was missed
            self.police()
        if time.time() - self.last_beat >= HEARTBEAT_S:
            self.heartbeat()
            self.collect_garbage()
        elif self.changed:
            self.heartbeat()
        return True

    def run(self) -> int:
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None).prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
        # SIGCHLD wakes the loop at once (reaping needs no polling); new jobs are polled for.
        wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        signal.signal(signal.SIGCHLD, lambda *_: None)
        signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
        self.jobs_dir.mkdir(exist_ok=True)
        self.heartbeat()
        mailbox.post_json(self.state / "ready", {"agent_pid": os.getpid(), "time": time.time(),
                                                 "kernel": os.uname().release, "protocol": PROTOCOL}, durable=False)
        log(f"ready on {self.channel}")
        woken, serving = False, True
        while serving:
            try:
                serving = self._tick(woken)
            except Exception as exc:  # noqa: BLE001 - keep serving; the log says what went wrong
                log(f"error: {exc!r}")
                time.sleep(0.5)
            woken = bool(select.select([wake_r], [], [], POLL_S)[0])
            if woken:
                with contextlib.suppress(BlockingIOError):
                    while os.read(wake_r, 512):
                        pass
        self.halt()
        log("halted")
        return 0


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: agent.py STATE CHANNEL", file=sys.stderr)
        return 2
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    return Agent(Path(argv[0]), argv[1]).run()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
