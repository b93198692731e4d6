"""Benchmark: what the guest's scheduling on the host does to real time (docs/timing.md TIME-11).

``python -m acldt_opt.bench.host_rt_benchmark [--pairs N] [--hog] [--json]``

Runs ``acldt sil --case 4 --point final --mode realtime --json`` in a User-Mode Linux guest of its
own, alternately with the guest under the host's normal policy (the baseline: how every guest ran
before) and under SCHED_FIFO pinned to one CPU (what a real-time run now gets), N pairs; both
record the host timeline, so each run says what the host took from it. ``--hog``: one CPU-bound
process runs on the host beside the bench throughout (a busy host). Prints each run (valid, late
commands, p99 and max |jitter|, the host's worst 100 ms and steal) and per arm the runs valid, the
median p99 |jitter| and its ratio to the baseline's. Figures only: nothing here is a pass/fail bound.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ..bus_host.host_watch import HostScheduling

ARMS = {"normal": HostScheduling(fifo=False), "fifo": HostScheduling()}
SIL = ("sil", "--case", "4", "--point", "final", "--mode", "realtime", "--json", "--quiet")


def one_run(arm: str, out: Path) -> dict[str, Any]:
    """One real-time run in a guest of its own under ``arm``'s host scheduling; its JSON (or an error)."""
    load = os.getloadavg()[0]
    with open(out, "w") as f:
        run = subprocess.run([sys.executable, "-c", _CHILD, arm, *SIL], stdout=f, stderr=subprocess.PIPE, text=True)
    rc = run.returncode
    try:
        r = json.loads(out.read_text())
    except ValueError:  # the run's own last words say why (e.g. no bench key: `acldt key init`)
        said = [line for line in run.stderr.splitlines() if line.strip()]
        return {"arm": arm, "rc": rc, "error": f"no JSON: {said[-1] if said else 'nothing on stderr'}", "load": load}
    jit = (r.get("timing") or {}).get("abs_jitter_us", {})
    host = r.get("host", {})
    return {"arm": arm, "rc": rc, "load": load, "valid": r["valid"], "late": r["load"]["late_commands"],
            "p99_jitter_us": jit.get("p99"), "max_jitter_us": jit.get("max"),
            "worst_window_ms": host.get("worst_window_ms"), "steal_ms": host.get("steal_ms"),
            "scheduling": host.get("scheduling"), "reason": r["reason"]}


#: the child: the host side of `acldt sil` with the arm's scheduling (the CLI takes fifo or normal for
#: the nodes and the guest together; here only the guest's changes)
_CHILD = """
import sys
from acldt_opt.bench.host_rt_benchmark import ARMS
from acldt_opt.bench.launcher import on_bus
argv = [sys.executable, "-m", "acldt_opt.cli", *sys.argv[2:]]
sys.exit(on_bus(argv, "vcan0", timeout=600, realtime=ARMS[sys.argv[1]]))
"""


def summary(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out = {}
    for arm in ARMS:
        mine = [r for r in rows if r["arm"] == arm and "error" not in r]
        p99 = [r["p99_jitter_us"] for r in mine if r["p99_jitter_us"] is not None]
        out[arm] = {"runs": len(mine), "valid": sum(r["valid"] for r in mine),
                    "median_p99_jitter_us": statistics.median(p99) if p99 else None,
                    "max_worst_window_ms": max((r["worst_window_ms"] or 0.0) for r in mine) if mine else None}
    base, new = out["normal"]["median_p99_jitter_us"], out["fifo"]["median_p99_jitter_us"]
    out["fifo"]["p99_ratio_to_normal"] = new / base if base and new is not None else None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m acldt_opt.bench.host_rt_benchmark", description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=3, help="alternating pairs of runs (default 3)")
    ap.add_argument("--hog", action="store_true", help="one CPU-bound process on the host beside the bench")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.hog else None
    rows: list[dict[str, Any]] = []
    try:
        with tempfile.TemporaryDirectory(prefix="acldt-host-rt-") as tmp:
            for i in range(args.pairs):
                for arm in ARMS:
                    t0 = time.monotonic()
                    r = one_run(arm, Path(tmp) / f"{arm}{i}.json")
                    rows.append(r)
                    if not args.json:
                        print(f"pair {i + 1} {arm:<6} load {r['load']:.2f}  " + (
                            r.get("error", "") or
                            f"{'valid' if r['valid'] else 'INVALID'} late {r['late']:>3}  p99 |jitter| "
                            f"{r['p99_jitter_us']:7.0f} us  max {r['max_jitter_us']:7.0f} us  host worst 100 ms "
                            f"{r['worst_window_ms']} ms, steal {r['steal_ms']} ms  ({r['scheduling']}; "
                            f"{time.monotonic() - t0:.0f} s)"), flush=True)
                    if "error" in r and len(rows) == 1:  # the first run could not fly: none will
                        print(f"host_rt_benchmark: stopped: the first run gave {r['error']}", file=sys.stderr)
                        return 1
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    s = summary(rows)
    if args.json:
        print(json.dumps({"hog": args.hog, "runs": rows, "summary": s}, indent=2))
    else:
        for arm, v in s.items():
            ratio = v.get("p99_ratio_to_normal")
            p99 = v["median_p99_jitter_us"]
            print(f"{arm:<6}: {v['valid']} of {v['runs']} valid, median p99 |jitter| "
                  + ("-" if p99 is None else f"{p99:.0f}") + " us"
                  + (f" ({ratio:.2f} x the normal guest's)" if ratio is not None else "")
                  + f", worst host window {v['max_worst_window_ms']} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
