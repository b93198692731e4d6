"""Fuzz and attack suite against the running processes on a real vcan (docs/security.md, SEC-6).

Each test is one guest run of tests/fuzz_driver.py; the figures it returns are printed (``-s``) and
checked here.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from test_sil_vcan import _in_process_wire

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import run_on_vcan
from acldt_opt.measure.runner import measure_in_process

ROOT = Path(__file__).resolve().parent.parent
DRIVER = Path(__file__).resolve().parent / "fuzz_driver.py"
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")]


def _scenario(name: str, tmp_path: Path, timeout: float, **env: str) -> dict:
    """The driver's scenario ``name`` in one guest (real-time ones: the guest under SCHED_FIFO on the host)."""
    out = tmp_path / f"{name}.json"
    realtime = name == "rtflood" or env.get("FORGE_MODE") == "realtime"
    rc = run_on_vcan([sys.executable, str(DRIVER), name, str(out)], cwd=ROOT, timeout=timeout,
                     env={**os.environ, **env}, realtime=realtime)
    assert rc == 0, f"driver {name} exited {rc}"
    result = json.loads(out.read_text())
    print(f"\n{name} figures: " + json.dumps({k: v for k, v in result.items() if not k.endswith("_err")}))
    return result


@pytest.mark.slow
def test_100k_random_frames_crash_nothing_hang_nothing_and_change_no_table(tmp_path: Path) -> None:
    r = _scenario("fuzz", tmp_path, timeout=600)
    assert sum(r["kinds"].values()) == r["frames"] == 100_000
    assert r["fsw_exit"] == 0 and r["plant_exit"] == 0, (r["fsw_err"], r["plant_err"])  # 0 crashes
    assert r["fsw_alive"] and r["plant_alive"]  # 0 hangs: both answer after the campaign
    assert r["crc_after"] == r["crc_before"]  # the active table never changed
    assert r["upload_after"] is True  # and a genuine authenticated upload still works
    for node, key in (("FSW", "fsw_counters"), ("PLANT", "plant_counters")):
        got, want = r[key], r["expected"][node]
        assert got is not None, r[f"{node.lower()}_err"]
        assert got["wrong_dlc"] == want["wrong_dlc"] > 0, (node, got, want)  # every one accounted for
        assert got["crc"] == want["crc"] > 0, (node, got, want)
        assert got["unknown_id"] == 0, (node, got)  # unknown, 29-bit and remote: dropped by the kernel


def test_a_flood_during_a_lockstep_run_leaves_max_alpha_bit_exact(tmp_path: Path) -> None:
    r = _scenario("flood", tmp_path, timeout=600)
    sil = r["sil"]
    assert r["rc"] == 0 and sil["valid"], sil
    assert sil["bit_exact"] is True and sil["fsw_mode"] == "STANDBY"
    assert r["sent"] > 1000 and r["flood_s"] > sil["wall_s"]  # the flood covered the whole run


@pytest.mark.slow
@pytest.mark.realtime
def test_a_flood_during_a_real_time_run_leaves_it_valid_or_reports_the_load(tmp_path: Path) -> None:
    """SEC-11: a real-time run under the flood of SEC-5 (unknown ids, random payloads on every
    identifier the nodes receive, replays, at the sender's maximum rate) is either valid with its
    commands on time, or invalid with a reason that gives the late commands, the bus load and the
    fault counters that grew; never a valid result from a loop that did not run on time."""
    r = _scenario("rtflood", tmp_path, timeout=900)
    quiet, sil = r["quiet"], r["sil"]
    assert sil is not None and quiet is not None, r
    load, base = sil["load"], quiet["load"]
    print(f"\nquiet run: {quiet['reason']}\nflooded run: {sil['reason']}")
    assert r["sent"] > 1000 and r["flood_s"] > sil["wall_s"]  # the flood covered the whole run
    # the load is seen: the interface counter has the flood in it, also the 40 % on unknown
    # identifiers that the kernel filters keep from every process (the tuner's included)
    assert load["bus_frames_per_s"] >= 0.5 * r["rate"], (load, r["rate"])
    assert load["bus_frames"] - load["tuner_frames"] >= 0.2 * r["rate"] * load["wall_s"], (load, r["rate"])
    assert base["bus_frames"] - base["tuner_frames"] < 0.05 * base["bus_frames"], base  # without: (almost) none
    # random payloads on the nodes' own identifiers: their CRC counters grew (and went on the wire)
    assert load["faults_grown"]["FSW"].get("CRC_ERR", 0) > 0 and load["faults_grown"]["PLANT"].get("CRC_ERR", 0) > 0
    if sil["valid"]:
        assert load["late_commands"] <= load["late_allowed"], load  # a valid result ran on time
        if quiet["valid"]:
            assert sil["max_alpha_deg"] == pytest.approx(quiet["max_alpha_deg"], rel=0.1)
    else:
        reason = sil["reason"]
        assert "commands late" in reason and "frames/s" in reason and "fault counters grown" in reason, reason
        assert "CRC_ERR" in reason, reason


def test_forged_frames_sent_first_in_lockstep_end_invalid_naming_the_attack_with_the_genuine_max_alpha(
        tmp_path: Path) -> None:
    """SEC-24, the issue's table on vcan, lockstep: a forger without the key races the genuine frame
    of every cycle with a 0.5° bias (SENSORS_IMU in one run, ACT_CMD in another). Whatever it wins,
    the genuine frames are used (Max α bit-exact with the in-process twin) and the run is invalid,
    its reason naming the attack and the node that saw it."""
    runs = _scenario("forge", tmp_path, timeout=900, FORGE_MODE="lockstep", FORGE_FRAMES="SENSORS_IMU,ACT_CMD")
    for frame, who in (("SENSORS_IMU", "fsw"), ("ACT_CMD", "plant")):
        r = runs[frame]
        sil = r["sil"]
        assert r["sent"] > 400 and sil is not None, r
        assert sil["max_alpha_equals_in_process"] is True, sil  # the genuine figure, to the last bit
        assert not sil["valid"] and "attack on the bus" in sil["reason"] and who in sil["reason"], sil["reason"]
        assert sil["bus_security"][who]["CONFLICTS"] > 0, sil["bus_security"]


@pytest.mark.slow
@pytest.mark.realtime
def test_forged_frames_sent_first_in_real_time_never_end_valid_with_another_figure(tmp_path: Path) -> None:
    """SEC-24 in real time: the forger races the genuine frames (the sensors' a cycle ahead: it wins;
    the command's right after the sensors: the flight software, under SCHED_FIFO, usually answers
    first). A run where a forged frame came first is reported invalid naming the attack; a valid run
    has the genuine figure (equal to the in-process twin's when no command was late). Then the issue's last real-time
    row: a 400 ms stall of the flight software, every STATUS_PLANT followed by a forged one saying
    LATE_CMDS = 0: the run is invalid for its late commands (counted inside the plant's authenticated
    result), the forgery changes nothing."""
    runs = _scenario("forge", tmp_path, timeout=900, FORGE_MODE="realtime", FORGE_FRAMES="SENSORS_IMU,ACT_CMD")
    for frame in ("SENSORS_IMU", "ACT_CMD"):
        r = runs[frame]
        sil = r["sil"]
        assert r["sent"] > 400 and sil is not None, r
        attacked = any(c and (c["CONFLICTS"] or c["AUTH_FAIL"]) for c in sil["bus_security"].values())
        if attacked:
            assert not sil["valid"] and "attack on the bus" in sil["reason"], sil["reason"]
        elif sil["valid"] and sil["load"]["late_commands"] == 0:  # no forgery won: the genuine figure (the
            # twin here runs on the host, the bench in the guest: 1e-9, where a 0.5 deg forgery moves it 1e-1),
            # with the law the bench flew (the fixed and float64 laws differ by 2e-4 relative)
            assert sil["max_alpha_deg"] == pytest.approx(_in_process_wire(backend=sil["backend"]), rel=1e-9), (
                sil["max_alpha_deg"], sil["backend"])
    assert "attack on the bus" in runs["SENSORS_IMU"]["sil"]["reason"]  # a cycle ahead, the forger wins
    r = _scenario("forge", tmp_path, timeout=600, FORGE_MODE="realtime", FORGE_FRAMES="STATUS_PLANT",
                  FORGE_SIL_ARGS="--debug-delay-cycle 100 --debug-delay-ms 400")["STATUS_PLANT"]
    sil = r["sil"]
    assert r["sent"] > 20 and sil is not None, r
    assert not sil["valid"] and sil["load"]["late_commands"] > sil["load"]["late_allowed"], (sil["reason"], sil["load"])
    # the stall was the flight software's own busy wait, the guest had its host CPU: the bench's fault (TIME-12)
    assert sil["host"]["measured"] and "cause: the bench's" in sil["reason"], (sil["reason"], sil["host"])


@pytest.mark.slow
def test_forged_measurement_frames_sent_first_leave_the_genuine_measurement_and_say_attacked(tmp_path: Path) -> None:
    """SEC-25 on vcan: ``acldt measure --case 4 --point final`` in lockstep while a forger without the
    key sends, ahead of each cycle's genuine frames, FSW_TLM_1 and FSW_TLM_MEAS (e and r + 0.5°) and
    ACT_CMD (δc + 0.5°). The measurement is the genuine one to the last bit (the in-process twin's
    margins, MEAS-7), the injection flew in every cycle, and the run is reported invalid naming the
    attack (exit status 1); had no forged frame been seen, it would be valid."""
    r = _scenario("measureforge", tmp_path, timeout=900)
    m = r["measure"]
    assert r["sent"] > 3000 and m is not None, r
    (twin,) = measure_in_process([(4, "final", dict(get_case(4).point("final").params))], backend="fixed")
    want = twin.measured.as_dict()
    assert {k: float.hex(m["margins"][k]) for k in MARGINS} == {k: float.hex(want[k]) for k in MARGINS}
    rec = m["record"]
    assert rec["injected_cycles"] == rec["cycles_recorded"] == m["plan"]["run_cycles"], rec
    seen = {who: c for who, c in m["bus_security"].items() if c and (c["CONFLICTS"] or c["AUTH_FAIL"])}
    print(f"\nmeasurement: {m['reason']}; what each receiver saw: {m['bus_security']}; "
          f"the record's checks: {rec['authentication']}")
    assert seen, m["bus_security"]  # the forged ACT_CMDs at least: the plant's and the recorder's checks
    assert not m["valid"] and r["rc"] == 1 and "attack on the bus" in m["reason"], (m["reason"], r["rc"])
    assert all(who in m["reason"] for who in seen), m["reason"]
