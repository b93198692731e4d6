"""The bench's security (docs/security.md): the key, the authenticated commit on the bus, replays.

Each test is an attack of the threat model (an attacker who can send and record any frame on the
bus, without the key) that must change nothing. In-process over python-can ``virtual``; the same
attacks against the processes on vcan are in tests/test_fuzz_vcan.py.
"""

from __future__ import annotations

import os
import stat
import threading
import time
import uuid

import can
import pytest

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.bench.tuner import SilError, TunerClient
from bus_defs import dbc
from bus_defs.config import BusConfig, open_bus
from bus_defs.database import lookup_id
from flight_sw import node as fsw_node
from flight_sw.freshness import CounterFile
from flight_sw.node import STANDBY, FswConfig, FswNode
from flight_sw.params import PARAMS
from flight_sw.upload import BENCH_KEY, BenchKeyError, init_key, load_key, resolve_key
from plant_sim.vehicle import default_vehicle

KEY = bytes(range(7, 39))


def _table(k_f: float | None = None):
    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    return table if k_f is None else table.replace(k_f=k_f)


class Bench:
    """An FSW node in a thread, a tuner, and an attacker's bus on one ``virtual`` channel."""

    def __init__(self, state_file=None) -> None:
        self.cfg = BusConfig(interface="virtual", channel=f"sec-{uuid.uuid4().hex}")
        self.opened: list[can.BusABC] = []
        self.state_file = state_file
        self.fsw: FswNode | None = None
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None

    def bus(self) -> can.BusABC:
        self.opened.append(open_bus(self.cfg))
        return self.opened[-1]

    def start_fsw(self) -> FswNode:
        self.stop = threading.Event()
        self.fsw = FswNode(self.bus(), FswConfig(key=KEY, state_file=self.state_file))
        self.thread = threading.Thread(target=self.fsw.run, args=(self.stop,), daemon=True)
        self.thread.start()
        return self.fsw

    def stop_fsw(self) -> None:
        self.stop.set()
        assert self.thread is not None
        self.thread.join(5)

    def close(self) -> None:
        self.stop.set()
        for b in self.opened:
            b.shutdown()


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path / "counters.json")
    yield b
    b.close()


def _recording_tuner(bench: Bench) -> tuple[TunerClient, list[can.Message]]:
    tuner = TunerClient(bench.bus(), key=KEY)
    sent: list[can.Message] = []
    transmit = tuner.bus.send

    def tap(msg: can.Message, timeout=None) -> None:  # the attacker records every frame on the bus
        sent.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False))
        transmit(msg)

    tuner.bus.send = tap  # type: ignore[method-assign]
    return tuner, sent


def _status(tuner: TunerClient) -> tuple[int, int]:
    got = tuner.wait_for("STATUS_FSW", 5)
    assert got is not None
    return int(got.values["PARAM_CRC"]), int(got.values["FSW_MODE"])


def _replay(attacker: can.BusABC, frames: list[can.Message], encoder: dbc.Encoder) -> None:
    """Replay recorded frames; E2E-protected ones re-stamped with counters that follow the bus's
    (anyone can: E2E has no secret), so that only the authentication can refuse them."""
    for m in frames:
        name = lookup_id(m.arbitration_id)
        if name == "PARAM_SET":
            values = {k: v for k, v in dbc.decode(name, bytes(m.data)).items() if not k.startswith("E2E_")}
            m = encoder.message(name, values)
        attacker.send(m)


def _commit_answers(tuner: TunerClient) -> list[str]:
    acks = []
    while (got := tuner.wait_for("PARAM_ACK", 0.5)) is not None:
        if got.values["ACK_OF"] == 1:
            acks.append(dbc.enum_label("PARAM_ACK", "REASON", int(got.values["REASON"])))
    return acks


def test_a_recorded_upload_replayed_after_a_later_one_never_becomes_active_again(bench) -> None:
    """SEC-1 on the bus: record upload A, upload B, replay A verbatim (after B, after 257 more
    transactions, after a RESET, after a restart of the flight software): B stays active."""
    bench.start_fsw()
    tuner, sent = _recording_tuner(bench)
    crc_a = tuner.upload(_table())
    a_frames = [m for m in sent if lookup_id(m.arbitration_id) in ("PARAM_SET", "PARAM_COMMIT", "PARAM_AUTH")]
    crc_b = tuner.upload(_table(k_f=2.5))
    assert crc_a != crc_b and bench.fsw.active_crc == crc_b
    attacker = bench.bus()
    for m in a_frames:  # verbatim
        attacker.send(m)
    assert "OK" not in _commit_answers(tuner) and bench.fsw.active_crc == crc_b
    enc = dbc.Encoder()
    for _ in range(16):  # the attacker's E2E counters catch up with any history
        enc.next_counter("PARAM_SET")
    _replay(attacker, a_frames, enc)
    assert _commit_answers(tuner) == ["STALE_FRESHNESS"]
    assert bench.fsw.active_crc == crc_b
    for _ in range(257):  # the 8-bit transaction id wraps; the freshness value does not
        tuner.new_transaction()
    crc_b = tuner.upload(_table(k_f=2.5))
    tuner.sim_ctrl("RESET")
    _replay(attacker, a_frames, enc)
    assert _commit_answers(tuner) == ["STALE_FRESHNESS"]
    assert bench.fsw.active_crc == crc_b and bench.fsw.mode == STANDBY
    bench.stop_fsw()
    restarted = bench.start_fsw()  # the same counter file: the freshness value survives the restart
    _replay(attacker, a_frames, enc)
    assert _commit_answers(tuner) == ["STALE_FRESHNESS"]
    assert restarted.active is None and restarted.params.freshness == 4  # A, B, the 3rd upload, RESET


def test_a_made_up_table_signed_with_the_public_key_is_refused(bench) -> None:
    """SEC-2 on the bus: k_f = 9.9, kfb = 0 signed with the published default key."""
    bench.start_fsw()
    good = TunerClient(bench.bus(), key=KEY)
    crc = good.upload(_table())
    forger = TunerClient(bench.bus(), key=BENCH_KEY)
    # it cannot authenticate SEC_STATUS, but it reads the counters off the bus as anyone can
    forger.fsw_freshness, forger.fsw_version = good.fsw_freshness, good.fsw_version
    forged = _table().replace(k_f=9.9, kfb=0.0)
    forger.new_transaction()
    values = [getattr(forged, p.name) for p in PARAMS]
    for p, v in zip(PARAMS, values, strict=True):
        assert forger.set_param(p.index, v) == "OK"  # staging is not activation
    with pytest.raises(SilError, match="no authenticated PARAM_ACK"):  # nor can it read the answer's authenticator
        forger.commit(values, timeout=2.0)
    assert bench.fsw.active_crc == crc


def test_the_fsw_process_refuses_the_public_key_unless_told_it_is_insecure(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("ACLDT_BENCH_KEY", str(tmp_path / "none.key"))
    assert fsw_node.main(["--can-interface", "virtual", "--period", "0"]) == 2
    err = capsys.readouterr().err
    assert "no bench key" in err and "acldt key init" in err
    with pytest.raises(BenchKeyError):
        resolve_key(None, insecure=False)
    assert resolve_key(None, insecure=True) == BENCH_KEY
    # with the explicit flag it gets past the key (and stops at the bad period)
    assert fsw_node.main(["--can-interface", "virtual", "--period", "0", "--insecure-bench-key"]) == 2
    assert "period must be positive" in capsys.readouterr().err


def test_key_init_writes_a_0600_key_and_never_overwrites(tmp_path) -> None:
    path = tmp_path / "cfg" / "bench.key"
    assert init_key(path) is True
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_key(path)
    assert len(key) == 32 and key != BENCH_KEY
    with pytest.raises(BenchKeyError, match="exists"):
        init_key(path)
    assert init_key(path, exist_ok=True) is False and load_key(path) == key
    other = tmp_path / "other.key"
    init_key(other)
    assert load_key(other) != key  # random per bench


def test_a_key_file_others_can_read_or_holding_the_public_key_is_refused(tmp_path) -> None:
    path = tmp_path / "bench.key"
    init_key(path)
    os.chmod(path, 0o644)
    with pytest.raises(BenchKeyError, match="chmod 600"):
        load_key(path)
    public = tmp_path / "public.key"
    public.write_text(BENCH_KEY.hex())
    os.chmod(public, 0o600)
    with pytest.raises(BenchKeyError, match="published"):
        load_key(public)


def test_acldt_key_init_and_path(tmp_path, capsys) -> None:
    from acldt_opt.cli import main

    path = tmp_path / "k" / "bench.key"
    assert main(["key", "init", "--path", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert main(["key", "init", "--path", str(path)]) == 2  # never overwrites
    assert "exists" in capsys.readouterr().err
    assert main(["key", "init", "--if-missing", "--path", str(path)]) == 0
    assert main(["key", "path", "--path", str(path)]) == 0
    assert str(path) in capsys.readouterr().out


def test_the_counters_survive_a_restart_and_only_grow(tmp_path) -> None:
    path = tmp_path / "c.json"
    b = Bench(path)
    try:
        b.start_fsw()
        tuner = TunerClient(b.bus(), key=KEY)
        tuner.upload(_table())
        tuner.upload(_table(k_f=2.5))
        assert CounterFile(path).load().freshness == 2 and CounterFile(path).load().version == 2
        b.stop_fsw()
        b.start_fsw()
        fresh = TunerClient(b.bus(), key=KEY)  # a new tuner learns the counters from SEC_STATUS
        fresh.upload(_table())
        assert CounterFile(path).load().freshness == 3 and b.fsw.params.version == 3
    finally:
        b.close()


@pytest.mark.parametrize("spec", PARAMS, ids=[p.name for p in PARAMS])
def test_every_documented_bound_uploads_as_the_wire_carries_it(spec) -> None:
    """SEC-7: one rounding rule (binary32, `flight_sw.params.in_range`) for every checker: a bound that
    passes `evaluate` (make_table) also passes the flight software's check of its binary32 value."""
    import struct

    from flight_sw.param_store import ParamStore
    from flight_sw.params import check_value, in_range

    store = ParamStore(KEY, lambda t: t)
    for bound in (spec.lo, spec.hi):
        if spec.name == "filter_order" or spec.name == "filter_unit_dc":
            continue  # discrete values, exact in binary32
        wire = struct.unpack("<f", struct.pack("<f", bound))[0]
        assert check_value(spec.name, bound) == bound  # evaluate / --params
        assert in_range(spec, wire)
        assert store.set(1, spec.index, wire, in_standby=True) == "OK"  # the flight software
    for outside in (spec.lo - max(abs(spec.lo), 1.0) * 1e-3, spec.hi + max(abs(spec.hi), 1.0) * 1e-3):
        assert store.set(1, spec.index, outside, in_standby=True) == "OUT_OF_RANGE"


def test_the_bounds_of_the_issue_upload_end_to_end(bench) -> None:
    """tau_est = 0.01, zero = pole1 = 1e-4, tau_lr = 0.01, bucket_limit = 0.2 over the bus."""
    bench.start_fsw()
    tuner = TunerClient(bench.bus(), key=KEY)
    table = _table().replace(tau_est=0.01, tau_lr=0.01, bucket_limit=0.2)
    tuner.new_transaction()
    for name, v in (("tau_est", 0.01), ("zero", 1e-4), ("pole1", 1e-4), ("tau_lr", 0.01), ("bucket_limit", 0.2)):
        assert tuner.set_param(next(p.index for p in PARAMS if p.name == name), v) == "OK", name
    assert tuner.upload(table) == bench.fsw.active_crc


class _NeverEmpty:
    """A receive queue a flood keeps full: every receive returns another frame at once."""

    def __init__(self) -> None:
        self.taken = 0

    def recv(self, timeout: float | None = None) -> can.Message:
        self.taken += 1
        return can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False)


def test_a_flood_faster_than_the_tuner_drains_never_keeps_it_past_its_deadline(bench) -> None:
    """SEC-11: during a run the tuner takes its frames in batches; a bus flooded faster than it drains
    them (the receive queue never empties) must not keep it in the batch: it gives up at its deadline
    as on a quiet bus (a clean CI run's flood test hung 900 s in that loop)."""
    from acldt_opt.bench.tuner import BATCH_S

    tuner = TunerClient(bench.bus(), key=KEY)
    flood = _NeverEmpty()
    tuner.io = flood  # type: ignore[assignment]
    tuner._batch_s = BATCH_S  # as during a run
    done: list[object] = []
    t = threading.Thread(target=lambda: done.append(tuner.wait_for("SIM_RESULT", 0.3)), daemon=True)
    t.start()
    t.join(10)
    assert not t.is_alive(), "the tuner stayed in its batch past its deadline"
    assert done == [None] and flood.taken > 1  # it heard the flood, found no SIM_RESULT, and gave up
    assert tuner.counts["0x7AB"] == flood.taken  # every frame taken was counted


class _Queued:
    """A receive queue holding some frames already (what a run's TRUTH_1 backlog looks like)."""

    def __init__(self, frames: list[can.Message]) -> None:
        self.frames = list(frames)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.frames.pop(0) if self.frames else None


def test_frames_already_queued_are_taken_without_waiting_a_batch_period(bench, monkeypatch) -> None:
    """A caller that returns on one frame (the run loop, on every TRUTH_1) finds the next ones queued
    at once; the tuner sleeps a batch period only when nothing is queued. (Sleeping first paced the
    bus evaluator's run to one TRUTH_1 per batch period: 6.8 s for a 1.1 s lockstep transient.)"""
    from acldt_opt.bench import tuner as tuner_mod

    enc = dbc.Encoder()
    frames = []
    for k in range(20):
        values = {s.name: 0 for s in dbc.message("TRUTH_1").signals if not s.name.startswith("E2E_")}
        frames.append(enc.message("TRUTH_1", {**values, "CYCLE": k}))
    tuner = TunerClient(bench.bus(), key=KEY)
    tuner.io = _Queued(frames)  # type: ignore[assignment]
    tuner._batch_s = tuner_mod.BATCH_S
    sleeps: list[float] = []
    monkeypatch.setattr(tuner_mod.time, "sleep", lambda s: sleeps.append(s))
    got = [tuner.wait_for("TRUTH_1", 5) for _ in range(20)]
    assert [int(g.values["CYCLE"]) for g in got if g is not None] == list(range(20))
    assert sleeps == []  # twenty frames, each taken at once
    tuner.wait_for("TRUTH_1", 0.05)  # nothing queued: now it sleeps (batch periods up to the deadline)
    assert sleeps and max(sleeps) <= tuner_mod.BATCH_S


# ------------------------------------------------------------------ not deniable by a few frames (SEC-13..15)

def _overwrite_a_staged_value(bench: Bench, index: int, value: float, times: int) -> tuple[TunerClient, list[str]]:
    """A recording tuner whose genuine PARAM_SET ``index`` is, once acknowledged, overwritten in the same
    transaction by the attacker (a valid value; an E2E frame with a counter that leaves the tuner's
    next one acceptable) — in the first ``times`` transactions. Returns the tuner and its commits' answers."""
    tuner, sent = _recording_tuner(bench)
    attacker = bench.bus()
    set_param, commit = tuner.set_param, tuner.commit
    left = [times]
    answers: list[str] = []

    def overwritten(i: int, v: float, **kw) -> str:
        reason = set_param(i, v, **kw)
        if i == index and left[0] > 0:
            left[0] -= 1
            last = next(m for m in reversed(sent) if lookup_id(m.arbitration_id) == "PARAM_SET")
            ctr = (int(dbc.decode("PARAM_SET", bytes(last.data))["E2E_CTR"]) + 8) % 16
            forged = dbc.encode("PARAM_SET", {"PARAM_TXN": tuner.txn, "PARAM_INDEX": index,
                                              dbc.param_signal(index): value}, counter=ctr)
            attacker.send(can.Message(arbitration_id=dbc.frame_id("PARAM_SET"), data=forged, is_extended_id=False))
            deadline = time.monotonic() + 5
            while bench.fsw.params.staged.get(index) != value and time.monotonic() < deadline:
                time.sleep(0.005)
            assert bench.fsw.params.staged.get(index) == value, "the forged PARAM_SET was not staged"
        return reason

    def answered(*args, **kw):
        got = commit(*args, **kw)
        answers.append(got[0])
        return got

    tuner.set_param = overwritten  # type: ignore[method-assign]
    tuner.commit = answered  # type: ignore[method-assign]
    return tuner, answers


def test_a_forged_param_set_costs_the_upload_one_retry(bench) -> None:
    """SEC-15: a forged PARAM_SET overwrites a staged value (k_f = 9.5) once: the first commit is
    NOT_AUTHENTICATED, the tuner stages the whole table again in a new transaction and the upload
    succeeds; the forged value never becomes active."""
    bench.start_fsw()
    tuner, answers = _overwrite_a_staged_value(bench, 0, 9.5, times=1)
    table = _table()
    assert table.k_f != 9.5
    txn = tuner.txn
    crc = tuner.upload(table)
    assert answers == ["NOT_AUTHENTICATED", "OK"] and tuner.txn == txn + 2
    assert crc == bench.fsw.active_crc == dbc.param_table_crc([getattr(table, p.name) for p in PARAMS])
    assert bench.fsw.params.active.k_f == pytest.approx(table.k_f)


def test_an_upload_overwritten_twice_says_it_retried(bench) -> None:
    bench.start_fsw()
    tuner, answers = _overwrite_a_staged_value(bench, 0, 9.5, times=2)
    with pytest.raises(SilError, match="NOT_AUTHENTICATED after one retry"):
        tuner.upload(_table())
    assert answers == ["NOT_AUTHENTICATED", "NOT_AUTHENTICATED"] and bench.fsw.active is None


def _forge_sec_status(bench: Bench, freshness: int) -> None:
    attacker = bench.bus()
    for ctr in (0, 1):  # one of two consecutive counters follows whatever the tuner saw last
        data = dbc.encode("SEC_STATUS", {"FRESHNESS": freshness, "TABLE_VERSION": 7}, counter=ctr)
        attacker.send(can.Message(arbitration_id=dbc.frame_id("SEC_STATUS"), data=data, is_extended_id=False))


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_a_forged_sec_status_never_uses_the_counter_up(bench) -> None:
    """SEC-13/SEC-22 on the bus: a forged SEC_STATUS of 0xFFFFFFFE. No tuner believes it (it has no valid
    SEC_STATUS_AUTH), an old one nor a new one; and a tuner that signs 0xFFFFFFFF anyway (the key's
    holder, confused) is refused by the flight software (STALE_FRESHNESS: beyond its window) with its
    counter file unchanged — the counter is never used up."""
    bench.start_fsw()
    tuner = TunerClient(bench.bus(), key=KEY)
    tuner.upload(_table())
    _forge_sec_status(bench, 0xFFFFFFFE)
    tuner._pump(tuner.clock() + 0.3)
    assert tuner.fsw_freshness == bench.fsw.params.freshness == 1
    crc = tuner.upload(_table(k_f=2.5))
    assert crc == bench.fsw.active_crc and bench.fsw.params.freshness == 2
    before = bench.state_file.read_bytes()
    fresh = TunerClient(bench.bus(), key=KEY)
    _forge_sec_status(bench, 0xFFFFFFFE)
    assert fresh.security_counters(5)[0] == 2  # only the authenticated SEC_STATUS counts
    confused = TunerClient(bench.bus(), key=KEY)
    confused.fsw_freshness, confused.fsw_version = 0xFFFFFFFE, bench.fsw.params.version
    with pytest.raises(SilError, match="STALE_FRESHNESS"):
        confused.upload(_table(k_f=3.0))
    assert bench.state_file.read_bytes() == before and bench.fsw.params.freshness == 2
    assert bench.fsw.active_crc == crc
    assert tuner.upload(_table(k_f=3.0)) == bench.fsw.active_crc  # the counter goes on from 3
    assert bench.fsw.params.freshness == 3
