"""Authenticated cyclic data (bus_defs/cycle_auth.py, docs/security.md SEC-13): the signer's MAC covers
every covered frame's content, the run and the cycle; the verifier releases the genuine set behind
forged frames, counts conflicts and failed authenticators, and never releases a forged set."""

from __future__ import annotations

import random

import pytest

from bus_defs import dbc
from bus_defs.cycle_auth import (
    KEEP,
    TRY_BUDGET,
    CycleSigner,
    CycleVerifier,
    authenticator_of,
    covered,
    mac_covered_frames,
    merged,
    saturated,
)

pytestmark = pytest.mark.fast

KEY = bytes(range(32))


def _sensors(k: int, theta: float = 0.001, counter: int = 0) -> list[bytes]:
    return [dbc.encode("SENSORS_IMU", {"CYCLE": k, "THETA_M": theta, "DV_N": 0.5}, counter=counter),
            dbc.encode("SENSORS_NOZ", {"CYCLE": k, "DELTA_M": 0.002}, counter=counter)]


def test_the_dbc_names_what_each_authenticator_covers() -> None:
    assert covered("SENSORS_AUTH") == ("SENSORS_IMU", "SENSORS_NOZ")
    assert covered("ACT_AUTH") == ("ACT_CMD",)
    assert covered("TRUTH_AUTH") == tuple(dbc.cycle_set_frames("TRUTH"))
    assert covered("FSW_TLM_AUTH")[:6] == tuple(dbc.cycle_set_frames("FSW_TLM"))
    assert authenticator_of("ACT_CMD") == "ACT_AUTH" and authenticator_of("STATUS_TUNER") is None
    assert authenticator_of("STATUS_FSW") == "SEC_STATUS_AUTH"
    assert authenticator_of("FAULTS_PLANT") == "STATUS_PLANT_AUTH"
    # every frame a node acts on in a run, and every report a result comes from, is covered by a MAC
    for name in ("SENSORS_IMU", "SENSORS_NOZ", "ACT_CMD", "SIM_MAX_ALPHA", "SIM_RESULT", "PLANT_REPORT",
                 "FSW_REPORT", "FSW_REPORT_2", "FSW_REPORT_3", "PARAM_ACK", "SEC_STATUS", "SIM_CTRL", "TRUTH_2",
                 "FSW_TLM_4"):
        assert name in mac_covered_frames(), name
    with pytest.raises(KeyError, match="authenticates no frame"):
        covered("STATUS_FSW")


def test_the_mac_covers_content_run_and_cycle_and_ignores_only_the_e2e_counter() -> None:
    sign = CycleSigner(KEY, "SENSORS_AUTH")
    base = sign.mac(7, 3, _sensors(3))
    assert sign.mac(7, 3, _sensors(3, counter=9)) == base  # the E2E counter (re-stamped freely) is not covered
    assert sign.mac(8, 3, _sensors(3)) != base  # another run
    assert sign.mac(7, 4, _sensors(3)) != base  # another cycle
    assert sign.mac(7, 3, _sensors(3, theta=0.0011)) != base  # one LSB of θm
    assert CycleSigner(b"other key" * 4, "SENSORS_AUTH").mac(7, 3, _sensors(3)) != base
    act = dbc.encode("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 3, "DELTA_C": 0.01})
    assert CycleSigner(KEY, "ACT_AUTH").mac(7, 3, [act]) != CycleSigner(KEY, "TRUTH_AUTH").mac(7, 3, [act])
    assert 0 <= base < 2 ** 32


def test_the_genuine_set_is_released_behind_forged_frames_and_counted() -> None:
    sign, ver = CycleSigner(KEY, "SENSORS_AUTH"), CycleVerifier(KEY, "SENSORS_AUTH")
    ver.start(7)
    genuine = _sensors(5)
    forged = _sensors(5, theta=0.2)  # valid E2E, the right cycle, arriving first
    ver.frame("SENSORS_IMU", 5, forged[0])
    ver.frame("SENSORS_IMU", 5, genuine[0])
    ver.frame("SENSORS_NOZ", 5, genuine[1])
    assert ver.counters.conflicts == 1
    attacker = CycleSigner(b"not the bench key" * 2, "SENSORS_AUTH")  # knows the scheme, not the key
    assert ver.auth(5, attacker.mac(7, 5, forged[:1] + genuine[1:])) is None
    assert ver.counters.auth_fail == 1
    got = ver.auth(5, sign.mac(7, 5, genuine))
    assert got == {"SENSORS_IMU": genuine[0], "SENSORS_NOZ": genuine[1]}
    assert ver.counters.verified == 1 and ver.counters.attacked
    assert ver.auth(5, sign.mac(7, 5, genuine)) is None  # released once: a replayed authenticator frees nothing
    ver.frame("SENSORS_IMU", 5, genuine[0])  # a replay of a released cycle: no candidate, no conflict
    nxt = _sensors(6)
    ver.frame("SENSORS_IMU", 6, genuine[0])  # a content released before, at the next cycle: kept, no conflict
    ver.frame("SENSORS_IMU", 6, nxt[0])
    ver.frame("SENSORS_NOZ", 6, nxt[1])
    assert ver.counters.replayed == 3 and ver.counters.conflicts == 1
    assert ver.auth(6, sign.mac(7, 6, nxt)) is not None  # the genuine one behind it
    assert saturated(ver.counters) == {"AUTH_FAIL": 1, "CONFLICTS": 1, "CTR_JUMPS": 0}


def test_a_forged_set_never_verifies_and_a_flood_of_candidates_is_bounded() -> None:
    sign, ver = CycleSigner(KEY, "SENSORS_AUTH"), CycleVerifier(KEY, "SENSORS_AUTH")
    ver.start(1)
    rng = random.Random(3)
    for _ in range(50):  # random payloads with valid E2E on both frames: KEEP kept, the rest dropped and counted
        ver.frame("SENSORS_IMU", 0, _sensors(0, theta=rng.uniform(-0.5, 0.5))[0])
        ver.frame("SENSORS_NOZ", 0, _sensors(0)[1])
    assert ver.counters.conflicts == 49 and ver.counters.dropped == 50 - KEEP
    for _ in range(200):  # random MACs: none releases anything
        assert ver.auth(0, rng.getrandbits(32)) is None
    assert ver.counters.auth_fail == 200 and KEEP ** 2 <= TRY_BUDGET
    genuine = _sensors(1)
    ver.frame("SENSORS_IMU", 1, genuine[0])
    ver.frame("SENSORS_NOZ", 1, genuine[1])
    assert ver.auth(1, sign.mac(1, 1, genuine)) is not None  # the next cycle is unaffected


def test_an_authenticator_of_another_run_or_cycle_releases_nothing() -> None:
    sign, ver = CycleSigner(KEY, "ACT_AUTH"), CycleVerifier(KEY, "ACT_AUTH")
    act = dbc.encode("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 9, "DELTA_C": 0.01})
    ver.start(100)
    ver.frame("ACT_CMD", 9, act)
    assert ver.auth(9, sign.mac(99, 9, [act])) is None  # recorded in the previous run
    assert ver.auth(8, sign.mac(100, 8, [act])) is None  # another cycle
    assert ver.auth(9, sign.mac(100, 9, [act])) == {"ACT_CMD": act}
    ver.start(101)  # a new run forgets everything
    assert ver.counters.auth_fail == 0 and ver.auth(9, sign.mac(101, 9, [act])) is None


def test_the_optional_frame_is_covered_only_when_flagged() -> None:
    sign = CycleSigner(KEY, "FSW_TLM_AUTH")
    assert "FSW_TLM_MEAS" not in sign.names(0) and sign.names(1)[-1] == "FSW_TLM_MEAS"
    six = [bytes(8)] * 6
    assert sign.mac(1, 2, six, 0) != sign.mac(1, 2, six + [bytes(8)], 1)


def _truth(k: int, delta: float = 0.001, t: float = 0.0) -> dict[str, bytes]:
    """TRUTH_1…9 of cycle k (zeros but TRUTH_4's δ and TRUTH_1's time), as the plant sends them."""
    out = {}
    for name in covered("TRUTH_AUTH"):
        values = {s.name: 0.0 for s in dbc.message(name).signals if not s.name.startswith("E2E_")}
        values.update({"CYCLE": k} if "CYCLE" in values else {"CYCLE_TAG": k % 16})
        values.update({"DELTA": delta} if name == "TRUTH_4" else {"SIM_TIME": t} if name == "TRUTH_1" else {})
        out[name] = dbc.encode(name, values)
    return out


def _offer(ver: CycleVerifier, frames: dict[str, bytes]) -> None:
    for name, payload in frames.items():
        ver.offer(name, dbc.decode(name, payload), payload)


def test_a_tagged_frame_is_a_candidate_of_the_pending_cycles_with_its_low_bits() -> None:
    """CycleVerifier.offer (the tuner's telemetry check, a measurement's recorder): a frame with the whole
    cycle is a candidate of that cycle; one with its low 4 bits of each cycle with candidates held and
    those bits; one of no such cycle (sent before its cycle's first frame) is ignored, uncounted. Nothing
    but a release moves the verifier: a forged first frame of another cycle hides nothing."""
    sign, ver = CycleSigner(KEY, "TRUTH_AUTH"), CycleVerifier(KEY, "TRUTH_AUTH")
    ver.start(7)
    genuine, forged = _truth(19), _truth(19, delta=0.1)
    ver.offer("TRUTH_4", dbc.decode("TRUTH_4", forged["TRUTH_4"]), forged["TRUTH_4"])  # before TRUTH_1: no cycle
    assert ver.counters == type(ver.counters)()
    header = _truth(35, t=9.0)["TRUTH_1"]  # a forged first frame of cycle 35 (the same low bits as 19), first
    ver.offer("TRUTH_1", dbc.decode("TRUTH_1", header), header)
    _offer(ver, {"TRUTH_1": genuine["TRUTH_1"]})
    ver.offer("TRUTH_4", dbc.decode("TRUTH_4", forged["TRUTH_4"]), forged["TRUTH_4"])  # of 19 and 35 now
    _offer(ver, {n: p for n, p in genuine.items() if n != "TRUTH_1"})
    assert ver.counters.conflicts == 2  # the forged TRUTH_4 beside the genuine one, in cycles 19 and 35
    got = ver.auth(19, sign.mac(7, 19, list(genuine.values())))
    assert got == genuine and ver.last_released == 19
    for k in range(20, 36):  # the next cycles, genuine, up to 35: its genuine set released behind the forged one
        _offer(ver, _truth(k, delta=0.001 * k))
        assert ver.auth(k, sign.mac(7, k, list(_truth(k, delta=0.001 * k).values()))) is not None, k
    assert ver.counters.verified == 17 and ver.counters.conflicts == 4  # TRUTH_1 and TRUTH_4 of 35: the forged
    assert merged(ver.counters, ver.counters).verified == 34


def test_the_bus_evaluators_alpha_history_takes_alpha_only_from_authenticated_cycles() -> None:
    """The α series `optimize --via-bus` is computed from (acldt_opt.bench.worker.AlphaHistory): a
    forged TRUTH_2 sent ahead of the genuine one (valid E2E, another α) and a forged TRUTH_1 of a cycle
    with the same low bits, right after the genuine one, move nothing (before, the forged TRUTH_1 moved
    the history's cycle and the genuine frames were filed under it: the cycle was never released); the
    genuine α of every cycle is taken once TRUTH_AUTH vouches for it."""
    import can

    from acldt_opt.bench.worker import AlphaHistory

    fv = 77
    hist, sign = AlphaHistory(KEY, lambda: fv), CycleSigner(KEY, "TRUTH_AUTH")

    def send(name: str, payload: bytes) -> None:
        hist.on_message_received(can.Message(arbitration_id=dbc.frame_id(name), data=payload, is_extended_id=False))

    def frames(k: int, alpha: float) -> dict[str, bytes]:
        out = {}
        for name in covered("TRUTH_AUTH"):
            values = {s.name: 0.0 for s in dbc.message(name).signals if not s.name.startswith("E2E_")}
            values.update({"CYCLE": k} if "CYCLE" in values else {"CYCLE_TAG": k % 16})
            values.update({"ALPHA": alpha} if name == "TRUTH_2" else {})
            out[name] = dbc.encode(name, values, counter=k % 16)
        return out

    for k in range(5):
        genuine, forged = frames(k, 0.002 + 0.001 * k), frames(k, 0.5)
        send("TRUTH_1", genuine["TRUTH_1"])
        send("TRUTH_1", frames(k + 16, 0.0)["TRUTH_1"])  # forged: a cycle ahead with the same low bits
        send("TRUTH_2", forged["TRUTH_2"])  # forged, first
        for name, payload in genuine.items():
            if name != "TRUTH_1":
                send(name, payload)
        mac = sign.mac(fv, k, [genuine[n] for n in sign.names()])
        send("TRUTH_AUTH", dbc.encode("TRUTH_AUTH", {"CYCLE": k, "AUTH_MAC": mac}, counter=k % 16))
    assert hist.series(5) == pytest.approx([0.002 + 0.001 * k for k in range(5)], abs=1e-6)
    assert hist.truth.counters.verified == 5 and hist.truth.counters.conflicts >= 5  # each forged TRUTH_2 at least
