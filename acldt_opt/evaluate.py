"""Evaluate one design point of a case: the five margins and the in-process transient (Max α).

This is the single entry point the command line, the reports and (later) the optimisers use, so a
design is always judged the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from plant_sim.vehicle import Vehicle, default_vehicle

from .cases import Case, case_plant, fsw_table
from .cycle_map import spectral_radius
from .margins import MarginEngine, Margins, constraints_met, load_bands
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
    margins: Margins
    constraints_met: Mapping[str, bool]
    closed_loop_radius: float  # largest root of the exact linear sampled closed loop

    def to_json(self) -> dict:
        return {
            "case": self.case,
            "point": self.point,
            "params": dict(self.params),
            "max_alpha_deg": self.max_alpha_deg if not self.diverged else None,
            "diverged": self.diverged,
            "margins": self.margins.as_dict(),
            "margin_units": {"gml": "dB", "pmr": "deg", "gmh": "dB", "pmb": "deg", "gmb": "dB"},
            "pmb_gain_stabilised": self.margins.pmb_gain_stabilised,
            "constraints_met": dict(self.constraints_met),
            "all_constraints_met": all(self.constraints_met.values()),
            "closed_loop_stable": self.closed_loop_radius < 1.0,
            "closed_loop_radius": self.closed_loop_radius,
            "vehicle": self.vehicle,
            "backend": "float64",
            "noise": self.config.noise,
            "quantise": self.config.quantise,
            "seed": self.config.seed,
        }


def evaluate(case: Case, design: Mapping[str, float], point: str = "custom",
             vehicle: Vehicle | None = None, cfg: TransientConfig = TransientConfig(),
             record: bool = False, engine: MarginEngine | None = None) -> Evaluation:
    """Margins and Max α of ``design`` (the case's design parameters, project sign convention)."""
    vehicle = vehicle or default_vehicle()
    pm = case_plant(case, vehicle)
    table = fsw_table(case, design, pm)
    res = simulate(pm, table, cfg, record=record)
    engine = engine or MarginEngine(pm, load_bands(case.number))
    margins = engine.margins(table)
    # margins are searched in bands only: the closed-loop roots say whether the loop is stable at all
    radius = spectral_radius(pm, table, plant="zoh")
    return Evaluation(case=case.number, point=point, params=dict(design),
                      max_alpha_deg=float(res.max_alpha_deg[0]), diverged=bool(res.diverged[0]),
                      transient=res, config=cfg, vehicle=vehicle.name, margins=margins,
                      constraints_met=constraints_met(margins, case.constraints), closed_loop_radius=radius)
