"""The study's linear optimiser: a bounded variant of the simplex method (spec §5), as a pure unit.

Problem::

    minimise  c·z   subject to  E·z = b,  lo ≤ z ≤ up

started from a *feasible* point ``z0`` (E·z0 = b) and a basis ``B`` of ``m = rows(E)`` column indices
with E_B non-singular. Non-basic variables may start anywhere inside their bounds (the ACLDT starts
every call at the current design, not at a vertex); from then on they only move to a bound.

One exchange (the study's words in quotes):

* for every non-basic j the *cost gradient* ``d_j = c_j − c_B·E_B⁻¹·E_j`` (with the ACLDT's
  ``E = A``, ``c = (dcdx, c_i)``: "dcdx·(−A⁻¹a_i) + c_i", the change of cost when j moves and the
  basic variables move to hold the constraints);
* j can move up if d_j < 0 and it is below its upper bound, down if d_j > 0 and above its lower;
* its step is the largest that keeps every basic variable within its bounds ("drives one basic
  variable to its upper or lower bound (not to zero)") or that takes j to its own bound;
* "invite the most beneficial one": the candidate whose full step lowers the linear cost most,
  ``|d_j|·step`` (the study does not say how "beneficial" is measured; the full-step improvement is
  independent of the variables' units, where |d_j| alone is not). Ties, and a choice among
  degenerate (zero-step) candidates only, go to the smallest index (Bland's rule, no cycling);
* the basic variable that reaches its bound leaves the basis and stays at that bound; if j reaches
  its own bound first, j stays non-basic there (a bound flip);
* ``verify(z)`` (optional, the ACLDT's full frequency run) is called after every exchange that moves
  z; if it returns False the exchange is undone and j is not invited again in this call.

The loop stops when no non-basic variable can lower the cost (``optimal``: for a linear problem the
simplex optimum — tested against :func:`scipy.optimize.linprog`), when every remaining candidate was
refused by ``verify`` (``refused``), or after ``max_pivots`` exchanges.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Exchange:
    """One exchange of the LP: the entering and leaving variable (None: a bound flip), the
    direction, the step, the entering variable's cost gradient d_j and whether ``verify`` accepted it."""
    entering: int
    leaving: int | None  # None: a bound flip (the entering variable reached its own bound)
    direction: int  # +1 up, −1 down
    step: float
    cost_gradient: float  # d_j
    accepted: bool


@dataclass
class LPResult:
    """The LP's end point ``z``, its basis, how it stopped (``status``) and every exchange tried."""
    z: np.ndarray
    basis: list[int]
    status: str  # "optimal" | "refused" | "max_pivots" | "unbounded"
    exchanges: list[Exchange] = field(default_factory=list)


def cost_gradients(c: np.ndarray, E: np.ndarray, basis: Sequence[int]) -> np.ndarray:
    """d = c − Eᵀ·y with E_Bᵀ·y = c_B: the reduced cost of every column (zero on the basis)."""
    B = list(basis)
    y = np.linalg.solve(E[:, B].T, c[B])
    d = c - E.T @ y
    d[B] = 0.0
    return d


def basic_solution(E: np.ndarray, b: np.ndarray, basis: Sequence[int], z_nonbasic: np.ndarray) -> np.ndarray:
    """z with the non-basic entries of ``z_nonbasic`` and the basic ones solving E·z = b."""
    z = np.array(z_nonbasic, dtype=float)
    B = list(basis)
    z[B] = 0.0
    z[B] = np.linalg.solve(E[:, B], b - E @ z)
    return z


@dataclass(frozen=True)
class _Move:
    j: int
    direction: int
    step: float
    leave: int | None  # position in the basis of the variable that reaches its bound
    dzb: np.ndarray  # change of the basic variables per unit step


def _ratio_test(
    E: np.ndarray,
    EB: np.ndarray,
    B: list[int],
    z: np.ndarray,
    lo: np.ndarray,
    up: np.ndarray,
    j: int,
    direction: int,
) -> _Move:
    """The largest step of j in ``direction`` keeping j and every basic variable within bounds;
    ties go to the basic variable of smallest index."""
    dzb = -direction * np.linalg.solve(EB, E[:, j])
    step = (up[j] - z[j]) if direction > 0 else (z[j] - lo[j])
    leave = None
    for k, i in enumerate(B):
        if dzb[k] > 1e-14:
            t = (up[i] - z[i]) / dzb[k]
        elif dzb[k] < -1e-14:
            t = (lo[i] - z[i]) / dzb[k]
        else:
            continue
        t = max(t, 0.0)
        if t < step or (t == step and leave is not None and i < B[leave]):
            step, leave = t, k
    return _Move(j, direction, float(step), leave, dzb)


def bounded_simplex(
    c: np.ndarray,
    E: np.ndarray,
    z0: np.ndarray,
    lo: np.ndarray,
    up: np.ndarray,
    basis: Sequence[int],
    verify: Callable[[np.ndarray], bool] | None = None,
    max_pivots: int | None = None,
    tol: float = 1e-10,
) -> LPResult:
    """Minimise c·z over E·z = E·z0, lo ≤ z ≤ up from the feasible ``z0`` and ``basis``."""
    c = np.asarray(c, dtype=float)
    E = np.atleast_2d(np.asarray(E, dtype=float))
    lo = np.asarray(lo, dtype=float)
    up = np.asarray(up, dtype=float)
    z = np.clip(np.array(z0, dtype=float), lo, up)
    m, n = E.shape
    B = [int(i) for i in basis]
    if len(B) != m or len(set(B)) != m:
        raise ValueError(f"basis needs {m} distinct columns, got {B}")
    if np.linalg.matrix_rank(E[:, B]) < m:
        raise ValueError(f"basis {B} is singular")
    max_pivots = 4 * (n + m) if max_pivots is None else max_pivots
    ctol = tol * max(1.0, float(np.max(np.abs(c))))
    span = np.where(np.isfinite(up - lo), up - lo, 1.0)
    ztol = 1e-12 * np.maximum(1.0, np.abs(span))
    refused: set[int] = set()
    log: list[Exchange] = []
    status = "max_pivots"
    for _ in range(max_pivots):
        EB = E[:, B]
        d = cost_gradients(c, E, B)
        moves = []
        for j in range(n):
            if j in B or j in refused:
                continue
            if d[j] < -ctol and z[j] < up[j] - ztol[j]:
                moves.append(_ratio_test(E, EB, B, z, lo, up, j, 1))
            elif d[j] > ctol and z[j] > lo[j] + ztol[j]:
                moves.append(_ratio_test(E, EB, B, z, lo, up, j, -1))
        if not moves:
            status = "refused" if refused else "optimal"
            break
        # the most beneficial: largest full-step decrease of the linear cost; smallest index on ties
        # (so among degenerate, zero-step candidates only, Bland's rule)
        mv = max(moves, key=lambda mv: (abs(d[mv.j]) * mv.step, -mv.j))
        if not np.isfinite(mv.step):
            status = "unbounded"
            break
        j, B_leave = mv.j, (None if mv.leave is None else B[mv.leave])
        znew = z.copy()
        znew[j] += mv.direction * mv.step
        znew[B] += mv.step * mv.dzb
        if mv.leave is not None:  # land exactly on the bound the leaving variable reached
            znew[B_leave] = up[B_leave] if mv.dzb[mv.leave] > 0 else lo[B_leave]
        else:
            znew[j] = up[j] if mv.direction > 0 else lo[j]
        znew = np.clip(znew, lo, up)
        ok = mv.step == 0.0 or verify is None or bool(verify(znew))
        log.append(Exchange(j, B_leave, mv.direction, mv.step, float(d[j]), ok))
        if not ok:
            refused.add(j)
            continue
        z = znew
        if mv.leave is not None:
            B[mv.leave] = j
    return LPResult(z=z, basis=B, status=status, exchanges=log)
