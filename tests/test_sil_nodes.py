"""Fast tests of the bus nodes (plant, flight software, tuner) over python-can's ``virtual`` interface.

The node logic takes any python-can bus (transport by configuration); here every node gets its own
``virtual`` bus on a private channel. Requirements: docs/plant_process.md, docs/fsw_process.md.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time

import can
import numpy as np
import pytest

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.analysis.kernel_transient import simulate_compiled
from acldt_opt.analysis.transient import TransientConfig, simulate
from acldt_opt.bench.tuner import TunerClient
from bus_defs import dbc, secoc
from bus_defs.cycle_auth import CycleSigner
from flight_sw import law
from flight_sw.law_fixed import SATURATION_SIGNALS
from flight_sw.node import FAULT, RUN, STANDBY, FswConfig, FswNode
from flight_sw.params import PARAMS
from flight_sw.upload import BENCH_KEY, commit_mac
from plant_sim.imu import ImuSampler, SensorConfig
from plant_sim.node import PlantNode
from plant_sim.plant import PlantCycle
from plant_sim.vehicle import default_vehicle

KEY = bytes(range(100, 132))  # the tests' own bench key (the public one is refused: docs/security.md)


def _case(n: int = 4, point: str = "final"):
    case = get_case(n)
    pm = case_plant(case, default_vehicle())
    return case, pm, fsw_table(case, case.point(point).params, pm)


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _drain(bus: can.BusABC) -> list[dbc.Received]:
    rx = dbc.Receiver(None)
    out = []
    while (msg := bus.recv(timeout=0.02)) is not None:
        out.append(rx.check(msg))
    return out


def _feed(node, bus: can.BusABC) -> None:
    while (msg := bus.recv(timeout=0.02)) is not None:
        node.handle(msg)


# ------------------------------------------------------------------ the wire evaluator


def _reference_simulate(pm, table, cfg: TransientConfig) -> float:
    """The in-process loop exactly as it was before the wire option (single table, no record)."""
    T = pm.vehicle.timing.sample_period_s
    coeffs = law.design([table], T)
    plant = PlantCycle(pm, cfg.wind)
    imu = ImuSampler(pm, SensorConfig(quantise=cfg.quantise, noise=cfg.noise, seed=cfg.seed))
    x = plant.initial_state((1,))
    ls = law.initial_state(coeffs)
    dc_prev = np.zeros(1)
    max_alpha = np.zeros(1)
    for k in range(int(round(cfg.wind.duration_s / T))):
        th_m, dv, d_m = imu.sample(x)
        ls, out = law.step(ls, law.LawInputs(th_m, dv, d_m), coeffs)
        x, alphas = plant.advance(x, k, dc_prev, out.delta_c)
        dc_prev = out.delta_c
        for a in alphas:
            np.maximum(max_alpha, np.abs(a), out=max_alpha)
    return float(max_alpha[0]) * (180.0 / math.pi)


@pytest.mark.parametrize("n,point", [(3, "initial"), (4, "final")])
def test_wire_false_results_are_unchanged(n: int, point: str) -> None:
    _, pm, table = _case(n, point)
    for cfg in (TransientConfig(), TransientConfig(noise=False)):
        assert simulate(pm, table, cfg).max_alpha_deg[0] == _reference_simulate(pm, table, cfg)
        assert TransientConfig().wire is False


def test_wire_value_is_what_encode_then_decode_gives() -> None:
    rng = np.random.default_rng(5)
    lsb = dbc.signal_lsb("ACT_CMD", "DELTA_C")
    values = np.concatenate([rng.uniform(-0.13, 0.13, 2000), (np.arange(-40, 40) + 0.5) * lsb])
    wired = dbc.wire_value("ACT_CMD", "DELTA_C", values)
    for v, w in zip(values, wired, strict=True):
        payload = dbc.encode("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 0,
                                         "DELTA_C": float(v)}, saturate=True)
        assert dbc.decode("ACT_CMD", payload)["DELTA_C"] == w


# ------------------------------------------------------------------ the whole loop over virtual


def _wire_evaluator(pm, table, backend: str) -> float:
    """Max α of the in-process wire evaluator, as ``acldt sil`` computes it (the compiled transient: the
    plant process's cycle and the compiled step of the law, each bit for bit what the bus runs)."""
    return float(simulate_compiled(pm, table, TransientConfig(wire=True, backend=backend)).max_alpha_deg[0])


def _bench(buses, pm, backend: str = "fixed", fsw_kw: dict | None = None, **plant_kw):
    stop = threading.Event()
    plant = PlantNode(buses(), pm, key=KEY, **plant_kw)
    fsw = FswNode(buses(), FswConfig(key=KEY, period_s=pm.vehicle.timing.sample_period_s, backend=backend,
                                     **(fsw_kw or {})))
    threads = [threading.Thread(target=n.run, args=(stop,), daemon=True) for n in (plant, fsw)]
    for t in threads:
        t.start()
    return stop, threads, plant, fsw


@pytest.mark.parametrize("backend", ["fixed", "float64"])
def test_lockstep_over_virtual_equals_the_wire_evaluator_to_the_last_bit(buses, backend: str) -> None:
    case, pm, table = _case(4, "final")
    stop, threads, plant, fsw = _bench(buses, pm, backend)
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        result = tuner.run(mode="lockstep", table_crc=crc)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    ref = _wire_evaluator(pm, table, backend)
    assert result.valid and result.cycles == 500
    assert float.hex(result.max_alpha_deg) == float.hex(ref)
    # the numpy reference loop (numpy plant cycle) agrees to rounding (docs/kernel.md)
    numpy_ref = simulate(pm, table, TransientConfig(wire=True, backend=backend)).max_alpha_deg[0]
    assert abs(numpy_ref / ref - 1.0) <= 1e-6
    if backend == "fixed":  # the fixed law differs from the float64 one: the comparison is not vacuous
        assert float.hex(_wire_evaluator(pm, table, "float64")) != float.hex(ref)
    assert result.saturation["total"] == 0  # the published design never clamps a Q format
    for name in ("SENSORS_IMU", "SENSORS_NOZ", "ACT_CMD", "TRUTH_1", "TRUTH_9", "FSW_TLM_4", "FSW_TLM_5"):
        assert result.frame_counts[name] == 500
    assert result.e2e_errors == {}
    assert fsw.mode == STANDBY  # back after SIM_RESULT


def test_a_lean_tuner_hears_only_what_it_consumes_and_gets_the_same_run(buses) -> None:
    """The tuner as ``acldt sil`` runs it (``watch_all=False``: kernel filters of what it consumes,
    batches every 10 ms) gets the same result, to the last bit, as one that hears every frame; it
    counts no TRUTH, SENSORS or ACT_CMD frame, and its filters are restored after the run."""
    case, pm, table = _case(4, "final")
    stop, threads, plant, fsw = _bench(buses, pm, "float64")
    try:
        results = {}
        bus = buses()
        tuner = TunerClient(bus, key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        for watch_all in (True, False):
            tuner.watch_all = watch_all
            tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
            before = bus.filters
            results[watch_all] = tuner.run(mode="lockstep", table_crc=crc)
            assert bus.filters == before
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    full, lean = results[True], results[False]
    assert full.valid and lean.valid and lean.cycles == full.cycles == 500
    assert float.hex(lean.max_alpha_deg) == float.hex(full.max_alpha_deg)
    assert lean.saturation == full.saturation and lean.node_faults == full.node_faults
    assert set(lean.frame_counts) <= run_filters_names("lockstep")
    assert lean.frame_counts["FSW_REPORT_3"] == 1 and "TRUTH_1" not in lean.frame_counts
    assert "FSW_TLM_5" not in lean.frame_counts  # the saturation digest comes in the authenticated report
    assert full.frame_counts["TRUTH_1"] == 500


def run_filters_names(mode: str) -> set[str]:
    from acldt_opt.bench.tuner import run_filters

    return {dbc.frame_name(f["can_id"]) for f in run_filters(mode)}


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_plant_times_out_without_commands_and_reports_the_run_invalid(buses) -> None:
    _, pm, _ = _case(4, "final")
    stop = threading.Event()
    plant = PlantNode(buses(), pm, lockstep_timeout_s=0.2, key=KEY)
    thread = threading.Thread(target=plant.run, args=(stop,), daemon=True)
    thread.start()
    tuner = TunerClient(buses(), key=KEY)
    try:
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        result = tuner.run(mode="lockstep", table_crc=0, progress_timeout=10)
    finally:
        stop.set()
        thread.join(5)
    assert not result.valid and "TIMEOUT" in result.reason
    assert result.cycles == 0
    assert result.frame_counts["SENSORS_IMU"] == 1  # cycle 0 only: it never integrates without ACT_CMD


def test_a_plant_that_refuses_the_reset_is_reported_at_once(buses) -> None:
    """The plant's authenticated answer to a RESET it cannot fly (FAULT, nothing loaded: CASE_NUM 0)
    ends the handshake with that reason, not a timeout."""
    from acldt_opt.bench.tuner import SilError
    from plant_sim.run_control import RunControl

    _, pm, _ = _case(4, "final")
    stop = threading.Event()
    plant = PlantNode(buses(), pm, key=KEY)
    plant.control.reset = lambda info: RunControl.reset(plant.control, dataclasses.replace(info, condition=1))
    thread = threading.Thread(target=plant.run, args=(stop,), daemon=True)
    thread.start()
    tuner = TunerClient(buses(), key=KEY)
    t0 = time.monotonic()
    try:
        with pytest.raises(SilError, match="refused the RESET"):
            tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1, timeout=5.0)
    finally:
        stop.set()
        thread.join(5)
    assert time.monotonic() - t0 < 2.0


def test_plant_refuses_a_condition_it_does_not_fly(buses) -> None:
    _, pm, _ = _case(4, "final")
    plant = PlantNode(buses(), pm, key=KEY)
    tuner_bus = buses()
    # CONDITION lists only NOMINAL: a forged frame (strict off) carries the raw value 1.
    assert dbc.message("SIM_CTRL").get_signal_by_name("CONDITION").choices == {0: "NOMINAL"}
    msg = dbc.can_message("SIM_CTRL", dbc.encode("SIM_CTRL", {"CMD": "RESET", "SIM_MODE": 0, "NOISE": 1, "POINT": 1,
                                                              "CASE_NUM": 4, "CONDITION": 1, "SEED": 1}, strict=False))
    for m in (msg, dbc.can_message("SIM_CTRL_FV", dbc.encode("SIM_CTRL_FV", {"FRESHNESS": 1})),
              dbc.can_message("SIM_CTRL_AUTH", dbc.encode("SIM_CTRL_AUTH",
                                                          {"AUTH_MAC": secoc.ctrl_mac(KEY, 1, bytes(msg.data))}))):
        plant.handle(m)
    assert plant.state == dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "FAULT")
    status = [r for r in _drain(tuner_bus) if r.name == "STATUS_PLANT"]
    assert status[-1].values["PLANT_STATE"] == plant.state


# ------------------------------------------------------------------ flight software: upload


class Upload:
    """A flight-software node driven frame by frame, with a tuner-side bus to read its answers."""

    def __init__(self, buses, clock=None, backend: str = "fixed", **cfg) -> None:
        self.clock = clock or FakeClock()
        self.node = FswNode(buses(), FswConfig(key=KEY, backend=backend, **cfg), clock=self.clock)
        self.bus = buses()  # the node's frames arrive here; frames sent here reach the node
        self.node_in = self.node.bus
        self.tx = dbc.Encoder()
        self.txn = 7

    def send(self, name: str, values: dict, *, strict: bool = True) -> list[dbc.Received]:
        payload = self.tx.encode(name, values) if strict else dbc.encode(name, values, 0, strict=False)
        self.bus.send(dbc.can_message(name, payload))
        _feed(self.node, self.node_in)
        return _drain(self.bus)

    def set(self, index: int, value: float, **kw) -> str:
        out = self.send("PARAM_SET", {"PARAM_TXN": self.txn, "PARAM_INDEX": index, dbc.param_signal(index): value},
                        **kw)
        ack = [r for r in out if r.name == "PARAM_ACK"][-1].values
        assert ack["ACK_OF"] == 0 and ack["PARAM_INDEX"] == index
        return dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"]))

    def commit_frames(self, values, *, count: int | None = None, mac: int | None = None, key: bytes = KEY,
                      freshness: int | None = None, version: int | None = None,
                      rollback: bool = False) -> list[can.Message]:
        """PARAM_COMMIT + PARAM_AUTH as the tuner makes them (next freshness and version)."""
        count = len(values) if count is None else count
        freshness = self.node.params.freshness + 1 if freshness is None else freshness
        version = self.node.params.version + 1 if version is None else version
        if mac is None:
            mac = commit_mac(key, freshness=freshness, version=version, count=count, rollback=rollback,
                             values=values[:count])
        return [self.tx.message("PARAM_COMMIT", {"PARAM_COUNT": count, "ROLLBACK": int(rollback),
                                                 "TABLE_VERSION": version, "FRESHNESS": freshness}),
                self.tx.message("PARAM_AUTH", {"AUTH_MAC": mac})]

    def commit(self, values, **kw) -> tuple[str, int]:
        out = self.send_frames(self.commit_frames(values, **kw))
        ack = [r for r in out if r.name == "PARAM_ACK"][-1].values
        assert ack["ACK_OF"] == 1
        return dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"])), int(ack["TABLE_CRC"])

    def ctrl(self, cmd: str, *, key: bytes = KEY, freshness: int | None = None,
             sim_mode: int = 0) -> list[dbc.Received]:
        """An authenticated SIM_CTRL (SIM_CTRL, SIM_CTRL_FV, SIM_CTRL_AUTH) as the tuner sends it."""
        msg = self.tx.message("SIM_CTRL", {"CMD": cmd, "SIM_MODE": sim_mode, "NOISE": 1, "POINT": 1, "CASE_NUM": 4,
                                           "CONDITION": 0, "SEED": 1})
        fv = self.node.params.freshness + 1 if freshness is None else freshness
        return self.send_frames([msg, self.tx.message("SIM_CTRL_FV", {"FRESHNESS": fv}),
                                 self.tx.message("SIM_CTRL_AUTH",
                                                 {"AUTH_MAC": secoc.ctrl_mac(key, fv, bytes(msg.data))})])

    def send_frames(self, msgs: list[can.Message]) -> list[dbc.Received]:
        for m in msgs:
            self.bus.send(m)
        _feed(self.node, self.node_in)
        return _drain(self.bus)

    def upload(self, table) -> int:
        values = [float(np.float32(getattr(table, p.name))) for p in PARAMS]
        for p, v in zip(PARAMS, values, strict=True):
            assert self.set(p.index, v) == "OK"
        crc = dbc.param_table_crc(values)
        assert self.commit(values) == ("OK", crc)
        return crc


def test_a_good_upload_is_acknowledged_and_echoed_in_status(buses) -> None:
    _, _, table = _case()
    up = Upload(buses)
    crc = up.upload(table)
    assert up.node.active_crc == crc and up.node.active_txn == up.txn
    assert up.node.active.k_f == float(np.float32(table.k_f))


@pytest.mark.parametrize("index,value,reason", [
    (0, 1e6, "OUT_OF_RANGE"),
    (0, float("nan"), "NOT_FINITE"),
    (4, float("inf"), "NOT_FINITE"),
    (13, 2.0, "OUT_OF_RANGE"),      # filter order must be 1 or 4
    (20, 1.0, "BAD_INDEX"),
], ids=["out-of-range", "nan", "inf", "filter-order", "bad-index"])
def test_bad_parameter_values_are_nacked_with_their_reason(buses, index: int, value: float, reason: str) -> None:
    up = Upload(buses)
    # ±inf and a value past the DBC's range (the parameter's own) need the non-strict encoder: a strict
    # tuner cannot even send them, the flight software refuses them all the same
    strict = index >= len(PARAMS) or math.isnan(value) or PARAMS[index].lo <= value <= PARAMS[index].hi
    assert up.set(index, value, strict=strict) == reason


def test_bad_commits_are_nacked_and_never_touch_the_active_table(buses) -> None:
    _, _, table = _case()
    up = Upload(buses)
    good = up.upload(table)
    active = up.node.active
    values = [float(np.float32(getattr(table.replace(k_f=2.5), p.name))) for p in PARAMS]
    up.txn = 8
    for p, v in zip(PARAMS[:-1], values[:-1], strict=True):  # all but the last: incomplete
        assert up.set(p.index, v) == "OK"
    crc = dbc.param_table_crc(values)
    assert up.commit(values)[0] == "INCOMPLETE_TABLE"
    assert up.set(PARAMS[-1].index, values[-1]) == "OK"
    assert up.commit(values, key=b"wrong key")[0] == "NOT_AUTHENTICATED"
    assert up.commit(values, key=BENCH_KEY)[0] == "NOT_AUTHENTICATED"
    assert up.commit(values, mac=0)[0] == "NOT_AUTHENTICATED"
    assert up.commit(values, freshness=1)[0] == "STALE_FRESHNESS"
    assert up.commit(values, version=1)[0] == "ROLLBACK"
    assert up.commit(values, count=len(values) - 1)[0] == "INCOMPLETE_TABLE"
    assert up.node.active is active and up.node.active_crc == good
    assert up.commit(values)[0] == "OK"  # the same staged table, committed properly
    assert up.node.active_crc == crc != good


def test_set_and_commit_while_running_are_nacked(buses) -> None:
    _, _, table = _case()
    up = Upload(buses)
    crc = up.upload(table)
    up.ctrl("START")
    assert up.node.mode == RUN
    assert up.set(0, 2.0) == "NOT_IN_STANDBY"
    values = [float(np.float32(getattr(table, p.name))) for p in PARAMS]
    assert up.commit(values)[0] == "NOT_IN_STANDBY"
    assert up.node.active_crc == crc


# ------------------------------------------------------------------ flight software: bad frames, watchdog


def _running_fsw(buses, backend: str = "fixed"):
    _, _, table = _case()
    up = Upload(buses, backend=backend)
    up.upload(table)
    up.ctrl("START")
    return up


def _sensors(up: Upload, k: int, *, theta_m: float | None = None, dv_n: float = 0.0,
             delta_m: float = 0.0) -> list[can.Message]:
    """SENSORS_IMU, SENSORS_NOZ and their SENSORS_AUTH of cycle k, as the plant sends them in this run."""
    msgs = [up.tx.message("SENSORS_IMU", {"CYCLE": k, "THETA_M": 0.001 * k if theta_m is None else theta_m,
                                          "DV_N": dv_n}),
            up.tx.message("SENSORS_NOZ", {"CYCLE": k, "DELTA_M": delta_m})]
    return [*msgs, _sensor_auth(up, k, msgs)]


def _sensor_auth(up: Upload, k: int, msgs: list[can.Message], key: bytes = KEY) -> can.Message:
    """The plant's SENSORS_AUTH over ``msgs`` (SENSORS_IMU, SENSORS_NOZ of cycle k) for the running run."""
    mac = CycleSigner(key, "SENSORS_AUTH").mac(up.node.link.sensors.run_freshness, k, [bytes(m.data) for m in msgs])
    return up.tx.message("SENSORS_AUTH", {"CYCLE": k, "AUTH_MAC": mac})


def _send_raw(up: Upload, msgs: list[can.Message]) -> list[dbc.Received]:
    for m in msgs:
        up.bus.send(m)
    _feed(up.node, up.node_in)
    return _drain(up.bus)


def test_a_cycle_runs_on_a_complete_sensor_set_and_ends_with_act_cmd(buses) -> None:
    up = _running_fsw(buses)
    imu, noz, auth = _sensors(up, 0)
    assert not [r for r in _send_raw(up, [imu]) if r.name == "ACT_CMD"], "half a set never runs a cycle"
    assert not [r for r in _send_raw(up, [noz]) if r.name == "ACT_CMD"], "nor a set without its authenticator"
    out = _send_raw(up, [auth])
    names = [r.name for r in out]
    assert names[-2:] == ["ACT_CMD", "ACT_AUTH"] and out[-2].values["CYCLE_ECHO"] == out[-1].values["CYCLE_ECHO"] == 0
    assert names[:7] == ["FSW_TLM_1", "FSW_TLM_2", "FSW_TLM_3", "FSW_TLM_4", "FSW_TLM_5", "FSW_TLM_6", "FSW_TLM_AUTH"]


@pytest.mark.parametrize("backend", ["fixed", "float64"])
def test_fsw_tlm_5_carries_the_fixed_laws_saturation_counters_and_float64_sends_zeros(buses, backend: str) -> None:
    up = _running_fsw(buses, backend)
    k, tlm = 0, []
    for k in range(3):  # far outside the Q formats of the load-relief input and the rate estimate
        msgs = _sensors(up, k, theta_m=0.9, dv_n=15.0, delta_m=0.12)
        tlm += [r.values for r in _send_raw(up, msgs) if r.name == "FSW_TLM_5"]
    assert len(tlm) == 3 and all(t["CYCLE_TAG"] == i for i, t in enumerate(tlm))
    if backend == "float64":
        assert all(t["SAT_TOTAL"] == t["SAT_FIRST"] == t["SAT_MASK"] == t["SAT_CYCLE"] == 0 for t in tlm)
        return
    counts = [int(c) for c in up.node.law_state.saturations[0]]  # the law's own counters
    assert tlm[-1]["SAT_TOTAL"] == sum(counts) > 0
    assert tlm[-1]["SAT_MASK"] == sum(1 << i for i, c in enumerate(counts) if c)
    first = dbc.enum_label("FSW_TLM_5", "SAT_FIRST", int(tlm[0]["SAT_FIRST"]))
    assert first == SATURATION_SIGNALS[next(i for i, c in enumerate(counts) if c)].upper()
    assert (tlm[0]["SAT_CYCLE"] == tlm[0]["SAT_TOTAL"]
            and tlm[1]["SAT_CYCLE"] == tlm[1]["SAT_TOTAL"] - tlm[0]["SAT_TOTAL"])


@pytest.mark.realtime
def test_the_debug_delay_makes_its_cycle_an_overrun_in_real_time(buses) -> None:
    _, _, table = _case()
    up = Upload(buses, clock=time.monotonic, debug_delay_cycle=1, debug_delay_ms=15.0)
    up.upload(table)
    up.ctrl("START", sim_mode=1)
    tlm1, tlm4, tlm6 = {}, {}, {}
    for k in range(3):
        for r in _send_raw(up, _sensors(up, k)):
            if r.name == "FSW_TLM_1":
                tlm1[k] = r.values
            elif r.name == "FSW_TLM_4":
                tlm4[k] = r.values
            elif r.name == "FSW_TLM_6":
                tlm6[k] = r.values
    assert tlm1[1]["EXEC_TIME"] >= 15_000 > tlm1[0]["EXEC_TIME"]
    assert tlm4[1]["OVERRUNS"] >= 1 and tlm6[1]["MAX_EXEC_TIME"] >= 15_000
    assert tlm6[1]["LATENCY"] >= tlm1[1]["EXEC_TIME"]


def test_timing_fields_are_wide_enough_for_a_stalled_guest(buses) -> None:
    """A worst case of seconds is published as measured, not clamped at ±32.767 / 65.535 ms (the
    16-bit fields before): EXEC_TIME, LATENCY, MAX_EXEC_TIME to 16.7 s, JITTER to ±8.4 s."""
    for frame, sig, value in (("FSW_TLM_1", "EXEC_TIME", 2_500_000), ("FSW_TLM_6", "LATENCY", 3_000_000),
                              ("FSW_TLM_6", "MAX_EXEC_TIME", 16_000_000), ("FSW_TLM_4", "JITTER", -4_000_000),
                              ("FSW_TLM_4", "JITTER", 8_000_000), ("FSW_TLM_4", "OVERRUNS", 100_000)):
        values = {s.name: 0 for s in dbc.message(frame).signals if not s.name.startswith("E2E_")}
        values[sig] = value
        assert dbc.decode(frame, dbc.encode(frame, values, saturate=True))[sig] == value


def test_bad_frames_are_counted_and_ignored(buses) -> None:
    up = _running_fsw(buses)
    imu, noz, auth = _sensors(up, 0)
    corrupt = can.Message(arbitration_id=imu.arbitration_id, data=bytes([imu.data[0] ^ 0xFF]) + bytes(imu.data[1:]),
                          is_extended_id=False)
    short = can.Message(arbitration_id=imu.arbitration_id, data=bytes(imu.data[:4]), is_extended_id=False)
    unknown = can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False)
    out = _send_raw(up, [imu, imu, corrupt, short, unknown])  # imu twice: the same content, kept once
    assert not [r for r in out if r.name == "ACT_CMD"]
    f = up.node.faults
    # the E2E counter of an authenticated frame is checked only after its MAC (docs/security.md): no CTR_ERR here
    assert (f.crc, f.wrong_dlc, f.unknown_id, f.counter) == (1, 1, 1, 0)
    assert up.node.link.sensors.counters.conflicts == 0  # a verbatim repeat is no conflict
    out = _send_raw(up, [noz, auth])
    assert [r for r in out if r.name == "ACT_CMD"][0].values["CYCLE_ECHO"] == 0  # the good set still runs
    assert up.node.mode == RUN


def test_a_stale_set_is_counted_and_ignored(buses) -> None:
    up = _running_fsw(buses)
    _send_raw(up, _sensors(up, 0))
    _send_raw(up, _sensors(up, 1))
    out = _send_raw(up, _sensors(up, 1))  # fresh counters, old cycle
    assert not [r for r in out if r.name == "ACT_CMD"]
    assert up.node.faults.out_of_cycle == 3  # each frame of the old cycle (and its authenticator), refused by the gate
    assert up.node.faults.as_signals()["STALE"] == 3  # on the wire: STALE


def test_missing_sensors_hold_the_last_command_for_n_cycles_then_fault(buses) -> None:
    up = _running_fsw(buses)
    clock = up.clock
    out = _send_raw(up, _sensors(up, 0))
    held = [r for r in out if r.name == "ACT_CMD"][0].values["DELTA_C"]
    wd = up.node.cfg.lockstep_watchdog_s
    n = up.node.cfg.hold_cycles
    for _ in range(n):
        clock.t += wd * 1.01
        up.node.poll()
        cmds = [r for r in _drain(up.bus) if r.name == "ACT_CMD"]
        assert len(cmds) == 1 and cmds[0].values["DELTA_C"] == held and cmds[0].values["CYCLE_ECHO"] == 0
        assert up.node.mode == RUN
    clock.t += wd * 1.01
    up.node.poll()
    out = _drain(up.bus)
    assert up.node.mode == FAULT
    assert not [r for r in out if r.name == "ACT_CMD"]
    status = [r for r in out if r.name == "STATUS_FSW"][-1].values
    assert status["FSW_MODE"] == FAULT
    assert [r for r in out if r.name == "FAULTS_FSW"][-1].values["STALE"] == n + 1
    # FAULT is left only by a RESET
    _send_raw(up, _sensors(up, 1))
    assert up.node.mode == FAULT
    up.ctrl("RESET")
    assert up.node.mode == STANDBY


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_a_replayed_sensor_frame_is_dropped_and_the_genuine_next_one_still_runs(buses) -> None:
    """SEC-3: SENSORS_IMU of cycle 85 replayed at cycle 100 (its 4-bit E2E counter equals the next
    genuine frame's): counted (STALE), dropped without touching the receiver's counter history, and
    the genuine frames of cycle 101 run; the run never faults."""
    up = _running_fsw(buses)
    recorded = None
    for k in range(101):
        msgs = _sensors(up, k)
        if k == 85:
            recorded = msgs[0]
        out = _send_raw(up, msgs)
        assert [r.values["CYCLE_ECHO"] for r in out if r.name == "ACT_CMD"] == [k]
    assert recorded is not None
    imu_101, noz_101, auth_101 = _sensors(up, 101)
    assert dbc.e2e.counter_of(bytes(recorded.data)) == dbc.e2e.counter_of(bytes(imu_101.data))
    before = dataclasses.replace(up.node.faults)
    out = _send_raw(up, [recorded])
    assert not [r for r in out if r.name == "ACT_CMD"]
    after = up.node.faults
    assert after.out_of_cycle == before.out_of_cycle + 1 and after.counter == before.counter
    out = _send_raw(up, [imu_101, noz_101, auth_101])
    assert [r.values["CYCLE_ECHO"] for r in out if r.name == "ACT_CMD"] == [101]
    assert up.node.mode == RUN and up.node.faults.counter == before.counter


def test_sensor_frames_outside_a_run_or_of_another_cycle_never_touch_the_receiver(buses) -> None:
    up = _running_fsw(buses)
    _send_raw(up, _sensors(up, 0))
    for k in (0, 2, 5, 900):  # already run, one cycle too far, further, far ahead (another run)
        _send_raw(up, _sensors(up, k))
    assert up.node.faults.out_of_cycle == 12 and up.node.faults.counter == 0
    out = _send_raw(up, _sensors(up, 1))  # E2E counters jumped (LOST) but the set runs …
    assert [r.values["CYCLE_ECHO"] for r in out if r.name == "ACT_CMD"] == [1]
    assert up.node.link.sensors.counters.ctr_jumps == 2  # … and the jump is in the run's report (a fault)


class Replayer(threading.Thread):
    """An attacker on the bus: records every SENSORS_*/ACT_CMD frame of the run and, after each new
    one, replays one recorded 16 frames earlier (same 4-bit E2E counter as the next genuine frame of
    its id) — verbatim, valid CRC, the wrong cycle."""

    def __init__(self, bus: can.BusABC, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.bus, self.stop, self.sent = bus, stop, 0
        self.ids = {dbc.frame_id(n) for n in ("SENSORS_IMU", "SENSORS_NOZ", "ACT_CMD")}

    def run(self) -> None:
        seen: dict[int, list[can.Message]] = {}
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None or msg.arbitration_id not in self.ids:
                continue
            history = seen.setdefault(msg.arbitration_id, [])
            history.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                       is_extended_id=False))
            if len(history) > 15:
                self.bus.send(history[-16])
                self.sent += 1


def test_replays_during_a_lockstep_run_change_nothing_to_the_last_bit(buses) -> None:
    """SEC-3 over a whole run: every sensor and command frame replayed 15 cycles late; the run
    completes, Max α is bit-exact, and each replay is counted (STALE) by the node it reached."""
    case, pm, table = _case(4, "final")
    stop, threads, plant, fsw = _bench(buses, pm)
    attacker = Replayer(buses(), stop)
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
        attacker.start()
        result = tuner.run(mode="lockstep", table_crc=crc)
    finally:
        stop.set()
        for t in (*threads, attacker):
            t.join(5)
    ref = _wire_evaluator(pm, table, "fixed")  # _bench flies the fixed law
    assert result.valid and result.cycles == 500, result.reason
    assert float.hex(result.max_alpha_deg) == float.hex(ref)
    assert attacker.sent > 1000
    assert fsw.faults.out_of_cycle > 500 and plant.rx.faults.out_of_cycle > 200
    assert fsw.faults.counter == 0 and plant.rx.faults.counter == 0  # no genuine frame was refused


def test_commands_act_only_when_authentic_and_fresh(buses) -> None:
    """SEC-10: SIM_CTRL without its authenticator, with the public key's MAC, or replayed (its
    freshness used up) changes no mode; the genuine command does."""
    up = _running_fsw(buses)
    assert up.node.mode == RUN
    plain = up.tx.message("SIM_CTRL", {"CMD": "STOP", "SIM_MODE": 0, "NOISE": 1, "POINT": 1, "CASE_NUM": 4,
                                       "CONDITION": 0, "SEED": 1})
    up.send_frames([plain])  # E2E-valid, no authenticator
    up.ctrl("STOP", key=BENCH_KEY)  # signed with the public key
    assert up.node.mode == RUN
    recorded = up.node.params.freshness + 1
    up.ctrl("STOP", freshness=recorded)
    assert up.node.mode == STANDBY
    up.ctrl("START")
    assert up.node.mode == RUN
    up.ctrl("STOP", freshness=recorded)  # the recorded STOP replayed (re-stamped E2E, same MAC)
    # the public key's AUTH; the lone and the public key's SIM_CTRL and FV, not chosen by the genuine STOP; the replay
    assert up.node.mode == RUN and up.node.commands.refused == 5


def test_a_result_ends_the_run_only_when_authenticated_for_this_start(buses) -> None:
    """SEC-10: a random or replayed SIM_RESULT (valid CRC) never puts the running FSW in STANDBY."""
    up = _running_fsw(buses)
    start_fv = up.node.params.freshness
    alpha = up.tx.message("SIM_MAX_ALPHA", {"MAX_ALPHA": 0.01})
    result = up.tx.message("SIM_RESULT", {"VALID": 1, "PLANT_STATE": "STOPPED", "CYCLES": 500,
                                          "MAX_ALPHA_CRC": dbc.payload_crc32(bytes(alpha.data))})
    report = up.tx.message("PLANT_REPORT", {"LATE_CMDS": 0, "OVERRUNS": 0, "AUTH_FAIL": 0, "CONFLICTS": 0,
                                            "CTR_JUMPS": 0})
    flown = up.tx.message("PLANT_REPORT_2", {"VEHICLE_CRC": 0x1234ABCD})
    up.send_frames([alpha, result, report, flown])  # the issue: SIM_RESULT alone put the FSW in STANDBY mid-run
    old_run = secoc.result_mac(KEY, start_fv - 1, bytes(alpha.data), bytes(result.data), bytes(report.data),
                               bytes(flown.data))
    up.send_frames([up.tx.message("SIM_RESULT_AUTH", {"AUTH_MAC": old_run})])  # another run's result
    assert up.node.mode == RUN and up.node.results.refused == 1
    good = secoc.result_mac(KEY, start_fv, bytes(alpha.data), bytes(result.data), bytes(report.data),
                            bytes(flown.data))
    out = up.send_frames([alpha, result, report, flown, up.tx.message("SIM_RESULT_AUTH", {"AUTH_MAC": good})])
    assert up.node.mode == STANDBY
    # … and the flight software reports the run it flew, authenticated for this START
    names = [r.name for r in out]
    assert names[:4] == ["FSW_REPORT", "FSW_REPORT_2", "FSW_REPORT_3", "FSW_REPORT_AUTH"]
    rep = [r for r in out if r.name in ("FSW_REPORT", "FSW_REPORT_2", "FSW_REPORT_3")]
    assert secoc.report_mac(KEY, "FSW_REPORT_AUTH", start_fv, [r.payload for r in rep]) == out[3].values["AUTH_MAC"]
    assert rep[0].values["TABLE_CRC"] == up.node.active_crc and rep[0].values["TABLE_VERSION"] == up.node.params.version


def test_the_plant_obeys_only_authenticated_fresh_commands(buses) -> None:
    _, pm, _ = _case(4, "final")
    plant = PlantNode(buses(), pm, key=KEY)
    tx = dbc.Encoder()
    reset = {"CMD": "RESET", "SIM_MODE": 0, "NOISE": 1, "POINT": 1, "CASE_NUM": 4, "CONDITION": 0, "SEED": 1}

    def command(fv: int, key: bytes = KEY) -> list[can.Message]:
        msg = tx.message("SIM_CTRL", reset)  # a fresh E2E counter each time: only the MAC decides
        return [msg, tx.message("SIM_CTRL_FV", {"FRESHNESS": fv}),
                tx.message("SIM_CTRL_AUTH", {"AUTH_MAC": secoc.ctrl_mac(key, fv, bytes(msg.data))})]

    idle, ready = (dbc.enum_value("STATUS_PLANT", "PLANT_STATE", s) for s in ("IDLE", "READY"))
    for m in [tx.message("SIM_CTRL", reset), *command(5, BENCH_KEY)]:  # no authenticator; the public key
        plant.handle(m)
    assert plant.state == idle and plant.commands.refused == 1  # the AUTH; the frames held are counted when not chosen
    for m in command(5):
        plant.handle(m)
    assert plant.state == ready
    plant.state = idle
    for m in command(5):  # the same command replayed (re-stamped E2E, same freshness and MAC)
        plant.handle(m)
    assert plant.state == idle and plant.commands.refused == 5  # + the 3 frames not chosen, the replay


# ------------------------------------------------------------------ real-time scheduling (docs/timing.md TIME-10)

class PolicyClock:
    """The monotonic clock, noting the reading thread's scheduling policy at every read."""

    def __init__(self) -> None:
        self.seen: list[tuple[int, int]] = []

    def __call__(self) -> float:
        self.seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        return time.monotonic()


@pytest.mark.realtime
@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="SCHED_FIFO needs root here")
def test_both_nodes_run_a_real_time_run_under_sched_fifo_the_plant_above_and_lockstep_under_the_normal_policy(
        buses) -> None:
    from bus_defs.node_runtime import FSW_RT_PRIORITY, PLANT_RT_PRIORITY

    case, pm, table = _case(4, "final")
    stop = threading.Event()
    clocks = {"plant": PolicyClock(), "fsw": PolicyClock()}
    plant = PlantNode(buses(), pm, key=KEY, clock=clocks["plant"], rt_priority=PLANT_RT_PRIORITY)
    fsw = FswNode(buses(), FswConfig(key=KEY, period_s=pm.vehicle.timing.sample_period_s,
                                     rt_priority=FSW_RT_PRIORITY), clock=clocks["fsw"])
    threads = [threading.Thread(target=n.run, args=(stop,), daemon=True) for n in (plant, fsw)]
    for t in threads:
        t.start()
    normal = {"plant": plant.scheduling._normal, "fsw": fsw.scheduling._normal}
    seen = {}
    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        for mode in ("lockstep", "realtime"):
            for c in clocks.values():
                c.seen.clear()
            tuner.reset(case=4, point="final", mode=mode, noise=True, seed=1)
            result = tuner.run(mode=mode, table_crc=crc)
            time.sleep(0.3)  # a heartbeat or two after the run
            seen[mode] = {n: list(c.seen) for n, c in clocks.items()}
            assert result.cycles > 0, result.reason
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    fifo = {"plant": (os.SCHED_FIFO, PLANT_RT_PRIORITY), "fsw": (os.SCHED_FIFO, FSW_RT_PRIORITY)}
    for n in ("plant", "fsw"):
        assert fifo[n] not in seen["lockstep"][n] and set(seen["lockstep"][n]) == {normal[n]}
        assert seen["realtime"][n].count(fifo[n]) >= 400, (n, set(seen["realtime"][n]))  # every cycle
        assert seen["realtime"][n][-1] == normal[n]  # back to the normal policy after the run
        assert set(seen["realtime"][n]) == {fifo[n], normal[n]}


def test_a_node_that_exits_before_its_first_heartbeat_ends_the_wait_at_once_and_a_long_start_says_so(
        buses, monkeypatch: pytest.MonkeyPatch) -> None:
    """A node's start is its imports (over a minute in a guest on a loaded host: the wait is long), but a
    node that is gone ends it at once, naming it; a start that takes long says so as it goes."""
    import subprocess
    import sys

    from acldt_opt.bench import tuner as tuner_mod
    from acldt_opt.bench.launcher import node_exited
    from acldt_opt.bench.tuner import SilError

    tuner = TunerClient(buses(), key=KEY)
    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    dead.wait()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        t0 = time.monotonic()
        with pytest.raises(SilError, match=r"^the flight software exited with status 3 before its first heartbeat"):
            tuner.wait_nodes(120, exited=node_exited({"plant": alive, "fsw": dead}))
        assert time.monotonic() - t0 < 5
        monkeypatch.setattr(tuner_mod, "START_SAY_EVERY_S", 0.5)
        said: list[str] = []
        with pytest.raises(SilError, match=r"no heartbeat from the flight software and the plant within 2 s"):
            tuner.wait_nodes(2, exited=node_exited({"plant": alive}), say=said.append)
        assert said and said[0].startswith("still waiting for the flight software and the plant to start (")
    finally:
        alive.kill()
        alive.wait()
