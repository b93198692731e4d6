"""A vehicle handed to the running plant at a RESET, and results bound to the vehicle that flew
(docs/plant_process.md PLANT-14): the slot itself, then the plant and the flight software on python-can's
``virtual`` bus with the tuner checking the authenticated PLANT_REPORT_2.VEHICLE_CRC."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.analysis.kernel_transient import simulate_compiled
from acldt_opt.analysis.transient import TransientConfig
from acldt_opt.bench.sil import node_commands, plant_flies
from acldt_opt.bench.tuner import TunerClient
from acldt_opt.robustness.dispersion import dispersed_plant
from bus_defs.config import BusConfig
from flight_sw.node import FswConfig, FswNode
from plant_sim.config import VehicleSlot, parser, settings_from_args
from plant_sim.node import PlantNode
from plant_sim.schema import DataError
from plant_sim.vehicle import default_vehicle, flown_crc, plant_model, vehicle_toml, with_rk4_step

KEY = bytes(range(60, 92))


def _hand_over(slot: Path, vehicle_file: Path | None, condition: str) -> None:
    slot.write_text(json.dumps({"vehicle": None if vehicle_file is None else str(vehicle_file),
                                "condition": condition}))


def _dispersed(tmp_path: Path, pm, name: str = "dispersed.toml", **factors: float):
    flown = dispersed_plant(pm, factors or {"mass": 1.04, "mode_freq_2": 0.95})
    path = tmp_path / name
    path.write_text(vehicle_toml(flown.vehicle))
    return flown, path


def test_the_slot_names_a_vehicle_only_when_it_changed_and_says_what_is_wrong(tmp_path: Path) -> None:
    pm = case_plant(get_case(3), default_vehicle())
    slot = VehicleSlot(tmp_path / "slot.json")
    assert slot.take() is None  # no slot yet: the process's own vehicle
    _hand_over(slot.path, None, pm.condition.name)
    taken = slot.take()
    assert taken is not None and flown_crc(taken) == flown_crc(pm)
    assert slot.take() is None  # the same again: nothing to load
    flown, path = _dispersed(tmp_path, pm)
    _hand_over(slot.path, path, flown.condition.name)
    taken = slot.take()
    assert taken is not None and flown_crc(taken) == flown_crc(flown) != flown_crc(pm)
    path.write_text(vehicle_toml(_dispersed(tmp_path, pm, "other.toml", mass=0.97)[0].vehicle))
    assert flown_crc(slot.take()) != flown_crc(flown)  # the same name, another vehicle: taken again
    slot.path.write_text("{not json")
    with pytest.raises(DataError, match=r"vehicle slot .*slot\.json: not \{"):
        slot.take()
    _hand_over(slot.path, path, "no-such-condition")
    with pytest.raises(DataError, match="no flight condition 'no-such-condition'"):
        slot.take()
    _hand_over(slot.path, tmp_path / "missing.toml", pm.condition.name)
    with pytest.raises(DataError, match="cannot read .*missing.toml"):
        slot.take()
    # the process's --rk4-step applies to a vehicle handed over, as to its own
    step = VehicleSlot(tmp_path / "step.json", rk4_step=0.00125)
    _hand_over(step.path, None, pm.condition.name)
    assert step.take().vehicle.timing.rk4_step_s == 0.00125


def test_the_plant_command_line_takes_a_slot_and_the_tuner_expects_what_the_plant_flies(tmp_path: Path) -> None:
    pm = case_plant(get_case(3), default_vehicle())
    bus = BusConfig(interface="virtual", channel="x")
    argv = dict((n, a) for n, a, _ in node_commands(bus, default_vehicle(), pm, vehicle_slot=tmp_path / "s.json"))
    plant_argv = argv["plant"][argv["plant"].index("plant_sim") + 1:]
    args = parser().parse_args([*plant_argv, "--insecure-bench-key", "--state-file", str(tmp_path / "f.json")])
    started, settings = settings_from_args(args)
    assert settings["vehicle_slot"] == VehicleSlot((tmp_path / "s.json").resolve())
    assert flown_crc(started) == plant_flies(default_vehicle(), pm)
    step = with_rk4_step(default_vehicle(), 0.00125)
    assert plant_flies(default_vehicle(), pm, 0.00125) == flown_crc(plant_model(step, pm.condition.name))
    assert plant_flies(default_vehicle(), pm, 0.00125) != plant_flies(default_vehicle(), pm)


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_a_vehicle_handed_over_at_a_reset_flies_and_the_result_names_it(buses, tmp_path: Path) -> None:
    """PLANT-14: the running plant takes the slot's vehicle at the next RESET (no restart); the run's
    Max α is the in-process wire evaluator's of that vehicle to the last bit; the authenticated result
    names it; a tuner that expects another vehicle refuses the result; a slot that cannot be flown
    makes the RESET a FAULT, and the plant flies on once the slot is good again."""
    case = get_case(3)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    flown, path = _dispersed(tmp_path, pm)
    slot = tmp_path / "slot.json"
    stop = threading.Event()
    plant = PlantNode(buses(), pm, key=KEY, vehicle_slot=VehicleSlot(slot))
    fsw = FswNode(buses(), FswConfig(key=KEY, period_s=pm.vehicle.timing.sample_period_s, backend="fixed"))
    threads = [threading.Thread(target=n.run, args=(stop,), daemon=True) for n in (plant, fsw)]
    for t in threads:
        t.start()

    def run(expect: int | None):
        tuner.vehicle_crc = expect
        tuner.reset(case=3, point="custom", mode="lockstep", noise=True, seed=1)
        r = tuner.run(mode="lockstep", table_crc=crc)
        tuner.sim_ctrl("STOP", mode="lockstep")
        return r

    try:
        tuner = TunerClient(buses(), key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        first = run(flown_crc(pm))
        assert first.valid and first.vehicle_flown == {"crc": f"0x{flown_crc(pm):08X}"}
        _hand_over(slot, path, flown.condition.name)
        second = run(flown_crc(flown))
        assert second.valid, second.reason
        assert second.vehicle_flown == {"crc": f"0x{flown_crc(flown):08X}"}
        ref = simulate_compiled(flown, table, TransientConfig(wire=True, backend="fixed")).max_alpha_deg[0]
        assert float.hex(second.max_alpha_deg) == float.hex(float(ref)) != float.hex(first.max_alpha_deg)
        refused = run(flown_crc(pm))  # the tuner expected the nominal vehicle: the result is not its
        assert not refused.valid and "is not the one handed over" in refused.reason
        _hand_over(slot, path, "no-such-condition")
        with pytest.raises(Exception, match="refused the RESET"):
            run(None)
        _hand_over(slot, None, pm.condition.name)
        back = run(flown_crc(pm))
        assert back.valid and float.hex(back.max_alpha_deg) == float.hex(first.max_alpha_deg)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
