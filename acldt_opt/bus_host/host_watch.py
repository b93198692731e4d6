"""What the host does to a real-time guest: its scheduling on the host, and the host's stalls.

The whole bench of a real-time run shares the one CPU of a User-Mode Linux guest, and the guest is
itself a few ordinary processes of the host. Two things outside the guest can then make commands
late, and no scheduling inside it can help: the host running other work on the guest's CPU (the
guest's processes wait on the host's run queue), and the hypervisor taking the host's CPUs away
(steal time). Both are measured here, on the host, so that an invalid real-time run can say whose
fault it was (docs/timing.md, TIME-11 and TIME-12):

* :class:`HostScheduling` puts the guest on the host's SCHED_FIFO at a low real-time priority,
  pinned to one CPU, before the guest's kernel starts (every process it forks inherits both);
  where the host does not permit it the guest runs under the normal policy and the report says so.
* :class:`HostTimeline` samples, every :data:`SAMPLE_S`, the host's steal time (``/proc/stat``),
  how long the guest's processes waited for a host CPU (``/proc/<pid>/schedstat``) and whether one
  of them was blocked in the host's I/O (state ``D`` in ``/proc/<pid>/stat``: a hostfs write the
  host's disk holds up, memory reclaim), into a text file the guest can read (its root file system
  is the host's).
* :func:`host_during` reads that file for the wall-clock window of one run and summarises it:
  totals, the worst :data:`WINDOW_S` window and where it was, and every stretch of the run in which
  a window took at least :data:`STALL_MS` from the guest (``stalls``: what a late command is held
  against, :func:`acldt_opt.bench.load.cause`). It reads no clock: pure but for the file. The
  kernel books a wait when it ends (the process runs again), so one long stall shows up whole in the
  window where it ended.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import os
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

__all__ = ["HOST_TIMELINE_ENV", "LOCKSTEP", "SAMPLE_S", "STALL_MS", "WINDOW_S", "HostScheduling", "HostTimeline",
           "fifo_guest_cpus", "pinned_guests",
           "host_during", "kernel_rt_throttled", "summarise"]

#: The environment variable that names the timeline file inside the guest.
HOST_TIMELINE_ENV: Final = "ACLDT_HOST_TIMELINE"
#: How often the timeline samples the host (s).
SAMPLE_S: Final = 0.005
#: The window of the worst stall: about ten cycles, the time a stall needs to make commands late.
WINDOW_S: Final = 0.1
#: A host stall: more than this (ms) of the guest waiting for a host CPU, stolen by the hypervisor or
#: blocked in the host's I/O within one :data:`WINDOW_S` window (ten cycles). The plant's deadline
#: leaves a command ~8 ms; a host that takes a fifth of ten cycles from a guest that needs a third of
#: its CPU makes several of them late, where a quiet host's worst window is 1-5 ms (docs/timing.md TIME-12).
STALL_MS: Final = 20.0
#: The guest's real-time priority on the host: above every normal process, below the host's own
#: real-time threads (migration, watchdogs at 99) and well below what a node uses inside the guest.
HOST_PRIORITY: Final = 10
_TICK_S: Final = 1.0 / os.sysconf("SC_CLK_TCK")  # /proc/stat counts in these
_RESCAN_EVERY: Final = 20  # samples between re-reading the guest's process tree


@dataclass(frozen=True)
class HostScheduling:
    """How the guest is to run on the host: SCHED_FIFO at ``priority`` pinned to ``cpu`` (chosen by
    :meth:`target_cpu` when not given), or under the normal policy (``fifo=False``), pinned to one
    CPU all the same with ``pin`` (a lockstep guest: :data:`LOCKSTEP`)."""

    fifo: bool = True
    priority: int = HOST_PRIORITY
    cpu: int | None = None
    pin: bool = False

    def target_cpu(self) -> int:
        """The CPU given, else the best this process may use, ties to the highest. A real-time
        guest: one that no other real-time guest holds, else the last (two guests pinned to one
        core would share its real-time budget, 950 ms a second, and wait for each other while the
        other core has room). A pinned lockstep guest: one no real-time guest holds, with the
        fewest guests pinned to it."""
        if self.cpu is not None:
            return self.cpu
        allowed = sorted(os.sched_getaffinity(0))
        held = fifo_guest_cpus()
        if self.fifo:
            free = [c for c in allowed if c not in held]
            return max(free) if free else max(allowed)
        pinned = pinned_guests()
        return min(allowed, key=lambda c: (c in held, pinned.get(c, 0), -c))

    def resolved(self) -> HostScheduling:
        """This scheduling with its CPU chosen now, in the parent (the child between fork and exec
        must not scan ``/proc``)."""
        return self if self.cpu is not None or not self.applies() else dataclasses.replace(self, cpu=self.target_cpu())

    def applies(self) -> bool:
        """SCHED_FIFO or a pin is asked for and this process may use two CPUs or more: on a host of
        one, a real-time guest pinned to it would leave the host nothing when the kernel does not
        throttle real-time tasks (``sched_rt_runtime_us`` -1), and a pin changes nothing."""
        return (self.fifo or self.pin) and len(os.sched_getaffinity(0)) >= 2

    def preexec(self) -> None:  # pragma: no cover - runs in the child between fork and exec
        """In the child before exec: pin (and raise, SCHED_FIFO); silently left as it is where not
        permitted (:meth:`describe` then reports what the child got)."""
        if not self.applies():
            return
        with contextlib.suppress(OSError):  # the CPU chosen by resolved(); no /proc scan in the child
            os.sched_setaffinity(0, {self.cpu if self.cpu is not None else max(os.sched_getaffinity(0))})
        if self.fifo:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))

    @staticmethod
    def describe(pid: int) -> str:
        """What process ``pid`` runs under: e.g. ``SCHED_FIFO 10 on CPU 1`` or ``normal on CPUs 0-1``."""
        try:
            policy, cpus = os.sched_getscheduler(pid), sorted(os.sched_getaffinity(pid))
            prio = os.sched_getparam(pid).sched_priority
        except OSError as exc:
            return f"unknown ({exc.strerror})"
        where = f"CPU {cpus[0]}" if len(cpus) == 1 else f"CPUs {cpus[0]}-{cpus[-1]}"
        return f"SCHED_FIFO {prio} on {where}" if policy == os.SCHED_FIFO else f"normal on {where}"


def _guests() -> Iterable[tuple[int, int, frozenset[int]]]:
    """Every running guest kernel's processes (``linux.uml``): (pid, policy, CPUs it may use)."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        pid = int(entry)
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
                stat = f.read()
            if stat[stat.find("(") + 1:stat.rfind(")")] != "linux.uml":
                continue
            yield pid, os.sched_getscheduler(pid), frozenset(os.sched_getaffinity(pid))
        except OSError:
            continue


def pinned_guests() -> dict[int, int]:
    """How many running guests are pinned to each CPU (a guest: the ``linux.uml`` processes of one
    session, its kernel's and its processes' address spaces)."""
    sessions: dict[int, set[int]] = {}
    for pid, _, cpus in _guests():
        if len(cpus) == 1:
            with contextlib.suppress(OSError):
                sessions.setdefault(next(iter(cpus)), set()).add(os.getsid(pid))
    return {cpu: len(s) for cpu, s in sessions.items()}


#: A lockstep guest's scheduling on the host: the normal policy, pinned to one CPU. A guest's kernel
#: and its processes are host processes that hand the one virtual CPU to each other at every system
#: call and switch; on two host CPUs each hand-over is a wake-up of the other CPU (in this machine's
#: own virtual machine, an interrupt between virtual CPUs). Measured: `acldt sil` in a one-shot guest
#: 85-87 s unpinned, 29-34 s pinned (alternated A/B); a campaign draw's lockstep run 2187 → 1495 ms (docs/vcan.md).
LOCKSTEP: Final = HostScheduling(fifo=False, pin=True)


def fifo_guest_cpus() -> set[int]:
    """The CPUs that a running real-time guest (a ``linux.uml`` process under SCHED_FIFO, pinned to
    one CPU) holds now."""
    return {next(iter(cpus)) for _, policy, cpus in _guests() if policy == os.SCHED_FIFO and len(cpus) == 1}


def _steal_ticks() -> int:
    with open("/proc/stat", encoding="ascii") as f:
        return int(f.readline().split()[8])


def _tree(root: int) -> list[int]:
    """``root`` and every process below it (``/proc/<pid>/task/<tid>/children``)."""
    out, i = [root], 0
    while i < len(out):
        pid = out[i]
        i += 1
        with contextlib.suppress(OSError):
            for tid in os.listdir(f"/proc/{pid}/task"):
                with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{tid}/children", encoding="ascii") as f:
                    out.extend(int(x) for x in f.read().split())
    return out


def _blocked(pids: Iterable[int]) -> bool:
    """Whether one of ``pids`` is in uninterruptible sleep (``D``: waiting for the host's I/O) now."""
    for pid in pids:
        with contextlib.suppress(OSError, IndexError):
            if Path(f"/proc/{pid}/stat").read_text(encoding="ascii").rsplit(")", 1)[1].split()[0] == "D":
                return True
    return False


def _waits_ns(pids: Iterable[int]) -> dict[int, int]:
    """Each live process's total time waiting on a run queue (ns, ``schedstat``'s second field)."""
    out = {}
    for pid in pids:
        with contextlib.suppress(OSError, ValueError, IndexError):
            out[pid] = int(Path(f"/proc/{pid}/schedstat").read_text(encoding="ascii").split()[1])
    return out


class HostTimeline:
    """A thread that writes, every :data:`SAMPLE_S`, one line ``t steal_ms wait_ms blocked_ms`` to
    ``path``: the wall-clock time, the host's steal time and the time the process tree of ``root`` (the
    guest) waited for a host CPU — the longest wait of any of its processes — both since the previous
    line, and the time since the previous line if one of them is blocked in the host's I/O now (a
    sampled estimate). The first line is ``# <scheduling>`` (:meth:`HostScheduling.describe`)."""

    def __init__(self, root: int, path: Path, *, period_s: float = SAMPLE_S) -> None:
        self.root, self.path, self.period_s = root, Path(path), period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="host-timeline", daemon=True)

    def start(self) -> HostTimeline:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)

    def _loop(self) -> None:
        with contextlib.suppress(OSError), open(self.path, "w", encoding="ascii", buffering=1) as out:
            out.write(f"# {HostScheduling.describe(self.root)}\n")
            pids, n = _tree(self.root), 0
            waits, steal, last = _waits_ns(pids), _steal_ticks(), time.time()
            while not self._stop.wait(self.period_s):
                n += 1
                if n % _RESCAN_EVERY == 0:
                    pids = _tree(self.root)
                now_waits, now_steal = _waits_ns(pids), _steal_ticks()
                # the guest has one CPU: the longest wait of its processes is the time it lost (a new
                # process counts from now; the sum would count the same stall once per runnable process)
                waited = min(max((w - waits.get(p, w) for p, w in now_waits.items()), default=0), 10**9)
                now = time.time()
                blocked = (now - last) * 1e3 if _blocked(pids) else 0.0
                out.write(f"{now:.4f} {(now_steal - steal) * _TICK_S * 1e3:.0f} {waited / 1e6:.3f} {blocked:.1f}\n")
                waits, steal, last = now_waits, now_steal, now


def summarise(rows: Sequence[tuple[float, ...]], t0: float, t1: float, scheduling: str = "?",
              window_s: float = WINDOW_S, stall_ms: float = STALL_MS) -> dict[str, Any]:
    """The host during ``[t0, t1]`` from timeline rows (t, steal_ms, wait_ms[, blocked_ms]): totals, the
    worst ``window_s`` of all three and where it began (s after ``t0``), the largest gap between samples,
    and ``stalls``: the stretches ``[from_s, to_s, ms]`` (s after ``t0``, merged where they overlap) in
    which a window took at least ``stall_ms``. A wait is booked when it ends, so a stretch reaches back
    from the sample that booked it by the window or by the time booked, whichever is longer."""
    inside = [(r[0], r[1], r[2], r[3] if len(r) > 3 else 0.0) for r in rows if t0 <= r[0] <= t1]
    worst, worst_at, j, acc = 0.0, None, 0, 0.0
    stalls: list[list[float]] = []
    for t, s, w, b in inside:  # two pointers over the window that ends at this sample
        acc += s + w + b
        while inside[j][0] <= t - window_s:
            acc -= sum(inside[j][1:])
            j += 1
        if acc > worst:
            worst, worst_at = acc, inside[j][0] - t0
        if acc >= stall_ms:
            lo, hi = t - t0 - max(window_s, acc / 1e3), t - t0
            if stalls and lo <= stalls[-1][1]:
                stalls[-1][1], stalls[-1][2] = hi, max(stalls[-1][2], acc)
            else:
                stalls.append([lo, hi, acc])
    gaps = [b[0] - a[0] for a, b in zip(inside, inside[1:])]
    return {"measured": bool(inside), "scheduling": scheduling, "samples": len(inside),
            "steal_ms": round(sum(r[1] for r in inside), 1), "guest_wait_ms": round(sum(r[2] for r in inside), 1),
            "io_blocked_ms": round(sum(r[3] for r in inside), 1),
            "worst_window_ms": round(worst, 1), "window_s": window_s,
            "worst_window_at_s": None if worst_at is None else round(worst_at, 3),
            "largest_sample_gap_ms": round(1e3 * max(gaps), 1) if gaps else None,
            "stalls": [[round(a, 3), round(b, 3), round(ms, 1)] for a, b, ms in stalls]}


#: what the kernel logs (once a boot) when it first throttles real-time tasks
RT_THROTTLED_LINE: Final = "RT throttling activated"


def kernel_rt_throttled(kmsg: str = "/dev/kmsg") -> bool | None:
    """Whether this kernel has throttled its real-time tasks since it booted (its log says so once),
    ``None`` where the log cannot be read. In a guest booted for one command it is that command's."""
    try:
        fd = os.open(kmsg, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        while True:
            try:
                record = os.read(fd, 8192)
            except BlockingIOError:  # the end of the log
                return False
            except OSError as exc:
                if exc.errno == errno.EPIPE:  # a record overwritten while reading: go on
                    continue
                return None
            if not record:
                return False
            if RT_THROTTLED_LINE.encode() in record:
                return True
    finally:
        os.close(fd)


def host_during(path: str | os.PathLike[str] | None, t0: float, t1: float) -> dict[str, Any]:
    """What the host did during ``[t0, t1]`` (wall clock), from the timeline at ``path``; ``measured``
    False (and why) where there is none (a native bus, a shared guest, no file)."""
    if not path:
        return {"measured": False, "why": f"no host timeline ({HOST_TIMELINE_ENV} unset: native bus or shared guest)"}
    try:
        lines = Path(path).read_text(encoding="ascii").splitlines()
    except OSError as exc:
        return {"measured": False, "why": f"host timeline {path}: {exc.strerror}"}
    scheduling = lines[0][2:] if lines and lines[0].startswith("# ") else "?"
    rows = []
    for line in lines:
        parts = line.split()
        if len(parts) in (3, 4) and not line.startswith("#"):
            with contextlib.suppress(ValueError):
                rows.append(tuple(float(x) for x in parts))
    out = summarise(rows, t0, t1, scheduling)
    out["guest_rt_throttled"] = kernel_rt_throttled()  # the guest's own kernel: the timeline's file is the guest's
    return out
