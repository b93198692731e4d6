"""The evaluator: margins and transients of a batch of parameter tables, behind one interface.

Everything that judges a design — ``acldt evaluate``, the optimisers' :class:`~acldt_opt.optimize.
problem.Problem`, the calibration, the report and the benchmarks — goes through an
:class:`Evaluator`, so a design is always judged the same way and a second implementation (the bus,
which uploads each table to the running flight software) plugs in without touching its users.

:class:`InProcessEvaluator` is the implementation in this process: margins from the exact linear
sampled loop (:class:`~acldt_opt.analysis.margins.MarginEngine`, built once per case and vehicle),
Max α from the batched closed-loop simulation (or, for the calibration's fit, from the exact
linear loop), the control law chosen by ``cfg.backend``.

Off-nominal evaluation (spec §7, :mod:`.conditions`): ``condition=NAME`` flies the loop on the case's
plant under that condition (or ``plant=`` on any plant, e.g. a Monte Carlo draw). The flight
software's table — its estimator coefficients c_V, c_D — is derived from what it is told of the
condition: the condition's thrust, mass and pitch inertia with the nominal geometry and aerodynamics
(:func:`~acldt_opt.analysis.conditions.told_plant`); a plant given as ``plant=`` is not told (the
nominal plant's table). ``load_factor`` turns Max α into Max α_eff (spec §4, with the changes the condition
states; 1 on the nominal plant); ``normal_load_factor`` is the flown normal load's (the vehicle's Mach
response of C_Nα in it: :func:`~acldt_opt.analysis.conditions.normal_load_factor`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flight_sw.params import ParamTable
from plant_sim.vehicle import PlantModel, Vehicle, default_vehicle

from .cases import MARGIN_UNITS, Case, case_plant, estimator_coefficients, fsw_table
from .conditions import NOMINAL, load_factor, normal_load_factor, off_nominal_plant, told_plant
from .cycle_map import spectral_radius
from .kernel_transient import KERNEL_BACKENDS, simulate_compiled
from .linear_transient import max_alpha_linear
from .margins import MarginEngine, Margins, constraints_met, load_bands
from .transient import TransientConfig, TransientResult, simulate

#: Max α models of :class:`InProcessEvaluator`: the compiled nonlinear simulation (the default; the
#: numpy path for a law backend the kernel does not have), the readable numpy simulation (the
#: reference the kernel is held to), or the exact linear loop
TRANSIENT_MODELS = ("kernel", "numpy", "linear")


def wire_alpha_history(alpha_rad: np.ndarray) -> np.ndarray:
    """The α history as the bus carries it (TRUTH_2.ALPHA: clamped to its range, nearest LSB of
    2⁻²⁰ rad): what the bus evaluator reads, so the wire evaluator's histories are the bus's too."""
    from bus_defs.dbc import wire_value

    return np.asarray(wire_value("TRUTH_2", "ALPHA", alpha_rad), dtype=float)


class Evaluator(Protocol):
    """Margins and transients of parameter tables of one case on one vehicle."""

    name: str
    case: Case
    vehicle: Vehicle
    pm: PlantModel
    cfg: TransientConfig

    def table(self, design: Mapping[str, float]) -> ParamTable:
        """The complete flight-software table of ``design`` (the case's design keys)."""

    def margins(self, tables: Sequence[ParamTable]) -> list[Margins]:
        """The five margins of each table."""

    def transients(self, tables: Sequence[ParamTable], cfg: TransientConfig | None = None,
                   record: bool = False) -> TransientResult:
        """The wind transient of each table (Max α, divergence; histories with ``record``)."""

    def closed_loop_radius(self, table: ParamTable) -> float:
        """Largest root of the linear sampled closed loop of ``table`` (< 1: stable)."""


class InProcessEvaluator:
    """The in-process evaluator of one case on one vehicle (see the module doc)."""

    name = "in-process"

    def __init__(self, case: Case, vehicle: Vehicle | None = None, cfg: TransientConfig = TransientConfig(),
                 *, transient_model: str = "kernel", engine: MarginEngine | None = None,
                 refine: str = "batch", condition: str = NOMINAL, plant: PlantModel | None = None) -> None:
        if transient_model not in TRANSIENT_MODELS:
            raise ValueError(f"transient_model must be one of {TRANSIENT_MODELS}, got {transient_model!r}")
        self.case = case
        self.vehicle = vehicle or default_vehicle()
        self.cfg = cfg
        self.transient_model = transient_model
        #: the plant the flight software is designed for
        self.nominal_pm = case_plant(case, self.vehicle)
        #: the plant the loop flies: the nominal one, under ``condition``, or ``plant``
        self.pm = plant if plant is not None else off_nominal_plant(self.nominal_pm, condition)
        self.condition = condition if plant is None else getattr(plant.condition, "name", "custom")
        #: the plant the table's c_V, c_D are derived from: the nominal one told the condition's
        #: thrust, mass and inertia (a ``plant=`` is not told)
        self.told_pm = self.nominal_pm if plant is not None else told_plant(self.nominal_pm, condition)
        self._told = estimator_coefficients(self.told_pm)
        #: Max α_eff / Max α (spec §4, the condition's stated changes)
        self.load_factor = load_factor(self.pm, self.nominal_pm)
        #: the flown normal load per unit α over the nominal's (the vehicle's Mach response included)
        self.normal_load_factor = normal_load_factor(self.pm, self.nominal_pm)
        # the margins are those of the law cfg.backend runs (its quantised coefficients for fixed point)
        self.engine = engine or MarginEngine(self.pm, load_bands(case.number), refine=refine,
                                             backend=cfg.backend, word_bits=cfg.word_bits)

    def table(self, design: Mapping[str, float]) -> ParamTable:
        """The complete flight-software table of ``design`` (the case's design parameters), with the
        estimator coefficients derived from what the flight software is told (``told_pm``)."""
        return fsw_table(self.case, design, self.told_pm)

    def as_told(self, table: ParamTable) -> ParamTable:
        """``table`` (another condition's table of the same design) with this condition's estimator
        coefficients: what this condition's flight software flies."""
        c_v, c_d = self._told
        return table if (table.c_v, table.c_d) == (c_v, c_d) else table.replace(c_v=c_v, c_d=c_d)

    def margins(self, tables: Sequence[ParamTable]) -> list[Margins]:
        """The five margins of each table by the margin engine."""
        return [self.engine.margins(t) for t in tables]

    def transients(self, tables: Sequence[ParamTable], cfg: TransientConfig | None = None,
                   record: bool = False) -> TransientResult:
        """The 5 s wind transient of every table (one batch); Max α per table. With ``cfg.wire`` the
        recorded α history is rounded as TRUTH_2 carries it (:func:`wire_alpha_history`)."""
        cfg = cfg or self.cfg
        if self.transient_model == "linear":
            if record:
                raise ValueError("the linear transient model records no histories")
            alpha = np.array([max_alpha_linear(self.pm, t, cfg.wind) for t in tables], dtype=float)
            diverged = ~np.isfinite(alpha)
            return TransientResult(max_alpha_deg=np.where(diverged, np.inf, alpha), diverged=diverged)
        if self.transient_model == "kernel" and cfg.backend in KERNEL_BACKENDS:
            res = simulate_compiled(self.pm, list(tables), cfg, record=record)
        else:
            res = simulate(self.pm, list(tables), cfg, record=record)
        if record and cfg.wire:
            res.history["alpha"] = wire_alpha_history(res.history["alpha"])
        return res

    def closed_loop_radius(self, table: ParamTable) -> float:
        """Largest root of the exact linear sampled closed loop (< 1: stable)."""
        return spectral_radius(self.pm, table, plant="zoh")


@dataclass(frozen=True)
class Evaluation:
    """One design judged completely: margins, constraints, closed-loop stability and Max α."""

    case: int
    point: str
    params: Mapping[str, float]
    max_alpha_deg: float
    diverged: bool
    transient: TransientResult
    config: TransientConfig
    vehicle: str
    evaluator: str
    margins: Margins
    constraints_met: Mapping[str, bool]
    closed_loop_radius: float  # largest root of the exact linear sampled closed loop
    condition: str = NOMINAL
    load_factor: float = 1.0   # Max α_eff / Max α (spec §4, the condition's stated changes)
    normal_load_factor: float = 1.0  # the flown normal load per unit α over the nominal's

    @property
    def max_alpha_eff_deg(self) -> float:
        """Max α_eff (deg): Max α times the condition's load factor (spec §4)."""
        return self.load_factor * self.max_alpha_deg

    def to_json(self) -> dict:
        """The evaluation as a JSON-ready dict (Max α ``None`` when diverged)."""
        return {
            "case": self.case,
            "point": self.point,
            "params": dict(self.params),
            "max_alpha_deg": self.max_alpha_deg if not self.diverged else None,
            "diverged": self.diverged,
            "condition": self.condition,
            "max_alpha_eff_deg": self.max_alpha_eff_deg if not self.diverged else None,
            "load_factor": self.load_factor,
            "normal_load_factor": self.normal_load_factor,
            "margins": self.margins.as_dict(),
            "margin_units": dict(MARGIN_UNITS),
            "pmb_gain_stabilised": self.margins.pmb_gain_stabilised,
            "pmb_peak_db": self.margins.pmb_peak_db,
            "constraints_met": dict(self.constraints_met),
            "all_constraints_met": all(self.constraints_met.values()),
            "closed_loop_stable": self.closed_loop_radius < 1.0,
            "closed_loop_radius": self.closed_loop_radius,
            "vehicle": self.vehicle,
            "evaluator": self.evaluator,
            "backend": self.config.backend,
            "word_bits": self.config.word_bits,
            "noise": self.config.noise,
            "quantise": self.config.quantise,
            "seed": self.config.seed,
        }


def evaluate(evaluator: Evaluator, design: Mapping[str, float], point: str = "custom",
             record: bool = False) -> Evaluation:
    """Margins, constraints, closed-loop stability and Max α of ``design`` (the case's design
    parameters, project sign convention)."""
    table = evaluator.table(design)
    res = evaluator.transients([table], record=record)
    margins = evaluator.margins([table])[0]
    # margins are searched in bands only: the closed-loop roots say whether the loop is stable at all
    radius = evaluator.closed_loop_radius(table)
    return Evaluation(case=evaluator.case.number, point=point, params=dict(design),
                      max_alpha_deg=float(res.max_alpha_deg[0]), diverged=bool(res.diverged[0]),
                      transient=res, config=evaluator.cfg, vehicle=evaluator.vehicle.name,
                      evaluator=evaluator.name, margins=margins,
                      constraints_met=constraints_met(margins, evaluator.case.constraints),
                      closed_loop_radius=radius, condition=getattr(evaluator, "condition", NOMINAL),
                      load_factor=getattr(evaluator, "load_factor", 1.0),
                      normal_load_factor=getattr(evaluator, "normal_load_factor", 1.0))
