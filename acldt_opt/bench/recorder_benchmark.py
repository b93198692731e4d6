"""Benchmark of the bus → Rerun recorder (docs/rerun.md REC-10).

``python -m acldt_opt.bench.recorder_benchmark [--realtime]``:

1. cost per frame: one lockstep cycle's frames (every 10 ms frame of the DBC, encoded with the codec)
   fed 500 times to :class:`bus_defs.recorder.RerunRecorder` writing a ``.rrd``; beside it, the
   decode-only baseline (:class:`bus_defs.receive.Receiver` alone) and what a real-time run pays
   during the run (:class:`bus_defs.recorder.FrameCapture`, the frames kept), in the same run;
2. ``--realtime [--pairs N]``: real-time ``acldt sil`` runs in one bus (guest), without and with
   ``--rrd`` alternately, N of each (the recording is made after each run, docs/rerun.md REC-12):
   per run the overruns, the late commands, the period jitter, the tuner's CPU, the conversion time;
   the sums; the host's load average before and after;
3. ``--receive-loop``: on the bus (guest), a tuner-like receive loop (``recv`` and check of every
   frame, 17 frames every 10 ms from a sender process) without and with ``FrameCapture``,
   alternately three times: the CPU per received frame of each (what the capture adds in the guest);
4. ``--live [--pairs N]``: real-time ``acldt sil`` runs started here (the bench in a guest of its own
   where the kernel has no vcan), without and with ``--serve`` and a client reading the served stream
   (:func:`served_sil_run`; the bench forwards its frames to the recorder here, docs/rerun.md REC-14),
   alternately: per run the overruns, the late commands, the host's verdict on the run, and how late
   the frames were decoded here.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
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
    from bus_defs.recorder import FrameCapture, RerunRecorder, close_stream, open_stream

    tx = dbc.Encoder()
    frames = [m for k in range(cycles) for m in _cycle_messages(tx, k)]
    rx = Receiver(None)
    t0 = time.perf_counter()
    for m in frames:
        rx.check(m)
    decode = (time.perf_counter() - t0) / len(frames)
    capture = FrameCapture()
    t0 = time.perf_counter()
    for m in frames:
        capture.on_message_received(m)
    kept = (time.perf_counter() - t0) / len(frames)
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
            "recorder_us": total * 1e6, "ratio": total / decode,
            "cpu_share_at_100Hz_pct": total * per_cycle * 100 * 100, "capture_us": kept * 1e6}


def realtime_comparison(out_dir: Path, pairs: int = 2) -> dict[str, dict]:
    """Real-time SIL runs in one bus environment, without and with ``--rrd`` alternately (``pairs``
    of each), so that both see the same host; per run: validity, overruns, late commands, |jitter|."""
    from ..bench.launcher import on_bus

    acldt = [sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final", "--mode", "realtime",
             "--json", "--quiet"]
    runs = {}
    for i in range(1, pairs + 1):
        runs[f"without_{i}"] = acldt
        runs[f"with_{i}"] = [*acldt, "--rrd", str(out_dir / f"rt{i}.rrd")]
    script = "; ".join(f"{' '.join(shlex.quote(a) for a in argv)} > {out_dir / (k + '.json')}"
                       for k, argv in runs.items())
    on_bus(["sh", "-c", script], "vcan0", timeout=600 * pairs)
    out = {}
    for k in runs:
        f = out_dir / f"{k}.json"
        if not f.exists() or not f.stat().st_size:
            out[k] = {"valid": None}
            continue
        r = json.loads(f.read_text())
        t = r.get("timing") or {}
        out[k] = {"valid": r["valid"], "reason": r["reason"], "cycles": r["cycles"], "overruns": t.get("overruns"),
                  "late_commands": r.get("load", {}).get("late_commands"),
                  "p99_abs_jitter_us": t.get("abs_jitter_us", {}).get("p99"),
                  "exec_p99_us": t.get("exec_time_us", {}).get("p99"),
                  "tuner_cpu_s": r.get("load", {}).get("tuner_cpu_s"),
                  "convert_s": r.get("recording", {}).get("convert_s")}
    return out


SIL_REALTIME = ("sil", "--case", "4", "--point", "final", "--mode", "realtime", "--json", "--quiet")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def served_sil_run(out_dir: Path, extra: list[str] | None = None, timeout: float = 900.0) -> dict:
    """``acldt sil --mode realtime --serve`` from this host, watched: once the URL is printed, the web
    viewer's page is fetched and Rerun's own client (``rerun download``) reads the served stream until
    the server closes (into ``out_dir/client/output.rrd``). The run's JSON, with ``host_lines`` (the
    command's stderr), ``host_recording`` (its recording's line, parsed: frames, live, lag_p50_s),
    ``page_status`` and ``client_exit``."""
    from bus_defs.rerun_stream import rerun_executable

    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", *SIL_REALTIME, "--serve", "--web-port", str(web),
                             "--grpc-port", str(grpc), "--keep-serving", "0", *(extra or [])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    serving = threading.Event()

    def read_stderr() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            if "serving live: open" in line:
                serving.set()
        serving.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    client, status = None, None
    try:
        serving.wait(120)
        if proc.poll() is None:  # served before the guest boots
            with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
                status = r.status
            client = subprocess.Popen([rerun_executable() or "rerun", "download", "-o", str(out_dir / "client"),
                                       f"rerun+http://127.0.0.1:{grpc}/proxy"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert proc.stdout is not None
        out = proc.stdout.read()  # (stderr is the reader's)
        proc.wait(timeout=timeout)
        if client is not None:
            client.wait(timeout=60)  # it reads until the server closes
    finally:
        for p in (proc, client):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    reader.join(10)
    r = json.loads(out) if out.strip() else {"valid": None}
    line = next((x for x in lines if "recorded on the host:" in x), "")
    m = re.search(r"recorded on the host: (\d+) frames \((\d+) live, while the bench ran; decoded here ([\d.]+) s",
                  line)
    host = {"frames": int(m.group(1)), "live": int(m.group(2)), "lag_p50_s": float(m.group(3))} if m else None
    return {**r, "host_lines": lines, "host_recording": host, "page_status": status,
            "client_exit": client and client.returncode}


def _row(r: dict) -> dict:
    t = r.get("timing") or {}
    return {"valid": r.get("valid"), "reason": r.get("reason"), "cycles": r.get("cycles"),
            "overruns": t.get("overruns"), "late_commands": r.get("load", {}).get("late_commands"),
            "host": {k: (r.get("host") or {}).get(k) for k in ("guest_wait_ms", "io_blocked_ms", "worst_window_ms")},
            "host_recording": r.get("host_recording")}


def live_comparison(out_dir: Path, pairs: int = 2) -> dict[str, dict]:
    """Real-time SIL runs started here, without and with ``--serve`` watched by a client, alternately."""
    runs = {}
    for i in range(1, pairs + 1):
        done = subprocess.run([sys.executable, "-m", "acldt_opt.cli", *SIL_REALTIME], capture_output=True, text=True,
                              timeout=900)
        runs[f"without_{i}"] = _row(json.loads(done.stdout) if done.stdout.strip() else {})
        d = out_dir / f"served_{i}"
        d.mkdir()
        runs[f"served_{i}"] = _row(served_sil_run(d))
    return runs


def _report_receive_loop() -> None:
    """:func:`receive_loop` in one bus environment (a guest here), its figures printed."""
    from ..bench.launcher import on_bus

    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        out = Path(d) / "loop.json"
        print(f"receive loop on the bus, host load average before: {os.getloadavg()}")
        on_bus(["sh", "-c", f"{shlex.quote(sys.executable)} -m acldt_opt.bench.recorder_benchmark --on-bus > {out}"],
               "vcan0", timeout=900)
        rows = json.loads(out.read_text()) if out.exists() and out.stat().st_size else []
    for r in rows:
        print(f"  {'with' if r['capture'] else 'without'} FrameCapture: {r['us_per_frame']:.0f} us CPU per received "
              f"frame ({r['frames']} frames)")
    print(f"receive loop, host load average after: {os.getloadavg()}")


def _sums(rt: dict[str, dict]) -> dict[str, dict[str, int]]:
    """Overruns (FSW + plant) and late commands summed over the runs without and with recording."""
    out = {}
    for kind in ("without", "with"):
        rows = [v for k, v in rt.items() if k.startswith(kind + "_") and v.get("overruns")]
        out[kind] = {"runs": len(rows), "overruns": sum(sum(v["overruns"].values()) for v in rows),
                     "late_commands": sum(v["late_commands"] or 0 for v in rows)}
    return out


def _send_cycles(channel: str, cycles: int) -> None:  # pragma: no cover - runs in a child on the bus
    """17 frames every 10 ms for ``cycles`` cycles (the receive-loop benchmark's sender)."""
    from bus_defs.config import BusConfig, open_bus

    bus = open_bus(BusConfig(channel=channel))
    msgs = [m for m in _cycle_messages(dbc.Encoder(), 1)]
    t0 = time.monotonic()
    for k in range(cycles):
        for m in msgs:
            bus.send(m)
        ahead = t0 + (k + 1) * 0.010 - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    bus.shutdown()


def receive_loop(channel: str = "vcan0", cycles: int = 400, rounds: int = 3) -> list[dict]:
    """On the bus: a receive loop like the tuner's (``recv`` and ``Receiver.check`` of every frame)
    fed by a sender process at 100 Hz, without and with a :class:`~bus_defs.recorder.FrameCapture`,
    alternately ``rounds`` times; the CPU time per received frame of each."""
    from bus_defs.config import BusConfig, enlarge_receive_buffer, open_bus
    from bus_defs.recorder import FrameCapture

    out = []
    for i in range(2 * rounds):
        capture = FrameCapture() if i % 2 else None
        bus = open_bus(BusConfig(channel=channel))
        enlarge_receive_buffer(bus)
        rx = Receiver(None)
        sender = subprocess.Popen([sys.executable, "-m", "acldt_opt.bench.recorder_benchmark", "--send-cycles",
                                   str(cycles), "--channel", channel])
        bus.recv(timeout=120.0)  # the sender is up
        n, cpu0 = 0, time.process_time()
        while (m := bus.recv(timeout=2.0)) is not None:
            if capture is not None:
                capture.on_message_received(m)
            rx.check(m)
            n += 1
        cpu = time.process_time() - cpu0
        sender.wait()
        bus.shutdown()
        out.append({"capture": capture is not None, "frames": n, "us_per_frame": cpu / max(n, 1) * 1e6})
    return out


def _under_load_average(comparison, pairs: int) -> dict[str, dict]:
    """``comparison(folder, pairs)`` in a temporary folder, the host's load average printed before and after."""
    print(f"host load average (1, 5, 15 min) before: {os.getloadavg()}")
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        out = comparison(Path(d), pairs)
    print(f"host load average (1, 5, 15 min) after: {os.getloadavg()}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.recorder_benchmark",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--realtime", action="store_true", help="also compare real-time SIL runs with and without --rrd")
    p.add_argument("--pairs", type=int, default=2,
                   help="--realtime: runs without and with --rrd, alternately (default 2)")
    p.add_argument("--live", action="store_true",
                   help="also compare real-time SIL runs started here without and with --serve (watched live)")
    p.add_argument("--receive-loop", action="store_true",
                   help="also time a tuner-like receive loop on the bus (guest) without and with FrameCapture")
    p.add_argument("--send-cycles", type=int, help=argparse.SUPPRESS)
    p.add_argument("--channel", default="vcan0", help=argparse.SUPPRESS)
    p.add_argument("--on-bus", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.send_cycles:
        _send_cycles(args.channel, args.send_cycles)
        return 0
    if args.on_bus:
        print(json.dumps(receive_loop(args.channel)))
        return 0
    c = cost_per_frame()
    print(f"recorder: {c['recorder_us']:.1f} us per frame ({c['frames']} frames, {c['frames_per_cycle']} per cycle); "
          f"decode-only baseline {c['decode_only_us']:.1f} us; ratio {c['ratio']:.2f}; "
          f"{c['cpu_share_at_100Hz_pct']:.1f} % of one CPU at 100 Hz; kept undecoded for after the run "
          f"(real time, FrameCapture): {c['capture_us']:.2f} us per frame")
    if args.receive_loop:
        _report_receive_loop()
    if args.live:
        live = _under_load_average(live_comparison, args.pairs)
        for k, v in live.items():
            print(f"real time {k}: valid {v['valid']}, {v['cycles']} cycles, overruns {v['overruns']}, late commands "
                  f"{v['late_commands']}; host {v['host']}"
                  + (f"; recorded here {v['host_recording']}" if v["host_recording"] else "")
                  + ("" if v["valid"] else f"; {v['reason']}"))
    if args.realtime:
        rt = _under_load_average(realtime_comparison, args.pairs)
        for k, v in rt.items():
            if v["valid"] is None:
                print(f"real time {k} --rrd: no result")
                continue
            jitter = v["p99_abs_jitter_us"]
            print(f"real time {k.replace('_', ' --rrd, pair ')}: valid {v['valid']}, {v['cycles']} cycles, overruns "
                  f"{v['overruns']}, late commands {v['late_commands']}, p99 |jitter| "
                  f"{'-' if jitter is None else f'{jitter / 1000:.1f} ms'}, tuner CPU {v['tuner_cpu_s']:.2f} s"
                  + (f", recorded after the run in {v['convert_s']:.1f} s" if v["convert_s"] is not None else ""))
        sums = _sums(rt)
        print(f"summed: without {sums['without']}, with {sums['with']}")
        ok = all(v["valid"] for v in rt.values())
        more = sums["with"]["overruns"] - sums["without"]["overruns"]
        print(f"overruns with recording minus without: {more}")
        return 0 if ok and more <= 0 else 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
