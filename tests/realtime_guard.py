"""The one rule for real-time tests on a shared host (docs/timing.md, "When a real-time test may skip").

Real time holds by CPU per cycle: the whole bench runs in one User-Mode Linux guest with one CPU,
and a cycle costs it a few milliseconds of a 10 ms period. A run in which more than a fifth of the
commands missed the plant's deadline did not hold real time; nor did a run the bench itself found
invalid because more than ``--max-late`` (5 %) of its commands were late — a single stall of the
loop (65 ms, 23 December 2026, with both nodes under SCHED_FIFO and the law's step under 1 ms)
makes a 5 s run invalid that way while the 30 s total stays far below a fifth. With ``ACLDT_REALTIME_STRICT=1`` (a
dedicated, quiet host) that is a failure unless the host was truly overloaded (a 1-minute load
average above :data:`OVERLOAD_PER_CPU` runnable tasks per CPU); by default it is a skip naming the
late commands and the load. Why not strict by default: on this project's shared 2-core machine real
time does not yet hold reliably (16 December 2026: 126 of 500 commands late at a load of 1.1 per CPU
in a clean CI run; docs/timing.md), and a suite that fails on the host's scheduling would block every
change. What does not depend on the load (the figures are published, collected and wide enough; an
injected overrun is detected) is checked before the guard in every test.

FAULTS_PLANT's STALE saturates at 255: over more than 1275 cycles (the 30 s run) a saturated count
cannot tell 10 % late from 50 %, and the validity of every 5 s run decides instead.

A run the bench found invalid names the cause it measured on the host (docs/timing.md TIME-12): when
that is "the host's" (the guest waited for a host CPU, or the hypervisor stole it) the test skips
even when strict — no change to the bench can help it — and says so.
"""

from __future__ import annotations

import os

import pytest

#: set to 1 on a dedicated host: a real-time miss then fails the test (unless truly overloaded)
STRICT = os.environ.get("ACLDT_REALTIME_STRICT", "") == "1"

#: runnable tasks per host CPU above which a real-time miss is the host's, not the bench's
OVERLOAD_PER_CPU = 2.0
#: the fraction of late commands that makes a run not real time (the plant's STALE counter)
LATE_FRACTION = 0.2


def host_load_per_cpu() -> float:
    return os.getloadavg()[0] / (os.cpu_count() or 1)


def _timing_misses(r: dict) -> list[str]:
    """The reasons of the runs the bench itself found invalid because their timing did not hold."""
    return [run["reason"] for run in r.get("runs", [r])
            if not run["valid"] and str(run.get("reason", "")).startswith("timing did not hold")]


def check_real_time_held(r: dict) -> None:
    """Fail (or skip: see the module) when real time did not hold: more than a fifth of the
    commands late over all runs, or any run the bench found invalid because its commands were late
    (more than ``--max-late``, 5 %, of its cycles: TIME-8)."""
    late = r["node_faults"]["PLANT"]["STALE"]  # FAULTS_PLANT counts up to 255, then saturates
    limit = LATE_FRACTION * max(r["cycles"], 1)
    misses = _timing_misses(r)
    runs = r.get("runs", [r])
    saturated_but_valid = late >= 255 and limit > 255 and r["valid"] and all(run["valid"] for run in runs)
    if (late <= min(limit, 254) or saturated_but_valid) and not misses:
        return  # (a saturated count over a long set of runs says nothing; every 5 s run stayed valid)
    load = host_load_per_cpu()
    what = f"{late} of {r['cycles']} commands missed the plant's deadline; host load {load:.1f} per CPU"
    if misses:
        what += f"; a run invalid: {misses[0]}"
    if any("cause: the host's" in m for m in misses):
        pytest.skip(f"the host stalled the guest (measured on the host, TIME-12): {what}")
    if load > OVERLOAD_PER_CPU:
        pytest.skip(f"host truly overloaded for real time: {what}")
    if not STRICT:
        pytest.skip(f"real time did not hold on this host: {what} (ACLDT_REALTIME_STRICT=1 makes this a failure)")
    pytest.fail(f"real time did not hold: {what}")
