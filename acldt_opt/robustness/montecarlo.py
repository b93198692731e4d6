"""The pure core of a Monte Carlo campaign: evaluate a chunk of draws (the summary: :mod:`.figures`).

:class:`CampaignSpec` says everything that fixes the numbers (case, design, vehicle, dispersions,
seed, runs, the delay scenarios); :func:`evaluate_draws` turns a list of draw indices into result
columns and depends on nothing else, so it gives the same numbers in this process, on a local Dask
worker or on a remote one. Each draw is flown under every delay scenario (the same dispersed vehicle:
common random numbers), one row per (draw, scenario): it builds its own plant and margin engine (a
dispersed vehicle changes the plant), flies the design's *nominal* flight-software table (the flight
software does not know the dispersion), and records every margin (PMB ``NaN`` with
``pmb_gain_stabilised`` where the first mode has no 0 dB crossing), each constraint met, the
closed-loop roots of the linear sampled loop the margins are computed on (``closed_loop_radius``,
``unstable``), Max α and Max α_eff (relative to the nominal plant).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flight_sw.params import ParamTable
from plant_sim.vehicle import Vehicle

from ..analysis.cases import MARGINS, case_plant, get_case
from ..analysis.conditions import load_factor
from ..analysis.cycle_map import closed_loop_eigenvalues
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.margins import constraints_met
from ..analysis.transient import TransientConfig
from .dispersion import DispersionData, delay_steps, dispersed_plant, draw, factor_columns

#: z of the two-sided 95 % Wilson score interval
Z95 = 1.959963984540054


@dataclass(frozen=True)
class CampaignSpec:
    """What fixes a campaign's numbers (and is checked again on ``--resume``)."""

    case: int
    point: str
    design: Mapping[str, float]
    runs: int
    seed: int
    vehicle: Vehicle = field(repr=False)
    dispersions: DispersionData = field(repr=False)
    noise: bool = True
    #: the computation-delay scenarios (ms), each flown on every draw; empty: the vehicle's own delay
    delays_ms: tuple[float, ...] = ()
    #: where the transients fly: "in-process", or "bus" (a campaign of either is resumed only as such)
    evaluator: str = "in-process"

    def __post_init__(self) -> None:
        t = self.vehicle.timing
        delays = tuple(float(d) for d in self.delays_ms) or (1e3 * t.computation_delay_s,)
        if len(set(delays)) != len(delays):
            raise ValueError(f"delay scenarios given twice: {delays}")
        for d in delays:
            delay_steps(d, t)  # a delay that is not a whole number of RK4 steps raises DataError
        object.__setattr__(self, "delays_ms", delays)

    def identity(self) -> dict:
        """The JSON-able identity of the campaign (stored beside the results)."""
        return {"case": self.case, "point": self.point, "design": dict(self.design), "runs": self.runs,
                "seed": self.seed, "vehicle": self.vehicle.name, "noise": self.noise,
                "dispersions": repr(self.dispersions), "delays_ms": list(self.delays_ms),
                **({} if self.evaluator == "in-process" else {"evaluator": self.evaluator})}


class Transient(Protocol):
    """Where a draw's transient flies instead of in process (the bus: :class:`acldt_opt.bench.dask_bench.
    BusTransient`): ``(evaluator of the draw's plant, table, draw) -> (Max α deg, diverged, extra
    columns)``; :attr:`columns` names the extra columns."""

    columns: tuple[str, ...]

    def __call__(self, ev: InProcessEvaluator, table: ParamTable, draw: int) -> tuple[float, bool, dict]: ...


def result_columns(case_n: int, n_modes: int, extra: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The columns of :func:`evaluate_draws`, one row per (draw, delay scenario) (``extra``: a
    :class:`Transient`'s)."""
    met = tuple(f"met_{m}" for m in get_case(case_n).constraints.values)
    return ("draw", "delay_ms", *factor_columns(n_modes), "max_alpha_deg", "max_alpha_eff_deg", "diverged",
            *MARGINS, "pmb_gain_stabilised", "pmb_peak_db", "pmb_peak_phase_deg",
            "closed_loop_radius", "unstable", "unstable_omega_rad_s",
            *met, "all_met", "build_ms", "margins_ms", "roots_ms", "transient_ms", *extra)


def closed_loop_roots(pm, table) -> tuple[float, float]:
    """(spectral radius, frequency in rad/s of the largest root) of the linear sampled closed loop on
    the plant ``pm`` — the ZOH-with-delay loop the margins are computed on (analysis/cycle_map.py).
    The loop is unstable when the radius is 1 or more."""
    roots = closed_loop_eigenvalues(pm, table, plant="zoh")
    k = int(np.argmax(np.abs(roots)))
    return float(abs(roots[k])), float(abs(np.angle(roots[k]))) / pm.vehicle.timing.sample_period_s


def _one(spec: CampaignSpec, nominal, index: int, factors: Mapping[str, float], delay_ms: float,
         transient: Transient | None = None) -> dict:
    case = get_case(spec.case)
    t0 = time.perf_counter()
    pm = dispersed_plant(nominal, factors, delay_ms)
    cfg = TransientConfig(noise=spec.noise, seed=int(factors["noise_seed"]))
    ev = InProcessEvaluator(case, spec.vehicle, cfg, plant=pm)
    table = ev.table(spec.design)
    t1 = time.perf_counter()
    margins = ev.margins([table])[0]
    t2 = time.perf_counter()
    radius, w_root = closed_loop_roots(pm, table)
    t3 = time.perf_counter()
    extra: dict = {}
    if transient is None:
        res = ev.transients([table])
        alpha, diverged = float(res.max_alpha_deg[0]), bool(res.diverged[0])
    else:
        alpha, diverged, extra = transient(ev, table, index)
    t4 = time.perf_counter()
    met = constraints_met(margins, case.constraints)
    unstable = not radius < 1.0
    row = {"draw": index, "delay_ms": float(delay_ms), **factors,
           "max_alpha_deg": alpha if not diverged else math.inf,
           "max_alpha_eff_deg": alpha * load_factor(pm, nominal) if not diverged else math.inf,
           "diverged": diverged}
    row.update({m: (math.nan if v is None else float(v)) for m, v in margins.as_dict().items()})
    pk = margins.pmb_peak
    row.update(pmb_gain_stabilised=bool(margins.pmb_gain_stabilised),
               pmb_peak_db=math.nan if pk is None else pk.gain_db,
               pmb_peak_phase_deg=math.nan if pk is None else abs(pk.phase_deg),
               closed_loop_radius=radius, unstable=unstable, unstable_omega_rad_s=w_root if unstable else math.nan)
    row.update({f"met_{m}": bool(ok) for m, ok in met.items()})
    row["all_met"] = bool(all(met.values())) and not diverged  # the nominal constraints; instability is `unstable`
    row.update(build_ms=1e3 * (t1 - t0), margins_ms=1e3 * (t2 - t1), roots_ms=1e3 * (t3 - t2),
               transient_ms=1e3 * (t4 - t3), **extra)
    return row


def evaluate_draws(spec: CampaignSpec, indices: Sequence[int], transient: Transient | None = None) -> dict[str, list]:
    """Result columns (:func:`result_columns`) of draws ``indices`` of campaign ``spec``: one row per
    draw and delay scenario (draw-major), every scenario flying the same dispersed vehicle; the
    transients in process, or where ``transient`` flies them (the margins stay analytic)."""
    from threadpoolctl import threadpool_limits

    nominal = case_plant(get_case(spec.case), spec.vehicle)
    extra = transient.columns if transient is not None else ()
    cols: dict[str, list] = {c: [] for c in result_columns(spec.case, nominal.n_modes, extra)}
    # one BLAS thread: the matrices are small, and a threaded OpenBLAS makes the build ~15x slower on a
    # busy machine (Dask workers already run with one; docs/robustness.md)
    with threadpool_limits(limits=1, user_api="blas"):
        for i in indices:
            factors = draw(spec.dispersions, spec.seed, int(i), nominal.n_modes)
            for d in spec.delays_ms:
                row = _one(spec, nominal, int(i), factors, d, transient)
                for c in cols:
                    cols[c].append(row[c])
    return cols


def chunks(indices: Sequence[int], size: int) -> list[list[int]]:
    """``indices`` in consecutive chunks of at most ``size`` (one Dask task each)."""
    idx = list(indices)
    return [idx[k:k + size] for k in range(0, len(idx), size)]


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k/n (two-sided, 95 % with the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, centre - half), 1.0 if k == n else min(1.0, centre + half))
