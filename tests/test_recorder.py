"""The bus → Rerun recorder (docs/rerun.md REC-1..REC-3), in process: frames encoded with the DBC fed
to :class:`bus_defs.recorder.RerunRecorder`, the recording read back with rerun-sdk."""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("datafusion")

from rrd_readback import entities, series, store  # noqa: E402

from bus_defs import dbc  # noqa: E402
from bus_defs.database import frame_info  # noqa: E402
from bus_defs.recorder import (  # noqa: E402
    DEG_PER_RAD,
    RecorderError,
    RerunRecorder,
    close_stream,
    display_unit,
    entity_path,
    open_stream,
    signal_display,
)

CYCLES = 60


def _cycle_frames(tx: dbc.Encoder, k: int) -> list[can.Message]:
    t = k * 0.01
    alpha = 0.01 * math.sin(t)
    return [
        tx.message("SENSORS_IMU", {"CYCLE": k, "THETA_M": 0.001 * k, "DV_N": 0.5}),
        tx.message("TRUTH_1", {"CYCLE": k, "SIM_TIME": t}),
        tx.message("TRUTH_2", {"CYCLE_TAG": k % 16, "ALPHA": alpha, "ALPHA_W": 0.02}),
        tx.message("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": k, "DELTA_C": 0.001}),
    ]


def _record(path, frames, **kw):
    rec = open_stream("test", rrd=path)
    recorder = RerunRecorder(rec, flush_frames=37, **kw)
    for i, m in enumerate(frames):
        m.timestamp = 1000.0 + 0.0025 * i
        recorder.on_message_received(m)
    recorder.stop()
    close_stream(rec)
    return recorder


def test_every_signal_is_logged_on_sim_time_and_cycle(tmp_path):
    tx = dbc.Encoder()
    frames = [m for k in range(CYCLES) for m in _cycle_frames(tx, k)]
    rec = _record(tmp_path / "r.rrd", frames)
    assert rec.frames == len(frames)
    st = store(tmp_path / "r.rrd")
    for name in ("SENSORS_IMU", "TRUTH_1", "TRUTH_2", "ACT_CMD"):
        for sig in frame_info(name).signals:
            t, v = series(st, entity_path(name, sig), "sim_time")
            assert len(t) == CYCLES, (name, sig)
            np.testing.assert_allclose(t, np.arange(CYCLES) * 0.01, atol=1e-9)
    k, alpha = series(st, "/bus/TRUTH_2/ALPHA", "cycle")
    np.testing.assert_array_equal(k, np.arange(CYCLES))
    want = [dbc.decode("TRUTH_2", m.data)["ALPHA"] for m in frames if m.arbitration_id == dbc.frame_id("TRUTH_2")]
    np.testing.assert_array_equal(alpha, np.asarray(want) * DEG_PER_RAD)  # the DBC's rad, shown in degrees
    assert "/bus/TRUTH_2/ALPHA" in entities(st)


def test_every_angle_is_logged_in_degrees_and_every_other_unit_as_the_dbc_has_it(tmp_path):
    """The unit policy (REC-15): the bus carries the DBC's units; a recording shows an angle (rad) in
    degrees and an angular rate (rad/s) in deg/s, as the in-process recordings do, and names the unit."""
    tx = dbc.Encoder()
    frames = [m for k in range(CYCLES) for m in _cycle_frames(tx, k)]
    _record(tmp_path / "r.rrd", frames)
    st = store(tmp_path / "r.rrd")
    for frame, sig, unit, scale in (("TRUTH_2", "ALPHA", "deg", DEG_PER_RAD), ("SENSORS_IMU", "THETA_M", "deg",
                                                                             DEG_PER_RAD),
                                    ("ACT_CMD", "DELTA_C", "deg", DEG_PER_RAD), ("SENSORS_IMU", "DV_N", "ft/s", 1.0)):
        want = [dbc.decode(frame, m.data)[sig] * scale for m in frames if m.arbitration_id == dbc.frame_id(frame)]
        np.testing.assert_array_equal(series(st, entity_path(frame, sig), "cycle")[1], want, err_msg=sig)
        (label,) = series(st, entity_path(frame, sig), "cycle", "SeriesLines:names")[1][:1] or [None]
        assert label == f"{frame}.{sig} [{unit}]", label
    assert display_unit("rad/s") == ("deg/s", DEG_PER_RAD) and display_unit("us") == ("us", 1.0)
    assert signal_display("FSW_TLM_3", "OMEGA_FB") == ("deg", DEG_PER_RAD)  # an angle (KFB x rate), not a rate


def test_cycle_tag_frames_after_the_next_header_keep_their_cycle(tmp_path):
    tx = dbc.Encoder()
    frames = []
    for k in range(20):  # TRUTH_2 of cycle k arrives after TRUTH_1 of cycle k+1
        frames.append(tx.message("TRUTH_1", {"CYCLE": k + 1, "SIM_TIME": 0.01 * (k + 1)}))
        frames.append(tx.message("TRUTH_2", {"CYCLE_TAG": k % 16, "ALPHA": 0.0, "ALPHA_W": 0.0}))
    _record(tmp_path / "r.rrd", frames)
    k, _ = series(store(tmp_path / "r.rrd"), "/bus/TRUTH_2/ALPHA", "cycle")
    np.testing.assert_array_equal(k, np.arange(20))


def test_a_tagged_frame_keeps_its_cycle_when_an_older_cycle_of_another_sender_comes_between(tmp_path):
    """Real time: the flight software lags; its FSW_TLM_1 (and ACT_CMD) of cycle k - 3 arrive between
    the plant's TRUTH_1 of k and TRUTH_2 of k: TRUTH_2 is reconciled with TRUTH_1, its own set's header."""
    tx = dbc.Encoder()
    frames = []
    for k in range(3, 40):
        frames.append(tx.message("TRUTH_1", {"CYCLE": k, "SIM_TIME": 0.01 * k}))
        frames.append(tx.message("FSW_TLM_1", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE": k - 3,
                                               "EXEC_TIME": 0}))
        frames.append(tx.message("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": k - 3,
                                             "DELTA_C": 0.0}))
        frames.append(tx.message("FSW_TLM_2", {"CYCLE_TAG": (k - 3) % 16, "ATT_ERR": 0.0, "THETA_LR": 0.0}))
        frames.append(tx.message("TRUTH_2", {"CYCLE_TAG": k % 16, "ALPHA": 0.0, "ALPHA_W": 0.0}))
    _record(tmp_path / "r.rrd", frames)
    st = store(tmp_path / "r.rrd")
    np.testing.assert_array_equal(series(st, "/bus/TRUTH_2/ALPHA", "cycle")[0], np.arange(3, 40))
    np.testing.assert_array_equal(series(st, "/bus/FSW_TLM_2/ATT_ERR", "cycle")[0], np.arange(0, 37))


def test_e2e_errors_lost_frames_modes_and_commits_are_events(tmp_path):
    """(STATUS_TUNER: a frame whose E2E counter the recorder checks on receipt; a MAC-covered one's, e.g.
    STATUS_FSW's, is checked only once authenticated, which the recorder, without the key, never does.)"""
    tx = dbc.Encoder()

    def status(state: str) -> can.Message:
        return tx.message("STATUS_TUNER", {"TUNER_STATE": state, "PARAM_TXN": 1, "EVALUATIONS": 0})

    frames = [status("IDLE")]
    frames.append(tx.message("PARAM_COMMIT", {"PARAM_COUNT": 9, "ROLLBACK": 0, "TABLE_VERSION": 3,
                                                "FRESHNESS": 41}))
    frames.append(status("RUNNING"))
    tx.encode("STATUS_TUNER", {"TUNER_STATE": "RUNNING", "PARAM_TXN": 1, "EVALUATIONS": 0})  # one lost
    frames.append(status("RUNNING"))
    bad = status("RUNNING")
    bad.data = bytearray(bad.data)
    bad.data[7] ^= 0xFF
    frames.append(bad)
    _record(tmp_path / "r.rrd", frames)
    st = store(tmp_path / "r.rrd")
    texts = {kind: list(series(st, f"/events/{kind}", "log_time", "TextLog:text")[1])
             for kind in ("mode", "param", "lost", "e2e")}
    assert texts["mode"] == ["STATUS_TUNER.TUNER_STATE: - -> IDLE", "STATUS_TUNER.TUNER_STATE: IDLE -> RUNNING"]
    assert texts["param"] == ["PARAM_COMMIT of 9 parameters, version 3, freshness 41"]
    assert texts["lost"] == ["STATUS_TUNER: LOST (1 frames lost)"]
    assert texts["e2e"] == ["STATUS_TUNER: CRC_ERROR"]


def test_wall_time_follows_realtime_sim_ctrl(tmp_path):
    tx = dbc.Encoder()
    frames = [tx.message("SIM_CTRL", {"CMD": dbc.enum_value("SIM_CTRL", "CMD", "START"),
                                      "SIM_MODE": dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME"),
                                      "NOISE": 1, "POINT": 1, "CASE_NUM": 4, "CONDITION": 0, "SEED": 1})]
    frames += [m for k in range(5) for m in _cycle_frames(tx, k)]
    rec = _record(tmp_path / "r.rrd", frames)
    assert rec.wall_time is True
    t, _ = series(store(tmp_path / "r.rrd"), "/bus/TRUTH_2/ALPHA", "wall_time")
    assert len(t) == 5


def test_a_notifier_drives_the_recorder_on_a_virtual_bus(tmp_path):
    channel = f"rec-{id(tmp_path)}"
    with (can.Bus(interface="virtual", channel=channel) as rx_bus,
          can.Bus(interface="virtual", channel=channel) as tx_bus):
        rec = open_stream("test", rrd=tmp_path / "n.rrd")
        recorder = RerunRecorder(rec)
        notifier = can.Notifier(rx_bus, [recorder], timeout=0.05)
        tx = dbc.Encoder()
        for k in range(10):
            for m in _cycle_frames(tx, k):
                tx_bus.send(m)
        deadline = time.monotonic() + 5
        while recorder.frames < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        notifier.stop()
        recorder.stop()
        close_stream(rec)
    t, _ = series(store(tmp_path / "n.rrd"), "/bus/ACT_CMD/DELTA_C", "sim_time")
    assert len(t) == 10


def test_an_unwritable_recording_is_a_clear_error(tmp_path):
    with pytest.raises(RecorderError, match="cannot write"):
        open_stream("test", rrd=tmp_path / "missing" / "x.rrd")
