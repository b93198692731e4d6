"""Batched refinement of the margins' crossings (the default of :class:`acldt_opt.margins.MarginEngine`).

The reference refinement (``MarginEngine(..., refine="scalar")``) calls ``brentq`` per crossing and
``minimize_scalar`` for the GMB peak, each evaluation a full :func:`acldt_opt.frequency.loop_response`
at one frequency that rebuilds the law's w-plane terms. Here the law's w-plane coefficients are
built once per table (:class:`LawW`), and every crossing of every band and the GMB peak are refined
together: each iteration is ONE vectorised evaluation of L at all the current trial frequencies.

* crossings (phase through 0 of angle(−L) for GML/GMH, log₁₀|L| through 0 for PMR/PMB): bracketed
  regula falsi with the Illinois modification, to the bracket width or step of the reference
  (xtol = 1e-9 rad/s + 1e-11 relative) — the root agrees with brentq's to that tolerance;
* GMB peak: re-gridding of the bracket around the grid maximum (``n_peak`` interior points a round,
  keep the neighbours of the best), to 1e-10 relative width.

The margin values are then read at the refined frequencies, as the reference does.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from flight_sw.params import ParamTable
from plant_sim.linear import Y_DELTA, Y_THETA, Y_V

from .frequency import SampledPlant

XTOL = 1e-9
RTOL = 1e-11


# coefficient vector of one table for the compiled evaluator
C_KF, C_KFB, C_KV, C_KD, C_CV, C_CD, C_AEST, C_ALR, C_HPG, C_T = range(10)


@njit(cache=True)
def _law_loop(w, h_th, h_v, h_d, secs, c):
    """L = K_F·D·G at w-plane points ``w`` from the plant responses there (frequency.combine)."""
    n = w.shape[0]
    out = np.empty(n, dtype=np.complex128)
    T = c[C_T]
    for i in range(n):
        wi = w[i]
        d = 1.0 + 0.0j
        for s in range(secs.shape[0]):
            num = (secs[s, 0, 0] * wi + secs[s, 0, 1]) * wi + secs[s, 0, 2]
            den = (secs[s, 1, 0] * wi + secs[s, 1, 1]) * wi + secs[s, 1, 2]
            d = d * (num / den)
        diff = 2.0 * wi / (1.0 + wi)
        den_est = c[C_AEST] * wi + 1.0
        dv = diff * h_v[i]
        theta_lr = (c[C_KV] * dv + c[C_KD] * h_d[i]) / (c[C_ALR] * wi + 1.0)
        omega_hat = (diff / (den_est * T)) * h_th[i] + (c[C_HPG] * (1.0 + wi) / den_est) * (
            c[C_CV] * dv + c[C_CD] * h_d[i])
        out[i] = c[C_KF] * d * (h_th[i] + theta_lr + c[C_KFB] * omega_hat)
    return out


@njit(cache=True)
def _loop_at(omega, T, eig, cv, vg0, vg1, secs, c):
    """L at frequencies ``omega`` (rad/s): the diagonalised plant (SampledPlant.responses) and the law."""
    n = omega.shape[0]
    ne = eig.shape[0]
    h_th = np.empty(n, dtype=np.complex128)
    h_v = np.empty(n, dtype=np.complex128)
    h_d = np.empty(n, dtype=np.complex128)
    w = np.empty(n, dtype=np.complex128)
    for i in range(n):
        z = np.exp(1j * (T * omega[i]))
        zi = 1.0 / z
        a0 = 0.0j
        a1 = 0.0j
        a2 = 0.0j
        for k in range(ne):
            g = (vg0[k] + vg1[k] * zi) / (z - eig[k])
            a0 += cv[0, k] * g
            a1 += cv[1, k] * g
            a2 += cv[2, k] * g
        h_th[i] = a0
        h_v[i] = a1
        h_d[i] = a2
        w[i] = (1.0 - zi) / (1.0 + zi)
    return _law_loop(w, h_th, h_v, h_d, secs, c)


class LawW:
    """The law's w-plane blocks of one table, with everything that does not depend on ω precomputed;
    :meth:`loop` evaluates L = K_F·D·G at any frequencies, :meth:`loop_on` on a prepared grid (same
    formulae as ``frequency.combine``; compiled)."""

    def __init__(self, sp: SampledPlant, table: ParamTable):
        self.T = T = sp.T
        sections = table.bending_sections()
        self.secs = np.zeros((len(sections), 2, 3))
        for i, (num, den) in enumerate(sections):
            for j, poly in enumerate((num, den)):
                poly = np.asarray(poly, dtype=float)
                self.secs[i, j, 3 - len(poly):] = poly
        self.c = np.array([table.k_f, table.kfb, table.kv_lr, table.kd_lr, table.c_v, table.c_d,
                           2.0 * table.tau_est / T, 2.0 * table.tau_lr / T, table.tau_est / T, T])
        self._eig = np.ascontiguousarray(sp._eig)
        self._cv = np.ascontiguousarray(sp._cv[[Y_THETA, Y_V, Y_DELTA]])
        self._vg0 = np.ascontiguousarray(sp._vg0)
        self._vg1 = np.ascontiguousarray(sp._vg1)

    def loop(self, omega: np.ndarray) -> np.ndarray:
        return _loop_at(np.ascontiguousarray(omega, dtype=float), self.T, self._eig, self._cv, self._vg0,
                        self._vg1, self.secs, self.c)

    def loop_on(self, w: np.ndarray, h: np.ndarray) -> np.ndarray:
        """L on a grid given its w-plane points ``w`` and the plant responses ``h`` (rows θ, v, δ)."""
        return _law_loop(w, h[0], h[1], h[2], self.secs, self.c)


def _crossing_value(L: np.ndarray, is_phase: np.ndarray) -> np.ndarray:
    return np.where(is_phase, np.degrees(np.angle(-L)), np.log10(np.abs(L)))


def refine(law_w: LawW, lo: np.ndarray, hi: np.ndarray, is_phase: np.ndarray,
           f_lo: np.ndarray, f_hi: np.ndarray, peak: tuple[float, float] | None,
           n_peak: int = 8, max_iter: int = 60) -> tuple[np.ndarray, float | None]:
    """Roots of the crossing functions in the brackets [lo, hi] (values f_lo, f_hi at the ends,
    opposite signs) and the frequency of max |L| in ``peak`` = (a, b), all in shared evaluations."""
    a = np.array(lo, dtype=float)
    b = np.array(hi, dtype=float)
    fa = np.array(f_lo, dtype=float)
    fb = np.array(f_hi, dtype=float)
    is_phase = np.asarray(is_phase, dtype=bool)
    k = len(a)
    x = 0.5 * (a + b)
    done = np.zeros(k, dtype=bool)
    side = np.zeros(k, dtype=int)  # Illinois: which end was kept last time (-1 a, +1 b)
    pa, pb = (peak if peak is not None else (0.0, 0.0))
    wpk = None
    peak_done = peak is None
    frac = np.arange(1, n_peak + 1) / (n_peak + 1)
    for _ in range(max_iter):
        if done.all() and peak_done:
            break
        act = ~done
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = np.where(fb != fa, b - fb * (b - a) / (fb - fa), 0.5 * (a + b))
        bad = ~((xs > a) & (xs < b))
        xs = np.where(bad, 0.5 * (a + b), xs)
        pts = [xs[act]]
        if not peak_done:
            pts.append(pa + (pb - pa) * frac)
        L = law_w.loop(np.concatenate(pts))
        if act.any():
            fx = np.empty(k)
            fx[act] = _crossing_value(L[:act.sum()], is_phase[act])
            fx[~act] = 0.0
            left = act & (np.sign(fx) == np.sign(fa))   # root in [x, b]
            right = act & ~left                          # root in [a, x]
            # Illinois: halve the retained end's value when the same end is kept twice
            fb = np.where(left & (side == 1), 0.5 * fb, fb)
            fa = np.where(right & (side == -1), 0.5 * fa, fa)
            a = np.where(left, xs, a)
            fa = np.where(left, fx, fa)
            b = np.where(right, xs, b)
            fb = np.where(right, fx, fb)
            side = np.where(left, 1, np.where(right, -1, side))
            x = np.where(act, xs, x)
            tol = XTOL + RTOL * np.abs(xs)
            done |= act & ((fx == 0.0) | (b - a < 2.0 * tol))
        if not peak_done:
            g = np.abs(L[act.sum():])
            j = int(np.argmax(g))
            grid = np.concatenate([[pa], pa + (pb - pa) * frac, [pb]])
            wpk = float(grid[j + 1])
            pa, pb = grid[j], grid[j + 2]
            peak_done = (pb - pa) < 1e-10 * wpk
    return x, wpk


def batched_margins(engine, table: ParamTable):
    """The margins of ``table`` on ``engine`` (a :class:`MarginEngine`) with batched refinement;
    the same :class:`Margins` as the reference refinement."""
    from .margins import Crossing, Margins

    om = engine.omega
    law_w = LawW(engine.sp, table)
    grid = getattr(engine, "_fast_grid", None)
    if grid is None:  # the grid's w-plane points and plant rows, contiguous, once per engine
        zi = 1.0 / engine._z
        h = engine._h
        grid = ((1.0 - zi) / (1.0 + zi),
                np.ascontiguousarray(np.stack([h[Y_THETA], h[Y_V], h[Y_DELTA]])))
        engine._fast_grid = grid
    L = law_w.loop_on(*grid)
    gain = 20.0 * np.log10(np.abs(L))
    ph = np.degrees(np.angle(-L))
    bands = engine.bands

    def in_band(name: str) -> np.ndarray:
        lo, hi = bands.of(name)
        return (om >= lo) & (om <= hi)

    names, idx_all, kinds = [], [], []
    for name, phase in (("gml", True), ("pmr", False), ("gmh", True), ("pmb", False)):
        mask = in_band(name)
        if phase:
            idx = np.nonzero(mask[:-1] & mask[1:] & (np.sign(ph[:-1]) != np.sign(ph[1:]))
                             & (np.abs(ph[:-1]) < 90.0) & (np.abs(ph[1:]) < 90.0))[0]
        else:
            idx = np.nonzero(mask[:-1] & mask[1:] & (np.sign(gain[:-1]) != np.sign(gain[1:])))[0]
        names += [name] * len(idx)
        idx_all.append(idx)
        kinds += [phase] * len(idx)
    idx = np.concatenate(idx_all).astype(int) if idx_all else np.zeros(0, dtype=int)
    is_phase = np.array(kinds, dtype=bool)
    pair = np.stack([idx, idx + 1], axis=1)
    val = np.where(is_phase[:, None], ph[pair], np.log10(np.abs(L[pair])))
    exact = val[:, 0] == 0.0

    gmask = in_band("gmb")
    peak = None
    i_pk = None
    if np.any(gmask):
        i_pk = int(np.flatnonzero(gmask)[np.argmax(gain[gmask])])
        a, b = om[max(i_pk - 1, 0)], om[min(i_pk + 1, len(om) - 1)]
        lo, hi = bands.gmb
        peak = (max(a, lo), min(b, hi))

    ref = ~exact
    roots = om[idx].astype(float)
    wpk = None
    if ref.any() or peak is not None:
        r, wpk = refine(law_w, om[idx][ref], om[idx + 1][ref], is_phase[ref], val[ref, 0], val[ref, 1], peak)
        roots[ref] = r
    # the values at the refined frequencies: one evaluation
    pts = np.concatenate([roots, [wpk] if wpk is not None else []])
    Lr = law_w.loop(pts) if len(pts) else np.zeros(0, dtype=complex)
    cr: dict[str, list[Crossing]] = {n: [] for n in ("gml", "pmr", "gmh", "pmb")}
    for n, w0, l0 in zip(names, roots, Lr[:len(roots)]):
        cr[n].append(Crossing(float(w0), 20 * math.log10(abs(l0)), math.degrees(np.angle(-l0))))
    gml = min((c.gain_db for c in cr["gml"]), default=None)
    gmh = max((c.gain_db for c in cr["gmh"]), default=None)
    pmr = min((c.phase_deg for c in cr["pmr"]), default=None)
    pmb_gs = not cr["pmb"]
    pmb = 180.0 if pmb_gs else min(abs(c.phase_deg) for c in cr["pmb"])
    gmb = None
    if peak is not None:
        lpk = complex(Lr[-1])
        wp = wpk
        if not abs(lpk) >= abs(L[i_pk]):
            wp, lpk = float(om[i_pk]), complex(L[i_pk])
        gmb = 20 * math.log10(abs(lpk))
        cr["gmb"] = [Crossing(wp, gmb, math.degrees(np.angle(-lpk)))]
    return Margins(gml=gml, pmr=pmr, gmh=gmh, pmb=pmb, gmb=gmb, pmb_gain_stabilised=pmb_gs, crossings=cr)
