"""The one rule for real-time tests on a shared host (docs/timing.md, "When a real-time test may skip").

Real time holds by CPU per cycle: the whole bench runs in one User-Mode Linux guest with one CPU,
and a cycle costs it a few milliseconds of a 10 ms period. A run in which more than a fifth of the
commands missed the plant's deadline is therefore a failure — unless the host itself was truly
overloaded: a 1-minute load average above :data:`OVERLOAD_PER_CPU` runnable tasks per CPU (the guest
then gets well under half a core). Only then does the test skip, naming the load.

FAULTS_PLANT's STALE saturates at 255: over more than 1275 cycles (the 30 s run) a saturated count
cannot tell 10 % late from 50 %, and the validity of every 5 s run decides instead.
"""

from __future__ import annotations

import os

import pytest

#: runnable tasks per host CPU above which a real-time miss is the host's, not the bench's
OVERLOAD_PER_CPU = 2.0
#: the fraction of late commands that makes a run not real time (the plant's STALE counter)
LATE_FRACTION = 0.2


def host_load_per_cpu() -> float:
    return os.getloadavg()[0] / (os.cpu_count() or 1)


def check_real_time_held(r: dict) -> None:
    """Fail (or, on a truly overloaded host, skip) when the run's commands were mostly late."""
    late = r["node_faults"]["PLANT"]["STALE"]  # FAULTS_PLANT counts up to 255, then saturates
    limit = LATE_FRACTION * max(r["cycles"], 1)
    if late <= min(limit, 254):
        return
    runs = r.get("runs", [r])
    if late >= 255 and limit > 255 and r["valid"] and all(run["valid"] for run in runs):
        return  # a saturated count over a long set of runs says nothing; every 5 s run stayed valid
    load = host_load_per_cpu()
    what = f"{late} of {r['cycles']} commands missed the plant's deadline; host load {load:.1f} per CPU"
    if load > OVERLOAD_PER_CPU:
        pytest.skip(f"host truly overloaded for real time: {what}")
    pytest.fail(f"real time did not hold: {what}")
