"""Input ports (docs/bus.md BUS-23, docs/fsw_process.md FSWP-17, docs/plant_process.md PLANT-12): each
node's and the tuner's frames in, one port per frame bound to its handler, built from the DBC and
checked against it; a frame a node has no port for is counted and changes nothing."""

from __future__ import annotations

import dataclasses

import can
import pytest
from test_sil_nodes import KEY, _case

from acldt_opt.bench.tuner import TunerClient
from bus_defs import dbc, secoc
from bus_defs.cycle_auth import CycleSigner
from bus_defs.ports import InputPorts, PortError, dbc_receives
from flight_sw.node import STANDBY, FswConfig, FswNode
from plant_sim.node import PlantNode


def _noop(got: dbc.Received) -> None:
    pass


def _nodes(buses):
    _, pm, _ = _case()
    return {"FSW": FswNode(buses(), FswConfig(key=KEY)), "PLANT": PlantNode(buses(), pm, key=KEY),
            "TUNER": TunerClient(buses(), key=KEY)}


def test_every_port_table_is_the_dbcs_receivers_each_handled_or_ignored_with_a_reason(buses) -> None:
    for node, obj in _nodes(buses).items():
        ports = obj.ports
        receives = dbc_receives(node)
        assert ports.node == node
        assert ports.handled <= receives and set(ports.ignored) <= receives, node
        assert ports.handled | set(ports.ignored) == receives, node  # nothing the DBC gives it is unbound
        assert not ports.handled & set(ports.ignored)
        assert all(why.strip() for why in ports.ignored.values())
        assert set(ports.table) == {dbc.frame_id(n) for n in receives}  # keyed by identifier
        assert all(isinstance(fid, int) for fid in ports.table)
    # the nodes handle every frame the DBC gives them; the tuner books some and awaits the rest
    assert _nodes(buses)["FSW"].ports.handled == dbc_receives("FSW")
    assert _nodes(buses)["PLANT"].ports.handled == dbc_receives("PLANT")


@pytest.mark.parametrize(("handlers", "ignored", "fragment"), [
    ({"NO_SUCH_FRAME": _noop}, {}, "not in the DBC"),
    ({"TRUTH_1": _noop}, {}, "does not have PLANT receive"),  # the plant sends it
    ({"ACT_CMD": _noop}, {}, "no handler, not ignored"),  # SIM_CTRL… and MEAS_… unbound
    ({n: _noop for n in dbc_receives("PLANT")}, {"ACT_CMD": "x"}, "both handled and ignored"),
    ({n: _noop for n in dbc_receives("PLANT") - {"ACT_CMD"}}, {"ACT_CMD": " "}, "without a reason"),
])
def test_a_table_that_does_not_match_the_dbc_is_refused_at_construction(handlers, ignored, fragment) -> None:
    with pytest.raises(PortError, match=fragment):
        InputPorts("PLANT", handlers, ignored=ignored)


def test_an_unknown_node_and_a_gate_without_a_port_are_refused() -> None:
    with pytest.raises(PortError, match="unknown node"):
        InputPorts("NOBODY", {})
    handlers = {n: _noop for n in dbc_receives("PLANT") - {"ACT_CMD"}}
    with pytest.raises(PortError, match="gate"):
        InputPorts("PLANT", handlers, ignored={"ACT_CMD": "test"}, gates={"ACT_CMD": lambda n, v: True})


def test_dispatch_is_by_identifier_and_a_frame_with_no_port_is_counted() -> None:
    seen = []
    ports = InputPorts("PLANT", {n: seen.append for n in dbc_receives("PLANT")})
    got = ports.receive(dbc.Encoder().message("SIM_CTRL_FV", {"FRESHNESS": 3}))
    assert got.accepted and [g.name for g in seen] == ["SIM_CTRL_FV"] and ports.unhandled == 0
    other = dbc.Received(dbc.FrameCheck.OK, dbc.frame_id("TRUTH_1"), "TRUTH_1", {"CYCLE": 0})
    assert ports.dispatch(other) is False and ports.unhandled == 1 and len(seen) == 1


def _foreign_frames() -> list[can.Message]:
    """A valid DBC frame for other nodes only (STATUS_TUNER: the recorder's), and an id not in the DBC."""
    tx = dbc.Encoder()
    unknown = can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)
    assert 0x7FF not in {dbc.frame_id(n) for n in dbc.frame_names()}
    return [tx.message("STATUS_TUNER", {"TUNER_STATE": 1, "PARAM_TXN": 1, "EVALUATIONS": 1}), unknown]


def test_the_fsw_counts_a_frame_it_has_no_port_for_and_nothing_changes(buses) -> None:
    node = FswNode(buses(), FswConfig(key=KEY))
    listener = buses()
    before = (node.mode, node.active_crc, node.params.freshness, dataclasses.asdict(node.faults))
    status, unknown = _foreign_frames()
    node.handle(status)
    assert node.ports.unhandled == 1 and node.faults.unknown_id == 0  # another node's frame: no fault on the wire
    node.handle(unknown)
    assert node.ports.unhandled == 1 and node.faults.unknown_id == 1  # not in the DBC: FAULTS_FSW UNKNOWN_ID
    after = dataclasses.asdict(node.faults)
    after["unknown_id"] -= 1
    assert (node.mode, node.active_crc, node.params.freshness, after) == before
    assert node.mode == STANDBY and listener.recv(timeout=0.05) is None  # no answer sent


def test_the_plant_counts_a_frame_it_has_no_port_for_and_nothing_changes(buses) -> None:
    _, pm, _ = _case()
    plant = PlantNode(buses(), pm, key=KEY)
    listener = buses()
    before = (plant.state, plant.control.cycle, plant.control.latest_cmd, dataclasses.asdict(plant.rx.faults))
    status, unknown = _foreign_frames()
    sensors = dbc.Encoder().message("SENSORS_IMU", {"CYCLE": 0, "THETA_M": 0.0, "DV_N": 0.0})  # the plant's own
    for msg in (status, sensors, unknown):
        plant.handle(msg)
    assert plant.ports.unhandled == 2 and plant.rx.faults.unknown_id == 1
    after = dataclasses.asdict(plant.rx.faults)
    after["unknown_id"] -= 1
    assert (plant.state, plant.control.cycle, plant.control.latest_cmd, after) == before
    assert listener.recv(timeout=0.05) is None


def test_the_tuner_books_by_port_and_counts_other_nodes_frames(buses) -> None:
    tuner = TunerClient(buses(), key=KEY)
    tx = dbc.Encoder()
    faults = {k: 0 for k in dbc.FaultCounters().as_signals()}

    def sec_status(fv: int, version: int, key: bytes = KEY, lost: int = 0) -> None:
        """The flight software's heartbeat: STATUS_FSW, FAULTS_FSW, SEC_STATUS, SEC_STATUS_AUTH over the three."""
        beat = [tx.message("STATUS_FSW", {"FSW_MODE": 0, "PARAM_CRC": 0, "OVERRUNS": 0, "PARAM_TXN": 0}),
                tx.message("FAULTS_FSW", {**faults, "LOST": lost}),
                tx.message("SEC_STATUS", {"FRESHNESS": fv, "TABLE_VERSION": version})]
        for m in beat:
            tuner._take(m)
        mac = secoc.report_mac(key, "SEC_STATUS_AUTH", fv, [bytes(m.data) for m in beat])
        tuner._take(tx.message("SEC_STATUS_AUTH", {"AUTH_MAC": mac}))

    sec_status(41, 3, lost=2)
    sec_status(40, 2)  # older: never undoes
    assert (tuner.fsw_freshness, tuner.fsw_version) == (41, 3) and tuner.status["FAULTS_FSW"]["LOST"] == 2
    tuner._take(tx.message("SEC_STATUS", {"FRESHNESS": 0xFFFFFFFE, "TABLE_VERSION": 9}))  # forged, no authenticator
    tuner._take(tx.message("FAULTS_FSW", {**faults, "LOST": 200}))
    sec_status(0xFFFFFFF0, 9, key=b"not the bench key", lost=100)  # forged, a made-up authenticator
    assert (tuner.fsw_freshness, tuner.fsw_version) == (41, 3) and tuner.status["FAULTS_FSW"]["LOST"] == 2
    sec_status(41, 3, lost=1)  # a replay of an earlier heartbeat of the same counter: not booked either
    assert tuner.status["FAULTS_FSW"]["LOST"] == 2
    # telemetry is booked only for a cycle its FSW_TLM_AUTH vouches for
    tuner.tlm_auth.start(5)
    tlm = [tx.message("FSW_TLM_1", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE": 0, "EXEC_TIME": 300}),
           tx.message("FSW_TLM_2", {"CYCLE_TAG": 0, "ATT_ERR": 0.0, "THETA_LR": 0.0}),
           tx.message("FSW_TLM_3", {"CYCLE_TAG": 0, "OMEGA_FB": 0.0, "BEND_OUT": 0.0}),
           tx.message("FSW_TLM_4", {"CYCLE_TAG": 0, "JITTER": 12.0, "OVERRUNS": 2}),
           tx.message("FSW_TLM_5", {"CYCLE_TAG": 0, "SAT_TOTAL": 0, "SAT_FIRST": 0, "SAT_MASK": 0, "SAT_CYCLE": 0}),
           tx.message("FSW_TLM_6", {"CYCLE_TAG": 0, "LATENCY": 400, "MAX_EXEC_TIME": 300})]
    for m in tlm:
        tuner._take(m)
    assert tuner._tlm["jitter"] == []
    mac = CycleSigner(KEY, "FSW_TLM_AUTH").mac(5, 0, [bytes(m.data) for m in tlm])
    tuner._take(tx.message("FSW_TLM_AUTH", {"MEAS": 0, "CYCLE": 0, "AUTH_MAC": mac}))
    assert tuner._tlm["jitter"] == [12.0] and tuner._overruns == 2 and tuner._tlm["latency"] == [400.0]
    assert tuner.ports.unhandled == 0
    tuner._take(tx.message("SENSORS_NOZ", {"CYCLE": 0, "DELTA_M": 0.0}))  # the watch-all tuner hears it, books nothing
    assert tuner.ports.unhandled == 1 and tuner.counts["SENSORS_NOZ"] == 1
