"""The bus recording of a SIL run (docs/rerun.md REC-8, REC-9): ``acldt sil --rrd`` on vcan (host or
one User-Mode Linux guest) read back with rerun-sdk and compared with the candump log of the same run."""

from __future__ import annotations

import json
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
from bus_defs.recorder import entity_path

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
            want = [row[sig] for row in log[name]]
            assert len(t) == 500, (name, sig, len(t))
            np.testing.assert_array_equal(values, np.asarray(want, dtype=float), err_msg=f"{name}.{sig}")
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
