"""Arming a measurement over the bus (bus_defs/measure_ctrl.py, docs/measure.md, docs/security.md): the gate
releases a request only when complete, authentic and fresh; the MAC covers the commit and every tone."""

from __future__ import annotations

import pytest

from bus_defs import dbc
from bus_defs.cycle_auth import authenticator_of
from bus_defs.measure_ctrl import MeasureGate, MeasureRequest, answer_mac, measure_mac

KEY = bytes(range(7, 39))


def _frames(count: int = 3, fresh: int = 10, run: int = 1500, key: bytes = KEY):
    enc = dbc.Encoder()
    tones = [enc.encode("MEAS_TONE", {"TONE_INDEX": i, "FREQ": 3.0 + 20 * i, "AMPLITUDE": 1e-3, "PHASE": 0.5 * i})
             for i in range(count)]
    commit = dbc.encode("MEAS_COMMIT", {"MEAS_SIGNAL": 1, "TONE_COUNT": count, "RAMP": 100, "RUN_CYCLES": run,
                                        "FRESHNESS": fresh})
    return tones, commit, measure_mac(key, fresh, commit, tones)


class Counter:
    def __init__(self) -> None:
        self.last = 0

    def __call__(self, fresh: int) -> bool:
        if fresh <= self.last:
            return False
        self.last = fresh
        return True


def _feed(gate: MeasureGate, tones, commit, mac):
    for t in tones:
        gate.tone(t, dbc.decode("MEAS_TONE", t))
    gate.commit(commit, dbc.decode("MEAS_COMMIT", commit))
    return gate.auth(mac)


def test_a_complete_authentic_fresh_commit_is_released_with_its_tones_in_order() -> None:
    tones, commit, mac = _frames()
    got = _feed(MeasureGate(KEY, Counter()), list(reversed(tones)), commit, mac)  # any order of staging
    assert isinstance(got, MeasureRequest)
    assert (got.signal, got.ramp, got.run_cycles, got.freshness) == (1, 100, 1500, 10)
    assert [t["FREQ"] for t in got.tones] == pytest.approx([3.0, 23.0, 43.0], abs=1e-4)


def test_refusals_come_in_order_incomplete_unauthenticated_stale_and_use_nothing_up() -> None:
    counter = Counter()
    gate = MeasureGate(KEY, counter)
    tones, commit, mac = _frames()
    assert _feed(gate, tones[:2], commit, mac) == "INCOMPLETE"
    assert counter.last == 0
    assert _feed(gate, tones, commit, mac ^ 1) == "NOT_AUTHENTICATED"
    _, _, other_key_mac = _frames(key=bytes(32))
    assert _feed(gate, tones, commit, other_key_mac) == "NOT_AUTHENTICATED"
    assert counter.last == 0
    assert isinstance(_feed(gate, tones, commit, mac), MeasureRequest)
    assert _feed(gate, tones, commit, mac) == "STALE_FRESHNESS"  # the recorded commit replayed
    assert gate.refused == 7  # 3 refusals, the 3 older copies of the commit held and not chosen, the replay
    assert gate.auth(mac) is None  # a lone MEAS_AUTH: nothing to answer


@pytest.mark.parametrize("what", ["tone", "commit"])
def test_the_mac_covers_every_tone_and_the_commit(what: str) -> None:
    tones, commit, mac = _frames()
    if what == "tone":  # another amplitude in tone 2, a fresh E2E frame: the CRC is right, the MAC is not
        tones[2] = dbc.Encoder().encode("MEAS_TONE", {"TONE_INDEX": 2, "FREQ": 43.0, "AMPLITUDE": 0.05, "PHASE": 1.0})
    else:  # a longer run
        commit = dbc.encode("MEAS_COMMIT", {"MEAS_SIGNAL": 1, "TONE_COUNT": 3, "RAMP": 100, "RUN_CYCLES": 9000,
                                            "FRESHNESS": 10})
    assert _feed(MeasureGate(KEY, Counter()), tones, commit, mac) == "NOT_AUTHENTICATED"


def test_the_mac_ignores_only_the_e2e_fields_of_the_tones() -> None:
    tones, commit, _ = _frames()
    restamped = [dbc.encode("MEAS_TONE",
                            {k: v for k, v in dbc.decode("MEAS_TONE", t).items() if not k.startswith("E2E")},
                            counter=9) for t in tones]
    assert restamped != tones
    assert measure_mac(KEY, 10, commit, restamped) == measure_mac(KEY, 10, commit, tones)


@pytest.mark.parametrize("attack", ["commit", "auth", "both"])
def test_a_forged_commit_or_auth_between_the_genuine_ones_does_not_deny_the_measurement(attack: str) -> None:
    """SEC-14 for measurements: a forged MEAS_COMMIT after the genuine one (the longest run, the last
    freshness value; MEAS_COMMIT has no E2E: anyone can make one), a forged MEAS_AUTH before the genuine one: the
    genuine commit is released exactly once, the replay is still refused."""
    counter = Counter()
    gate = MeasureGate(KEY, counter)
    tones, commit, mac = _frames(fresh=30)
    for t in tones:
        gate.tone(t, dbc.decode("MEAS_TONE", t))
    gate.commit(commit, dbc.decode("MEAS_COMMIT", commit))
    if attack in ("commit", "both"):
        forged = dbc.encode("MEAS_COMMIT", {"MEAS_SIGNAL": 1, "TONE_COUNT": 3, "RAMP": 100, "RUN_CYCLES": 20000,
                                            "FRESHNESS": 0xFFFFFFFF})
        gate.commit(forged, dbc.decode("MEAS_COMMIT", forged))
    if attack in ("auth", "both"):
        assert gate.auth(mac ^ 0xFF00) == "NOT_AUTHENTICATED" and counter.last == 0
    got = gate.auth(mac)
    assert isinstance(got, MeasureRequest) and (got.freshness, got.run_cycles) == (30, 1500)
    assert counter.last == 30
    assert gate.refused == {"commit": 1, "auth": 1, "both": 2}[attack]
    assert gate.auth(mac) is None  # released once: nothing is held any more
    assert _feed(gate, tones, commit, mac) == "STALE_FRESHNESS"  # the recorded commit replayed


def test_a_flood_of_forged_meas_auths_costs_no_mac_after_the_first(monkeypatch) -> None:
    from bus_defs import measure_ctrl

    counter = Counter()
    gate = MeasureGate(KEY, counter)
    tones, commit, mac = _frames(fresh=30)
    for t in tones:
        gate.tone(t, dbc.decode("MEAS_TONE", t))
    for _ in range(MeasureGate.KEEP):
        gate.commit(commit, dbc.decode("MEAS_COMMIT", commit))
    calls = []
    real = measure_ctrl.measure_mac
    monkeypatch.setattr(measure_ctrl, "measure_mac", lambda *a: calls.append(a) or real(*a))
    for forged in range(1000):
        assert gate.auth(forged) == "NOT_AUTHENTICATED"
    assert len(calls) == MeasureGate.KEEP
    assert isinstance(gate.auth(mac), MeasureRequest) and counter.last == 30


def test_the_answer_mac_binds_each_nodes_answer_to_the_meas_auth_answered() -> None:
    """MEAS_ACK_AUTH / MEAS_PLANT_ACK_AUTH (docs/security.md SEC-25): over the answer without its E2E
    counter, bound to the answered MEAS_AUTH's MAC; the two senders' domains differ."""
    signals = {"MEAS_REASON": 0, "MEAS_SIGNAL": 1, "ARMED": 1, "TONE_COUNT": 3, "RUN_CYCLES": 1500}
    ack = dbc.encode("MEAS_ACK", signals, counter=2)
    _, _, mac = _frames()
    base = answer_mac(KEY, "MEAS_ACK_AUTH", mac, ack)
    again = dbc.encode("MEAS_ACK", signals, counter=9)  # re-stamped: the same answer
    assert answer_mac(KEY, "MEAS_ACK_AUTH", mac, again) == base
    assert answer_mac(KEY, "MEAS_ACK_AUTH", mac ^ 1, ack) != base  # the answer to another request
    assert answer_mac(KEY, "MEAS_PLANT_ACK_AUTH", mac, ack) != base  # the other node's
    assert answer_mac(bytes(32), "MEAS_ACK_AUTH", mac, ack) != base
    refused = dbc.encode("MEAS_ACK", {**signals, "MEAS_REASON": 3, "ARMED": 0}, counter=2)
    assert answer_mac(KEY, "MEAS_ACK_AUTH", mac, refused) != base
    assert [authenticator_of(n) for n in ("MEAS_ACK", "MEAS_PLANT_ACK")] == ["MEAS_ACK_AUTH", "MEAS_PLANT_ACK_AUTH"]
