"""The feasibility phase: from a start that violates constraints, minimise the worst violation first.

A robust design (docs/robustness.md) constrains every margin at the nominal and the off-nominal
conditions. From the published starting points that problem is infeasible (case 3: GML 3.7 dB under
high aero against 6.1 dB), and both optimisers then stop at once — ACLDT's inner loop diverges on the
large margin errors (a weakness the study reports) and the SQP's correction steps cannot restore
them. This phase finds a point that meets every constraint first, with **frequency runs only** (no
transient: a margin set costs ~1/45 of a transient), and the optimiser then starts there.

The problem it solves is the max–min

    maximise s  subject to  (h_{c,m}(u) + r'_m) / r_m ≥ s  for every condition c and margin m,

where h_{c,m} = sign·(G_{c,m} − C_{c,m}) is the excess of margin m at condition c over that
condition's own constraint value, r_m the margin's error range and r'_m = (1 − buffer)·r_m: each
violation is measured **in error ranges** (0.1 dB of GML weighs what 0.3° of PMB does in cases 3–6, the
tolerances the study itself assigns), so s ≥ 0 means every constraint met by the spec's rule with
``buffer`` of its range to spare. Each (condition, margin) pair is its own smooth constraint: the
worst over the conditions is not differentiable where the worst condition changes.

Method: the modern SQP's trust-region minimax step (:func:`~acldt_opt.optimize.scaled.qp_step` on
the negated rows, forward-difference Jacobians in the optimisers' scaled variables, a damped-BFGS
Hessian of the Lagrangian); a step is kept when it achieves at least 10 % of the predicted rise of
the worst row. (A plain linear programme on the same rows zigzags between two binding rows with a
collapsing trust region: case 2 stalled 0.35 ranges short after 183 iterations; the curvature
model reaches feasibility on all six cases in 3–25 iterations.) It stops as soon as s ≥ 0 (the nearest
feasible point along the path, not the most robust one: the optimiser that follows trades the spare
margin for Max α), or when the trust region or the predicted gain vanishes — then the point of
smallest worst violation is returned and the result says the constraints cannot be met from this start.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import check_option
from .problem import Problem
from .scaled import Scaling, damped_bfgs, excess_jacobian, excess_vector, qp_step

Logger = Callable[[str], None]

@dataclass(frozen=True)
class FeasibilityOptions:
    """The feasibility phase's settings: the error-range buffer kept, the finite-difference step
    (scaled units), the iteration limit and the trust radius (initial, largest, smallest)."""
    buffer: float = 0.2  # the target keeps this fraction of every error range in reserve (as the SQP)
    fd_rel: float = 1e-3  # forward-difference step in scaled units
    maxiter: int = 200
    delta0: float = 0.2  # initial trust radius (∞-norm, scaled units)
    delta_max: float = 1.0
    delta_min: float = 1e-4

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, allowed: str) -> None:
            check_option("FeasibilityOptions", name, getattr(self, name), ok, allowed)

        check("buffer", 0.0 <= self.buffer < 1.0, "a fraction in [0, 1)")
        check("fd_rel", 0.0 < self.fd_rel < 0.5, "a step in (0, 0.5)")
        check("maxiter", isinstance(self.maxiter, int) and not isinstance(self.maxiter, bool) and self.maxiter >= 1,
              "a whole number of at least 1")
        for name in ("delta0", "delta_max", "delta_min"):
            check(name, getattr(self, name) > 0.0, "positive")
        check("delta_max", self.delta_max >= self.delta0, f"at least delta0 ({self.delta0:g})")


@dataclass
class FeasibilityResult:
    """Where the feasibility phase ended and how it got there."""

    x0: np.ndarray  # where it started
    x: np.ndarray  # where it ended
    feasible: bool  # every condition's constraints met with the buffer kept (worst ≥ 0)
    start_worst: float  # the worst row (h + r')/r at the start, in error ranges (negative: violated)
    worst: float  # the same at the end
    binding: str  # the (condition, margin) of the worst row at the end
    iterations: int
    frequency_runs: int
    wall_s: float
    message: str
    history: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self, problem: Problem) -> dict[str, Any]:
        """The phase's outcome as a JSON-ready dict (violations in error ranges, designs by name)."""
        return {"ran": True, "feasible": self.feasible, "start_worst_violation_ranges": -self.start_worst,
                "worst_violation_ranges": -self.worst, "binding": self.binding,
                "start_params": problem.design(self.x0), "params": problem.design(self.x),
                "iterations": self.iterations,
                "frequency_runs": self.frequency_runs, "wall_s": self.wall_s, "message": self.message,
                "history": self.history}


def _normalised(problem: Problem, h: np.ndarray, buffer: float) -> np.ndarray:
    r = np.tile(problem.ranges, len(problem.conditions))
    return (h + (1.0 - buffer) * r) / r


def _row_name(problem: Problem, k: int) -> str:
    c, m = divmod(int(k), len(problem.margins))
    return f"{problem.margins[m].upper()} at {problem.conditions[c]}"


def restore_feasibility(problem: Problem, x0: np.ndarray, options: FeasibilityOptions = FeasibilityOptions(),
                        log: Logger | None = None) -> FeasibilityResult:
    """Minimise the worst constraint violation of ``problem`` from ``x0`` (see the module doc);
    frequency runs only (counted in ``problem.count``)."""
    opts, log = options, log or (lambda _: None)
    t0, f0 = time.perf_counter(), problem.count.frequency
    sc = Scaling(problem, problem.clip(np.asarray(x0, dtype=float)))
    u_lo, u_hi = sc.u_bounds()
    rows = np.tile(problem.ranges, len(problem.conditions))

    def worst_rows(u: np.ndarray) -> np.ndarray:
        return _normalised(problem, excess_vector(problem, sc.x(u)), opts.buffer)

    def jac(u: np.ndarray) -> np.ndarray:
        return excess_jacobian(problem, sc, u, opts.fd_rel) / rows[:, None]

    u = np.zeros(sc.n)
    w = worst_rows(u)
    start, radius, k, msg = float(w.min()), opts.delta0, 0, ""
    history = [{"iteration": 0, "worst": start, "binding": _row_name(problem, int(np.argmin(w)))}]
    log(f"feasibility: start worst {start:+.3f} ranges ({history[0]['binding']})")
    A, Bm, none = (jac(u) if w.min() < 0.0 else None), np.eye(sc.n) * 1e-3, np.zeros((0, sc.n))
    while w.min() < 0.0:
        if k >= opts.maxiter or radius < opts.delta_min:
            msg = (f"iteration limit ({k})" if k >= opts.maxiter else
                   f"trust region below {opts.delta_min:g}: the worst violation cannot be reduced further here")
            break
        k += 1
        # min t + ½dᵀBd s.t. t ≥ −(w + A·d): the minimax QP of the modern SQP on the negated rows
        d, value, lam, _, _ = qp_step(-w, -A, np.zeros(0), none, Bm, np.maximum(u_lo - u, -radius),
                                      np.minimum(u_hi - u, radius))
        pred = -float(w.min()) - value
        if pred <= 1e-9:
            msg = "the local model predicts no further reduction of the worst violation"
            break
        u_try = np.clip(u + d, u_lo, u_hi)
        w_try = worst_rows(u_try)
        rho = (float(w_try.min()) - float(w.min())) / pred
        if rho >= 0.1:
            A_try = jac(u_try) if w_try.min() < 0.0 else A
            Bm = damped_bfgs(Bm, u_try - u, lam @ (A - A_try))  # ∇ of the Lagrangian Σλ·(−w)
            u, w, A = u_try, w_try, A_try
        if rho > 0.75 and float(np.max(np.abs(d))) > 0.8 * radius:
            radius = min(2.0 * radius, opts.delta_max)
        elif rho < 0.25:
            radius = 0.5 * radius
        history.append({"iteration": k, "worst": float(w.min()), "binding": _row_name(problem, int(np.argmin(w))),
                        "ratio": rho, "trust_radius": radius})
        log(f"feasibility {k:>3}: worst {w.min():+.3f} ranges ({history[-1]['binding']}), "
            f"ratio {rho:.2f}, radius {radius:.3g}")
    feasible = bool(w.min() >= 0.0)
    if feasible:
        msg = f"every constraint met at every condition after {k} iterations"
    return FeasibilityResult(x0=sc.x0, x=sc.x(u), feasible=feasible, start_worst=start, worst=float(w.min()),
                             binding=_row_name(problem, int(np.argmin(w))), iterations=k,
                             frequency_runs=problem.count.frequency - f0, wall_s=time.perf_counter() - t0,
                             message=msg, history=history)
