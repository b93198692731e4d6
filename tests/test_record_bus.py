"""The bus recording recorded after the run (docs/rerun.md REC-12), in process: the same frames through
a live :class:`acldt_opt.record.bus.BusRecording` and through one that only keeps them during the run
give the same recording, read back with rerun-sdk."""

from __future__ import annotations

import can
import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("datafusion")

from rrd_readback import entities, series, store  # noqa: E402

from acldt_opt.errors import BenchError  # noqa: E402
from acldt_opt.record.bus import BusRecording  # noqa: E402
from bus_defs import dbc  # noqa: E402
from bus_defs.recorder import FrameCapture  # noqa: E402

EVENTS = ("mode", "param", "lost", "e2e", "sim_ctrl")


def _frames() -> list[can.Message]:
    """A real-time START, 40 cycles, status changes, a commit, a lost and a corrupt frame."""
    tx = dbc.Encoder()
    start = {"CMD": dbc.enum_value("SIM_CTRL", "CMD", "START"),
             "SIM_MODE": dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME"), "NOISE": 1, "POINT": 1, "CASE_NUM": 4,
             "CONDITION": 0, "SEED": 1}
    status = {"FSW_MODE": 1, "PARAM_CRC": 0x1234, "OVERRUNS": 0, "PARAM_TXN": 1}
    out = [tx.message("PARAM_COMMIT", {"PARAM_COUNT": 9, "ROLLBACK": 0, "TABLE_VERSION": 3, "FRESHNESS": 41}),
           tx.message("SIM_CTRL", start)]
    for k in range(40):
        out += [tx.message("SENSORS_IMU", {"CYCLE": k, "THETA_M": 0.001 * k, "DV_N": 0.5}),
                tx.message("TRUTH_1", {"CYCLE": k, "SIM_TIME": k * 0.01}),
                tx.message("TRUTH_2", {"CYCLE_TAG": k % 16, "ALPHA": 0.01 * np.sin(k), "ALPHA_W": 0.02}),
                tx.message("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": k,
                                       "DELTA_C": 1e-3 * k})]
        if k % 10 == 0:
            out.append(tx.message("STATUS_FSW", {**status, "FSW_MODE": 0 if k == 0 else 1}))
            out.append(tx.message("STATUS_PLANT", {"PLANT_STATE": 2, "SIM_MODE": 1, "NOISE": 1, "POINT": 1,
                                                   "CASE_NUM": 4, "CONDITION": 0, "CYCLE": k, "OVERRUNS": 0,
                                                   "LATE_CMDS": k // 10}))
    tx.encode("STATUS_FSW", status)  # one lost
    out.append(tx.message("STATUS_FSW", status))
    bad = tx.message("STATUS_FSW", status)
    bad.data = bytearray(bad.data)
    bad.data[7] ^= 0xFF
    out.append(bad)
    for i, m in enumerate(out):
        m.timestamp = 1_800_000_000.0 + 0.0025 * i
    return out


def _record(path, after_run: bool) -> dict:
    # (a recording id of its own: Rerun keeps the time context per recording id and thread)
    rec = BusRecording(f"test-{'after' if after_run else 'live'}", rrd=path, after_run=after_run, wall_time=True,
                       delta_limit_rad=0.1)
    for m in _frames():
        rec.listener.on_message_received(m)
    return rec.finish()


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_a_recording_made_after_the_run_equals_the_live_one(tmp_path) -> None:
    live, after = _record(tmp_path / "live.rrd", False), _record(tmp_path / "after.rrd", True)
    assert (live["after_run"], after["after_run"]) == (False, True)
    assert live["frames"] == after["frames"] == len(_frames()) and live["events"] == after["events"] > 0
    a, b = store(tmp_path / "live.rrd"), store(tmp_path / "after.rrd")
    assert entities(a) == entities(b)
    paths = sorted(p for p in entities(a) if p.startswith(("/bus/", "/limits/")))
    assert "/bus/STATUS_PLANT/LATE_CMDS" in paths and "/bus/TRUTH_2/ALPHA" in paths
    for path in paths:
        for timeline in ("cycle", "sim_time", "wall_time"):
            ta, va = series(a, path, timeline)
            tb, vb = series(b, path, timeline)
            np.testing.assert_array_equal(ta, tb, err_msg=f"{path} {timeline}")
            np.testing.assert_array_equal(va, vb, err_msg=f"{path} {timeline}")
    assert len(series(b, "/bus/TRUTH_2/ALPHA", "wall_time")[0]) == 40
    for kind in EVENTS:
        for timeline in ("cycle", "wall_time"):
            ta, texts_a = series(a, f"/events/{kind}", timeline, "TextLog:text")
            tb, texts_b = series(b, f"/events/{kind}", timeline, "TextLog:text")
            assert list(texts_a) == list(texts_b) and list(ta) == list(tb), (kind, timeline)
    assert len(series(b, "/events/sim_ctrl", "cycle", "TextLog:text")[1]) == 1


def test_during_the_run_only_the_frames_are_kept_and_no_rerun_stream_exists(tmp_path, monkeypatch) -> None:
    import bus_defs.recorder as recorder

    opened = []
    real_open = recorder.open_stream
    monkeypatch.setattr("acldt_opt.record.bus.open_stream", lambda *a, **k: opened.append(1) or real_open(*a, **k))
    rec = BusRecording("test", rrd=tmp_path / "r.rrd", after_run=True, wall_time=True)
    assert isinstance(rec.listener, FrameCapture)
    for m in _frames():
        rec.listener.on_message_received(m)
    # kept, nothing decoded, no stream (no threads)
    assert opened == [] and rec.frames == len(_frames()) and len(rec.listener) == len(_frames())
    assert rec.finish()["frames"] == len(_frames()) and opened == [1]


def test_a_capture_keeps_each_frame_as_received_over_several_chunks_and_counts_what_it_did_not_keep() -> None:
    frames = _frames()[:20] + [
        can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01\x02", timestamp=5.0),
        can.Message(arbitration_id=0x030, is_remote_frame=True, dlc=8, timestamp=6.0),
        can.Message(arbitration_id=0x020, data=b"", timestamp=7.0)]
    cap = FrameCapture(limit=20, chunk=7)
    for m in frames + frames:
        cap.on_message_received(m)
    assert len(cap) == 21 and cap.dropped == 2 * len(frames) - 21  # whole chunks: 3 x 7
    cap = FrameCapture(chunk=7)
    for m in frames:
        cap.on_message_received(m)
    got = list(cap.messages())
    assert len(got) == len(frames)
    for a, b in zip(frames, got, strict=True):
        assert (a.timestamp, a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.dlc, bytes(a.data)) == (
            b.timestamp, b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.dlc, bytes(b.data))


def test_an_unwritable_recording_after_the_run_fails_before_the_run(tmp_path) -> None:
    (tmp_path / "a_file").write_text("")
    with pytest.raises(BenchError, match="cannot write"):
        BusRecording("test", rrd=tmp_path / "a_file" / "x.rrd", after_run=True)
    BusRecording("test", rrd=tmp_path / "fine.rrd", after_run=True)
    assert not (tmp_path / "fine.rrd").exists()  # the check leaves nothing behind
