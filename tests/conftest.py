"""Shared fixtures: the default vehicle, plant models of both flight conditions, the cases."""

from __future__ import annotations

import pytest

from acldt_opt.analysis.cases import CASE_NUMBERS, case_plant, fsw_table, get_case
from plant_sim.vehicle import default_vehicle, plant_model

PUBLISHED_POINTS = [(n, p) for n in CASE_NUMBERS for p in ("initial", "final") if p in get_case(n).points]


@pytest.fixture(scope="session")
def vehicle():
    return default_vehicle()


@pytest.fixture(scope="session")
def pm_nominal(vehicle):
    return plant_model(vehicle, "q4670")


def point_table(vehicle, n: int, point: str, **changes: float):
    """(plant model, flight-software table) of a published point, with design changes applied."""
    case = get_case(n)
    pm = case_plant(case, vehicle)
    design = dict(case.point(point).params)
    design.update(changes)
    return pm, fsw_table(case, design, pm)
