"""The in-process run of the design a bench flies, logged into the bench's bus recording: the bench
and the model side by side (docs/rerun.md, the overlay).

The model is the in-process wire transient (``TransientConfig(wire=True)``: the bus's binary32
parameters and wire LSBs, the law the flight-software process runs), whose Max α a lockstep bench
equals to the last bit; its histories go under ``/transient/...`` exactly as ``acldt evaluate --rrd``
logs them (same entities, same units), in the model's shade, and the bus blueprint draws each bench
signal over its model signal (:func:`acldt_opt.record.blueprint.overlay_views`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from flight_sw.config import FSW_BACKEND

from ..analysis.cases import case_plant, get_case
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.transient import TransientConfig
from .transient import log_transient

__all__ = ["ModelRun"]


@dataclass(frozen=True)
class ModelRun:
    """The transient a SIL run of ``design`` flies, as the in-process model runs it."""

    case: int
    design: Mapping[str, float]
    noise: bool = True
    seed: int = 1
    backend: str = FSW_BACKEND
    vehicle_path: str | None = None

    def _vehicle(self) -> Any:
        from plant_sim.vehicle import load_vehicle

        return load_vehicle(self.vehicle_path) if self.vehicle_path else load_vehicle()

    def delta_limit_rad(self) -> float:
        """The nozzle's deflection limit the plant flies (the ±δ lines of the recording)."""
        return float(case_plant(get_case(self.case), self._vehicle()).act_lim)

    def log(self, stream: Any) -> float:
        """Log the model's histories into ``stream`` (beside the bench's); its Max α in degrees."""
        cfg = TransientConfig(noise=self.noise, seed=self.seed, backend=self.backend, wire=True)
        ev = InProcessEvaluator(get_case(self.case), self._vehicle(), cfg)
        res = ev.transients([ev.table(self.design)], cfg, record=True)
        log_transient(stream, res, delta_limit_rad=ev.pm.act_lim, beside_bench=True)
        return float(res.max_alpha_deg[0])
