"""Key rotation (docs/security.md SEC-16): ``acldt key rotate``, the key ring, the nodes taking the
new key at the next RESET, and no key in any output."""

from __future__ import annotations

import json
import logging
import os
import secrets
import signal
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.bench.tuner import SilError, TunerClient
from bus_defs import dbc, secoc
from bus_defs.keyring import KeyRing, command_keys, rotate_key
from flight_sw.node import STANDBY, FswConfig, FswNode
from flight_sw.params import PARAMS
from plant_sim.node import PlantNode
from plant_sim.vehicle import default_vehicle

ROOT = Path(__file__).resolve().parents[1]


def _spellings(key: bytes) -> list[str]:
    """How a key could show in text: hex (either case), the bytes' repr, its halves' hex."""
    h = key.hex()
    return [h, h.upper(), repr(key), h[: len(h) // 2], h[len(h) // 2:]]


def _assert_no_key(text: str, *keys: bytes) -> None:
    for key in keys:
        for s in _spellings(key):
            assert s not in text, "a key appears in an output"


@pytest.fixture
def key_file(tmp_path) -> Path:
    path = tmp_path / "bench.key"
    secoc.init_key(path)
    return path


# ------------------------------------------------------------------ the key file


def test_rotate_writes_a_new_0600_key_and_keeps_the_previous(key_file) -> None:
    old = secoc.load_key(key_file)
    before = os.umask(0)  # whatever the umask: 0600
    try:
        rotate_key(key_file)
    finally:
        os.umask(before)
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    new, previous = secoc.load_keys(key_file)
    assert previous == old and new != old and len(new) == secoc.KEY_BYTES
    assert secoc.load_key(key_file) == new  # every reader takes the newest
    rotate_key(key_file)
    newer, previous = secoc.load_keys(key_file)
    assert previous == new and newer not in (new, old)  # only the one previous key is kept
    assert [p.name for p in key_file.parent.iterdir()] == [key_file.name]  # no temporary file left


def test_rotate_needs_a_usable_key_and_writes_nothing_otherwise(tmp_path, key_file) -> None:
    with pytest.raises(secoc.BenchKeyError, match="acldt key init"):
        rotate_key(tmp_path / "none.key")
    assert not (tmp_path / "none.key").exists()
    os.chmod(key_file, 0o644)
    text = key_file.read_text()
    with pytest.raises(secoc.BenchKeyError, match="chmod 600"):
        rotate_key(key_file)
    assert key_file.read_text() == text
    bad = tmp_path / "bad.key"
    bad.write_text(secrets.token_hex(32) + "\nnot hex\n")
    os.chmod(bad, 0o600)
    with pytest.raises(secoc.BenchKeyError, match="line 2 is not hex") as err:
        secoc.load_keys(bad)
    _assert_no_key(str(err.value), bytes.fromhex(bad.read_text().split()[0]))


def test_acldt_key_rotate_exit_codes_and_no_key_in_any_output(tmp_path, capsys) -> None:
    from acldt_opt.cli import main

    path = tmp_path / "k" / "bench.key"
    assert main(["key", "rotate", "--path", str(path)]) == 2  # nothing to rotate
    err = capsys.readouterr().err
    assert "no key to rotate" in err and "acldt key init" in err and not path.exists()
    outputs = [err]
    assert main(["key", "init", "--path", str(path)]) == 0
    assert main(["key", "init", "--path", str(path)]) == 2  # never overwrites: says rotate
    assert main(["key", "init", "--if-missing", "--path", str(path)]) == 0
    assert main(["key", "rotate", "--path", str(path)]) == 0
    assert main(["key", "rotate", "--path", str(path)]) == 0
    assert main(["key", "path", "--path", str(path)]) == 0
    got = capsys.readouterr()
    outputs += [got.out, got.err]
    assert "acldt key rotate" in got.err and "previous one kept" in got.out and str(path) in got.out
    os.chmod(path, 0o640)
    assert main(["key", "rotate", "--path", str(path)]) == 2  # a key others can read is not rotated
    assert main(["key", "init", "--if-missing", "--path", str(path)]) == 2
    got = capsys.readouterr()
    assert "chmod 600" in got.err
    outputs += [got.out, got.err]
    os.chmod(path, 0o600)
    _assert_no_key("\n".join(outputs), *secoc.load_keys(path))


# ------------------------------------------------------------------ the key ring


def test_the_key_ring_offers_the_rotated_key_adopts_it_and_drops_the_old(key_file) -> None:
    ring = KeyRing(key_file)
    old = ring.current
    assert ring.candidates() == (old,)
    rotate_key(key_file)
    new = secoc.load_key(key_file)
    assert ring.current == old  # until adopted, the old key
    assert ring.candidates() == (old, new)  # the file is re-read when it changed
    with pytest.raises(ValueError, match="only a key of its file"):
        ring.adopt(secrets.token_bytes(32))
    assert ring.adopt(new) and ring.current == new and ring.candidates() == (new,)
    assert not ring.adopt(new)
    rotate_key(key_file)
    rotate_key(key_file)  # two rotations between RESETs: the newest is offered
    assert ring.candidates() == (new, secoc.load_key(key_file))
    os.chmod(key_file, 0o644)  # an unusable file keeps the keys held
    key_file.touch()
    assert ring.candidates()[0] == new and "chmod 600" in (ring.reload_error or "")
    _assert_no_key(repr(ring) + str(ring) + (ring.reload_error or ""), new, old)
    fixed = KeyRing.fixed(new)
    assert fixed.candidates() == (new,) and not fixed.adopt_newest()
    _assert_no_key(repr(fixed), new)


def test_only_a_reset_may_use_the_rotated_key(key_file) -> None:
    ring = KeyRing(key_file)
    rotate_key(key_file)
    keys = command_keys(ring)
    reset, start = ({"CMD": dbc.enum_value("SIM_CTRL", "CMD", c)} for c in ("RESET", "START"))
    assert keys(reset) == ring.candidates() and len(keys(reset)) == 2
    assert keys(start) == (ring.current,)


# ------------------------------------------------------------------ the nodes


def _until(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _sender(bus: can.BusABC, tuner: TunerClient, key: bytes) -> TunerClient:
    """Another tuner with ``key``, continuing ``tuner``'s E2E counters (so that only the MAC decides)."""
    other = TunerClient(bus, key=key)
    other.tx = tuner.tx
    return other


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_running_nodes_take_the_rotated_key_at_the_next_reset_and_then_refuse_the_old(
        buses, key_file, tmp_path, caplog) -> None:
    """SEC-16: both nodes started on the old key keep it (uploads, runs) after ``acldt key rotate``
    until a RESET authenticated with the new key; they adopt it there, and from then on refuse
    commits and commands made with the old key; a RESET with a random key is refused. Nothing the
    nodes or the tuner log, and no ``repr`` of their key holders, shows a key."""
    caplog.set_level(logging.DEBUG)
    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    values = [getattr(table, p.name) for p in PARAMS]
    old = secoc.load_key(key_file)
    stop = threading.Event()
    plant = PlantNode(buses(), pm, key=KeyRing(key_file), freshness_file=tmp_path / "plant.json")
    fsw = FswNode(buses(), FswConfig(key=KeyRing(key_file), period_s=pm.vehicle.timing.sample_period_s,
                                     state_file=tmp_path / "fsw.json"))
    threads = [threading.Thread(target=n.run, args=(stop,), daemon=True) for n in (plant, fsw)]
    for t in threads:
        t.start()
    try:
        tuner = TunerClient(buses(), key=KeyRing(key_file))
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        rotate_key(key_file)
        new = secoc.load_key(key_file)
        # until the RESET: the old key everywhere (the tuner's upload before its RESET included)
        assert tuner.upload(table) == crc and fsw.cfg.key.current == plant.keys.current == tuner.key == old
        early = _sender(buses(), tuner, new)  # the new key is not valid before the handshake …
        early.fsw_freshness = tuner.fsw_freshness
        early.new_transaction()
        for p, v in zip(PARAMS, values, strict=True):
            assert early.set_param(p.index, v) == "OK"
        with pytest.raises(SilError, match="no authenticated PARAM_ACK"):  # refused, and its answer is signed with
            early.commit(values, timeout=2.0)                            # the old key: nothing this sender can trust
        assert fsw.active_crc == crc
        refused = fsw.commands.refused, plant.commands.refused
        early._sent_freshness = tuner._sent_freshness + 100
        early.sim_ctrl("START")  # … nor for any command but a RESET
        assert _until(lambda: (fsw.commands.refused, plant.commands.refused) == (refused[0] + 1, refused[1] + 1))
        assert fsw.mode == STANDBY
        tuner._sent_freshness = early._sent_freshness  # (the tuner's counter stays above what was sent)
        # a RESET with a random key is refused by both, and changes no key
        forger = _sender(buses(), tuner, secrets.token_bytes(32))
        forger._sent_freshness = tuner._sent_freshness + 10
        forger.sim_ctrl("RESET", case=4, point="final")
        assert _until(lambda: (fsw.commands.refused, plant.commands.refused) == (refused[0] + 2, refused[1] + 2))
        assert fsw.cfg.key.current == plant.keys.current == old
        tuner._sent_freshness = forger._sent_freshness
        # the RESET: signed with the new key, both nodes adopt it, the run uses it end to end
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        assert tuner.key == new and _until(lambda: fsw.cfg.key.current == plant.keys.current == new)
        result = tuner.run(mode="lockstep", table_crc=crc)
        # the plant's result MAC made with the new key, checked with it by the tuner and the FSW (back in STANDBY)
        assert result.valid and result.cycles == 500 and _until(lambda: fsw.mode == STANDBY)
        assert tuner.upload(table) == crc  # commits under the new key
        # afterwards the old key is refused: a commit, a RESET (the handshake is over), a STOP
        stale = _sender(buses(), tuner, old)
        stale.fsw_freshness, stale._sent_freshness = tuner.fsw_freshness, tuner._sent_freshness + 10
        stale.new_transaction()
        for p, v in zip(PARAMS, values, strict=True):
            assert stale.set_param(p.index, v) == "OK"
        with pytest.raises(SilError, match="no authenticated PARAM_ACK"):
            stale.commit(values, timeout=2.0)
        assert fsw.active_crc == crc
        refused = fsw.commands.refused, plant.commands.refused
        with pytest.raises(SilError, match="READY"):
            stale.reset(case=4, point="final", mode="lockstep", noise=True, seed=1, timeout=0.5)
        stale.sim_ctrl("STOP")
        assert _until(lambda: (fsw.commands.refused, plant.commands.refused) == (refused[0] + 2, refused[1] + 2))
        assert fsw.cfg.key.current == plant.keys.current == new
        holders = [fsw.cfg.key, fsw.cfg, fsw.params, fsw.commands, fsw.results, fsw.measurement, plant.keys,
                   plant.commands, plant.measure_gate, tuner.keys]
        _assert_no_key(" ".join(map(repr, holders)), old, new)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert "took the rotated bench key at RESET" in caplog.text
    _assert_no_key(caplog.text + "\n".join(str(r.args) for r in caplog.records), old, new)


@pytest.mark.parametrize("module", ["flight_sw", "plant_sim"])
def test_the_node_processes_print_no_key(key_file, tmp_path, module: str) -> None:
    """What a node process writes from its start to a clean stop (SIGTERM) names no key, also with a
    rotated key file (two keys)."""
    rotate_key(key_file)
    env = dict(os.environ, ACLDT_FSW_STATE=str(tmp_path / "fsw.json"), ACLDT_PLANT_STATE=str(tmp_path / "p.json"))
    proc = subprocess.Popen([sys.executable, "-m", module, "--can-interface", "virtual", "--can-channel",
                             f"keys-{uuid.uuid4().hex}", "--key-file", str(key_file), "--verbose"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "receive counters" in out, out
    _assert_no_key(out, *secoc.load_keys(key_file))


# ------------------------------------------------------------------ on the bus: the guest sees the host's file


@pytest.mark.vcan
def test_nodes_on_the_bus_take_a_key_rotated_on_the_host_at_the_next_reset(key_file, tmp_path) -> None:
    """SEC-16 where the bench runs (a host vcan, or the User-Mode Linux guest whose root is the host's
    ``/`` through hostfs: the nodes read the very key file the host rotates, no copy): the node
    processes started on the old key take the key ``acldt key rotate`` wrote on the host at the next
    RESET, run with it, then refuse a commit with the old key; their output names no key."""
    from acldt_opt.bus_host import uml, vcan

    if not (vcan.native_vcan_available() or uml.uml_available()):
        pytest.skip("neither native vcan nor user-mode-linux here")
    sync, out, log = tmp_path / "sync", tmp_path / "seen.json", tmp_path / "nodes.log"
    sync.mkdir()
    script = f"{sys.executable} {ROOT / 'tests' / 'keys_driver.py'} {key_file} {sync} {out} > {log} 2>&1"
    rc: list[int] = []
    guest = threading.Thread(target=lambda: rc.append(vcan.run_on_vcan(["sh", "-c", script], cwd=ROOT, timeout=900)))
    guest.start()
    try:
        assert _until(lambda: (sync / "ready").exists() or not guest.is_alive(), timeout=900), "no first run"
        assert (sync / "ready").exists(), log.read_text() if log.exists() else "no log"
        rotate_key(key_file)  # on the host
        (sync / "rotated").write_text("")
    finally:
        guest.join(900)
    assert rc == [0], log.read_text()
    seen = json.loads(out.read_text())
    assert seen == {"run_before": True, "upload_before_reset": True, "tuner_still_old": True,
                    "tuner_took_the_newest": True, "run_after": True, "upload_after": True,
                    "old_key_commit": "no authenticated answer"}, log.read_text()
    text = log.read_text()
    assert "parameter commit refused: NOT_AUTHENTICATED" in text  # the flight software's own word on it
    _assert_no_key(text + out.read_text(), *secoc.load_keys(key_file))
