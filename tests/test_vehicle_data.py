"""Vehicle data: the package file loads; bad files get a message naming the key and the range."""

from __future__ import annotations

import tomllib
from importlib import resources

import pytest
import tomli_w

from plant_sim.schema import DataError
from plant_sim.vehicle import load_vehicle, vehicle_from_dict


@pytest.fixture()
def raw():
    return tomllib.loads(resources.files("plant_sim").joinpath("data/representative.toml").read_text())


def test_default_vehicle_loads(vehicle):
    assert len(vehicle.modes) == 7
    assert [round(m.freq_hz, 3) for m in vehicle.modes[:3]] == [10.775, 10.8, 19.535]
    assert {c.name for c in vehicle.conditions} == {"q4670", "q6000"}
    a = vehicle.airframe
    # spec §8 relations, which the calibration was not told about: it lands within 8 % and 5 % of them
    n = a.s_cna_ft2 * 4670
    assert n * a.l_cp_ft / (a.thrust_lbf * a.l_cg_ft) == pytest.approx(0.87, rel=0.08)
    assert a.mass_slug * a.l_cg_ft / (n * (a.l_cp_ft + a.l_cg_ft) * 0.01) == pytest.approx(0.232, rel=0.05)


def test_out_of_range_value_names_key_and_range(raw):
    raw["airframe"]["mass_slug"] = -5.0
    with pytest.raises(DataError,
                       match=r"\[airframe\]: 'mass_slug' = -5.0 is out of range; allowed \[500, 100000\] slug"):
        vehicle_from_dict(raw, "v.toml")


def test_missing_unknown_and_non_finite(raw):
    bad = {**raw, "actuator": {k: v for k, v in raw["actuator"].items() if k != "zeta"}}
    with pytest.raises(DataError, match=r"missing key 'zeta'"):
        vehicle_from_dict(bad, "v.toml")
    bad = {**raw, "imu": {**raw["imu"], "gyro_bias": 1.0}}
    with pytest.raises(DataError, match=r"unknown key\(s\) 'gyro_bias'"):
        vehicle_from_dict(bad, "v.toml")
    bad = {**raw, "airframe": {**raw["airframe"], "thrust_lbf": float("inf")}}
    with pytest.raises(DataError, match=r"'thrust_lbf' must be finite"):
        vehicle_from_dict(bad, "v.toml")
    bad = {**raw, "airframe": {**raw["airframe"], "thrust_lbf": "big"}}
    with pytest.raises(DataError, match=r"'thrust_lbf' must be a number"):
        vehicle_from_dict(bad, "v.toml")


def test_mode_count_and_timing_are_checked(raw):
    with pytest.raises(DataError, match="exactly 7"):
        vehicle_from_dict({**raw, "mode": raw["mode"][:6]}, "v.toml")
    with pytest.raises(DataError, match="#3.*'freq_hz'"):
        modes = [dict(m) for m in raw["mode"]]
        modes[2]["freq_hz"] = 1000.0
        vehicle_from_dict({**raw, "mode": modes}, "v.toml")
    with pytest.raises(DataError, match="whole multiple"):
        vehicle_from_dict({**raw, "timing": {**raw["timing"], "computation_delay_s": 0.003}}, "v.toml")


def test_file_errors(tmp_path, raw):
    with pytest.raises(DataError, match="cannot read vehicle file"):
        load_vehicle(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("mass = ")
    with pytest.raises(DataError, match="not valid TOML"):
        load_vehicle(tmp_path / "bad.toml")
    (tmp_path / "ok.toml").write_text(tomli_w.dumps(raw))
    assert load_vehicle(tmp_path / "ok.toml").airframe.mass_slug == raw["airframe"]["mass_slug"]
