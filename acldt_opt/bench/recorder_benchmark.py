"""Benchmark of the bus → Rerun recorder (docs/rerun.md REC-10).

``python -m acldt_opt.bench.recorder_benchmark [--realtime]``:

1. cost per frame: one lockstep cycle's frames (every 10 ms frame of the DBC, encoded with the codec)
   fed 500 times to :class:`bus_defs.recorder.RerunRecorder` writing a ``.rrd``; beside it, the
   decode-only baseline (:class:`bus_defs.receive.Receiver` alone) measured in the same run;
2. ``--realtime``: two real-time ``acldt sil`` runs in one bus (guest), without and with ``--rrd``:
   the flight software's and the plant's overruns and the period jitter of each.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bus_defs import dbc
from bus_defs.database import frame_info
from bus_defs.receive import Receiver

CYCLES = 500


def _cycle_messages(tx: dbc.Encoder, k: int) -> list:
    out = []
    for name in dbc.frame_names():
        if dbc.cycle_time(name) != 0.010:
            continue
        values = {}
        for sig in frame_info(name).message.signals:
            if sig.name.startswith("E2E_"):
                continue
            if sig.name == "CYCLE" or sig.name == "CYCLE_ECHO":
                values[sig.name] = k
            elif sig.name == "CYCLE_TAG":
                values[sig.name] = k % 16
            else:
                values[sig.name] = sig.minimum if sig.minimum is not None and sig.minimum > 0 else 0
        out.append(tx.message(name, values))
    return out


def cost_per_frame(cycles: int = CYCLES) -> dict[str, float]:
    from bus_defs.recorder import RerunRecorder, close_stream, open_stream

    tx = dbc.Encoder()
    frames = [m for k in range(cycles) for m in _cycle_messages(tx, k)]
    rx = Receiver(None)
    t0 = time.perf_counter()
    for m in frames:
        rx.check(m)
    decode = (time.perf_counter() - t0) / len(frames)
    with tempfile.TemporaryDirectory() as d:
        rec = open_stream("bench", rrd=Path(d) / "b.rrd")
        recorder = RerunRecorder(rec)
        t0 = time.perf_counter()
        for m in frames:
            recorder.on_message_received(m)
        recorder.stop()
        total = (time.perf_counter() - t0) / len(frames)
        close_stream(rec)
    per_cycle = len(frames) // cycles
    return {"frames": len(frames), "frames_per_cycle": per_cycle, "decode_only_us": decode * 1e6,
            "recorder_us": total * 1e6, "ratio": total / decode, "cpu_share_at_100Hz_pct": total * per_cycle * 100 * 100}


def realtime_comparison(out_dir: Path) -> dict[str, dict]:
    """Two real-time SIL runs in one bus, without and with the recording."""
    from ..bench.launcher import on_bus

    acldt = [sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final", "--mode", "realtime",
             "--json", "--quiet"]
    runs = {"without": acldt, "with": [*acldt, "--rrd", str(out_dir / "rt.rrd")]}
    script = "; ".join(f"{' '.join(shlex.quote(a) for a in argv)} > {out_dir / (k + '.json')}" for k, argv in runs.items())
    on_bus(["sh", "-c", script], "vcan0", timeout=900)
    out = {}
    for k in runs:
        r = json.loads((out_dir / f"{k}.json").read_text())
        t = r.get("timing") or {}
        out[k] = {"valid": r["valid"], "overruns": t.get("overruns"), "p99_abs_jitter_us": t.get("abs_jitter_us", {}).get("p99"),
                  "exec_p99_us": t.get("exec_time_us", {}).get("p99")}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.recorder_benchmark", description=__doc__.split("\n\n")[0])
    p.add_argument("--realtime", action="store_true", help="also compare real-time SIL runs with and without --rrd")
    args = p.parse_args(argv)
    c = cost_per_frame()
    print(f"recorder: {c['recorder_us']:.1f} us per frame ({c['frames']} frames, {c['frames_per_cycle']} per cycle); "
          f"decode-only baseline {c['decode_only_us']:.1f} us; ratio {c['ratio']:.2f}; "
          f"{c['cpu_share_at_100Hz_pct']:.1f} % of one CPU at 100 Hz")
    if args.realtime:
        with tempfile.TemporaryDirectory(dir="/tmp") as d:
            rt = realtime_comparison(Path(d))
        for k, v in rt.items():
            print(f"real time {k} --rrd: valid {v['valid']}, overruns {v['overruns']}, "
                  f"p99 |jitter| {v['p99_abs_jitter_us']} us, p99 exec {v['exec_p99_us']} us")
        ok = all(v["valid"] for v in rt.values())
        w, wo = rt["with"]["overruns"] or {}, rt["without"]["overruns"] or {}
        more = sum(w.values()) - sum(wo.values()) if w and wo else None
        print(f"overruns with recording minus without: {more}")
        return 0 if ok and more is not None and more <= 0 else 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
