"""Attacks on a loop measurement (docs/security.md SEC-25, docs/measure.md MEAS-13): a sender that knows
the DBC and the E2E scheme but not the key, over python-can's ``virtual`` bus with the two nodes in
threads (lockstep), as in tests/test_attacks.py.

* The record: forged FSW_TLM_MEAS, FSW_TLM_1, FSW_TLM_6, ACT_CMD, TRUTH_4, TRUTH_5 frames, each sent
  every cycle just before or just after the genuine one (before its authenticator): the record (e, r, u,
  limiter flags, latency, applied command, largest δ and δ̇) equals the clean run's exactly, the
  injection flew in every cycle, and the run is invalid, its reason naming the attack and who saw it.
* The arming: a forged MEAS_TONE staged before the commit costs ``arm`` one retry (twice: it fails
  saying so); a forged MEAS_AUTH before the genuine one costs nothing; a forged answer (MEAS_ACK,
  MEAS_PLANT_ACK, with or without a made-up authenticator) neither arms nor denies a measurement.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest
from test_attacks import DEG, ForgeFirst
from test_measure_nodes import TONES
from test_sil_nodes import KEY, _bench, _case

from acldt_opt.bench.tuner import SilError
from acldt_opt.measure.plan import MeasurePlan, wire_tone
from acldt_opt.measure.runner import MeasureClient, MeasureRecord
from bus_defs import dbc
from bus_defs.config import BusConfig, open_bus
from flight_sw.injection import Tone

RUN = 300


def _plan(tones=TONES) -> MeasurePlan:
    return MeasurePlan("DWELL", tuple(wire_tone(t.omega, t.amplitude, t.phase, "", 0.01) for t in tones),
                       ramp_cycles=20, run_cycles=RUN, settle_cycles=100, T=0.01, plant_amplitude=0, binding="")


def _measure(buses, attack: Callable | None = None, *, tuner_attack: Callable | None = None,
             plan: MeasurePlan | None = None):
    """Case 4 final: upload, RESET, arm (``tuner_attack(client, attacker bus)`` armed before), then
    ``attack(plant, fsw, attacker bus)`` armed and the measurement run. (result, record, client, fsw, plant)."""
    _, pm, table = _case()
    stop, threads, plant, fsw = _bench(buses, pm, "fixed")
    try:
        c = MeasureClient(buses(), key=KEY)
        c.wait_nodes(10)
        crc = c.upload(table)
        c.reset(case=4, point="final", mode="lockstep", noise=False, seed=1)
        if tuner_attack is not None:
            tuner_attack(c, buses())
        c.arm(plan or _plan())
        if attack is not None:
            attack(plant, fsw, buses())
        result = c.run(mode="lockstep", table_crc=crc)
        record = c.recorder.record(result, c.tlm_auth.counters)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    return result, record, c, fsw, plant


@pytest.fixture(scope="module")
def clean() -> MeasureRecord:
    """The measurement without an attacker."""
    cfg = BusConfig(interface="virtual", channel=f"meas-{uuid.uuid4().hex}")
    opened: list[can.BusABC] = []

    def factory() -> can.BusABC:
        opened.append(open_bus(cfg))
        return opened[-1]

    try:
        result, record, client, _, _ = _measure(factory)
    finally:
        for bus in opened:
            bus.shutdown()
    assert result.valid and client.commits == 1, result.reason
    assert record.injected_cycles == RUN and len(record.k) == RUN
    assert all(c["verified"] >= RUN and not (c["auth_fail"] or c["conflicts"] or c["dropped"])
               for c in record.authentication.values()), record.authentication
    return record


def _same(a: MeasureRecord, b: MeasureRecord) -> None:
    for col in ("k", "e", "r", "u", "limited", "latency_us"):
        assert np.array_equal(getattr(a, col), getattr(b, col)), col
    assert np.array_equal(a.applied, b.applied, equal_nan=True)
    assert (a.max_delta, a.max_delta_rate, a.injected_cycles) == (b.max_delta, b.max_delta_rate, b.injected_cycles)


def _shift(**by: float) -> Callable[[dict], dict]:
    return lambda v: {**v, **{s: float(v[s]) + d for s, d in by.items()}}


FSW, PLANT = "fsw", "plant"
ATTACKS = {  # frame → (sender, forgery, forged copy after the genuine frame, who sees it)
    "ACT_CMD": (FSW, _shift(DELTA_C=0.5 * DEG), False, ("recorder", "plant")),
    "FSW_TLM_MEAS": (FSW, _shift(INJ=1e-3, LOOP_RETURN=-1e-3), False, ("tuner",)),
    "FSW_TLM_MEAS-after": (FSW, _shift(INJ=1e-3, LOOP_RETURN=-1e-3), True, ("tuner",)),
    "FSW_TLM_1-after": (FSW, lambda v: {**v, "MAG_LIM": 1}, True, ("tuner",)),
    "FSW_TLM_6-after": (FSW, lambda v: {**v, "LATENCY": 60000.0}, True, ("tuner",)),
    "TRUTH_4": (PLANT, lambda v: {**v, "DELTA": 0.1}, False, ("recorder",)),
    "TRUTH_5-after": (PLANT, lambda v: {**v, "DELTA_DOT": 0.9, "DELTA_C_APPLIED": float(v["DELTA_C_APPLIED"]) + 0.01},
                      True, ("recorder",)),
}


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_forged_frames_never_enter_the_record_and_the_measurement_says_attacked(buses, clean, attack: str) -> None:
    """Each frame a measurement's record is taken from, forged every cycle just before (or just after)
    the genuine one: the record is the clean one to the last bit, the injection flew in every cycle, and
    the run is invalid naming the attack and who saw it (the recorder's and the tuner's own checks; the
    plant for ACT_CMD)."""
    frame = attack.split("-")[0]
    sender, forge, after, who = ATTACKS[attack]
    forgers: list[ForgeFirst] = []

    def arm_forger(plant, fsw, atk) -> None:
        forgers.append(ForgeFirst((fsw if sender == FSW else plant).bus, atk, frame, forge, after=after))

    result, record, _, _, _ = _measure(buses, arm_forger)
    assert forgers[0].sent >= RUN
    _same(record, clean)
    assert record.injected_cycles == RUN and len(record.k) == RUN
    assert not result.valid and "attack on the bus" in result.reason, result.reason
    for w in who:  # a conflict each, except where the genuine content repeats one released in the last 32
        # cycles (FSW_TLM_6 in lockstep: latency 0, a tag that comes back every 16 cycles): the MAC decides
        assert w in result.reason and result.bus_security[w]["CONFLICTS"] > 0, result.bus_security


def _tone_forger(times: int) -> Callable:
    """Before the tuner's next ``times`` MEAS_COMMITs, a forged MEAS_TONE 1 (another amplitude) staged."""
    def attack(client: MeasureClient, atk: can.BusABC) -> None:
        send, left = client.bus.send, [times]

        def send_with_forgery(msg: can.Message, timeout: float | None = None) -> None:
            if msg.arbitration_id == dbc.frame_id("MEAS_COMMIT") and left[0]:
                left[0] -= 1
                t = TONES[1]
                atk.send(dbc.Encoder().message("MEAS_TONE", {"TONE_INDEX": 1, "FREQ": t.omega,
                                                             "AMPLITUDE": 2 * t.amplitude, "PHASE": t.phase}))
            send(msg, timeout)

        client.bus.send = send_with_forgery  # type: ignore[method-assign]
    return attack


def test_a_forged_tone_costs_arming_one_retry_and_the_measurement_is_the_genuine_one(buses, clean) -> None:
    result, record, client, fsw, plant = _measure(buses, tuner_attack=_tone_forger(1))
    assert client.commits == 2  # the first commit NOT_AUTHENTICATED, every tone staged again
    assert result.valid, result.reason
    _same(record, clean)


def test_a_tone_forged_again_in_the_retry_fails_the_arming_saying_it_retried(buses) -> None:
    with pytest.raises(SilError, match="NOT_AUTHENTICATED after one retry"):
        _measure(buses, tuner_attack=_tone_forger(2))


def test_a_forged_meas_auth_before_the_genuine_one_costs_nothing(buses, clean) -> None:
    """The forged MEAS_AUTH is answered NOT_AUTHENTICATED, bound to its own MAC: never taken for the
    answer to the genuine MEAS_AUTH, which arms both nodes at the first commit."""
    def attack(client: MeasureClient, atk: can.BusABC) -> None:
        send = client.bus.send

        def send_with_forgery(msg: can.Message, timeout: float | None = None) -> None:
            if msg.arbitration_id == dbc.frame_id("MEAS_AUTH"):
                atk.send(dbc.Encoder().message("MEAS_AUTH", {"AUTH_MAC": 0x0123456789ABCDEF}))
            send(msg, timeout)

        client.bus.send = send_with_forgery  # type: ignore[method-assign]

    result, record, client, fsw, plant = _measure(buses, tuner_attack=attack)
    assert client.commits == 1 and result.valid, result.reason
    assert fsw.measurement.gate.refused >= 1  # the forged MEAS_AUTH was refused there
    _same(record, clean)


@contextlib.contextmanager
def _ready(buses) -> Iterator[tuple[MeasureClient, object, object, object]]:
    """The bench with a table uploaded and the plant reset: (client, fsw, plant, table), ready to arm."""
    _, pm, table = _case()
    stop, threads, plant, fsw = _bench(buses, pm, "fixed")
    try:
        c = MeasureClient(buses(), key=KEY)
        c.wait_nodes(10)
        c.upload(table)
        c.reset(case=4, point="final", mode="lockstep", noise=False, seed=1)
        yield c, fsw, plant, table
    finally:
        stop.set()
        for t in threads:
            t.join(5)


def _forge_answer(node_bus: can.BusABC, atk: can.BusABC, frame: str, forged: dict) -> ForgeFirst:
    """Before each of the node's ``frame`` answers a forged one (``forged`` signals, the genuine E2E
    counter), and before its authenticator a made-up one."""
    ForgeFirst(node_bus, atk, f"{frame}_AUTH", lambda v: {**v, "AUTH_MAC": int(v["AUTH_MAC"]) ^ 1})
    return ForgeFirst(node_bus, atk, frame, lambda v: {**v, **forged})


@pytest.mark.parametrize("frame", ["MEAS_ACK", "MEAS_PLANT_ACK"])
def test_a_forged_refusal_before_the_genuine_answer_denies_nothing(buses, frame: str) -> None:
    """A forged "NOT_IN_STANDBY, not armed" answer before each genuine one, and a made-up authenticator
    before the genuine authenticator: the genuine answers arm both nodes at the first commit."""
    with _ready(buses) as (c, fsw, plant, _):
        forger = _forge_answer((fsw if frame == "MEAS_ACK" else plant).bus, buses(), frame,
                               {"MEAS_REASON": dbc.enum_value(frame, "MEAS_REASON", "NOT_IN_STANDBY"), "ARMED": 0})
        c.arm(_plan())
    assert forger.sent == 1 and c.commits == 1
    assert fsw.measurement.armed is not None and plant.measure_cycles == RUN


def test_a_forged_ok_never_arms_a_refused_measurement(buses) -> None:
    """The flight software refuses a plan over the headroom (OVER_HEADROOM); a forged "OK, armed"
    MEAS_ACK before its answer (and a made-up MEAS_ACK_AUTH) is never taken: arm fails with the genuine
    reason, and the flight software has nothing armed."""
    with _ready(buses) as (c, fsw, _, table):
        b = table.bucket_limit
        forger = _forge_answer(fsw.bus, buses(), "MEAS_ACK", {"MEAS_REASON": 0, "ARMED": 1})
        with pytest.raises(SilError, match="flight software OVER_HEADROOM"):
            c.arm(_plan((Tone(3.0, 0.3 * b), Tone(60.0, 0.25 * b))))
    assert forger.sent == 1 and c.commits == 1 and fsw.measurement.armed is None
