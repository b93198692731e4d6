"""Modern optimisers on the same evaluator: a trust-region SQP on an epigraph of the peak angle of
attack with the margins kept met at every iterate (``method="sqp"``, the default), and SciPy's
SLSQP and trust-constr on the same formulation (``"slsqp"``, ``"trust-constr"``) for comparison.

Why this shape (docs/optimizer.md has the measurements):

* **Minimax cost.** At a good design Max α has several near-equal peaks (the first overshoot, the
  wind peak, the swing after it): max|α| is not differentiable where the peak moves from one to
  another, which stalls a gradient method. The epigraph form is smooth: minimise t subject to
  t ≥ p_w(x) for every time window w, where p_w is the largest |α| in window w (0.25 s windows over
  the 5 s run). Each p_w is smooth while its peak stays inside the window.
* **A smooth model for the derivatives.** With the IMU quantised, Max α jumps by ~3·10⁻⁴ deg for
  parameter changes of 10⁻⁴ (the quantisation levels of a sensor sample flip): finite differences
  smaller than ~1 % are noise, and 1 % ones are 10–30 % wrong near an optimum. The optimiser's model
  therefore runs the same simulation with IMU noise and quantisation off (``model="smooth"``, the
  default), which is smooth to machine precision, so 0.1 % forward differences are exact to 3–4
  digits. The design it returns is judged on the project's evaluator (noise on, seed 1: the same
  Max α the ACLDT and ``acldt evaluate`` report). ``model="default"`` optimises the evaluator's own
  transient instead (1 % steps). Every model run is a full transient and is counted as one.
* **Scaled variables.** Filter corners, time constants and K_F act multiplicatively: they are
  optimised in log space; the load-relief gains, which may change sign, scaled by their range.
* **All variables move at once** (the study's suggestion of a pseudo-inverse over all variables)
  with a quasi-Newton model of curvature: steps are as large as the trust region allows.
* **Margins are cheap, transients are not** (one transient costs ~45 margin evaluations). The SQP
  keeps every iterate on the feasible side: a trial step whose true margins fail is corrected by
  least-change steps of all variables on the linearised margins (frequency runs only) before its
  transient is run, so no transient is spent on a design that would be rejected for its margins.
  SciPy's SLSQP, by contrast, wanders across the margin constraints and pays a full gradient batch
  at every infeasible iterate.
* **Batched sensitivities.** One batch of n transients per accepted iterate.
* **Stop when the gains are small** (``rtol``, 1 %): a gradient batch costs n transients, so the SQP
  stops when the QP predicts less than 1 % decrease of the peak within the trust region (checked
  before the trial's transient) or when an accepted step achieved less than 1 % (checked before
  the gradient batch at the new point). The tail of 0.1–0.5 % steps is not worth n + 1 transients
  each; ``rtol=0`` keeps iterating to the stall rule or ``maxiter``.
* **Margins that jump.** A margin jumps where a crossing appears or vanishes in its band (GML when
  a second phase crossing appears, PMB to 180° when the first mode drops below 0 dB). A finite
  difference whose perturbed point has a different set of crossings than the base point is taken
  backward instead (or set to zero if both sides change): the Jacobian describes the branch the
  iterate is on; the true margins of every trial are checked anyway.
* **Honest result.** The model constraints keep ``buffer`` (20 %) of each error range in reserve;
  every point the optimiser evaluated is kept, and the result is the best one that meets every
  constraint by the spec's rule, judged on the evaluator.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import Bounds, NonlinearConstraint, minimize

from ..analysis.cases import constraints_text
from ..errors import check_option
from .problem import Point, Problem, Result, format_row, history_entry
from .scaled import Scaling, crossing_signature, damped_bfgs, excess_jacobian, excess_vector, qp_step

__all__ = ["METHODS", "ModernOptions", "ScaledModel", "crossing_signature", "run_method", "run_modern", "window_peaks"]
_qp, _damped_bfgs = qp_step, damped_bfgs

Logger = Callable[[str], None]

METHODS = ("sqp", "slsqp", "trust-constr")


def _quiet(_: str) -> None:
    pass


@dataclass(frozen=True)
class ModernOptions:
    """The modern methods' settings: the method (SQP, SLSQP, trust-constr), the model (smooth or
    the evaluator's), finite-difference step, epigraph windows, iteration and stopping tolerances,
    the error-range buffer kept."""
    method: str = "sqp"  # "sqp" (trust-region SQP, below) | "slsqp" | "trust-constr" (SciPy)
    model: str = "smooth"  # "smooth" (noise and quantisation off) | "default" (the evaluator's)
    fd_rel: float | None = None  # finite-difference step / scale(x); None: 0.1 % smooth, 1 % default
    window_s: float = 0.25  # epigraph windows
    maxiter: int = 40
    ftol: float = 1e-5  # SLSQP's relative tolerance on the (normalised) cost
    buffer: float = 0.2  # fraction of each error range kept in reserve
    stall_tol: float = 0.002  # stop when 3 feasible iterations in a row improved the model peak ...
    stall_iters: int = 3  # ... by less than 0.2 % together
    rtol: float = 0.01  # sqp: stop when an accepted step lowered the model peak by less than 1 %, or
    # the QP predicts less than 1 % within the trust region (before a transient is spent on it)
    delta0: float = 0.2  # initial trust radius (∞-norm, scaled units: ~20 % change)
    delta_max: float = 2.0
    b0: float = 1e-3  # initial Hessian b0·I: small, the trust region sets the first steps

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, allowed: str) -> None:
            check_option("ModernOptions", name, getattr(self, name), ok, allowed)

        check("method", self.method in METHODS, f"one of {', '.join(map(repr, METHODS))}")
        check("model", self.model in ("smooth", "default"), "'smooth' or 'default'")
        check("fd_rel", self.fd_rel is None or 0.0 < self.fd_rel < 0.5, "None or a fraction in (0, 0.5)")
        for name in ("maxiter", "stall_iters"):
            v = getattr(self, name)
            check(name, isinstance(v, int) and not isinstance(v, bool) and v >= 1, "a whole number of at least 1")
        for name in ("window_s", "ftol", "delta0", "delta_max", "b0"):
            check(name, getattr(self, name) > 0.0, "positive")
        for name in ("buffer", "stall_tol", "rtol"):
            check(name, 0.0 <= getattr(self, name) < 1.0, "a fraction in [0, 1)")
        check("delta_max", self.delta_max >= self.delta0, f"at least delta0 ({self.delta0:g})")

    @property
    def step(self) -> float:
        """The finite-difference step in scaled units: ``fd_rel``, else 0.1 % (smooth) or 1 %."""
        return self.fd_rel if self.fd_rel is not None else (1e-3 if self.model == "smooth" else 1e-2)


def window_peaks(abs_alpha: np.ndarray, n_per_window: int) -> np.ndarray:
    """The largest |α| of each window of ``n_per_window`` samples (last axis); inf where diverged."""
    a = np.asarray(abs_alpha, dtype=float)
    n = a.shape[-1]
    W = int(math.ceil(n / n_per_window))
    pad = W * n_per_window - n
    if pad:
        a = np.concatenate([a, np.repeat(a[..., -1:], pad, axis=-1)], axis=-1)
    return a.reshape(*a.shape[:-1], W, n_per_window).max(axis=-1)


class ScaledModel:
    """The optimiser's view of the problem in scaled variables v = (u, t), t = Z/Z0.

    u_i = ln(x_i/x0_i) for a variable whose bounds are positive (gains, filter corners, time
    constants act multiplicatively: a unit of u is the same relative change everywhere), and
    u_i = (x_i − x0_i)/σ_i with σ_i = (absx_up − absx_lo)/10 for a gain that may change sign
    (KV_LR, KD_LR): scaled by the range, not by the starting value, which may be near zero.
    """

    def __init__(self, problem: Problem, x0: np.ndarray, opts: ModernOptions, log: Logger):
        self.p = problem
        self.opts = opts
        self.log = log
        self.x0 = x0
        self.n = len(x0)
        self.scaling = Scaling(problem, x0)
        self.logvar, self.sigma = self.scaling.logvar, self.scaling.sigma
        self.cfg = (
            dataclasses.replace(problem.cfg, noise=False, quantise=False)
            if opts.model == "smooth"
            else problem.cfg
        )
        T = problem.pm.vehicle.timing.sample_period_s
        self.per_window = max(1, int(round(opts.window_s / T)))
        #: the error range of every constraint row (a robust problem: every margin at every condition)
        self.ranges = np.tile(problem.ranges, len(problem.conditions))
        self.r_eff = self.ranges * (1.0 - opts.buffer)
        self.visited: list[np.ndarray] = []
        self.big = 10.0  # a diverged window counts as 10 × the initial peak (finite for the QP)
        self.Z0 = 1.0
        peaks0 = self.peaks(np.zeros(self.n))
        self.Z0 = float(np.max(peaks0[np.isfinite(peaks0)])) if np.any(np.isfinite(peaks0)) else 1.0

    def x(self, u: np.ndarray) -> np.ndarray:
        """The design x of the scaled variables ``u``."""
        return self.scaling.x(u)

    def u(self, x: np.ndarray) -> np.ndarray:
        """The scaled variables u of the design ``x``."""
        return self.scaling.u(x)

    def u_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The (lower, upper) bounds of u."""
        return self.scaling.u_bounds()

    def _peaks_x(self, xs: list[np.ndarray]) -> np.ndarray:
        pk = window_peaks(self.p.alpha_histories(xs, self.cfg), self.per_window) / self.Z0
        return np.where(np.isfinite(pk), pk, self.big)

    def peaks(self, u: np.ndarray) -> np.ndarray:
        """The window peaks of |α| at x(u), in units of the initial peak Z0 (a diverged window: 10)."""
        x = self.x(u)
        self.visited.append(x)
        return self._peaks_x([x])[0]

    def fd_points(self, u: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """x(u) and the n forward-perturbed designs (backward at an upper bound), steps in u."""
        u = np.asarray(u, dtype=float)
        x = self.x(u)
        d = self.opts.step
        _, u_hi = self.u_bounds()
        steps = np.where(u + d > u_hi, -d, d)
        xs = []
        for i in range(self.n):
            up = u.copy()
            up[i] += steps[i]
            xs.append(self.x(up))
        return x, xs, steps

    def peaks_jac(self, u: np.ndarray) -> np.ndarray:
        """∂peaks/∂u by forward differences (windows × variables)."""
        x, xs, steps = self.fd_points(u)
        pk = self._peaks_x([x, *xs])
        return ((pk[1:] - pk[0]) / steps[:, None]).T  # (W, n)

    def excess(self, u: np.ndarray) -> np.ndarray:
        """Every constraint row's excess plus its allowed share of the error range (≥ 0: met with the
        buffer kept); one row per margin, per condition on a robust problem (the smooth form: the
        worst over the conditions is not differentiable where the worst condition changes)."""
        return excess_vector(self.p, self.x(u)) + self.r_eff

    def excess_jac(self, u: np.ndarray) -> np.ndarray:
        """∂excess/∂u by finite differences (constraint rows × variables)."""
        return excess_jacobian(self.p, self.scaling, u, self.opts.step)

    # -- the epigraph problem in v = (u, t) ----------------------------------------------------
    def constraints(self, v: np.ndarray) -> np.ndarray:
        """The epigraph constraints at v = (u, t), each ≥ 0 when met: t − peaks(u), then excess(u)."""
        u, t = v[:-1], v[-1]
        return np.concatenate([t - self.peaks(u), self.excess(u)])

    def constraints_jac(self, v: np.ndarray) -> np.ndarray:
        """The Jacobian of :meth:`constraints` with respect to v = (u, t)."""
        u = v[:-1]
        Jp = self.peaks_jac(u)
        Je = self.excess_jac(u)
        top = np.hstack([-Jp, np.ones((Jp.shape[0], 1))])
        bottom = np.hstack([Je, np.zeros((Je.shape[0], 1))])
        return np.vstack([top, bottom])


class _Stop(Exception):
    pass


class _Recorder:
    """One history row, progress line and stall check per iteration (shared by every method)."""

    def __init__(
        self,
        problem: Problem,
        model: ScaledModel,
        opts: ModernOptions,
        history: list,
        progress: Logger,
        log: Logger,
    ):
        self.p, self.model, self.opts = problem, model, opts
        self.history, self.progress, self.log = history, progress, log
        self.trail: list[float] = []  # model peak per iteration, nan where a constraint is not met
        self.k = 0

    def __call__(self, u: np.ndarray, **extra) -> bool:
        """Record iterate u; True when the stall rule says stop."""
        self.k += 1
        problem, model = self.p, self.model
        x = model.x(u)
        pt = problem.frequency(x)
        peak = float(np.max(model._peaks_x([x])[0]) * model.Z0)
        row = history_entry(problem, self.k, pt, model_max_alpha_deg=peak, **extra)
        row["max_alpha_deg"] = float(problem.costs([x])[0]) if self.opts.model == "default" else peak
        self.history.append(row)
        line = format_row(problem, row, label="iter ")
        if self.opts.model == "smooth":
            line = line.replace("Max alpha", "Max alpha (model)")
        self.progress(line)
        self.log(line)
        self.trail.append(peak if pt.all_met(problem) else math.nan)
        s = self.opts.stall_iters
        last = self.trail[-1 - s :]
        if (
            len(last) == s + 1
            and all(math.isfinite(v) for v in last)
            and last[0] - min(last[1:]) < self.opts.stall_tol * last[0]
        ):
            self.log(
                f"stop: {s} feasible iterations in a row improved the peak by less than "
                f"{100 * self.opts.stall_tol:g} %"
            )
            return True
        return False


def run_modern(
    problem: Problem,
    x0: np.ndarray | None = None,
    options: ModernOptions = ModernOptions(),
    progress: Logger = _quiet,
    log: Logger = _quiet,
    history: list[dict] | None = None,
) -> Result:
    """Optimise ``problem`` from ``x0`` (default: the published initial point); the trace rows are
    appended to ``history`` (default: a new list)."""
    opts = options
    problem.reset()
    x0 = problem.x0() if x0 is None else problem.clip(np.asarray(x0, dtype=float))
    initial = problem.evaluate(x0)
    model = ScaledModel(problem, x0, opts, log)
    history = [] if history is None else history
    history.append(history_entry(problem, 0, initial))
    progress(format_row(problem, history[0], label="iter "))
    log(
        f"{opts.method.upper()} case {problem.case.number}: variables {list(problem.names)}; "
        f"model {opts.model} (noise {model.cfg.noise}, quantise {model.cfg.quantise}); "
        f"FD step {opts.step:g} in scaled units; {len(model._peaks_x([x0])[0])} epigraph windows of "
        f"{opts.window_s:g} s; buffer {opts.buffer:g} of ranges"
    )
    log(format_row(problem, history[0], label="iter "))
    record = _Recorder(problem, model, opts, history, progress, log)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if opts.method == "sqp":
            stop = _sqp_trust_region(model, opts, record, log)
        else:
            stop = _scipy(model, opts, record)
    log(f"{opts.method}: {stop}")
    final = _best_visited(problem, model, initial, log)
    log(f"final: Max alpha {final.cost:.5f} deg, {constraints_text(final.met(problem))}")
    return Result(
        method=opts.method,
        case=problem.case.number,
        initial=initial,
        final=final,
        evaluations=problem.count.as_dict(),
        wall_s=problem.wall(),
        history=history,
        stop_reason=stop,
    )


def _scipy(model: ScaledModel, opts: ModernOptions, record: _Recorder) -> str:
    """SciPy's SLSQP or trust-constr on the epigraph problem in v = (u, t)."""
    n = model.n
    u_lo, u_hi = model.u_bounds()
    v0 = np.concatenate([np.zeros(n), [float(np.max(model.peaks(np.zeros(n))))]])
    bounds = Bounds(np.concatenate([u_lo, [0.0]]), np.concatenate([u_hi, [model.big]]))

    def f(v):
        return float(v[-1])

    def fgrad(v):
        g = np.zeros_like(v)
        g[-1] = 1.0
        return g

    def callback(intermediate_result):
        if record(np.asarray(intermediate_result.x)[:-1]):
            raise StopIteration

    if opts.method == "slsqp":
        cons = [{"type": "ineq", "fun": model.constraints, "jac": model.constraints_jac}]
        res = minimize(
            f,
            v0,
            jac=fgrad,
            method="SLSQP",
            bounds=bounds,
            constraints=cons,
            callback=callback,
            options={"maxiter": opts.maxiter, "ftol": opts.ftol},
        )
    else:
        nlc = NonlinearConstraint(model.constraints, 0.0, np.inf, jac=model.constraints_jac)
        res = minimize(
            f,
            v0,
            jac=fgrad,
            method="trust-constr",
            bounds=bounds,
            constraints=[nlc],
            hess=lambda v: np.zeros((len(v), len(v))),
            callback=callback,
            options={"maxiter": opts.maxiter, "gtol": 1e-6, "xtol": 1e-6, "initial_tr_radius": opts.delta0},
        )
    return f"{res.message} ({getattr(res, 'nit', '?')} iterations)"


# --- a trust-region SQP that keeps every iterate feasible -----------------------------------------


def _least_change(
    g: np.ndarray, A: np.ndarray, target: np.ndarray, d_lo: np.ndarray, d_hi: np.ndarray
) -> np.ndarray:
    """The smallest δ (2-norm) with g + A·δ ≥ target inside the bounds: margins already met are held,
    violated ones pushed back, all variables move (the study's pseudo-inverse suggestion, with the
    met margins kept as inequalities)."""
    n = A.shape[1]
    res = minimize(
        lambda dd: 0.5 * dd @ dd,
        np.zeros(n),
        jac=lambda dd: dd,
        method="SLSQP",
        bounds=Bounds(d_lo, d_hi),
        constraints=[{"type": "ineq", "fun": lambda dd: g + A @ dd - target, "jac": lambda dd: A}],
        options={"maxiter": 100, "ftol": 1e-14},
    )
    return np.clip(res.x, d_lo, d_hi)


def _correct(
    model: ScaledModel,
    u: np.ndarray,
    g: np.ndarray,
    A: np.ndarray,
    u_lo: np.ndarray,
    u_hi: np.ndarray,
    tol: np.ndarray,
    tries: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Bring the true margins back to g ≥ −tol with least-change steps on the linearised margins,
    one frequency run each (no transient)."""
    for _ in range(tries):
        if (g >= -tol).all():
            break
        u = np.clip(u + _least_change(g, A, 0.2 * tol, u_lo - u, u_hi - u), u_lo, u_hi)
        g = model.excess(u)
    return u, g


def _sqp_trust_region(model: ScaledModel, opts: ModernOptions, record: _Recorder, log: Logger) -> str:
    """SQP on max_w p_w(u) with a trust region, linearised peaks (one batch of finite differences per
    accepted iterate), a damped-BFGS Lagrangian Hessian and margins that are kept met at every
    iterate: a trial step whose true margins are violated is corrected with cheap frequency runs
    before its transient is run, so no transient is spent on an infeasible design."""
    n = model.n
    u_lo, u_hi = model.u_bounds()
    u = np.zeros(n)
    tol = 0.5 * opts.buffer * model.ranges  # a trial may use half of the reserve
    g = model.excess(u)
    A = model.excess_jac(u)
    if (g < -tol).any():
        for _ in range(3):
            u, g = _correct(model, u, g, A, u_lo, u_hi, tol, tries=3)
            if (g >= -tol).all():
                break
            A = model.excess_jac(u)
        if (g < -tol).any():
            log("sqp: the start cannot be made to meet its constraints; continuing from the best attempt")
        log(f"sqp: start restored to the constraints with frequency runs only: excess {np.round(g, 3)}")
    p = model.peaks(u)
    J = model.peaks_jac(u)
    if not np.array_equal(u, np.zeros(n)):
        A = model.excess_jac(u)
    Bm = np.eye(n) * opts.b0
    radius = opts.delta0
    trials = 0
    accepted = 0
    while accepted < opts.maxiter and trials < 3 * opts.maxiter:
        d, mval, lam, mu, solved = _qp(
            p, J, np.maximum(g, 0.0), A, Bm, np.maximum(u_lo - u, -radius), np.minimum(u_hi - u, radius)
        )
        pred = float(np.max(p)) - mval
        if pred <= 1e-7 * float(np.max(p)) or float(np.max(np.abs(d))) < 1e-7:
            return f"converged: the model predicts no further decrease ({accepted} iterations)"
        if pred < opts.rtol * float(np.max(p)):
            return (
                f"converged: the model predicts a decrease of {100 * pred / float(np.max(p)):.2g} % "
                f"< {100 * opts.rtol:g} % within radius {radius:.3g} ({accepted} iterations)"
            )
        trials += 1
        u_try = np.clip(u + d, u_lo, u_hi)
        g_try = model.excess(u_try)
        if (g_try < -tol).any():
            u_try, g_try = _correct(model, u_try, g_try, A, u_lo, u_hi, tol, tries=3)
        if (g_try < -tol).any():
            radius = 0.5 * float(np.max(np.abs(d)))
            log(f"   trial {trials}: margins not restorable by frequency runs; radius -> {radius:.3g}")
            continue
        p_try = model.peaks(u_try)
        actual = float(np.max(p)) - float(np.max(p_try))
        rho = actual / pred
        step = float(np.max(np.abs(u_try - u)))
        if rho < 0.1:
            radius = 0.5 * float(np.max(np.abs(d)))
            log(
                f"   trial {trials}: peak {np.max(p_try) * model.Z0:.5f} deg, ratio {rho:.2f}: rejected; "
                f"radius -> {radius:.3g}"
            )
            continue
        if actual < opts.rtol * float(np.max(p)):
            # converged: the step the model trusted gained less than rtol; the sensitivities at the
            # new point (n transients) would only buy steps of the same size
            accepted += 1
            rel = 100 * actual / float(np.max(p))
            record(u_try, trust_radius=radius, ratio=rho)
            return (
                f"converged: the last step lowered the peak by {rel:.2g} % < {100 * opts.rtol:g} % "
                f"(predicted {100 * pred / float(np.max(p)):.2g} %; {accepted} iterations)"
            )
        J_new = model.peaks_jac(u_try)
        A_new = model.excess_jac(u_try)
        y = (lam @ J_new - mu @ A_new) - (lam @ J - mu @ A)
        Bm = _damped_bfgs(Bm, u_try - u, y)
        if rho > 0.75 and step > 0.8 * radius:
            radius = min(2.0 * radius, opts.delta_max)
        elif rho < 0.25:
            radius = 0.5 * radius
        u, p, J, g, A = u_try, p_try, J_new, g_try, A_new
        accepted += 1
        if record(u, trust_radius=radius, ratio=rho):
            return f"stalled ({accepted} iterations)"
        if not solved:
            log("   (the QP solver reported trouble; its step was still checked and accepted)")
    return f"iteration limit ({accepted} iterations, {trials} trials)"


def _best_visited(problem: Problem, model: ScaledModel, initial: Point, log: Logger) -> Point:
    """The best design the optimiser evaluated: every constraint met by the spec's rule and a
    transient that does not diverge, lowest model peak. The three best by the model are run on the
    evaluator (one batch) and the lowest Max α wins, so a model/evaluator disagreement at the
    quantisation level cannot pick a worse design."""
    seen: dict[bytes, np.ndarray] = {}
    for x in model.visited:
        seen.setdefault(x.tobytes(), x)
    cands = []
    for x in seen.values():
        pt = problem.frequency(x)
        peak = float(np.max(model._peaks_x([x])[0]))
        if pt.all_met(problem) and peak < model.big:
            cands.append((peak, pt))
    cands.sort(key=lambda c: c[0])
    if not cands:
        log("no evaluated design meets every constraint: returning the best of the initial and the last")
        last = problem.evaluate(model.visited[-1]) if model.visited else initial
        return min((initial, last), key=lambda p: (-p.n_met(problem), p.cost))
    top = [pt for _, pt in cands[:3]]
    zs = problem.costs([pt.x for pt in top])
    for pt, z in zip(top, zs):
        pt.cost = float(z)
    best = min(top, key=lambda p: p.cost)
    if initial.all_met(problem) and math.isfinite(initial.cost) and initial.cost <= best.cost:
        return initial
    return best


def run_method(problem: Problem, x0: np.ndarray | None = None, *, method: str = "sqp",
               max_major: int | None = None, progress: Logger = _quiet, log: Logger = _quiet,
               model: str = "smooth", history: list[dict] | None = None, rtol: float | None = None) -> Result:
    """The registry's entry point (:mod:`acldt_opt.optimize.methods`) for sqp, slsqp, trust-constr."""
    opts = ModernOptions(method=method, model=model, **({"maxiter": max_major} if max_major else {}),
                        **({"rtol": rtol} if rtol is not None else {}))
    return run_modern(problem, x0, opts, progress=progress, log=log, history=history)
