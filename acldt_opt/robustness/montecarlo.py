"""The pure core of a Monte Carlo campaign: evaluate a chunk of draws, and summarise a campaign.

:class:`CampaignSpec` says everything that fixes the numbers (case, design, vehicle, dispersions,
seed, runs); :func:`evaluate_draws` turns a list of draw indices into result columns and depends on
nothing else, so it gives the same numbers in this process, on a local Dask worker or on a remote one.
Each draw builds its own plant and margin engine (a dispersed vehicle changes the plant), flies the
design's *nominal* flight-software table (the flight software does not know the dispersion), and
records every margin, each constraint met, Max α and Max α_eff (relative to the nominal plant).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from plant_sim.vehicle import Vehicle

from ..analysis.cases import MARGINS, case_plant, get_case
from ..analysis.conditions import load_factor
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.margins import constraints_met
from ..analysis.transient import TransientConfig
from .dispersion import DispersionData, dispersed_plant, draw, factor_columns

#: the percentiles a campaign reports
PERCENTILES = (1, 5, 50, 95, 99)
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

    def identity(self) -> dict:
        """The JSON-able identity of the campaign (stored beside the results)."""
        return {"case": self.case, "point": self.point, "design": dict(self.design), "runs": self.runs,
                "seed": self.seed, "vehicle": self.vehicle.name, "noise": self.noise,
                "dispersions": repr(self.dispersions)}


def result_columns(case_n: int, n_modes: int) -> tuple[str, ...]:
    met = tuple(f"met_{m}" for m in get_case(case_n).constraints.values)
    return ("draw", *factor_columns(n_modes), "max_alpha_deg", "max_alpha_eff_deg", "diverged", *MARGINS,
            *met, "all_met", "build_ms", "margins_ms", "transient_ms")


def _one(spec: CampaignSpec, nominal, index: int) -> dict:
    case = get_case(spec.case)
    factors = draw(spec.dispersions, spec.seed, index, nominal.n_modes)
    t0 = time.perf_counter()
    pm = dispersed_plant(nominal, factors)
    cfg = TransientConfig(noise=spec.noise, seed=int(factors["noise_seed"]))
    ev = InProcessEvaluator(case, spec.vehicle, cfg, plant=pm)
    table = ev.table(spec.design)
    t1 = time.perf_counter()
    margins = ev.margins([table])[0]
    t2 = time.perf_counter()
    res = ev.transients([table])
    t3 = time.perf_counter()
    alpha, diverged = float(res.max_alpha_deg[0]), bool(res.diverged[0])
    met = constraints_met(margins, case.constraints)
    row = {"draw": index, **factors, "max_alpha_deg": alpha if not diverged else math.inf,
           "max_alpha_eff_deg": alpha * load_factor(pm, nominal) if not diverged else math.inf,
           "diverged": diverged}
    row.update({m: (math.nan if v is None else float(v)) for m, v in margins.as_dict().items()})
    row.update({f"met_{m}": bool(ok) for m, ok in met.items()})
    row["all_met"] = bool(all(met.values())) and not diverged
    row.update(build_ms=1e3 * (t1 - t0), margins_ms=1e3 * (t2 - t1), transient_ms=1e3 * (t3 - t2))
    return row


def evaluate_draws(spec: CampaignSpec, indices: Sequence[int]) -> dict[str, list]:
    """Result columns (:func:`result_columns`) of draws ``indices`` of campaign ``spec``."""
    from threadpoolctl import threadpool_limits

    nominal = case_plant(get_case(spec.case), spec.vehicle)
    cols: dict[str, list] = {c: [] for c in result_columns(spec.case, nominal.n_modes)}
    # one BLAS thread: the matrices are small, and a threaded OpenBLAS makes the build ~15x slower on a
    # busy machine (Dask workers already run with one; docs/robustness.md)
    with threadpool_limits(limits=1, user_api="blas"):
        for i in indices:
            row = _one(spec, nominal, int(i))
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


def _percentiles(x: np.ndarray) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {f"p{q}": None for q in PERCENTILES} | {"mean": None, "min": None, "max": None, "n": 0}
    vals = np.percentile(x, PERCENTILES)
    return ({f"p{q}": float(v) for q, v in zip(PERCENTILES, vals)}
            | {"mean": float(x.mean()), "min": float(x.min()), "max": float(x.max()), "n": int(x.size)})


def summarise(cols: Mapping[str, Sequence], case_n: int, seed: int, n_worst: int = 5) -> dict:
    """``runs``, ``percentiles`` (Max α, Max α_eff, every margin; finite values), ``p_violation``
    per constraint with its 95 % Wilson interval, ``diverged``, and the ``worst`` draws by Max α_eff
    (each with the command that re-runs it)."""
    order = np.argsort(np.asarray(cols["draw"]))
    c = {k: np.asarray(v)[order] for k, v in cols.items()}
    n = int(c["draw"].size)
    case = get_case(case_n)
    out: dict = {"runs": n, "percentiles": {}, "p_violation": {}, "diverged": int(np.sum(c["diverged"]))}
    for name in ("max_alpha_eff_deg", "max_alpha_deg", *MARGINS):
        out["percentiles"][name] = _percentiles(c[name].astype(float))
    for m in (*case.constraints.values, "all"):
        key = "all_met" if m == "all" else f"met_{m}"
        k = int(n - np.sum(c[key]))
        lo, hi = wilson(k, n)
        out["p_violation"][m] = {"p": k / n if n else None, "count": k, "ci95": [lo, hi], "interval": "wilson"}
    worst = np.argsort(-np.where(np.isfinite(c["max_alpha_eff_deg"]), c["max_alpha_eff_deg"], np.inf),
                       kind="stable")[:n_worst]
    out["worst"] = [{"draw": int(c["draw"][i]), "max_alpha_eff_deg": _finite(c["max_alpha_eff_deg"][i]),
                     "violated": [m for m in case.constraints.values if not c[f"met_{m}"][i]],
                     "rerun": f"acldt montecarlo --case {case_n} --draw {int(c['draw'][i])} --seed {seed}"}
                    for i in worst]
    out["time_ms_per_draw"] = {k: float(np.mean(c[k])) if n else None
                               for k in ("build_ms", "margins_ms", "transient_ms")}
    return out


def _finite(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None
