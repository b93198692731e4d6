"""The issue's attacks on the bus, as tests (docs/security.md SEC-13 … SEC-16): a sender that knows the
DBC and the E2E scheme but not the key, its forged frames sent to arrive *first* (before the genuine
frame of the same cycle, with the E2E counter the receiver expects), every cycle, over python-can's
``virtual`` bus with the two nodes in threads (lockstep). Each must end with the genuine Max α and a
valid run, or a run reported invalid naming the attack; none may end valid with a different figure.

The real-time rows run on vcan in tests/test_fuzz_vcan.py (the guest's forger)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import can
import pytest
from test_sil_nodes import KEY, _bench, _case, _wire_evaluator

from acldt_opt.bench.tuner import SilError, TunerClient
from bus_defs import dbc, e2e
from flight_sw.node import FswConfig, FswNode
from flight_sw.params import PARAMS
from plant_sim.node import PlantNode

pytestmark = pytest.mark.fast


DEG = math.pi / 180.0


class ForgeFirst:
    """An attacker on its own bus that, each time ``node_bus`` is about to send frame ``name``, sends a
    forged copy first (``forge(values)`` → the forged signals, or None to let that one pass): a valid
    CRC, the genuine frame's E2E counter (what the receiver expects next), the right cycle. No key.
    ``after``: the forged copy right after the genuine frame instead (the next E2E counter), before
    whatever the node sends next (its authenticator). ``strict=False``: any bits (a value the DBC does
    not list)."""

    def __init__(self, node_bus: can.BusABC, attacker: can.BusABC, name: str,
                 forge: Callable[[dict], dict | None], *, after: bool = False, strict: bool = True) -> None:
        self.fid, self.name, self.sent = dbc.frame_id(name), name, 0
        send = node_bus.send

        def send_with_forgery(msg: can.Message, timeout: float | None = None) -> None:
            if after:
                send(msg, timeout)
            if msg.arbitration_id == self.fid and not msg.is_extended_id:
                values = {k: v for k, v in dbc.decode(name, bytes(msg.data)).items() if not k.startswith("E2E_")}
                forged = forge(values)
                if forged is not None:
                    counter = (e2e.counter_of(bytes(msg.data)) + int(after)) % 16
                    payload = dbc.encode(name, forged, counter=counter, saturate=strict,
                                         strict=strict)  # not strict: any bits, a value the DBC does not list
                    attacker.send(can.Message(arbitration_id=self.fid, data=payload, is_extended_id=False))
                    self.sent += 1
            if not after:
                send(msg, timeout)

        node_bus.send = send_with_forgery  # type: ignore[method-assign]


def _run(buses, attack: Callable[[object, object, can.BusABC], ForgeFirst | None], *, case: int = 4,
         point: str = "final", listeners: tuple = (), during: str = "run", tuner: Callable | None = None,
         fsw_kw: dict | None = None, run_kw: dict | None = None, mode: str = "lockstep"):
    """Case 4 final in lockstep (or ``mode``) with ``attack(plant, fsw, attacker_bus)`` armed after the
    upload (``during`` the ``"upload"``: before it; ``tuner(plant, fsw, tuner)``: a last word on the
    tuner and the nodes)."""
    _, pm, table = _case(case, point)
    stop, threads, plant, fsw = _bench(buses, pm, fsw_kw=fsw_kw)
    try:
        client = TunerClient(buses(), key=KEY, listeners=listeners)
        if tuner is not None:
            tuner(plant, fsw, client)
        client.wait_nodes(10)
        forger = attack(plant, fsw, buses()) if during == "upload" else None
        crc = client.upload(table)
        if during == "run":
            forger = attack(plant, fsw, buses())
        client.reset(case=case, point=point, mode=mode, noise=True, seed=1)
        result = client.run(mode=mode, table_crc=crc, **(run_kw or {}))
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    return result, forger, _wire_evaluator(pm, table, "fixed")


def _assert_genuine_and_reported(result, genuine_deg: float, who: str) -> None:
    """The attack changed nothing the bench computed, and the run says it was attacked."""
    assert result.max_alpha_deg is not None and float.hex(result.max_alpha_deg) == float.hex(genuine_deg)
    assert not result.valid and "attack on the bus" in result.reason and who in result.reason
    assert result.bus_security[who]["CONFLICTS"] > 0 or result.bus_security[who]["AUTH_FAIL"] > 0


def _bias(signal: str, by: float, every: int = 1, cycle: str = "CYCLE") -> Callable[[dict], dict | None]:
    def forge(values: dict) -> dict | None:
        if int(values[cycle]) % every:
            return None
        return {**values, signal: float(values[signal]) + by}
    return forge


def test_no_attack_is_valid_and_bit_exact(buses) -> None:
    result, _, genuine = _run(buses, lambda plant, fsw, atk: None)
    assert result.valid and float.hex(result.max_alpha_deg) == float.hex(genuine)
    clean = {"AUTH_FAIL": 0, "CONFLICTS": 0, "CTR_JUMPS": 0}
    assert result.bus_security == {w: clean for w in ("tuner", "plant", "fsw")}
    assert result.table_flown == {"crc": f"0x{result.table_crc:08X}", "version": result.table_flown["version"]}


@pytest.mark.parametrize("bias_deg,every", [(0.5, 1), (2.0, 1), (2.0, 10)], ids=["0.5deg", "2deg", "2deg-every-10th"])
def test_forged_sensor_frames_change_nothing_and_the_run_says_attacked(buses, bias_deg: float, every: int) -> None:
    """Rows 2–4 of the issue: SENSORS_IMU with an attitude bias, before the genuine frame."""
    result, forger, genuine = _run(buses, lambda plant, fsw, atk: ForgeFirst(
        plant.bus, atk, "SENSORS_IMU", _bias("THETA_M", bias_deg * DEG, every)))
    assert forger.sent >= 500 // every - 1
    _assert_genuine_and_reported(result, genuine, "fsw")


@pytest.mark.parametrize("forge", [_bias("DELTA_C", 0.5 * DEG, cycle="CYCLE_ECHO"),
                                   lambda v: {**v, "DELTA_C": 0.0}], ids=["0.5deg", "zero"])
def test_forged_actuator_commands_change_nothing_and_the_run_says_attacked(buses, forge) -> None:
    """Rows 5 and 8: ACT_CMD with a bias, or forced to zero, before the genuine command."""
    result, forger, genuine = _run(buses, lambda plant, fsw, atk: ForgeFirst(fsw.bus, atk, "ACT_CMD", forge))
    assert forger.sent >= 499
    _assert_genuine_and_reported(result, genuine, "plant")


def test_forged_authenticators_before_the_genuine_ones_are_counted_and_change_nothing(buses) -> None:
    """An attacker who sends its own SENSORS_AUTH (valid E2E, the right cycle, a made-up MAC) first."""
    result, forger, genuine = _run(buses, lambda plant, fsw, atk: ForgeFirst(
        plant.bus, atk, "SENSORS_AUTH", lambda v: {**v, "AUTH_MAC": (int(v["AUTH_MAC"]) ^ 0x5A5A5A5A)}))
    assert forger.sent >= 499
    _assert_genuine_and_reported(result, genuine, "fsw")
    assert result.bus_security["fsw"]["AUTH_FAIL"] >= 255  # saturated on the wire: ~500 failed


def test_a_forged_status_frame_never_decides_validity(buses) -> None:
    """Row 10's mechanism: the late-command count comes from the authenticated PLANT_REPORT; forged
    STATUS_PLANT frames (LATE_CMDS 255, a FAULT state) and a forged STATUS_FSW FAULT change nothing."""
    def attack(plant, fsw, atk):
        f = ForgeFirst(plant.bus, atk, "STATUS_PLANT", lambda v: {**v, "LATE_CMDS": 255, "OVERRUNS": 255})
        ForgeFirst(fsw.bus, atk, "STATUS_FSW", lambda v: {**v, "FSW_MODE": 2})
        return f
    result, forger, genuine = _run(buses, attack)
    assert forger.sent > 40
    assert result.valid and float.hex(result.max_alpha_deg) == float.hex(genuine)
    assert result.load["late_commands"] == 0 and result.overruns["plant"] == 0


def test_a_result_for_another_table_than_the_committed_one_is_refused(buses) -> None:
    """Row 9's binding: the flight software reports (authenticated) the table that flew; a run whose
    table is not the one the tuner committed is refused, whatever Max α it has."""
    _, pm, table = _case(4, "final")
    stop, threads, _, fsw = _bench(buses, pm)
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc_a = tuner.upload(table)
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        other = dbc.param_table_crc([float(getattr(table.replace(k_f=table.k_f * 1.1), p.name)) for p in PARAMS])
        result = tuner.run(mode="lockstep", table_crc=other)  # the tuner believes design B flies
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert not result.valid and "is not the one committed" in result.reason
    assert result.table_flown["crc"] == f"0x{crc_a:08X}" and fsw.active_crc == crc_a


def test_a_forged_commit_ok_is_never_taken_for_the_answer(buses) -> None:
    """Row 9: PARAM_ACK "COMMIT OK" with the staged table's CRC, forged before the genuine answer of a
    commit the flight software refuses (a staged value replaced by a forged PARAM_SET): the tuner
    takes only the authenticated answer (NOT_AUTHENTICATED), never the forgery."""
    _, pm, table = _case(4, "final")
    stop, threads, _, fsw = _bench(buses, pm)
    atk_bus = buses()
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc_a = tuner.upload(table)
        b = table.replace(k_f=table.k_f * 1.1)
        values = [float(getattr(b, p.name)) for p in PARAMS]
        crc_b = dbc.param_table_crc(values)
        tuner.new_transaction()
        for p, v in zip(PARAMS, values, strict=True):
            assert tuner.set_param(p.index, v) == "OK"
        atk = dbc.Encoder()
        atk_bus.send(atk.message("PARAM_SET", {"PARAM_TXN": tuner.txn, "PARAM_INDEX": 0, "K_F": 1.0}))  # overwrite
        ForgeFirst(fsw.bus, atk_bus, "PARAM_ACK", lambda v: {**v, "REASON": 0, "ACK": 1, "TABLE_CRC": crc_b}
                   if int(v["ACK_OF"]) == 1 else None)
        reason, echoed = tuner.commit(values)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert reason == "NOT_AUTHENTICATED" and fsw.active_crc == crc_a != crc_b


def test_a_forged_sec_status_never_moves_the_freshness(buses) -> None:
    """Row 11: one SEC_STATUS forged with FRESHNESS 0xFFFFFFFE: the tuner ignores it (no valid
    SEC_STATUS_AUTH), its next commit uses the genuine counter, and no counter file moves near 2³²."""
    _, pm, table = _case(4, "final")
    stop, threads, plant, fsw = _bench(buses, pm)
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        tuner.upload(table)
        genuine = tuner.fsw_freshness
        atk = dbc.Encoder()
        for _ in range(3):
            buses().send(atk.message("SEC_STATUS", {"FRESHNESS": 0xFFFFFFFE, "TABLE_VERSION": 9}))
        tuner.wait_for("STATUS_FSW", 1.0)
        assert tuner.fsw_freshness is not None and tuner.fsw_freshness < 2 ** 20 and tuner.fsw_freshness >= genuine
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        assert fsw.params.freshness < 2 ** 20
    finally:
        stop.set()
        for t in threads:
            t.join(5)


def test_an_attacker_without_the_key_cannot_read_an_answer_as_genuine(buses) -> None:
    """The tuner trusts only what the flight software authenticates: a tuner with another key gets
    no SEC_STATUS and no commit answer it can use (exit with a clear error, no table changed)."""
    _, pm, table = _case(4, "final")
    stop, threads, _, fsw = _bench(buses, pm)
    try:
        wrong = TunerClient(buses(), key=b"a key the bench does not have")
        with pytest.raises(SilError, match="no authenticated SEC_STATUS"):
            wrong.security_counters(timeout=1.0)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert fsw.params.coeffs is None  # nothing was committed


#: frames with a value outside the DBC's value table of an enumeration (anyone can put any bits there)
OUT_OF_TABLE = (("SIM_CTRL", {"CMD": 15, "SIM_MODE": 0, "NOISE": 1, "POINT": 1, "CASE_NUM": 4, "CONDITION": 7,
                              "SEED": 1}),
                ("STATUS_PLANT", {"PLANT_STATE": 15, "SIM_MODE": 0, "NOISE": 1, "POINT": 1, "CASE_NUM": 4,
                                  "CONDITION": 7, "CYCLE": 0, "OVERRUNS": 0, "LATE_CMDS": 0}),
                ("STATUS_FSW", {"FSW_MODE": 3, "PARAM_CRC": 0, "OVERRUNS": 0, "PARAM_TXN": 0}),
                ("STATUS_TUNER", {"TUNER_STATE": 15, "PARAM_TXN": 0, "EVALUATIONS": 0}),
                ("PARAM_ACK", {"REASON": 15, "ACK": 1, "ACK_OF": 1, "PARAM_INDEX": 0, "PARAM_TXN": 0, "TABLE_CRC": 0}))


def _send_out_of_table(atk: can.BusABC) -> None:
    for name, values in OUT_OF_TABLE:
        for ctr in range(2):
            atk.send(dbc.can_message(name, dbc.encode(name, values, ctr, strict=False)))


def test_a_recording_tuner_takes_values_outside_every_value_table_and_goes_on(buses, tmp_path) -> None:
    """``acldt sil --rrd``: the recorder hears every frame through the tuner; frames whose enumerations
    carry a value the DBC does not list (SIM_CTRL.CMD 15, a PLANT_STATE, FSW_MODE, TUNER_STATE, REASON
    of 15) are recorded with the number (``15?``) — they once raised KeyError in the tuner's receive
    loop and ended ``acldt sil`` — and the run is valid and bit-exact."""
    pytest.importorskip("rerun")
    from bus_defs.recorder import RerunRecorder, close_stream, open_stream

    stream = open_stream("attack", rrd=tmp_path / "r.rrd")
    recorder = RerunRecorder(stream)
    texts: list[str] = []
    event = recorder._event
    recorder._event = lambda kind, text, *a, **kw: (texts.append(text), event(kind, text, *a, **kw))[1]

    def attack(plant, fsw, atk):
        _send_out_of_table(atk)
        return None

    result, _, genuine = _run(buses, attack, listeners=(recorder,))
    recorder.stop()
    close_stream(stream)
    assert result.valid and float.hex(result.max_alpha_deg) == float.hex(genuine)
    assert any("SIM_CTRL 15?" in t for t in texts) and any("-> 15?" in t for t in texts)
    assert any("PARAM_ACK COMMIT: 15?" in t for t in texts)


# ------------------------------------------------------------------ the upload: a forged frame costs at most one retry

_OUT_OF_RANGE = dbc.enum_value("PARAM_ACK", "REASON", "OUT_OF_RANGE")


def _valid_and_genuine(result, genuine_deg: float) -> None:
    assert result.valid, result.reason
    assert float.hex(result.max_alpha_deg) == float.hex(genuine_deg)


def test_forged_refusals_of_every_param_set_neither_end_nor_break_the_upload(buses) -> None:
    """Each PARAM_SET answered first by a forged PARAM_ACK (E2E only): REASON OUT_OF_RANGE, or 15 (no
    label in the DBC). The answers pace the upload and decide nothing: before, the first ended it
    ("PARAM_SET … refused"), the second raised KeyError out of the tuner."""
    def forge(v: dict) -> dict | None:
        if int(v["ACK_OF"]) != 0:
            return None
        return {**v, "ACK": 0, "REASON": _OUT_OF_RANGE if int(v["PARAM_INDEX"]) % 2 else 15}

    result, forger, genuine = _run(buses, lambda plant, fsw, atk: ForgeFirst(fsw.bus, atk, "PARAM_ACK", forge,
                                                                             strict=False), during="upload")
    assert forger.sent == len(PARAMS)
    _valid_and_genuine(result, genuine)


def test_a_forged_param_set_of_another_transaction_before_the_commit_costs_one_retry(buses) -> None:
    """A PARAM_SET of another transaction just before the commit starts a new staged table at the flight
    software: the commit is INCOMPLETE_TABLE (its answer, for that transaction, once never reached the
    tuner, which waited for its own transaction's); the tuner stages the table again and commits."""
    answers: list[str] = []

    def hook(plant, fsw, client) -> None:
        commit, atk = client.commit, buses()

        def forged_first(values, **kw):
            if not answers:
                atk.send(dbc.Encoder().message("PARAM_SET", {"PARAM_TXN": (client.txn + 100) % 256, "PARAM_INDEX": 0,
                                                             "K_F": 1.0}))
                time.sleep(0.05)  # staged at the flight software before the commit
            got = commit(values, **kw)
            answers.append(got[0])
            return got

        client.commit = forged_first

    result, _, genuine = _run(buses, lambda plant, fsw, atk: None, tuner=hook)
    assert answers == ["INCOMPLETE_TABLE", "OK"]
    _valid_and_genuine(result, genuine)


def test_forged_status_fsw_frames_with_the_next_counter_do_not_deny_the_upload(buses) -> None:
    """Every STATUS_FSW preceded by a forged one with the counter the tuner expects (the genuine one is
    then an E2E repeat) saying another table: the upload, which once waited for STATUS_FSW to echo the
    table's CRC, completes on the authenticated commit answer alone."""
    result, forger, genuine = _run(buses, lambda plant, fsw, atk: ForgeFirst(
        fsw.bus, atk, "STATUS_FSW", lambda v: {**v, "PARAM_CRC": 0x0BADC0DE}), during="upload")
    assert forger.sent > 0
    _valid_and_genuine(result, genuine)


def test_a_replayed_older_sec_status_costs_a_new_tuner_one_retry(buses) -> None:
    """A genuine heartbeat (…, SEC_STATUS, SEC_STATUS_AUTH) recorded before the last upload, replayed to a new tuner
    before it heard the flight software's current one: its commit is STALE_FRESHNESS (once the upload's
    end); it learns the current counter from the next authenticated SEC_STATUS and commits again."""
    _, pm, table = _case(4, "final")
    stop, threads, _, fsw = _bench(buses, pm, fsw_kw={"heartbeat_s": 0.5})
    spy, atk = buses(), buses()
    beat = ("STATUS_FSW", "FAULTS_FSW", "SEC_STATUS", "SEC_STATUS_AUTH")  # the heartbeat, authenticated
    names = {dbc.frame_id(n): n for n in beat}
    try:
        TunerClient(buses(), key=KEY).upload(table)
        recorded = []
        while len(recorded) < len(beat) and (m := spy.recv(5)) is not None:
            if names.get(m.arbitration_id) == beat[len(recorded)]:
                recorded.append(m)
        TunerClient(buses(), key=KEY).upload(table.replace(k_f=table.k_f * 1.01))  # the counter moves on
        while (m := spy.recv(5)) is not None and names.get(m.arbitration_id) != "SEC_STATUS_AUTH":
            pass  # a heartbeat just went: the next one is 0.5 s away
        fresh = TunerClient(buses(), key=KEY)
        for m in recorded:
            atk.send(m)
        answers: list[str] = []
        commit = fresh.commit
        fresh.commit = lambda values, **kw: answers.append((got := commit(values, **kw))[0]) or got
        crc = fresh.upload(table)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert answers == ["STALE_FRESHNESS", "OK"] and fsw.active_crc == crc


# ------------------------------------------------------------------ the verdict: only authenticated figures

def test_a_forged_status_plant_cycle_never_widens_the_late_commands_allowed(buses) -> None:
    """Real time: a run's late commands are judged against its cycles as the plant's authenticated result
    gives them, never a STATUS_PLANT's CYCLE. Every STATUS_PLANT is followed by a forged one saying CYCLE
    65535 (once booked: 3 276 late commands allowed); a 50-cycle run with 30 more late commands than it
    had (the plant's count, inside its authenticated report) is invalid: 2.5 allowed."""
    def thirty_late(plant, fsw, client) -> None:
        plant.control.n_cycles = 50
        finish = plant.control.finish

        def late_finish(end_state: int) -> None:
            plant.control.info.late_commands += 30
            finish(end_state)

        plant.control.finish = late_finish

    result, forger, _ = _run(buses, lambda plant, fsw, atk: ForgeFirst(
        plant.bus, atk, "STATUS_PLANT", lambda v: {**v, "CYCLE": 65535}, after=True), tuner=thirty_late,
        mode="realtime")
    assert forger.sent > 0 and result.cycles == 50
    assert result.load["cycles"] == 50 and result.load["late_allowed"] == pytest.approx(2.5)
    assert result.load["late_commands"] >= 30 and not result.valid and "timing did not hold" in result.reason


# ------------------------------------------------------------------ the heartbeats: authenticated, or nothing

_READY = dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "READY")
_RESET = dbc.enum_value("SIM_CTRL", "CMD", "RESET")


def test_the_reset_handshake_completes_only_on_both_nodes_authenticated_answers(buses) -> None:
    """The tuner's first RESET pushed out of both nodes' command gates (four forged SIM_CTRLs between it and
    its SIM_CTRL_FV: never obeyed), and every STATUS_PLANT followed by a forged one saying READY with the
    case loaded: the handshake once completed on the forgery (the plant never reset, the START ignored, the
    run lost); it waits for the nodes' authenticated answers, sends the RESET again, and the run is valid."""
    pushed: list[int] = []

    def hook(plant, fsw, client) -> None:
        send, atk, tx = client.bus.send, buses(), dbc.Encoder()

        def send_then_push_out(msg: can.Message, timeout: float | None = None) -> None:
            send(msg, timeout)
            if msg.arbitration_id == dbc.frame_id("SIM_CTRL") and int(dbc.decode("SIM_CTRL", bytes(msg.data))["CMD"]) \
                    == _RESET and not pushed:
                values = {k: v for k, v in dbc.decode("SIM_CTRL", bytes(msg.data)).items() if not k.startswith("E2E_")}
                for seed in range(2, 6):
                    atk.send(tx.message("SIM_CTRL", {**values, "SEED": seed}))
                pushed.append(1)

        client.bus.send = send_then_push_out
        ForgeFirst(plant.bus, atk, "STATUS_PLANT", lambda v: {**v, "PLANT_STATE": _READY, "CASE_NUM": 4}, after=True)

    result, _, genuine = _run(buses, lambda plant, fsw, atk: None, tuner=hook, run_kw={"progress_timeout": 3.0})
    assert pushed
    _valid_and_genuine(result, genuine)


def test_forged_fault_counters_never_reach_a_valid_runs_figures(buses) -> None:
    """FAULTS_PLANT and FAULTS_FSW forged before every genuine one (CRC_ERR 200, LOST 100): the run's
    node_faults and load.faults_grown (``acldt sil --json``) are the nodes' authenticated counters."""
    def attack(plant, fsw, atk):
        ForgeFirst(fsw.bus, atk, "FAULTS_FSW", lambda v: {**v, "CRC_ERR": 200, "LOST": 100})
        return ForgeFirst(plant.bus, atk, "FAULTS_PLANT", lambda v: {**v, "CRC_ERR": 200, "LOST": 100})

    result, forger, genuine = _run(buses, attack)
    assert forger.sent > 10
    _valid_and_genuine(result, genuine)
    assert result.node_faults["PLANT"]["CRC_ERR"] == result.node_faults["FSW"]["CRC_ERR"] == 0
    assert result.node_faults["PLANT"]["LOST"] == result.node_faults["FSW"]["LOST"] == 0
    assert result.load["faults_grown"] == {"FSW": {}, "PLANT": {}}


def test_forged_plant_heartbeats_never_keep_a_silent_plants_run_waiting(buses) -> None:
    """The plant stops after the RESET; an attacker sends STATUS_PLANT (RUNNING, a growing CYCLE) every
    50 ms: the run ends for no progress after ``progress_timeout`` (once: only at its total timeout)."""
    _, pm, table = _case(4, "final")
    stops = {"plant": threading.Event(), "fsw": threading.Event()}
    plant = PlantNode(buses(), pm, key=KEY)
    fsw = FswNode(buses(), FswConfig(key=KEY, period_s=pm.vehicle.timing.sample_period_s))
    threads = {n: threading.Thread(target=node.run, args=(stops[n],), daemon=True)
               for n, node in (("plant", plant), ("fsw", fsw))}
    for t in threads.values():
        t.start()
    atk, tx, forging = buses(), dbc.Encoder(), threading.Event()

    def forge() -> None:
        k = 0
        while not forging.wait(0.05):
            k += 10
            atk.send(tx.message("STATUS_PLANT", {"PLANT_STATE": "RUNNING", "SIM_MODE": 0, "NOISE": 1, "POINT": 1,
                                                 "CASE_NUM": 4, "CONDITION": 0, "CYCLE": k, "OVERRUNS": 0,
                                                 "LATE_CMDS": 0}))

    forger = threading.Thread(target=forge, daemon=True)
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        stops["plant"].set()
        threads["plant"].join(5)
        forger.start()
        result = tuner.run(mode="lockstep", table_crc=crc, progress_timeout=1.0, total_timeout=8.0)
    finally:
        forging.set()
        for s in stops.values():
            s.set()
        for t in threads.values():
            t.join(5)
    assert not result.valid and "no progress" in result.reason and result.wall_s < 5.0


def test_forged_heartbeats_do_not_stand_for_a_flight_software_not_up_yet(buses) -> None:
    """STATUS_FSW and STATUS_PLANT forged before the flight software has started (1.5 s later): the tuner
    waits for its authenticated heartbeat, then uploads within a 1 s answer timeout (once: it took the
    forgery for the node, and the upload found no authenticated SEC_STATUS within that second)."""
    _, pm, table = _case(4, "final")
    stop = threading.Event()
    plant = PlantNode(buses(), pm, key=KEY)
    fsw = FswNode(buses(), FswConfig(key=KEY, period_s=pm.vehicle.timing.sample_period_s))
    threads = [threading.Thread(target=plant.run, args=(stop,), daemon=True),
               threading.Thread(target=lambda: stop.wait(1.5) or fsw.run(stop), daemon=True)]
    atk, tx = buses(), dbc.Encoder()
    try:
        tuner = TunerClient(buses(), key=KEY)
        for t in threads:
            t.start()
        atk.send(tx.message("STATUS_FSW", {"FSW_MODE": "STANDBY", "PARAM_CRC": 0, "OVERRUNS": 0, "PARAM_TXN": 0}))
        tuner.wait_nodes(10)
        crc = tuner.upload(table, timeout=1.0)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert crc == fsw.active_crc


# ------------------------------------------------------------------ odd frames: nothing raises

def _random_frame(rng) -> can.Message:
    """A frame of the threat model: a DBC identifier with a random payload and a valid CRC (most), an
    unknown or 29-bit identifier, a wrong DLC, a remote or an error frame."""
    from bus_defs.database import frame_info

    name = rng.choice(dbc.frame_names())
    fid, r = dbc.frame_id(name), rng.random()
    data = bytes(rng.randrange(256) for _ in range(8))
    if r < 0.05:
        return can.Message(arbitration_id=rng.randrange(1 << 29), data=data, is_extended_id=True)
    if r < 0.10:
        return can.Message(arbitration_id=rng.randrange(0x800), data=data[:rng.randrange(9)], is_extended_id=False)
    if r < 0.15:
        return can.Message(arbitration_id=fid, is_remote_frame=True, dlc=rng.randrange(9), is_extended_id=False)
    if r < 0.18:
        return can.Message(arbitration_id=fid, is_error_frame=True, is_extended_id=False)
    if r < 0.22:
        return can.Message(arbitration_id=fid, data=data[:rng.choice([0, 1, 7])], is_extended_id=False)
    if (did := frame_info(name).data_id) is not None:
        data = e2e.protect(data, did, rng.randrange(16))
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def test_random_frames_during_uploads_resets_and_runs_raise_nothing_and_change_no_figure(buses) -> None:
    """A fuzzer (random payloads with a valid CRC on every DBC identifier, unknown and 29-bit
    identifiers, wrong DLCs, remote and error frames, ~200 a second) during two evaluations of the bus
    evaluator's loop (upload, RESET, lockstep run, STOP): no node and no tuner step raises anything but
    the bench's SilError, no node stops, and every Max α reported is the genuine one (a run is valid, or
    invalid saying it was attacked)."""
    import random

    _, pm, table = _case(4, "final")
    stop, threads, plant, fsw = _bench(buses, pm)
    rng, atk, quiet = random.Random(24), buses(), threading.Event()

    def fuzz() -> None:
        while not quiet.wait(0.005):
            atk.send(_random_frame(rng))

    fuzzer = threading.Thread(target=fuzz, daemon=True)
    outcomes = []
    try:
        tuner = TunerClient(buses(), key=KEY)
        fuzzer.start()
        for _ in range(2):
            try:
                tuner.wait_nodes(10)
                crc = tuner.upload(table)
                tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
                outcomes.append(tuner.run(mode="lockstep", table_crc=crc, progress_timeout=5.0))
                tuner.sim_ctrl("STOP")
            except SilError as exc:  # a denial (the bench says so), never a crash
                outcomes.append(str(exc))
        alive = [t.is_alive() for t in threads]
    finally:
        quiet.set()
        stop.set()
        for t in threads:
            t.join(5)
    genuine = _wire_evaluator(pm, table, "fixed")
    assert alive == [True, True]
    runs = [r for r in outcomes if not isinstance(r, str)]
    assert runs, outcomes
    for r in runs:
        assert r.max_alpha_deg is None or float.hex(r.max_alpha_deg) == float.hex(genuine), r.reason
        assert r.valid or "attack on the bus" in r.reason or "no " in r.reason, r.reason


def _nodes_state(plant: PlantNode, fsw: FswNode) -> dict:
    """What each node's run state was at the end (a failed attack test says where the loop stopped)."""
    return {"fsw": {"mode": fsw.mode, "last_cycle": fsw.rate_group.last_cycle, "run_fv": fsw.link.run_freshness,
                    "released_fv": fsw.commands.last_released, "sensors": fsw.link.sensors.counters.as_dict(),
                    "sensors_last": fsw.link.sensors.last_released, "faults": fsw.faults.as_signals()},
            "plant": {"state": plant.state, "cycle": plant.control.cycle, "run_fv": plant.link.run_freshness,
                      "released_fv": plant.commands.last_released, "latest_cmd": plant.control.latest_cmd,
                      "commands": plant.link.commands.counters.as_dict(), "faults": plant.rx.faults.as_signals()}}


def test_an_earlier_runs_frames_replayed_during_a_later_run_are_never_obeyed(buses) -> None:
    """The same bench, the same key: every frame of a recorded evaluation (its upload, RESET, START, the
    cycles, STOP, the results, reports and heartbeats; older freshness values) replayed, in order, during
    the next one. No node obeys an old command (the run goes its 500 cycles, the table stays), the tuner
    takes no old answer, result or heartbeat, and Max α is the genuine one (the run invalid: the replayed
    authenticators failed)."""
    _, pm, table = _case(4, "final")
    stop, threads, plant, fsw = _bench(buses, pm)
    spy, atk, replaying = buses(), buses(), threading.Event()
    recorded: list[can.Message] = []
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        while spy.recv(0) is not None:
            pass
        crc = tuner.upload(table)  # the evaluation recorded
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        first = tuner.run(mode="lockstep", table_crc=crc)
        tuner.sim_ctrl("STOP")
        end = time.monotonic() + 0.3  # the STOP's answer, a heartbeat or two
        while (m := spy.recv(0.05)) is not None or time.monotonic() < end:
            if m is not None:
                recorded.append(m)

        cyclic = {dbc.frame_id(n) for n in dbc.frame_names() if dbc.cycle_time(n) == 0.010}
        # the old commands, answers, results and heartbeats first (the old STOP lands mid-run), then the cycles
        recorded.sort(key=lambda m: m.arbitration_id in cyclic)

        def replay() -> None:
            for m in recorded:
                if replaying.is_set():
                    return
                atk.send(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
                time.sleep(0.0005)

        crc = tuner.upload(table)
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        replayer = threading.Thread(target=replay, daemon=True)
        replayer.start()
        second = tuner.run(mode="lockstep", table_crc=crc)
    finally:
        replaying.set()
        stop.set()
        for t in threads:
            t.join(5)
    assert len(recorded) > 10_000 and first.valid
    assert second.cycles == 500, (second.reason, _nodes_state(plant, fsw))
    assert second.table_flown["crc"] == first.table_flown["crc"] == f"0x{fsw.active_crc:08X}"
    assert float.hex(second.max_alpha_deg) == float.hex(first.max_alpha_deg)
    assert second.valid or "attack on the bus" in second.reason, second.reason
