"""The issue's attacks on the bus, as tests (docs/security.md SEC-13 … SEC-16): a sender that knows the
DBC and the E2E scheme but not the key, its forged frames sent to arrive *first* (before the genuine
frame of the same cycle, with the E2E counter the receiver expects), every cycle, over python-can's
``virtual`` bus with the two nodes in threads (lockstep). Each must end with the genuine Max α and a
valid run, or a run reported invalid naming the attack; none may end valid with a different figure.

The real-time rows run on vcan in tests/test_fuzz_vcan.py (the guest's forger)."""

from __future__ import annotations

import math
from collections.abc import Callable

import can
import pytest
import test_sil_nodes
from test_sil_nodes import KEY, _bench, _case, _wire_evaluator

from acldt_opt.bench.tuner import SilError, TunerClient
from bus_defs import dbc, e2e
from flight_sw.params import PARAMS

pytestmark = pytest.mark.fast

# the fixtures, bound by assignment (a test's ``buses`` parameter then redefines no import: F811)
buses, channel = test_sil_nodes.buses, test_sil_nodes.channel

DEG = math.pi / 180.0


class ForgeFirst:
    """An attacker on its own bus that, each time ``node_bus`` is about to send frame ``name``, sends a
    forged copy first (``forge(values)`` → the forged signals, or None to let that one pass): a valid
    CRC, the genuine frame's E2E counter (what the receiver expects next), the right cycle. No key.
    ``after``: the forged copy right after the genuine frame instead (the next E2E counter), before
    whatever the node sends next (its authenticator)."""

    def __init__(self, node_bus: can.BusABC, attacker: can.BusABC, name: str,
                 forge: Callable[[dict], dict | None], *, after: bool = False) -> None:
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
                    payload = dbc.encode(name, forged, counter=counter, saturate=True)
                    attacker.send(can.Message(arbitration_id=self.fid, data=payload, is_extended_id=False))
                    self.sent += 1
            if not after:
                send(msg, timeout)

        node_bus.send = send_with_forgery  # type: ignore[method-assign]


def _run(buses, attack: Callable[[object, object, can.BusABC], ForgeFirst | None], *, case: int = 4,
         point: str = "final"):
    """Case 4 final in lockstep with ``attack(plant, fsw, attacker_bus)`` armed after the upload."""
    _, pm, table = _case(case, point)
    stop, threads, plant, fsw = _bench(buses, pm)
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        forger = attack(plant, fsw, buses())
        tuner.reset(case=case, point=point, mode="lockstep", noise=True, seed=1)
        result = tuner.run(mode="lockstep", table_crc=crc)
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
