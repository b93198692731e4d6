"""The loop-measurement injection on the bus nodes, over python-can's ``virtual`` interface
(docs/measure.md, docs/fsw_process.md, docs/plant_process.md): arming only authenticated, fresh, in
STANDBY, within the headroom; an armed run injects exactly what it reports; disarmed, nothing changes."""

from __future__ import annotations

import math

import can
import numpy as np
from test_sil_nodes import KEY, Upload, _bench, _case

from acldt_opt.analysis.transient import wire_table
from acldt_opt.measure.runner import MeasureClient
from bus_defs import dbc
from bus_defs.measure_ctrl import measure_mac
from flight_sw import law_fixed
from flight_sw.injection import Injector, Tone
from flight_sw.node import RUN, STANDBY
from plant_sim.node import PlantNode

TONES = (Tone(2.96, 1e-3, 0.0), Tone(38.1, 5e-4, 1.0), Tone(63.06, 5e-4, 2.0))


def meas_frames(tx: dbc.Encoder, tones=TONES, *, fresh: int, signal: int = 1, ramp: int = 20, run: int = 300,
                key: bytes = KEY) -> list[can.Message]:
    """MEAS_TONE…, MEAS_COMMIT, MEAS_AUTH as the tuner sends them."""
    msgs = [tx.message("MEAS_TONE", {"TONE_INDEX": i, "FREQ": t.omega, "AMPLITUDE": t.amplitude, "PHASE": t.phase})
            for i, t in enumerate(tones)]
    commit = tx.message("MEAS_COMMIT", {"MEAS_SIGNAL": signal, "TONE_COUNT": len(tones), "RAMP": ramp,
                                        "RUN_CYCLES": run, "FRESHNESS": fresh})
    mac = measure_mac(key, fresh, bytes(commit.data), [bytes(m.data) for m in msgs])
    return [*msgs, commit, tx.message("MEAS_AUTH", {"AUTH_MAC": mac})]


def _reason(answers: list[dbc.Received], frame: str = "MEAS_ACK") -> tuple[str, int]:
    ack = [r for r in answers if r.name == frame][-1].values
    return dbc.enum_label(frame, "MEAS_REASON", int(ack["MEAS_REASON"])), int(ack["ARMED"])


def test_the_fsw_arms_the_injection_only_authenticated_fresh_in_standby_with_a_table_within_headroom(buses) -> None:
    _, _, table = _case()
    up = Upload(buses)
    fresh = lambda: up.node.params.freshness + 1  # noqa: E731
    assert _reason(up.send_frames(meas_frames(up.tx, fresh=fresh()))) == ("NO_TABLE", 0)
    up.upload(table)
    assert _reason(up.send_frames(meas_frames(up.tx, fresh=fresh(), key=bytes(32)))) == ("NOT_AUTHENTICATED", 0)
    b = table.bucket_limit
    big = (Tone(3.0, 0.3 * b), Tone(60.0, 0.25 * b))
    assert _reason(up.send_frames(meas_frames(up.tx, big, fresh=fresh()))) == ("OVER_HEADROOM", 0)
    assert _reason(up.send_frames(meas_frames(up.tx, (Tone(400.0, 1e-3),), fresh=fresh()))) == ("BAD_FREQUENCY", 0)
    good = fresh()
    assert _reason(up.send_frames(meas_frames(up.tx, fresh=good))) == ("OK", 1)
    assert up.node.measurement.armed is not None
    assert _reason(up.send_frames(meas_frames(up.tx, fresh=good))) == ("STALE_FRESHNESS", 1)  # a replay: refused
    assert _reason(up.send_frames(meas_frames(up.tx, (), fresh=fresh(), signal=0))) == ("OK", 0)  # OFF disarms
    assert up.node.measurement.armed is None
    assert _reason(up.send_frames(meas_frames(up.tx, fresh=fresh()))) == ("OK", 1)
    up.ctrl("RESET")
    assert up.node.measurement.armed is None  # RESET disarms
    up.ctrl("START")
    assert up.node.mode == RUN
    assert _reason(up.send_frames(meas_frames(up.tx, fresh=fresh()))) == ("NOT_IN_STANDBY", 0)


def test_the_plant_arms_a_wind_free_run_only_when_authenticated_fresh_and_not_running(buses) -> None:
    _, pm, _ = _case()
    plant = PlantNode(buses(), pm, key=KEY)
    tuner = buses()
    tx = dbc.Encoder()

    def send(msgs):
        for m in msgs:
            plant.handle(m)
        out = []
        while (msg := tuner.recv(timeout=0.05)) is not None:
            out.append(dbc.Receiver(None).check(msg))
        return _reason(out, "MEAS_PLANT_ACK")

    assert send(meas_frames(tx, fresh=3, key=bytes(32))) == ("NOT_AUTHENTICATED", 0)
    assert send(meas_frames(tx, fresh=3, run=0)) == ("BAD_CONFIG", 0)
    assert send(meas_frames(tx, fresh=4, run=20001)) == ("BAD_CONFIG", 0)
    assert send(meas_frames(tx, fresh=4, run=300)) == ("STALE_FRESHNESS", 0)
    assert send(meas_frames(tx, fresh=5, run=300)) == ("OK", 1) and plant.measure_cycles == 300
    plant.state = dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "RUNNING")
    assert send(meas_frames(tx, fresh=6, run=400)) == ("NOT_IN_STANDBY", 1)
    assert plant.measure_cycles == 300


def _measure_client(buses):
    c = MeasureClient(buses(), key=KEY)
    c.wait_nodes(10)
    return c


def test_an_armed_run_injects_what_it_reports_and_the_plant_flies_it_without_wind(buses) -> None:
    """MEAS-1/2: every cycle of the run sends FSW_TLM_MEAS; e is the injection's (replayed here), the
    command the plant gets is lim_B(r + e); the plant runs RUN_CYCLES cycles with α_w = 0."""
    _, pm, table = _case()
    stop, threads, plant, fsw = _bench(buses, pm, "fixed")
    try:
        c = _measure_client(buses)
        crc = c.upload(table)
        c.reset(case=4, point="final", mode="lockstep", noise=False, seed=1)
        from acldt_opt.measure.plan import MeasurePlan, wire_tone

        plan = MeasurePlan("DWELL", tuple(wire_tone(t.omega, t.amplitude, t.phase, "", 0.01) for t in TONES),
                           ramp_cycles=20, run_cycles=300, settle_cycles=100, T=0.01, plant_amplitude=0, binding="")
        c.arm(plan)
        result = c.run(mode="lockstep", table_crc=crc)
        rec = c.recorder.record(result)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    assert result.valid and result.cycles == 300 and fsw.mode == STANDBY
    assert result.frame_counts["FSW_TLM_MEAS"] == 300 and list(rec.k) == list(range(300))
    coeffs = law_fixed.design([wire_table(table)], 0.01)
    inj = Injector(plan.injection(), 0.01, coeffs)
    e = np.array([inj.step(0.0)[1] for _ in range(300)])
    assert np.array_equal(rec.e, dbc.wire_value("FSW_TLM_MEAS", "INJ", e))
    lsb = dbc.signal_lsb("ACT_CMD", "DELTA_C")
    assert np.max(np.abs(rec.u - (rec.r + rec.e))) <= 1.0 * lsb  # each rounded to the wire once
    assert np.max(np.abs(rec.e)) > 1e-3 and not np.any(rec.limited)
    assert plant.measure_cycles is None  # used up by the run


def test_disarmed_the_injection_changes_nothing_to_the_last_bit(buses) -> None:
    """MEAS-3: a run after an armed-then-RESET injection, and the run after a measurement run, are the
    ordinary 5 s wind transient, bit for bit (the same Max α and commands as a run that never saw a
    measurement frame), with no FSW_TLM_MEAS."""
    _, pm, table = _case()
    stop, threads, plant, fsw = _bench(buses, pm, "fixed")
    runs = []
    try:
        c = _measure_client(buses)
        crc = c.upload(table)
        for arm in (False, True):
            c.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
            if arm:
                for m in meas_frames(c.tx, fresh=c.next_freshness()):
                    c._transmit(m)
                acks: set[str] = set()  # both nodes answer, in either order (the FSW arms before its MEAS_ACK)
                while len(acks) < 2 and (got := c._pump(c.clock() + 5, lambda g, acks=acks: g.name in (
                        "MEAS_ACK", "MEAS_PLANT_ACK") and g.name not in acks)) is not None:
                    acks.add(got.name)
                assert acks == {"MEAS_ACK", "MEAS_PLANT_ACK"}
                assert fsw.measurement.armed is not None and plant.measure_cycles == 300
                c.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)  # RESET disarms
            c.recorder.reset()
            runs.append(c.run(mode="lockstep", table_crc=crc))
            c.sim_ctrl("STOP")
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    plain, after = runs
    assert plain.valid and after.valid and plain.cycles == after.cycles == 500
    assert float.hex(plain.max_alpha_deg) == float.hex(after.max_alpha_deg)
    assert "FSW_TLM_MEAS" not in plain.frame_counts and "FSW_TLM_MEAS" not in after.frame_counts
    assert math.isfinite(plain.max_alpha_deg) and plain.max_alpha_deg > 0.1  # the wind transient, not a rest
