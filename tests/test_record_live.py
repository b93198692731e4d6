"""Live viewing (docs/rerun.md REC-13, REC-14, REC-17): ``--serve`` (Rerun's web viewer and gRPC server,
the URL printed), a viewer that is not there is a one-line error within seconds, a viewer that goes
away costs the run nothing, the frames a bench forwards are recorded on the host while they come,
and every loop signal has its own colour. No browser: the served page is fetched over HTTP and the
served stream read with Rerun's own client (``rerun download``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("datafusion")

from rrd_readback import entities, series, store  # noqa: E402

from acldt_opt.cli import main  # noqa: E402
from acldt_opt.record import blueprint, signals  # noqa: E402
from acldt_opt.record.live import HostRecording  # noqa: E402
from acldt_opt.record.transient import entity  # noqa: E402
from bus_defs import dbc  # noqa: E402
from bus_defs.rerun_stream import close_stream, open_stream, rerun_executable  # noqa: E402
from bus_defs.tap import FrameTail, count_frames, pack_batch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ACLDT = [sys.executable, "-m", "acldt_opt.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _no_display() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def _timed(argv: list[str], env: dict[str, str] | None = None) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run(ACLDT + argv, cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    return proc, time.monotonic() - t0


@pytest.mark.parametrize("command", [["evaluate", "--case", "4", "--point", "final"],
                                     ["sil", "--case", "4", "--point", "final"]], ids=["evaluate", "sil"])
def test_connect_to_no_viewer_is_a_one_line_usage_error_within_seconds(command) -> None:
    """Before: a traceback (``RuntimeError: Flush timed out``) after 44-50 s, exit 1. ``sil`` says so
    before a guest boots."""
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    proc, took = _timed(command + ["--connect", url])
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("acldt: error: no Rerun viewer at " + url), proc.stderr
    assert took < 15.0, took  # Python's start and imports included; the check itself waits at most 3 s


def test_spawn_without_a_display_is_a_one_line_usage_error_at_once() -> None:
    proc, took = _timed(["evaluate", "--case", "4", "--point", "final", "--spawn"], env=_no_display())
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines() == [
        "acldt: error: --spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset) for a viewer window; "
        "watch from a browser with --serve instead (docs/rerun.md)"]
    assert took < 15.0, took


def test_a_served_port_in_use_is_a_usage_error(capsys) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        rc = main(["evaluate", "--case", "4", "--point", "final", "--serve", "--grpc-port", str(port),
                   "--web-port", "0", "--keep-serving", "0"])
    assert rc == 2
    assert f"cannot serve on 127.0.0.1:{port}" in capsys.readouterr().err


def test_a_viewer_that_goes_away_mid_run_costs_the_run_nothing(tmp_path) -> None:
    """The viewer (a Rerun server) dies while the recording streams to it: logging goes on at the same
    pace, closing takes seconds and says what was lost, the ``.rrd`` holds everything."""
    exe = rerun_executable()
    assert exe is not None
    port = _free_port()
    server = subprocess.Popen([exe, "--serve-grpc", "--port", str(port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        import rerun as rr

        rec = open_stream("gone", rrd=tmp_path / "r.rrd", connect=f"rerun+http://127.0.0.1:{port}/proxy")

        def burst(start: int) -> float:
            t0 = time.monotonic()
            for i in range(start, start + 5000):
                rec.set_time("sim_time", duration=i * 0.01)
                rec.log("/x", rr.Scalars(float(i)))
            return time.monotonic() - t0

        before = burst(0)
        time.sleep(0.5)
    finally:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    after = burst(5000)
    t0 = time.monotonic()
    warning = close_stream(rec)
    closed = time.monotonic() - t0
    assert after < 5 * before + 1.0, (before, after)
    assert closed < 15.0, closed
    assert warning is not None and "did not take the whole recording" in warning
    assert len(series(store(tmp_path / "r.rrd"), "/x", "sim_time")[0]) == 10_000


def _frames(n_cycles: int, t0: float) -> list[can.Message]:
    tx = dbc.Encoder()
    out = []
    for k in range(n_cycles):
        for m in (tx.message("TRUTH_1", {"CYCLE": k, "SIM_TIME": 0.01 * k}),
                  tx.message("TRUTH_2", {"CYCLE_TAG": k % 16, "ALPHA": 1e-3 * k, "ALPHA_W": 0.02})):
            m.timestamp = t0 + 0.01 * k
            out.append(m)
    return out


def test_a_tap_s_batches_come_back_whole_with_their_receive_times_also_when_read_half_written(tmp_path) -> None:
    path = tmp_path / "f.bin"
    frames = _frames(300, 1000.0)
    data = b"".join(pack_batch(frames[i:i + 37]) for i in range(0, len(frames), 37))
    path.write_bytes(b"")
    tail = FrameTail(path)
    got = []
    with open(path, "ab") as f:
        for i in range(0, len(data), 1000):  # a reader sees the file grow in pieces, mid-batch too
            f.write(data[i:i + 1000])
            f.flush()
            got += tail.read()
    assert [(m.arbitration_id, bytes(m.data), round(m.timestamp, 6)) for m in got] == \
        [(m.arbitration_id, bytes(m.data), round(m.timestamp, 6)) for m in frames]
    assert count_frames(path) == len(frames) == tail.frames


def test_a_bench_s_forwarded_frames_are_recorded_on_the_host_while_they_come(tmp_path) -> None:
    """HostRecording (the host's side of a bench in the guest) follows the tap's file while batches are
    appended to it at 100 cycles a second: frames are decoded before the bench is done, and the
    ``.rrd`` holds every one, in the display units."""
    host = HostRecording("live", rrd=tmp_path / "r.rrd")
    frames = _frames(150, time.time())
    seen_live = []

    def bench() -> None:
        with open(host.path, "ab", buffering=0) as f:
            for i in range(0, len(frames), 20):  # ten cycles a batch, as the tap's 0.1 s
                f.write(pack_batch(frames[i:i + 20]))
                time.sleep(0.1)
            time.sleep(0.5)
            seen_live.append(host.live_frames)

    with host:
        writer = threading.Thread(target=bench)
        writer.start()
        writer.join()
    assert seen_live[0] == len(frames), seen_live
    st = store(tmp_path / "r.rrd")
    k, alpha = series(st, "/bus/TRUTH_2/ALPHA", "cycle")
    np.testing.assert_array_equal(k, np.arange(150))
    np.testing.assert_allclose(alpha, np.degrees(dbc.wire_value("TRUTH_2", "ALPHA", 1e-3 * np.arange(150))))
    assert not host.dir.exists()  # the tap's file is gone


def test_every_loop_signal_has_its_own_colour_in_its_view_and_the_model_its_shade() -> None:
    """α and α_w, θ, θ_m, γ and the error: each its own colour within a view (they shared one); the
    model's line the bench's hue, translucent; every overlay view holds both."""
    for _, _, names, _ in blueprint.LOOPS:
        colours = [signals.COLOR[n] for n in names]
        assert len(set(colours)) == len(colours), names
        assert signals.LIMIT not in colours
        for n in names:
            assert signals.model_color(n)[:3] == signals.COLOR[n] and signals.model_color(n)[3] < 255
    assert all(set(signals.BUS) >= set(names) for _, _, names, _ in blueprint.LOOPS)
    assert signals.bus_entity("omega_fb") == "/bus/FSW_TLM_3/OMEGA_FB"
    assert entity("omega_fb") == "/transient/rate/omega_fb"


@pytest.mark.slow
def test_serve_gives_the_web_viewer_page_and_the_recording_over_grpc(tmp_path) -> None:
    """``acldt evaluate --serve``: the URL printed, the page served over HTTP, the whole recording read
    from the gRPC server by Rerun's own client (it reads until the server closes) while the command
    keeps serving once its report is out; the command then exits 0."""
    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen(ACLDT + ["evaluate", "--case", "4", "--point", "final", "--serve", "--web-port", str(web),
                                     "--grpc-port", str(grpc), "--keep-serving", "6"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        while not any("still serving" in x for x in lines):
            line = proc.stderr.readline()
            assert line, "".join(lines)
            lines.append(line)
        page = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        assert f"acldt evaluate: serving live: open {page}\n" in lines, lines
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200 and b"Rerun" in r.read()
        got = subprocess.run([rerun_executable(), "download", "-o", str(tmp_path), f"rerun+http://127.0.0.1:{grpc}/proxy"],
                             capture_output=True, text=True, timeout=60)
        assert got.returncode == 0, got.stderr
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "Max alpha:" in out
        st = store(tmp_path / "output.rrd")
        assert len(series(st, "/transient/alpha/alpha", "sim_time")[0]) == 500
        assert "/frequency/margins" in entities(st)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
