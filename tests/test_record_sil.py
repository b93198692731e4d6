"""The bus recording of a SIL run (docs/rerun.md REC-8, REC-9, REC-16, REC-18): ``acldt sil --rrd`` on vcan
(host or one User-Mode Linux guest: the recording is made by the command on the host from the frames the
bench forwards) read back with rerun-sdk and compared with the candump log of the same run and with the
in-process run of the same design it holds beside the bench's signals; its screenshot shows the overlay."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import CYCLIC_10MS

from acldt_opt.bus_host import uml, vcan
from bus_defs import dbc
from bus_defs.database import frame_info, lookup_id
from bus_defs.recorder import entity_path, signal_display

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not (vcan.native_vcan_available() or uml.uml_available()),
                                                     reason="neither native vcan nor user-mode-linux here")]
pytest.importorskip("rerun")
pytest.importorskip("datafusion")
from rrd_readback import series, store  # noqa: E402


@pytest.fixture(scope="module")
def sil_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    d = tmp_path_factory.mktemp("sil_rrd")
    proc = subprocess.run([sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final", "--json",
                           "--rrd", str(d / "case4.rrd"), "--candump", str(d / "case4.log")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return d, json.loads(proc.stdout)


def _decoded_log(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for msg in can.LogReader(str(path)):
        name = lookup_id(msg.arbitration_id)
        if name is not None and len(msg.data) == 8:
            out.setdefault(name, []).append(dbc.decode(name, bytes(msg.data)))
    return out


def test_sil_recording_holds_every_signal_of_every_cyclic_frame_equal_to_candump(sil_run) -> None:
    d, result = sil_run
    assert result["valid"] and result["cycles"] == 500
    st = store(d / "case4.rrd")
    log = _decoded_log(d / "case4.log")
    for name in CYCLIC_10MS:
        for sig in sorted(frame_info(name).signals):
            t, values = series(st, entity_path(name, sig), "sim_time")
            want = np.asarray([row[sig] for row in log[name]], dtype=float) * signal_display(name, sig)[1]
            assert len(t) == 500, (name, sig, len(t))
            np.testing.assert_array_equal(values, want, err_msg=f"{name}.{sig}")  # in the display unit
            np.testing.assert_allclose(t, np.arange(500) * 0.01, atol=1e-9, err_msg=f"{name}.{sig}")


def test_sil_recording_holds_the_heartbeats_and_the_events(sil_run) -> None:
    d, _ = sil_run
    st = store(d / "case4.rrd")
    for name in ("STATUS_FSW", "STATUS_PLANT", "FAULTS_FSW", "FAULTS_PLANT", "STATUS_TUNER", "SIM_RESULT"):
        for sig in frame_info(name).signals:
            assert len(series(st, entity_path(name, sig), "cycle")[0]) >= 1, (name, sig)
    _, params = series(st, "/events/param", "log_time", "TextLog:text")
    assert any("PARAM_COMMIT" in p for p in params) and any("PARAM_ACK COMMIT: OK" in p for p in params)
    _, modes = series(st, "/events/mode", "log_time", "TextLog:text")
    assert any("STATUS_FSW.FSW_MODE" in m and "-> RUN" in m for m in modes)


def test_sil_recording_overlays_the_bench_on_the_in_process_run_of_the_same_design(sil_run) -> None:
    """REC-16: the model's histories are in the SIL recording under the evaluate recording's entities, on
    the same timelines and in the same units as the bench's signals, so that each bench signal lies on its
    model signal: a lockstep bench equals the model to half a wire LSB (α to the bit)."""
    from acldt_opt.record import blueprint, signals
    from acldt_opt.record.transient import entity

    d, _ = sil_run
    st = store(d / "case4.rrd")
    for name in signals.BUS:
        frame, sig = signals.BUS[name]
        tb, bench = series(st, signals.bus_entity(name), "sim_time")
        tm, model = series(st, entity(name), "sim_time")
        assert len(model) == 500, name
        np.testing.assert_allclose(tb, tm, rtol=0, atol=1e-9, err_msg=name)
        lsb = frame_info(frame).message.get_signal_by_name(sig).scale * signal_display(frame, sig)[1]
        np.testing.assert_allclose(bench, model, rtol=0, atol=0.5 * lsb + 1e-12, err_msg=name)
    np.testing.assert_array_equal(*(series(st, e, "sim_time")[1] for e in ("/bus/TRUTH_2/ALPHA", entity("alpha"))))
    views = blueprint.overlay_views()
    assert len(views) == len(blueprint.LOOPS)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="no Chromium here")
def test_the_overlay_screenshot_of_a_sil_recording_is_drawn(sil_run, tmp_path) -> None:
    """REC-18: the screenshot tool waits until the bus recording is drawn (it once shot a bus recording
    with 272 KiB of 2.5 MB loaded and called it a success); the README's overlay picture is such a shot."""
    from PIL import Image

    from acldt_opt.record.screenshot import MIN_SERIES_PIXELS, screenshot, series_pixels

    d, _ = sil_run
    png = screenshot(d / "case4.rrd", tmp_path / "shot.png", timeout_s=300)
    assert Image.open(png).size == (1600, 1000)
    assert series_pixels(png.read_bytes()) >= 2 * MIN_SERIES_PIXELS
    committed = ROOT / "docs" / "rerun_sil_overlay_case4.png"
    assert Image.open(committed).size == (1600, 1000) and series_pixels(committed.read_bytes()) >= 2 * MIN_SERIES_PIXELS
    assert "docs/rerun_sil_overlay_case4.png" in (ROOT / "README.md").read_text()
