"""The study's Automated Control Loop Design Tool (spec §5), faithfully: major and minor loops, the
inner loop, the bounded simplex with exchanges, the minor-loop acceptance rule and the termination
rule. Each rule is a small unit here (docs/optimizer.md maps every spec sentence to its code).

The linear optimiser works in *scaled* variables u = Δx / scale(x) (a relative change; the MLPL
bounds and the 5 % cap are relative, so the simplex sees O(1) numbers) and on the margins' *excess*
h = sign·(G − C) (positive on the good side). Its constraint rows are

    Hs·u − s = −h0,    s = the new excess,

one slack s_m per margin. ``constraints="inequality"`` (default) lets s_m ≥ 0 grow freely: a margin
must *meet* its constraint (the spec's rule is one-sided). ``constraints="equality"`` bounds s_m
between 0 and its current value: margins are driven onto their constraints, as the study's
ΔM = constraint − margin reads literally. Augmented index j < n is design variable j, n + m is the
slack of margin m; the basis (one column per constraint) persists across calls and major loops.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from itertools import combinations
from typing import Any

import numpy as np

from ..analysis.cases import constraints_text
from ..errors import DesignError, OptionsError, check_option
from .lp import LPResult, bounded_simplex
from .methods import ObservedHistory
from .problem import Point, Problem, Result, Sensitivities, format_row, history_entry
from .trace import ACCEPTED, FEWER_MET, NOT_LOWER, major_row, minor_row

Logger = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


#: the initial basis of one run: "conditioned" is the study's rule as this project reads spec §5
#: (docs/optimizer.md, "ACLDT as the study ran it"); "data" the per-case bases of acldt.toml
BASIS_RULES = ("conditioned", "data")
#: how many runs: "single" (the study's tool: one run from the rule's basis) or "every" (the project's
#: extension, choice 13: one run from every admissible initial basis, the best final kept)
SEARCHES = ("single", "every")
STUDY_BASIS_RULE = "conditioned"


@dataclass(frozen=True)
class AcldtOptions:
    """The ACLDT's settings (spec §5): major and minor loops, the Minor Loop Percentage Limit, the
    finite-difference perturbation, the inner loop, and the choices the spec leaves open (marked open)."""
    max_major: int = 30
    n_minor: int = 6  # up to six minor loops per major loop
    mlpl_start: float = 0.02  # Minor Loop Percentage Limit: 2 % ...
    mlpl_step: float = 0.01  # ... + 1 % per minor loop ...
    mlpl_max: float = 0.07  # ... up to 7 %
    perturbation: float = 0.015  # 1.5 % finite-difference perturbation
    inner_iterations: int = 4  # inner loop: at most 4 iterations per call
    inner_cap: float = 0.05  # each inner-loop increment capped at 5 % of the variable
    improvement_tol: float = 0.0  # (open) stop when a major loop (all met twice) does not lower Max α
    constraints: str = "inequality"  # (open) "inequality" (met = one-sided) or "equality"
    basis_rule: str = STUDY_BASIS_RULE  # (open) the initial basis of a run: "conditioned" (the study's rule:
    # the best-conditioned A, the load-relief gains outside) or "data" (acldt.toml's per-case basis)
    search: str = "single"  # "single" (the study's tool: one run) or "every" (the project's extension:
    # one run from every admissible initial basis, the best final kept; choice 13)
    equal_not_lower: str = "keep"  # (open) a minor loop with an equal count and no lower cost: "keep" or "restore"
    inner_target: str = "constraint"  # (open) the inner loop restores margins to their "constraint" or error "range"

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, allowed: str) -> None:
            check_option("AcldtOptions", name, getattr(self, name), ok, allowed)

        check("constraints", self.constraints in ("inequality", "equality"), "'inequality' or 'equality'")
        check("basis_rule", self.basis_rule in BASIS_RULES,
              "'conditioned' or 'data' (the search over every basis is search='every')")
        check("search", self.search in SEARCHES, "'single' or 'every'")
        check("basis_rule", self.search == "single" or self.basis_rule == STUDY_BASIS_RULE,
              "left at its default with search='every' (that search starts from every admissible basis)")
        check("equal_not_lower", self.equal_not_lower in ("restore", "keep"), "'restore' or 'keep'")
        check("inner_target", self.inner_target in ("range", "constraint"), "'range' or 'constraint'")
        for name in ("max_major", "n_minor", "inner_iterations"):
            v = getattr(self, name)
            check(name, isinstance(v, int) and not isinstance(v, bool) and v >= 1, "a whole number of at least 1")
        for name in ("mlpl_start", "mlpl_max", "perturbation", "inner_cap"):
            v = getattr(self, name)
            check(name, isinstance(v, (int, float)) and 0.0 < v < 1.0, "a fraction in (0, 1)")
        check("mlpl_step", 0.0 <= self.mlpl_step < 1.0, "a fraction in [0, 1)")
        check("mlpl_max", self.mlpl_max >= self.mlpl_start, f"at least mlpl_start ({self.mlpl_start:g})")
        check("improvement_tol", 0.0 <= self.improvement_tol < 1.0, "a fraction in [0, 1)")


# --- the termination rule -------------------------------------------------------------------------


class Termination:
    """Spec §5 step 4, fed one major loop's final cost at a time.

    ``update`` returns ``"continue"``, ``"converged"`` (all constraints met in this and the previous
    major loop and the relative improvement is below the criterion, not a rise) or ``"revert"`` (the
    cost rose for two consecutive major loops: go back to the best solution and stop). One rise is
    allowed, a chance to leave a local minimum.
    """

    def __init__(self, improvement_tol: float):
        self.tol = improvement_tol
        self.prev_cost: float | None = None
        self.prev_all_met = False
        self.rises = 0

    def update(self, cost: float, all_met: bool) -> str:
        """Take one major loop's final ``cost`` (Max α, deg) and whether it met every constraint;
        return ``"continue"``, ``"converged"`` or ``"revert"``."""
        prev, prev_met = self.prev_cost, self.prev_all_met
        self.prev_cost, self.prev_all_met = cost, all_met
        if prev is None:
            return "continue"
        rose = cost > prev
        self.rises = self.rises + 1 if rose else 0
        if self.rises >= 2:
            return "revert"
        if not rose and all_met and prev_met:
            improvement = (
                (prev - cost) / abs(prev)
                if prev not in (0.0, math.inf)
                else (0.0 if cost == prev else math.inf)
            )
            if improvement < self.tol:
                return "converged"
        return "continue"


def minor_accept(n_met_old: int, cost_old: float, n_met_new: int, cost_new: float) -> bool:
    """The minor-loop acceptance rule: continue if the number of met constraints rose, or stayed
    equal with a lower cost. Otherwise (it fell — or, a choice the spec leaves open, it stayed equal
    without a lower cost) restore the previous minor loop's X and leave the minor loop."""
    if n_met_new != n_met_old:
        return n_met_new > n_met_old
    return cost_new < cost_old


# --- the inner loop -------------------------------------------------------------------------------


def met_within(h: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """The spec's rule on the excess: met when h + range ≥ 0 (nan: not met)."""
    with np.errstate(invalid="ignore"):
        return (h + ranges >= -1e-12) & np.isfinite(h)


def on_target(h: np.ndarray, ranges: np.ndarray, mode: str) -> np.ndarray:
    """The inner loop's convergence test: met (inequality) or within ±range of the constraint
    (equality: ΔM = constraint − margin drives every margin onto its constraint)."""
    if mode == "inequality":
        return met_within(h, ranges)
    with np.errstate(invalid="ignore"):
        return (np.abs(h) <= ranges + 1e-12) & np.isfinite(h)


def slack_values(h: np.ndarray, mode: str) -> np.ndarray:
    """Where each non-basic slack is held: a met margin where it is (inequality; in equality mode on
    its constraint), a violated one on its constraint (ΔM = constraint − margin)."""
    return np.maximum(h, 0.0) if mode == "inequality" else np.zeros_like(h)


def _pivot_out_slacks(Hs: np.ndarray, basis: list[int], bad: np.ndarray, usable: np.ndarray) -> list[int]:
    """Replace each basic slack of a margin outside its range by the non-basic usable design variable
    with the largest pivot, so the inner loop's design moves correct that margin."""
    m, n = Hs.shape
    E = np.hstack([Hs, -np.eye(m)])
    B = list(basis)
    for k, j in enumerate(list(B)):
        if j < n or not bad[j - n]:
            continue
        W = np.linalg.solve(E[:, B], E[:, :n])  # E_B⁻¹·E_j for every design column
        cands = [(abs(W[k, i]), i) for i in range(n) if i not in B and usable[i]]
        if cands:
            piv, i = max(cands)
            if piv > 1e-9:
                B[k] = i
    return B


@dataclass
class InnerLog:
    """What one call's inner loop did: its iterations, the excess h at its start and end, and the
    error ranges it loosened (margin index → range) for the call."""
    iterations: int = 0
    h_start: np.ndarray = field(default_factory=lambda: np.zeros(0))
    h_end: np.ndarray = field(default_factory=lambda: np.zeros(0))
    loosened: dict[int, float] = field(default_factory=dict)


def inner_loop(
    margin_excess: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    h: np.ndarray,
    dH: np.ndarray,
    basis: list[int],
    ranges: np.ndarray,
    scale: Callable[[np.ndarray], np.ndarray],
    lo: np.ndarray,
    hi: np.ndarray,
    usable: np.ndarray,
    opts: AcldtOptions,
) -> tuple[np.ndarray, np.ndarray, list[int], np.ndarray, InnerLog]:
    """Restore the margins with the basic variables (spec §5, inner loop).

    ``dH`` is ∂h/∂x per unit x (m × n); ``margin_excess(x)`` is one full frequency run. Each
    iteration solves A·ΔX_B = ΔM over the basis (A = the basic columns, slack columns −e_m),
    ΔM = constraint − margin for the margins outside their ranges (the others held), scales the step
    so no increment exceeds ``inner_cap`` of its variable (the direction of the Newton step is kept:
    clipping increments one by one would push the margins already on target off it), clips to the
    absolute bounds and re-evaluates the true margins. At most ``inner_iterations``; a margin still
    not met afterwards gets its range loosened to its current error for this call (only a violated
    margin needs it: the exchanges are verified with the spec's one-sided rule).
    Returns (x, h, basis, ranges for this call, log).
    """
    m, n = dH.shape
    mode = opts.constraints
    log = InnerLog(h_start=h.copy())
    r = ranges.astype(float).copy()
    B = list(basis)
    target = r if opts.inner_target == "range" else np.zeros_like(r)

    def merit(hh: np.ndarray) -> tuple[int, float]:
        """Margins outside their ranges, then the summed deficit below the constraints in ranges."""
        if not np.all(np.isfinite(hh)):
            return (m + 1, math.inf)
        return (int(np.sum(~met_within(hh, r))), float(np.sum(np.maximum(-hh, 0.0) / np.maximum(r, 1e-9))))

    best = (merit(h), x, h)
    for _ in range(opts.inner_iterations):
        ok = on_target(h, target, mode)
        if ok.all() or not np.all(np.isfinite(h)):
            break
        S = scale(x)
        Hs = dH * S[None, :]
        if mode == "inequality":
            B = _pivot_out_slacks(Hs, B, ~ok, usable)
        E = np.hstack([Hs, -np.eye(m)])
        t = slack_values(h, mode)
        rhs = -h.copy()
        for mm in range(m):
            if n + mm not in B:
                rhs[mm] += t[mm]
        try:
            zb = np.linalg.solve(E[:, B], rhs)
        except np.linalg.LinAlgError:
            break
        du = np.zeros(n)
        for k, j in enumerate(B):
            if j < n:
                du[j] = zb[k]
        big = float(np.max(np.abs(du))) if du.size else 0.0
        if big > opts.inner_cap:
            du *= opts.inner_cap / big
        x_new = np.minimum(np.maximum(x + du * S, lo), hi)
        if np.array_equal(x_new, x):
            break
        x = x_new
        h = margin_excess(x)
        log.iterations += 1
        if opts.inner_target == "constraint" and merit(h) < best[0]:
            best = (merit(h), x, h)
    if opts.inner_target == "constraint":
        _, x, h = best  # the best iterate: an inner loop that diverges does not damage the design
    for mm in np.flatnonzero(~met_within(h, r)):
        if math.isfinite(h[mm]):
            r[mm] = -h[mm]
            log.loosened[int(mm)] = float(r[mm])
    log.h_end = h.copy()
    return x, h, B, r, log


LOAD_RELIEF_GAINS = ("kv_lr", "kd_lr")  # always non-basic at the start (spec §5)


def _basis_quality(dH_scaled: np.ndarray, cols: Sequence[int]) -> float:
    """The smallest singular value of the basis columns: how well A⁻¹·ΔM is determined."""
    return float(np.linalg.svd(dH_scaled[:, list(cols)], compute_uv=False)[-1])


def _basis_candidates(names: Sequence[str], m: int, usable: np.ndarray) -> list[tuple[int, ...]]:
    cands = [i for i, nm in enumerate(names) if nm not in LOAD_RELIEF_GAINS and usable[i]]
    if len(cands) < m:
        bad = [nm for i, nm in enumerate(names) if not usable[i]]
        raise DesignError(f"the starting design has {len(cands)} usable design variables, the ACLDT's basis needs "
                          f"{m}: perturbing {', '.join(bad) or 'none'} gives a margin without a crossing or a "
                          "non-finite cost (a cancelled pole-zero pair, zero = pole1, does that); start from another "
                          "design")
    return list(combinations(cands, m))


def conditioned_basis(names: Sequence[str], dH_scaled: np.ndarray, usable: np.ndarray) -> list[int]:
    """The initial basis by rule: of the design variables other than the load-relief gains, the
    set of one per constraint whose scaled margin sensitivities (A, per relative change) have the
    largest smallest singular value — the basis whose inner-loop step A⁻¹·ΔM is best determined.
    Ties go to the first set in index order."""
    best, best_q = None, -1.0
    for cols in _basis_candidates(names, dH_scaled.shape[0], usable):
        q = _basis_quality(dH_scaled, cols)
        if q > best_q * (1 + 1e-9):
            best, best_q = list(cols), q
    assert best is not None
    return best


def admissible_bases(names: Sequence[str], dH_scaled: np.ndarray, usable: np.ndarray) -> list[list[int]]:
    """Every initial basis the rule "every" starts from: each set of one design variable per
    constraint, the load-relief gains outside (spec §5), whose A is not singular (smallest singular
    value above 1e-9 of the best set's), best-conditioned first (ties in index order)."""
    sets = _basis_candidates(names, dH_scaled.shape[0], usable)
    q = [_basis_quality(dH_scaled, c) for c in sets]
    top = max(q)
    order = sorted(range(len(sets)), key=lambda k: -q[k])
    return [list(sets[k]) for k in order if q[k] > 1e-9 * top]


# --- one call of the linear optimiser -------------------------------------------------------------


def lp_bounds(
    x0: np.ndarray, S: np.ndarray, mlpl: float, lo: np.ndarray, hi: np.ndarray, usable: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of u = Δx/S: x_up = min(absx_up, x·(1+MLPL)), x_lo = max(absx_lo, x/(1+MLPL)) (spec),
    taken on the magnitude for a negative x and with S = max(|x|, floor) for a small one."""
    pos = x0 >= 0
    u_up = np.where(pos, mlpl, mlpl / (1 + mlpl))
    u_lo = np.where(pos, -mlpl / (1 + mlpl), -mlpl)
    u_up = np.minimum(u_up, (hi - x0) / S)
    u_lo = np.maximum(u_lo, (lo - x0) / S)
    u_up = np.where(usable, np.maximum(u_up, 0.0), 0.0)
    u_lo = np.where(usable, np.minimum(u_lo, 0.0), 0.0)
    return u_lo, u_up


def _repair_basis(E: np.ndarray, basis: list[int]) -> list[int]:
    """Keep the basis if E_B is well conditioned; otherwise swap columns in greedily (largest gain in
    the smallest singular value) until it is."""
    B = list(basis)
    m, N = E.shape

    def quality(cols: list[int]) -> float:
        return float(np.linalg.svd(E[:, cols], compute_uv=False)[-1])

    for _ in range(m):
        if quality(B) > 1e-8:
            return B
        best = (quality(B), None, None)
        for k in range(m):
            for j in range(N):
                if j in B:
                    continue
                trial = B.copy()
                trial[k] = j
                q = quality(trial)
                if q > best[0]:
                    best = (q, k, j)
        if best[1] is None:
            break
        B[best[1]] = best[2]
    return B


@dataclass
class CallLog:
    """What one minor-loop call did: its MLPL, its inner loop, the LP's result (None if not run),
    the number of exchanges verified by a frequency run, and the design bounds hit."""
    mlpl: float
    inner: InnerLog
    lp: LPResult | None
    verified: int
    bounds_hit: dict[int, str] = field(default_factory=dict)  # design variable → "MLPL up" etc.


def bounds_hit(u: np.ndarray, u_lo: np.ndarray, u_up: np.ndarray, x0: np.ndarray, S: np.ndarray,
               lo: np.ndarray, hi: np.ndarray) -> dict[int, str]:
    """Which bound each design variable of the LP's solution sits on: the step limit ("MLPL up",
    "MLPL down") or the absolute bound ("absx_up", "absx_lo"); variables strictly inside are left out."""
    out: dict[int, str] = {}
    for i in range(len(u)):
        tol = 1e-9 * max(1.0, abs(u_up[i] - u_lo[i]))
        if u_up[i] > u_lo[i] and u[i] >= u_up[i] - tol:
            out[i] = "absx_up" if x0[i] + u[i] * S[i] >= hi[i] - 1e-12 * max(1.0, abs(hi[i])) else "MLPL up"
        elif u_up[i] > u_lo[i] and u[i] <= u_lo[i] + tol:
            out[i] = "absx_lo" if x0[i] + u[i] * S[i] <= lo[i] + 1e-12 * max(1.0, abs(lo[i])) else "MLPL down"
    return out


def linear_optimiser(
    problem: Problem, point: Point, sens: Sensitivities, basis: list[int], mlpl: float, opts: AcldtOptions
) -> tuple[np.ndarray, list[int], CallLog]:
    """One call: the inner loop, then the bounded simplex about the restored X within the MLPL bounds,
    every exchange verified by a full frequency run. Returns (new X, basis, log)."""
    m, n = len(problem.margins), len(problem.names)
    mode = opts.constraints
    dH = problem.sign[:, None] * sens.dG
    x, h, B, r, ilog = inner_loop(
        lambda xx: problem.frequency(xx).h,
        point.x.copy(),
        point.h.copy(),
        dH,
        list(basis),
        problem.ranges,
        problem.scale,
        problem.lo,
        problem.hi,
        sens.usable,
        opts,
    )
    if not np.all(np.isfinite(h)):
        return x, B, CallLog(mlpl, ilog, None, 0)
    S = problem.scale(x)
    Hs = dH * S[None, :]
    E = np.hstack([Hs, -np.eye(m)])
    c = np.concatenate([sens.dZ * S, np.zeros(m)])
    u_lo, u_up = lp_bounds(x, S, mlpl, problem.lo, problem.hi, sens.usable)
    s_lo = np.minimum(h, 0.0)
    s_up = np.full(m, np.inf) if mode == "inequality" else np.maximum(h, 0.0)
    lo = np.concatenate([u_lo, s_lo])
    up = np.concatenate([u_up, s_up])
    z0 = np.concatenate([np.zeros(n), h])
    B = _repair_basis(E, B)
    n_verified = 0
    x0 = x

    def to_x(z: np.ndarray) -> np.ndarray:
        return problem.clip(x0 + z[:n] * S)

    def verify(z: np.ndarray) -> bool:
        nonlocal n_verified
        n_verified += 1
        return bool(met_within(problem.frequency(to_x(z)).h, r).all())

    res = bounded_simplex(c, E, z0, lo, up, B, verify=verify)
    hit = bounds_hit(res.z[:n], u_lo, u_up, x0, S, problem.lo, problem.hi)
    return to_x(res.z), res.basis, CallLog(mlpl, ilog, res, n_verified, hit)


# --- major and minor loops ------------------------------------------------------------------------


def _met_count(problem: Problem, p: Point) -> int:
    """Constraints met, with a diverged transient counted below any design (−1): margins inside
    their bands do not prove stability (a loop can meet all five and still diverge)."""
    return p.n_met(problem) if p.cost is not None and math.isfinite(p.cost) else -1


def _rank(problem: Problem, p: Point) -> tuple[int, float]:
    """Order of merit: more constraints met first, then lower Max α."""
    return (-_met_count(problem, p), p.cost if p.cost is not None else math.inf)


def _fmt_vec(v: Sequence[float], fmt: str = "{:.4g}") -> str:
    return "[" + " ".join(fmt.format(a) for a in v) + "]"


def _describe_call(problem: Problem, call: CallLog) -> list[str]:
    names = list(problem.names) + [f"s_{m}" for m in problem.margins]
    out = []
    il = call.inner
    if il.iterations:
        out.append(
            f"      inner loop: {il.iterations} iteration(s), excess {_fmt_vec(il.h_start, '{:+.3f}')} -> "
            f"{_fmt_vec(il.h_end, '{:+.3f}')}"
        )
    for mm, rr in il.loosened.items():
        out.append(
            f"      inner loop: {problem.margins[mm].upper()} range loosened to {rr:.3f} for this call"
        )
    if call.lp is not None:
        for e in call.lp.exchanges:
            what = "bound flip" if e.leaving is None else f"{names[e.leaving]} leaves"
            out.append(
                f"      exchange: {names[e.entering]} {'up' if e.direction > 0 else 'down'} "
                f"(cost gradient {e.cost_gradient:+.4g}, step {e.step:.4g}), {what}"
                f"{'' if e.accepted else ' -- margins broken, undone'}"
            )
        out.append(
            f"      LP: {call.lp.status}; basis {[names[j] for j in call.lp.basis]}; "
            f"{call.verified} verification run(s)"
        )
    return out


def run_acldt(
    problem: Problem,
    x0: np.ndarray | None = None,
    options: AcldtOptions = AcldtOptions(),
    basis: Sequence[str] | None = None,
    progress: Logger = _quiet,
    log: Logger = _quiet,
    history: list[dict] | None = None,
    starts_map: StartsMap | None = None,
) -> Result:
    """Optimise ``problem`` from ``x0`` (default: the published initial point) with the ACLDT;
    the trace rows are appended to ``history`` (default: a new list). By default (``search="single"``)
    one run, as the study ran its tool, from ``basis`` or the rule's basis (``basis_rule``; default the
    study's rule, "conditioned"). With ``search="every"`` (and no ``basis`` given) the project's
    extension: one run from every admissible initial basis, the best final kept
    (:func:`run_every_basis`; ``starts_map``: its runs as tasks, e.g. on Dask, the same result).
    ``result.extra["search"]`` names the search (:func:`search_json`)."""
    if basis is None and options.search == "every":
        return run_every_basis(problem, x0, options, progress=progress, log=log, history=history,
                               starts_map=starts_map)
    if starts_map is not None:
        raise OptionsError("starts_map runs the starts of search='every' as tasks; one run has one start")
    return _run_one(problem, x0, options, basis, progress, log, history)


def search_label(name: str, basis_rule: str | None = None, runs: int = 1, given_basis: bool = False) -> str:
    """How a result names its search: ``single (study basis rule: ...)`` or ``every (project extension:
    N bases, best kept)``."""
    if name == "every":
        return f"every (project extension: {runs} bases, best kept)"
    if given_basis:
        return "single (a given initial basis)"
    if basis_rule == "data":
        return "single (acldt.toml's per-case basis, chosen by trial runs)"
    return "single (study basis rule: one run from the best-conditioned basis, KV_LR and KD_LR outside)"


def search_json(name: str, *, basis_rule: str | None, initial_basis: Sequence[str], runs: int,
                major_loops: int, given_basis: bool = False, **more: Any) -> dict[str, Any]:
    """The ``search`` key of an ACLDT result: its name and label, whether it is the project's extension
    (not the study's tool), the initial basis of the returned run, the number of runs and the returned
    run's major loops (``more``: the every-basis search's own keys)."""
    return {"name": name, "label": search_label(name, basis_rule, runs, given_basis),
            "project_extension": name == "every", "basis_rule": basis_rule,
            "initial_basis": list(initial_basis), "runs": runs, "major_loops": major_loops, **more}


def start_bases(problem: Problem, x: np.ndarray, rel: float = AcldtOptions.perturbation) -> list[list[int]]:
    """:func:`admissible_bases` at ``x``: its first linearisation (``rel`` perturbations), scaled."""
    pt = problem.frequency(x)
    sens = problem.sensitivities(pt, rel=rel)
    dH = problem.sign[:, None] * sens.dG * problem.scale(pt.x)[None, :]
    return admissible_bases(list(problem.names), dH, sens.usable)


#: runs the starts of a search elsewhere: ``starts_map(fn, shared, items)`` yields ``(i, fn(shared, items[i]))``
#: for every i, in any order (:func:`acldt_opt.cluster.completed` on a Dask client); None: one after the other here
StartsMap = Callable[[Callable[[Any, Any], Any], Any, Sequence[Any]], Iterable[tuple[int, Any]]]


def run_every_basis(
    problem: Problem,
    x0: np.ndarray | None = None,
    options: AcldtOptions = AcldtOptions(),
    progress: Logger = _quiet,
    log: Logger = _quiet,
    history: list[dict] | None = None,
    starts_map: StartsMap | None = None,
) -> Result:
    """The ACLDT's global step (docs/optimizer.md choice 13): linearise at the start, then one whole
    ACLDT run from each admissible initial basis (:func:`admissible_bases`, best-conditioned first)
    and keep the best final (more constraints met first, then the lowest Max α: the order a run keeps
    its own best by; ties to the better-conditioned start). The basis is the
    open choice the study calls engineering judgement and names as a weakness; the runs from
    different bases end in different local minima, so trying every one is the rule.

    The result is the chosen run's (its trace, history and stop reason); its evaluations and wall
    time are the whole search's; ``extra["basis_starts"]`` lists every start's basis and outcome and
    ``extra["chosen_basis_start"]`` the chosen one (1-based, in that list's order), ``extra["search"]``
    the search (:func:`search_json`: the project's extension, its runs, the chosen run's major loops, the
    major loops of all runs and the chosen run's own evaluations). The caller's ``history`` hears every
    start's rows, each tagged ``start``.

    With ``starts_map`` the runs are independent tasks (docs/optimizer.md, "The search on Dask"): each
    runs on a copy of ``problem`` and records what it says; ``progress`` hears a run's lines when it
    finishes (in the order the runs finish, then ``runs done``), ``log`` and ``history`` in the order of
    the starts once every earlier start has finished, so the result, the log and the history are the
    serial run's bit for bit."""
    one = replace(options, search="single", basis_rule=STUDY_BASIS_RULE)
    t0 = time.perf_counter()
    problem.reset()
    names = list(problem.names)
    x = problem.x0() if x0 is None else problem.clip(np.asarray(x0, dtype=float))
    bases = start_bases(problem, x, options.perturbation)
    spent = problem.count.as_dict()
    log(f"ACLDT over every admissible initial basis: {len(bases)} starts")
    starts = [[names[j] for j in cols] for cols in bases]
    if starts_map is None:
        runs = [_start_run(problem, x, one, B, k, len(starts), progress, log, history)
                for k, B in enumerate(starts, 1)]
    else:
        runs = _mapped_runs(problem, x, one, starts, starts_map, progress, log, history)
    for res in runs:
        spent = {key: spent[key] + res.evaluations[key] for key in spent}
    chosen = min(range(len(runs)), key=lambda k: _rank(problem, runs[k].final))  # a run's own order of merit
    summary = [{"basis": B, "final_max_alpha_deg": r.final.cost,
                "all_constraints_met": r.final.all_met(problem), "major_loops": len(r.history) - 1,
                "stop_reason": r.stop_reason, "evaluations": dict(r.evaluations)}
               for B, r in zip(starts, runs)]
    best = runs[chosen]
    own_evaluations = dict(best.evaluations)
    best.evaluations = spent
    best.wall_s = time.perf_counter() - t0
    search = search_json("every", basis_rule=None, initial_basis=summary[chosen]["basis"], runs=len(runs),
                         major_loops=summary[chosen]["major_loops"], chosen_run=chosen + 1,
                         major_loops_all_runs=sum(st["major_loops"] for st in summary),
                         chosen_run_evaluations=own_evaluations)
    best.extra = {"search": search, "basis_starts": summary, "chosen_basis_start": chosen + 1}
    msg = (f"best of {len(bases)} starts: start {chosen + 1} (basis {' '.join(summary[chosen]['basis'])}), "
           f"Max alpha {best.final.cost:.5f} deg, {constraints_text(best.final.met(problem))}")
    progress(msg)
    log(msg)
    return best


def _start_run(problem: Problem, x: np.ndarray, one: AcldtOptions, B: list[str], k: int, n: int,
               progress: Logger, log: Logger, history: list[dict] | None) -> Result:
    """Start ``k`` of ``n`` of the every-basis search: one whole run from basis ``B``, its progress
    lines tagged ``start k/n`` and its history rows ``start``."""
    log(f"=== start {k}/{n}: basis {B}")
    tag = f"start {k:2d}/{n}"
    own = [] if history is None else ObservedHistory(lambda row: history.append({**row, "start": k}))
    res = _run_one(problem, x, one, B, lambda line: progress(f"{tag} {line}"), log, own)
    progress(f"{tag} ended (basis {' '.join(B)}): Max alpha {res.final.cost:.5f} deg, "
             f"{constraints_text(res.final.met(problem))}, {len(res.history) - 1} major loops, {res.stop_reason}")
    return res


@dataclass(frozen=True)
class _StartTask:
    """What every start of a mapped search shares: the problem (pickled: each task runs on its own
    copy), the start, the one run's options, the number of starts and the caller's BLAS threads."""
    problem: bytes
    x: np.ndarray
    one: AcldtOptions
    n: int
    blas_threads: int | None


def _blas_threads() -> int | None:
    """This process's BLAS thread count (None where threadpoolctl finds no BLAS): one ACLDT run depends
    on it (docs/optimizer.md, "Found on the way"), so a task runs with the caller's."""
    from threadpoolctl import threadpool_info

    counts = [lib["num_threads"] for lib in threadpool_info() if lib.get("user_api") == "blas"]
    return max(counts) if counts else None


def _run_start_task(task: _StartTask, start: tuple[int, list[str]]) -> tuple[Result, list[str], list[str], list[dict]]:
    """One start of a mapped search (a task on a worker): the run, and what it said to progress, to
    the log and to the history, in order."""
    import pickle

    from threadpoolctl import threadpool_limits

    k, B = start
    said: tuple[list[str], list[str], list[dict]] = ([], [], [])
    with threadpool_limits(limits=task.blas_threads, user_api="blas"):
        res = _start_run(pickle.loads(task.problem), task.x, task.one, B, k, task.n, said[0].append,
                         said[1].append, said[2])
    res.history = list(res.history)  # a plain list: the observer stays here
    return (res, *said)


def _mapped_runs(problem: Problem, x: np.ndarray, one: AcldtOptions, starts: list[list[str]], starts_map: StartsMap,
                 progress: Logger, log: Logger, history: list[dict] | None) -> list[Result]:
    """The starts as tasks of ``starts_map``: progress as each finishes, log and history in start order."""
    import pickle

    task = _StartTask(pickle.dumps(problem), x, one, len(starts), _blas_threads())
    done: dict[int, tuple[Result, list[str], list[str], list[dict]]] = {}
    told = 0
    for i, out in starts_map(_run_start_task, task, list(enumerate(starts, 1))):
        done[i] = out
        for line in out[1]:
            progress(line)
        progress(f"runs done: {len(done)}/{len(starts)}")
        while told in done:  # the log and the history in the order of the starts, as the serial search
            for line in done[told][2]:
                log(line)
            for row in done[told][3] if history is not None else ():
                history.append(row)  # one by one: an observed history hears each
            told += 1
    return [done[i][0] for i in range(len(starts))]


def met_finals(starts: Sequence[dict]) -> list[float]:
    """The final Max α of the starts of a search (``basis_starts``) that met every constraint, sorted."""
    return sorted(st["final_max_alpha_deg"] for st in starts
                  if st["all_constraints_met"] and st["final_max_alpha_deg"] is not None)


def _run_one(
    problem: Problem,
    x0: np.ndarray | None,
    options: AcldtOptions,
    basis: Sequence[str] | None,
    progress: Logger,
    log: Logger,
    history: list[dict] | None,
) -> Result:
    """One ACLDT run from one initial basis (``basis``, or the rule's: conditioned or data); the result's
    ``extra["search"]`` names it (:func:`search_json`)."""
    opts = options
    problem.reset()
    names = list(problem.names)
    B = [names.index(v) for v in (basis or problem.setup.basis)]
    x = problem.x0() if x0 is None else problem.clip(np.asarray(x0, dtype=float))
    pt = problem.frequency(x)
    term = Termination(opts.improvement_tol)
    history = [] if history is None else history
    trace: list[dict] = []
    initial: Point | None = None
    best: Point | None = None
    stop = "max_major"
    log(
        f"ACLDT case {problem.case.number}: variables {names}; margins {list(problem.margins)}; "
        f"constraints {opts.constraints}; basis {[names[j] for j in B]}"
    )
    for k in range(1, opts.max_major + 1):
        x_start, B_start = pt.x.copy(), list(B)
        sens = problem.sensitivities(pt, rel=opts.perturbation)
        if initial is None:
            initial = Point(pt.x.copy(), pt.G.copy(), pt.h.copy(), pt.margins, pt.cost)
            best = initial
            row = history_entry(problem, 0, pt)
            history.append(row)
            progress(format_row(problem, row))
            log(format_row(problem, row))
        S = problem.scale(pt.x)
        if k == 1 and basis is None and opts.basis_rule == "conditioned":
            B = conditioned_basis(names, problem.sign[:, None] * sens.dG * S[None, :], sens.usable)
            B_start = list(B)  # the run starts from the rule's basis (a stall compares with it)
            log(f"   basis by rule (best-conditioned A, load-relief gains outside): {[names[j] for j in B]}")
        log(f"== major {k}: sensitivities per 1 % of each variable (dZ deg; dG rows {list(problem.margins)})")
        log("   dZ " + _fmt_vec(sens.dZ * S * 0.01, "{:+.5f}"))
        for mm, name in enumerate(problem.margins):
            log(f"   d{name.upper()} " + _fmt_vec(sens.dG[mm] * S * 0.01, "{:+.4f}"))
        if not sens.usable.all():
            log(
                f"   frozen this major loop (perturbed run diverged or lost a margin): "
                f"{[names[i] for i in np.flatnonzero(~sens.usable)]}"
            )
        n_acc = 0
        for i in range(opts.n_minor):
            mlpl = min(opts.mlpl_start + i * opts.mlpl_step, opts.mlpl_max)
            x_new, B_new, call = linear_optimiser(problem, pt, sens, B, mlpl, opts)
            new = problem.evaluate(x_new)
            ok = minor_accept(_met_count(problem, pt), pt.cost, _met_count(problem, new), new.cost)
            outcome = ACCEPTED if ok else (FEWER_MET if _met_count(problem, new) < _met_count(problem, pt)
                                           else NOT_LOWER)
            trace.append(minor_row(problem, k, i + 1, call, B, pt, new, sens, outcome))
            log(f"   minor {i + 1} (MLPL {100 * mlpl:.0f} %):")
            for line in _describe_call(problem, call):
                log(line)
            log(
                f"      -> Max alpha {new.cost:.5f} deg, {constraints_text(new.met(problem))}: "
                + ("accepted" if ok else "rejected, previous X restored, minor loop left")
            )
            if not ok:
                if outcome == NOT_LOWER and opts.equal_not_lower == "keep":
                    pt, B = new, B_new  # kept: the termination rule judges the major loop's rise
                break
            pt, B, n_acc = new, B_new, n_acc + 1
        row = history_entry(problem, k, pt)
        history.append(row)
        progress(format_row(problem, row))
        log(format_row(problem, row))
        if _rank(problem, pt) < _rank(problem, best):
            best = pt
        decision = term.update(pt.cost, pt.all_met(problem) and _met_count(problem, pt) >= 0)
        if decision == "continue" and np.array_equal(pt.x, x_start) and B == B_start:
            decision = "stalled"  # nothing accepted: the next major loop would repeat this one exactly
        ended = "max_major" if decision == "continue" and k == opts.max_major else decision
        trace.append(major_row(k, pt.cost, _met_count(problem, pt), ended, n_acc))
        if decision != "continue":
            stop = decision
            break
    assert initial is not None and best is not None
    log(f"stop: {stop}; best Max alpha {best.cost:.5f} deg, {constraints_text(best.met(problem))}")
    return Result(
        method="acldt",
        case=problem.case.number,
        initial=initial,
        final=best,
        evaluations=problem.count.as_dict(),
        wall_s=problem.wall(),
        history=history,
        stop_reason=stop,
        trace=trace,
        extra={"search": _one_run_search(trace, basis is not None, opts.basis_rule)},
    )


def _one_run_search(trace: Sequence[dict], given_basis: bool, rule: str) -> dict[str, Any]:
    """The ``search`` of one run (:func:`search_json`): its initial basis is its first minor loop's."""
    return search_json("single", basis_rule=None if given_basis else rule, initial_basis=trace[0]["basis"], runs=1,
                       major_loops=sum(r["minor"] is None for r in trace), given_basis=given_basis)


def run_method(problem: Problem, x0: np.ndarray | None = None, *, method: str = "acldt",
               max_major: int | None = None, progress: Logger = _quiet, log: Logger = _quiet,
               constraints: str = "inequality", basis_rule: str = STUDY_BASIS_RULE, search: str = "single",
               history: list[dict] | None = None, starts_map: StartsMap | None = None) -> Result:
    """The registry's entry point (:mod:`acldt_opt.optimize.methods`)."""
    opts = AcldtOptions(constraints=constraints, basis_rule=basis_rule, search=search,
                        **({"max_major": max_major} if max_major else {}))
    return run_acldt(problem, x0, opts, progress=progress, log=log, history=history, starts_map=starts_map)
