"""The pieces the modern optimiser and the feasibility phase share: the scaled variables, every
condition's margin excess and its Jacobian, the minimax QP of one trust-region step and the damped
BFGS update (docs/optimizer.md, "Modern optimiser"; docs/robustness.md, "Robust design")."""

from __future__ import annotations

import numpy as np
from scipy.optimize import Bounds, minimize

from ..analysis.margins import Margins
from .problem import Problem

#: the excess given to a margin the engine cannot find (far from met), as the modern model does
LOST = -100.0


def crossing_signature(m: Margins) -> tuple:
    """Which crossings exist in each band: a change means a margin may have jumped."""
    return tuple(len(m.crossings.get(k, [])) for k in ("gml", "pmr", "gmh", "pmb")) + (m.pmb_gain_stabilised,)


class Scaling:
    """The optimisers' scaled variables u (docs/optimizer.md): u = ln(x/x0) for a variable whose
    bounds are positive, u = (x − x0)/σ with σ = (absx_up − absx_lo)/10 for a gain that may change sign."""

    def __init__(self, problem: Problem, x0: np.ndarray):
        self.p = problem
        self.x0 = np.asarray(x0, dtype=float)
        self.n = len(self.x0)
        self.logvar = problem.lo > 0
        self.sigma = np.where(self.logvar, 1.0, (problem.hi - problem.lo) / 10.0)

    def x(self, u: np.ndarray) -> np.ndarray:
        """The design x of the scaled variables ``u``."""
        u = np.asarray(u, dtype=float)
        with np.errstate(over="ignore"):
            x = np.where(
                self.logvar, self.x0 * np.exp(np.where(self.logvar, u, 0.0)), self.x0 + u * self.sigma
            )
        return self.p.clip(x)

    def u(self, x: np.ndarray) -> np.ndarray:
        """The scaled variables u of the design ``x``."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(
                self.logvar, np.log(np.where(self.logvar, x / self.x0, 1.0)), (x - self.x0) / self.sigma
            )

    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The (lower, upper) bounds of u: the problem's bounds scaled."""
        return self.u(self.p.lo), self.u(self.p.hi)


def excess_vector(problem: Problem, x: np.ndarray) -> np.ndarray:
    """Every condition's excess, flattened (condition-major); a lost margin is :data:`LOST`."""
    h = problem.excess_rows(x).ravel()
    return np.where(np.isfinite(h), h, LOST)


def excess_jacobian(problem: Problem, scaling: Scaling, u: np.ndarray, step: float) -> np.ndarray:
    """d(excess_vector)/du by forward differences of ``step`` (backward at an upper bound). Per
    condition, a column whose perturbed point has other crossings than the base point (a margin that
    jumped) is taken backward instead, or set to zero if both sides change: the Jacobian describes the
    branch the iterate is on."""
    u = np.asarray(u, dtype=float)
    _, u_hi = scaling.u_bounds()
    steps = np.where(u + step > u_hi, -step, step)
    x = scaling.x(u)
    base_m = problem.margins_rows(x)
    base_h = problem.excess_rows(x)
    n_c, n_m = base_h.shape
    sig = [crossing_signature(m) for m in base_m]
    J = np.zeros((n_c, n_m, scaling.n))
    for i in range(scaling.n):
        uf = u.copy()
        uf[i] += steps[i]
        ub = u.copy()
        ub[i] -= steps[i]
        xf = scaling.x(uf)
        fm, fh = problem.margins_rows(xf), problem.excess_rows(xf)
        back = None
        for c in range(n_c):
            if crossing_signature(fm[c]) == sig[c] and np.all(np.isfinite(fh[c])):
                J[c, :, i] = (fh[c] - base_h[c]) / steps[i]
                continue
            if back is None:
                xb = scaling.x(ub)
                back = problem.margins_rows(xb), problem.excess_rows(xb)
            bm, bh = back
            if crossing_signature(bm[c]) == sig[c] and np.all(np.isfinite(bh[c])):
                J[c, :, i] = (base_h[c] - bh[c]) / steps[i]
    return J.reshape(n_c * n_m, scaling.n)


def qp_step(
    p: np.ndarray,
    J: np.ndarray,
    g: np.ndarray,
    A: np.ndarray,
    Bm: np.ndarray,
    d_lo: np.ndarray,
    d_hi: np.ndarray,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, bool]:
    """min t + ½dᵀBd  s.t.  t ≥ p_w + J_w·d,  g + A·d ≥ 0,  d_lo ≤ d ≤ d_hi.
    Returns (d, model value, peak multipliers λ, margin multipliers μ, solved)."""
    n, W, m = J.shape[1], J.shape[0], A.shape[0]
    Cp = np.hstack([-J, np.ones((W, 1))])
    Cm = np.hstack([A, np.zeros((m, 1))])
    cons = [
        {
            "type": "ineq",
            "fun": lambda v: np.concatenate([Cp @ v - p, Cm @ v + g]),
            "jac": lambda v: np.vstack([Cp, Cm]),
        }
    ]
    v0 = np.concatenate([np.zeros(n), [float(np.max(p))]])
    res = minimize(
        lambda v: v[-1] + 0.5 * v[:-1] @ Bm @ v[:-1],
        v0,
        jac=lambda v: np.concatenate([Bm @ v[:-1], [1.0]]),
        method="SLSQP",
        bounds=Bounds(np.concatenate([d_lo, [-np.inf]]), np.concatenate([d_hi, [np.inf]])),
        constraints=cons,
        options={"maxiter": 200, "ftol": 1e-12},
    )
    v = res.x
    d = np.clip(v[:-1], d_lo, d_hi)
    mult = np.asarray(getattr(res, "multipliers", np.zeros(W + m)), dtype=float)
    if mult.size != W + m:
        mult = np.zeros(W + m)
    value = float(np.max(p + J @ d) + 0.5 * d @ Bm @ d)
    return d, value, np.maximum(mult[:W], 0.0), np.maximum(mult[W:], 0.0), bool(res.success)


def damped_bfgs(Bm: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Powell's damped BFGS update: stays positive definite whatever the sign of sᵀy."""
    Bs = Bm @ s
    sBs = float(s @ Bs)
    if sBs <= 1e-16:
        return Bm
    sy = float(s @ y)
    theta = 1.0 if sy >= 0.2 * sBs else 0.8 * sBs / (sBs - sy)
    r = theta * y + (1.0 - theta) * Bs
    return Bm - np.outer(Bs, Bs) / sBs + np.outer(r, r) / float(s @ r)
