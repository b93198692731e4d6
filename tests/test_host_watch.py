"""What the host does to a real-time guest (acldt_opt/bus_host/host_watch.py, docs/timing.md TIME-11,
TIME-12): the timeline's summary, the cause a late run is given, the guest's scheduling on the host."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from acldt_opt.bench.load import HOST_STALL_MS, cause, judge, late_spans, merge_hosts
from acldt_opt.bus_host.host_watch import (
    LOCKSTEP,
    SAMPLE_S,
    HostScheduling,
    HostTimeline,
    fifo_guest_cpus,
    host_during,
    kernel_rt_throttled,
    pinned_guests,
    summarise,
)

LOAD = {"late_commands": 40, "late_allowed": 25.0, "late_saturated": False, "cycles": 500,
        "bus_frames_per_s": 2380.0, "nominal_frames_per_s": 2380.0, "faults_grown": {"FSW": {}, "PLANT": {}}}


def _rows(t0: float, n: int, stall_at: int | None = None, stall_ms: float = 0.0) -> list[tuple[float, float, float]]:
    """``n`` samples 5 ms apart from ``t0``, 0.1 ms waited each; ``stall_ms`` of waiting spread over the
    ten samples from ``stall_at``."""
    return [(t0 + SAMPLE_S * i, 0.0, 0.1 + (stall_ms / 10 if stall_at is not None and stall_at <= i < stall_at + 10
                                                else 0.0)) for i in range(n)]


def test_the_summary_finds_the_worst_window_and_where_it_began() -> None:
    rows = _rows(1000.0, 1000, stall_at=400, stall_ms=60.0)  # 5 s; 60 ms of waiting at 2.0-2.05 s
    h = summarise(rows, 1000.0, 1005.0, "SCHED_FIFO 10 on CPU 1")
    assert h["measured"] and h["samples"] == 1000 and h["scheduling"] == "SCHED_FIFO 10 on CPU 1"
    assert h["guest_wait_ms"] == pytest.approx(0.1 * 1000 + 60.0)
    assert h["worst_window_ms"] == pytest.approx(60.0 + 0.1 * 20, abs=0.2)  # the stall and the 0.1 ms around it
    assert 1.94 <= h["worst_window_at_s"] <= 2.0
    assert h["largest_sample_gap_ms"] == pytest.approx(5.0)
    # the window is the run's: a stall before it is not the run's
    assert summarise(rows, 1003.0, 1005.0)["worst_window_ms"] < 3.0


def test_a_late_run_is_the_hosts_fault_only_when_the_host_took_the_cpu() -> None:
    stalled = summarise(_rows(0.0, 1000, stall_at=100, stall_ms=HOST_STALL_MS + 5), 0.0, 5.0, "normal on CPUs 0-1")
    quiet = summarise(_rows(0.0, 1000), 0.0, 5.0, "SCHED_FIFO 10 on CPU 1")
    assert cause(stalled).startswith("the host's: it stalled the guest (worst 100 ms: 27 ms")
    assert cause(quiet).startswith("the bench's: the host gave the guest its CPU (worst 100 ms: 2")
    assert "guest SCHED_FIFO 10 on CPU 1" in cause(quiet)
    assert cause({"measured": False, "why": "no host timeline"}) == "cause not measured (no host timeline)"
    valid, reason = judge(True, "completed", LOAD, stalled)
    assert not valid and reason.startswith("timing did not hold") and "; cause: the host's" in reason
    assert judge(True, "completed", {**LOAD, "late_commands": 3}, stalled) == (True, "completed")
    # a run invalid for another reason is not given a timing cause
    assert "cause" not in judge(False, "flight software in FAULT", LOAD, stalled)[1]


def test_the_summary_lists_every_stretch_of_the_run_the_host_stalled() -> None:
    rows = _rows(0.0, 1000, stall_at=20, stall_ms=30.0) + _rows(5.0, 0)
    rows[600:610] = [(t, 0.0, w + 4.0) for t, _, w in rows[600:610]]  # a second stall at 3.0-3.05 s
    h = summarise(rows, 0.0, 5.0)
    assert len(h["stalls"]) == 2, h["stalls"]
    (a0, a1, ams), (b0, b1, bms) = h["stalls"]
    assert a0 < 0.1 < a1 < 0.3 and ams == pytest.approx(30.0 + 0.1 * 20, abs=0.2)
    assert b0 < 3.0 < b1 < 3.2 and bms >= HOST_STALL_MS
    assert summarise(_rows(0.0, 1000), 0.0, 5.0)["stalls"] == []


def test_late_commands_are_placed_in_time_from_the_plants_heartbeats() -> None:
    """Heartbeats every ten cycles (cycle, late so far, received): the late commands' stretches, cycle k
    at k·10 ms after the least delayed heartbeat; what the 8-bit count could not say, from the result."""
    beats = [(k, 0 if k < 110 else min(255, k - 100), 100.0 + 0.01 * k + (0.05 if k == 50 else 0.002))
             for k in range(10, 501, 10)]
    spans = late_spans(beats, total=300, cycles=500, t0=100.0, period_s=0.01)
    assert spans[0] == pytest.approx([1.002, 1.102, 10.0])
    assert sum(n for *_, n in spans) == 300 and spans[-1][2] == 300 - 255
    assert late_spans([], total=7, cycles=500, t0=0.0, period_s=0.01) == [[0.0, 5.0, 7.0]]
    assert late_spans([(10, 0, 0.1)], total=0, cycles=500, t0=0.0, period_s=0.01) == []
    # a heartbeat taken in late (a stalled guest, a busy tuner): its stretch reaches to when it was taken in
    assert late_spans([(10, 0, 0.102), (20, 5, 0.9)], total=5, cycles=30, t0=0.0, period_s=0.01) == [
        pytest.approx([0.102, 0.9, 5.0])]


def test_late_commands_are_the_hosts_only_where_the_host_stalled_when_they_were_late() -> None:
    """CI's stop 29: a 400 ms stall of the flight software at 1 s (50 commands late) and a 33 ms host
    stall at the run's start: the bench's, not the host's. A stall when they were late: the host's."""
    early = summarise(_rows(0.0, 1000, stall_at=0, stall_ms=33.0), 0.0, 5.0, "SCHED_FIFO 10 on CPU 1")
    at_1s = summarise(_rows(0.0, 1000, stall_at=200, stall_ms=300.0), 0.0, 5.0, "normal on CPUs 0-1")
    late = [[1.0, 1.1, 10.0], [1.1, 1.2, 10.0], [1.2, 1.3, 10.0], [1.3, 1.4, 10.0], [1.4, 1.5, 10.0]]
    load = {**LOAD, "late_commands": 50}
    assert cause(early).startswith("the host's")  # without the times, the worst window decides
    assert cause(early, load, late).startswith("the bench's: the host gave the guest its CPU (worst 100 ms: 3")
    assert cause(at_1s, load, late).startswith("the host's: it stalled the guest when the commands were late")
    # partly: 20 of 50 at a stall, 30 (more than the 25 allowed) elsewhere
    mixed = late[:2] + [[3.0, 3.1, 10.0], [3.1, 3.2, 10.0], [3.2, 3.3, 10.0]]
    assert "for 30 of the 50 late commands; the host's stalls explain 20" in cause(at_1s, load, mixed)
    valid, reason = judge(True, "completed", load, early, late)
    assert not valid and "; cause: the bench's" in reason
    merged = merge_hosts([early, at_1s])
    assert merged["stalls"] is None and cause(merged, load, late).startswith("the host's: it stalled the guest (")


def test_back_to_back_runs_sum_the_host_and_keep_the_worst_window() -> None:
    a = summarise(_rows(0.0, 1000, stall_at=100, stall_ms=30.0), 0.0, 5.0)
    b = summarise(_rows(10.0, 1000), 10.0, 15.0)
    m = merge_hosts([a, b])
    assert m["worst_window_ms"] == a["worst_window_ms"] and m["samples"] == 2000
    assert m["guest_wait_ms"] == pytest.approx(a["guest_wait_ms"] + b["guest_wait_ms"])


def test_no_timeline_is_said_not_measured(tmp_path: Path) -> None:
    assert host_during(None, 0.0, 1.0)["measured"] is False
    missing = host_during(tmp_path / "none", 0.0, 1.0)
    assert missing["measured"] is False and "No such file" in missing["why"]


def test_the_timeline_of_a_real_process_tree_is_written_and_read_back(tmp_path: Path) -> None:
    """On this host: a busy child and its parent, sampled for half a second."""
    child = subprocess.Popen([sys.executable, "-c", "import time\nt=time.time()\nwhile time.time()-t<2: pass"])
    try:
        path = tmp_path / "timeline"
        t0 = time.time()
        line = HostTimeline(os.getpid(), path).start()
        time.sleep(0.5)
        line.stop()
        h = host_during(path, t0, time.time())
    finally:
        child.kill()
        child.wait()
    assert h["measured"] and h["samples"] >= 20, h  # 100 expected; a loaded CI host is slower
    assert h["scheduling"].startswith(("normal on", "SCHED_FIFO")) and h["guest_wait_ms"] >= 0.0
    assert path.read_text().splitlines()[0].startswith("# ")


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root (or CAP_SYS_NICE) on this host")
def test_the_guest_runs_under_sched_fifo_pinned_to_one_cpu_and_its_children_inherit_both() -> None:
    sched = HostScheduling().resolved()  # the CPU chosen as a guest's is (another real-time guest may hold one)
    proc = subprocess.Popen(["sh", "-c", "sleep 5 & wait"], preexec_fn=sched.preexec)
    try:
        time.sleep(0.3)
        kids = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        want = f"SCHED_FIFO 10 on CPU {sched.target_cpu()}"
        assert HostScheduling.describe(proc.pid) == want
        assert kids and HostScheduling.describe(int(kids[0])) == want
    finally:
        proc.kill()
        proc.wait()
    normal = subprocess.Popen(["sleep", "5"], preexec_fn=HostScheduling(fifo=False).preexec)
    try:
        assert HostScheduling.describe(normal.pid).startswith("normal on")
    finally:
        normal.kill()
        normal.wait()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="a pin needs two CPUs to choose from")
def test_a_lockstep_guest_is_pinned_to_the_cpu_with_fewest_guests_under_the_normal_policy(tmp_path: Path) -> None:
    """TIME-14: every guest that is not a real-time one runs pinned to one host CPU under the normal
    policy (its kernel and its processes hand the one virtual CPU to each other: on one host CPU, no
    wake-up of another); the CPU is the one with the fewest guests pinned to it, not a real-time
    guest's; its children inherit the pin."""
    allowed = sorted(os.sched_getaffinity(0))
    before = pinned_guests()  # other sessions' guests may be pinned already
    first = LOCKSTEP.resolved()
    assert first.cpu in allowed and not first.fifo
    free = [c for c in allowed if c not in fifo_guest_cpus()]
    if free:
        assert before.get(first.cpu, 0) == min(before.get(c, 0) for c in free)
    fake = tmp_path / "linux.uml"
    fake.symlink_to("/bin/sleep")
    held = subprocess.Popen([str(fake), "30"], preexec_fn=first.preexec, start_new_session=True)
    kid = subprocess.Popen(["sh", "-c", "sleep 5 & wait"], preexec_fn=first.preexec)
    try:
        time.sleep(0.3)
        assert HostScheduling.describe(held.pid) == f"normal on CPU {first.cpu}"
        kids = Path(f"/proc/{kid.pid}/task/{kid.pid}/children").read_text().split()
        assert kids and HostScheduling.describe(int(kids[0])) == f"normal on CPU {first.cpu}"
        assert pinned_guests().get(first.cpu, 0) == before.get(first.cpu, 0) + 1
        second = LOCKSTEP.resolved()  # the other CPU now has fewer (unless other sessions' guests say otherwise)
        counts, free = pinned_guests(), [c for c in allowed if c not in fifo_guest_cpus()]
        if free:
            assert counts.get(second.cpu, 0) == min(counts.get(c, 0) for c in free)
    finally:
        for p in (held, kid):
            p.kill()
            p.wait()
    assert not HostScheduling(fifo=False).applies() and HostScheduling(fifo=False).resolved().cpu is None


@pytest.mark.skipif(os.geteuid() != 0 or len(os.sched_getaffinity(0)) < 2,
                    reason="SCHED_FIFO needs root, and a choice of CPU needs two")
def test_a_second_real_time_guest_takes_a_cpu_no_other_real_time_guest_holds(tmp_path: Path) -> None:
    """Two guests pinned to one core share its real-time budget and wait for each other: the second
    one's CPU is another (a stand-in named linux.uml, under SCHED_FIFO on the last CPU)."""
    allowed = sorted(os.sched_getaffinity(0))
    last, others = allowed[-1], fifo_guest_cpus()  # other sessions' real-time guests may hold CPUs already
    assert HostScheduling().target_cpu() == max([c for c in allowed if c not in others] or [last])
    fake = tmp_path / "linux.uml"
    fake.symlink_to("/bin/sleep")
    held = subprocess.Popen([str(fake), "30"], preexec_fn=HostScheduling(cpu=last).preexec)
    try:
        time.sleep(0.2)
        assert last in fifo_guest_cpus()
        chosen = HostScheduling().resolved()
        free = [c for c in allowed if c not in others | {last}]
        assert chosen.cpu == (max(free) if free else last)
        assert HostScheduling(cpu=last).resolved().cpu == last  # a CPU given is kept
        assert HostScheduling(fifo=False).resolved().cpu is None  # the normal policy pins nothing
    finally:
        held.kill()
        held.wait()
    assert last not in fifo_guest_cpus() - others


def test_a_late_run_in_a_guest_whose_kernel_throttled_its_real_time_tasks_says_so(tmp_path: Path) -> None:
    """The kernel logs "RT throttling activated" once a boot: the guest's log is read after the run
    (in a guest booted for the command, the command's), and a late run the host did not stall names it."""
    log = tmp_path / "kmsg"
    log.write_text("6,1,2,-;vcan: Virtual CAN interface driver\n")
    assert kernel_rt_throttled(str(log)) is False
    log.write_text("6,1,2,-;vcan: Virtual CAN interface driver\n4,2,3,-;sched: RT throttling activated\n")
    assert kernel_rt_throttled(str(log)) is True
    assert kernel_rt_throttled(str(tmp_path / "none")) is None
    rows = [(0.005 * i, 0.0, 0.5, 0.0) for i in range(1000)]
    h = summarise(rows, 0.0, 5.0, "SCHED_FIFO 10 on CPU 1")
    assert cause(h).startswith("the bench's: the host gave the guest its CPU (")
    h["guest_rt_throttled"] = True
    assert "the guest's kernel throttled its real-time tasks" in cause(h)
    assert merge_hosts([dict(h, guest_rt_throttled=False), h])["guest_rt_throttled"] is True
    h["worst_window_ms"] = 2 * HOST_STALL_MS  # the host's stall comes first: it is what the guest lost
    assert cause(h).startswith("the host's")


def test_time_blocked_in_the_hosts_io_counts_as_the_hosts(tmp_path: Path) -> None:
    """A guest process in state D (a hostfs write the host's disk holds up): the timeline's fourth column."""
    rows = [(0.005 * i, 0.0, 0.0, 5.0 if 200 <= i < 210 else 0.0) for i in range(1000)]
    path = tmp_path / "timeline"
    path.write_text("# normal on CPUs 0-1\n" + "".join(" ".join(f"{x:g}" for x in r) + "\n" for r in rows))
    h = host_during(path, 0.0, 5.0)
    assert h["io_blocked_ms"] == pytest.approx(50.0) and h["worst_window_ms"] == pytest.approx(50.0)
    assert cause(h).startswith("the host's") and "50 ms blocked" in cause(h)


def test_on_a_host_of_one_cpu_the_guest_is_not_made_real_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """A real-time guest pinned to a host's only CPU could leave the host nothing: it stays normal."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert not HostScheduling().applies() and not HostScheduling(fifo=False).applies()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert HostScheduling().applies()
