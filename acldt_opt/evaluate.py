"""Evaluate one design point of a case: the in-process transient (Max α) on a vehicle.

This is the single entry point the command line, the reports and (later) the optimisers use, so a
design is always judged the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from plant_sim.vehicle import Vehicle, default_vehicle

from .cases import Case, case_plant, fsw_table
from .transient import TransientConfig, TransientResult, simulate


@dataclass(frozen=True)
class Evaluation:
    case: int
    point: str
    params: Mapping[str, float]
    max_alpha_deg: float
    diverged: bool
    transient: TransientResult
    config: TransientConfig
    vehicle: str

    def to_json(self) -> dict:
        return {
            "case": self.case,
            "point": self.point,
            "params": dict(self.params),
            "max_alpha_deg": self.max_alpha_deg if not self.diverged else None,
            "diverged": self.diverged,
            "vehicle": self.vehicle,
            "backend": "float64",
            "noise": self.config.noise,
            "quantise": self.config.quantise,
            "seed": self.config.seed,
        }


def evaluate(case: Case, design: Mapping[str, float], point: str = "custom",
             vehicle: Vehicle | None = None, cfg: TransientConfig = TransientConfig(),
             record: bool = False) -> Evaluation:
    """Max α of ``design`` (the case's design parameters, project sign convention) on ``vehicle``."""
    vehicle = vehicle or default_vehicle()
    pm = case_plant(case, vehicle)
    table = fsw_table(case, design, pm)
    res = simulate(pm, table, cfg, record=record)
    return Evaluation(case=case.number, point=point, params=dict(design),
                      max_alpha_deg=float(res.max_alpha_deg[0]), diverged=bool(res.diverged[0]),
                      transient=res, config=cfg, vehicle=vehicle.name)
