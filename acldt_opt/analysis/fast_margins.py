"""Batched refinement of the margins' crossings (the default of :class:`acldt_opt.margins.MarginEngine`).

The reference refinement (``MarginEngine(..., refine="scalar")``) calls ``brentq`` per crossing and
``minimize_scalar`` for the GMB peak, each evaluation a full :func:`acldt_opt.frequency.loop_response`
at one frequency that rebuilds the law's w-plane terms (~0.1 ms a point, 40-odd points a set). Here
the law's w-plane coefficients are built once per table (:class:`LawW`), the grid response is one
compiled pass over the cached plant responses, and all the crossings of all the bands and the GMB
peak are refined in ONE compiled call (:func:`_refine_all`, ~1 µs a point):

* crossings (phase through 0 of angle(−L) for GML/GMH, log₁₀|L| through 0 for PMR/PMB): bracketed
  regula falsi with the Illinois modification, to a bracket of 2·(1e-9 rad/s + 1e-11·ω) — the
  tolerance given to the reference's brentq;
* GMB peak: re-gridding of the bracket around the grid maximum (``n_peak`` interior points a round,
  keep the neighbours of the best) to 1e-10 relative width (the reference's bounded Brent stops at
  √eps·ω + xatol/3, so its peak frequency is the less precise one; the values agree to ~1e-11 dB).

The margin values are then read at the refined frequencies in one evaluation, as the reference does.
Compiled with numba, cached on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from flight_sw.law import LawCoefficients
from flight_sw.params import ParamTable
from plant_sim.linear import Y_DELTA, Y_THETA, Y_V

from .frequency import SampledPlant

XTOL = 1e-9
RTOL = 1e-11


# coefficient vector of one table for the compiled evaluator
C_KF, C_KFB, C_KV, C_KD, C_CV, C_CD, C_AEST, C_ALR, C_HPG, C_T = range(10)


@njit(cache=True)
def _law_point(wi, h_th, h_v, h_d, secs, c):
    """L = K_F·D·G at one w-plane point from the plant responses there (frequency.combine)."""
    T = c[C_T]
    d = 1.0 + 0.0j
    for s in range(secs.shape[0]):
        num = (secs[s, 0, 0] * wi + secs[s, 0, 1]) * wi + secs[s, 0, 2]
        den = (secs[s, 1, 0] * wi + secs[s, 1, 1]) * wi + secs[s, 1, 2]
        d = d * (num / den)
    diff = 2.0 * wi / (1.0 + wi)
    den_est = c[C_AEST] * wi + 1.0
    dv = diff * h_v
    theta_lr = (c[C_KV] * dv + c[C_KD] * h_d) / (c[C_ALR] * wi + 1.0)
    omega_hat = (diff / (den_est * T)) * h_th + (c[C_HPG] * (1.0 + wi) / den_est) * (
        c[C_CV] * dv + c[C_CD] * h_d)
    return c[C_KF] * d * (h_th + theta_lr + c[C_KFB] * omega_hat)


# coefficient vector of the z-domain law (LawZ): gains and 1/T
Z_KF, Z_KFB, Z_KV, Z_KD, Z_CV, Z_CD, Z_INVT = range(7)


@njit(cache=True)
def _biquad_z(sos, s, zi):
    return ((sos[s, 0, 0] + (sos[s, 0, 1] + sos[s, 0, 2] * zi) * zi)
            / (1.0 + (sos[s, 0, 3] + sos[s, 0, 4] * zi) * zi))


@njit(cache=True)
def _law_point_z(zi, h_th, h_v, h_d, sos, cz):
    """L = K_F·D·G at one point z (given z⁻¹) from z-domain biquads (law_z.combine_z). ``sos`` rows
    (shape (n, 1, 5)): the bending sections, then the estimator low-pass, then the load-relief
    low-pass. The accumulator with the complementary high-pass is (1 − LP(z))/(1 − z⁻¹), evaluated
    as it stands (no cancellation: with quantised coefficients LP(1) ≠ 1)."""
    nb = sos.shape[0] - 2
    d = 1.0 + 0.0j
    for s in range(nb):
        d = d * _biquad_z(sos, s, zi)
    diff = 1.0 - zi
    den_est = 1.0 + (sos[nb, 0, 3] + sos[nb, 0, 4] * zi) * zi
    lp_est = (sos[nb, 0, 0] + (sos[nb, 0, 1] + sos[nb, 0, 2] * zi) * zi) / den_est
    hp_num = (1.0 - sos[nb, 0, 0]) + ((sos[nb, 0, 3] - sos[nb, 0, 1]) + (sos[nb, 0, 4] - sos[nb, 0, 2]) * zi) * zi
    hp_acc = hp_num / (den_est * diff)
    dv = diff * h_v
    theta_lr = _biquad_z(sos, nb + 1, zi) * (cz[Z_KV] * dv + cz[Z_KD] * h_d)
    omega_hat = lp_est * diff * cz[Z_INVT] * h_th + hp_acc * (cz[Z_CV] * dv + cz[Z_CD] * h_d)
    return cz[Z_KF] * d * (h_th + theta_lr + cz[Z_KFB] * omega_hat)


@njit(cache=True)
def _law_loop(w, h_th, h_v, h_d, secs, c):
    out = np.empty(w.shape[0], dtype=np.complex128)
    for i in range(w.shape[0]):
        out[i] = _law_point(w[i], h_th[i], h_v[i], h_d[i], secs, c)
    return out


@njit(cache=True)
def _law_loop_z(zi, h_th, h_v, h_d, sos, cz):
    out = np.empty(zi.shape[0], dtype=np.complex128)
    for i in range(zi.shape[0]):
        out[i] = _law_point_z(zi[i], h_th[i], h_v[i], h_d[i], sos, cz)
    return out


@njit(cache=True)
def _loop_point(om, T, eig, cv, vg0, vg1, secs, c, zlaw):
    """L at one frequency (rad/s): the diagonalised plant (SampledPlant.responses) and the law
    (the w-plane law of ``secs``/``c``; the z-domain law of ``secs``/``c`` when ``zlaw``)."""
    z = np.exp(1j * (T * om))
    zi = 1.0 / z
    a0 = 0.0j
    a1 = 0.0j
    a2 = 0.0j
    for k in range(eig.shape[0]):
        g = (vg0[k] + vg1[k] * zi) / (z - eig[k])
        a0 += cv[0, k] * g
        a1 += cv[1, k] * g
        a2 += cv[2, k] * g
    if zlaw:
        return _law_point_z(zi, a0, a1, a2, secs, c)
    return _law_point((1.0 - zi) / (1.0 + zi), a0, a1, a2, secs, c)


@njit(cache=True)
def _loop_at(omega, T, eig, cv, vg0, vg1, secs, c, zlaw):
    out = np.empty(omega.shape[0], dtype=np.complex128)
    for i in range(omega.shape[0]):
        out[i] = _loop_point(omega[i], T, eig, cv, vg0, vg1, secs, c, zlaw)
    return out


@njit(cache=True)
def _crossing_fn(L, phase):
    if phase:
        return math.degrees(math.atan2(-L.imag, -L.real))
    return math.log10(abs(L))


@njit(cache=True)
def _refine_all(lo, hi, f_lo, f_hi, is_phase, peak_a, peak_b, has_peak, n_peak, max_iter,
                T, eig, cv, vg0, vg1, secs, c, zlaw, roots):
    """Illinois (bracketed regula falsi) per crossing into ``roots``; returns the GMB peak frequency
    from re-gridding [peak_a, peak_b] (or NaN without a peak)."""
    for r in range(lo.shape[0]):
        a = lo[r]
        b = hi[r]
        fa = f_lo[r]
        fb = f_hi[r]
        ph = is_phase[r]
        x = 0.5 * (a + b)
        side = 0
        for _ in range(max_iter):
            x = b - fb * (b - a) / (fb - fa) if fb != fa else 0.5 * (a + b)
            if not (x > a and x < b):
                x = 0.5 * (a + b)
            fx = _crossing_fn(_loop_point(x, T, eig, cv, vg0, vg1, secs, c, zlaw), ph)
            if fx == 0.0:
                break
            if (fx > 0.0) == (fa > 0.0):  # root in [x, b]
                if side == 1:
                    fb *= 0.5
                a = x
                fa = fx
                side = 1
            else:                           # root in [a, x]
                if side == -1:
                    fa *= 0.5
                b = x
                fb = fx
                side = -1
            if b - a < 2.0 * (XTOL + RTOL * abs(x)):
                break
        roots[r] = x
    if not has_peak:
        return np.nan
    pa = peak_a
    pb = peak_b
    wpk = 0.5 * (pa + pb)
    for _ in range(max_iter):
        best = -1.0
        jbest = 1
        for j in range(1, n_peak + 1):
            wj = pa + (pb - pa) * (j / (n_peak + 1))
            g = abs(_loop_point(wj, T, eig, cv, vg0, vg1, secs, c, zlaw))
            if g > best:
                best = g
                jbest = j
        step = (pb - pa) / (n_peak + 1)
        wpk = pa + (pb - pa) * (jbest / (n_peak + 1))
        pa, pb = wpk - step, wpk + step
        if pb - pa < 1e-10 * wpk:
            break
    return wpk


class _CompiledLaw:
    """What LawW and LawZ share: the plant's diagonal form and the compiled loop, refinement and grid
    evaluation over the law's coefficient arrays ``secs`` (3-D) and ``c``."""

    zlaw = False
    secs: np.ndarray
    c: np.ndarray

    def __init__(self, sp: SampledPlant):
        self.T = sp.T
        self._eig = np.ascontiguousarray(sp._eig)
        self._cv = np.ascontiguousarray(sp._cv[[Y_THETA, Y_V, Y_DELTA]])
        self._vg0 = np.ascontiguousarray(sp._vg0)
        self._vg1 = np.ascontiguousarray(sp._vg1)

    def loop(self, omega: np.ndarray) -> np.ndarray:
        return _loop_at(np.ascontiguousarray(omega, dtype=float), self.T, self._eig, self._cv, self._vg0,
                        self._vg1, self.secs, self.c, self.zlaw)

    def refine(self, lo, hi, is_phase, f_lo, f_hi, peak, n_peak: int = 8, max_iter: int = 100):
        """Compiled :func:`refine`: the same roots (to the tolerance) and peak."""
        roots = np.empty(len(lo))
        pa, pb = peak if peak is not None else (0.0, 0.0)
        wpk = _refine_all(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float),
                          np.asarray(f_lo, dtype=float), np.asarray(f_hi, dtype=float),
                          np.asarray(is_phase, dtype=np.bool_), float(pa), float(pb), peak is not None,
                          n_peak, max_iter, self.T, self._eig, self._cv, self._vg0, self._vg1, self.secs,
                          self.c, self.zlaw, roots)
        return roots, (None if peak is None else float(wpk))


class LawW(_CompiledLaw):
    """The law's w-plane blocks of one table, with everything that does not depend on ω precomputed;
    :meth:`loop` evaluates L = K_F·D·G at any frequencies, :meth:`loop_on` on a prepared grid (same
    formulae as ``frequency.combine``; compiled)."""

    def __init__(self, sp: SampledPlant, table: ParamTable):
        super().__init__(sp)
        T = sp.T
        sections = table.bending_sections()
        self.secs = np.zeros((len(sections), 2, 3))
        for i, (num, den) in enumerate(sections):
            for j, poly in enumerate((num, den)):
                poly = np.asarray(poly, dtype=float)
                self.secs[i, j, 3 - len(poly):] = poly
        self.c = np.array([table.k_f, table.kfb, table.kv_lr, table.kd_lr, table.c_v, table.c_d,
                           2.0 * table.tau_est / T, 2.0 * table.tau_lr / T, table.tau_est / T, T])

    def loop_on(self, w: np.ndarray, h: np.ndarray) -> np.ndarray:
        """L on a grid given its w-plane points ``w`` and the plant responses ``h`` (rows θ, v, δ)."""
        return _law_loop(w, h[0], h[1], h[2], self.secs, self.c)


class LawZ(_CompiledLaw):
    """The law of one set of difference-equation coefficients (a :class:`flight_sw.law.LawCoefficients`
    of batch 1: the float design, or a backend's quantised one), evaluated from its z-domain biquads
    (the formulae of :func:`acldt_opt.analysis.law_z.combine_z`; compiled)."""

    zlaw = True

    def __init__(self, sp: SampledPlant, coeffs: LawCoefficients):
        super().__init__(sp)
        if coeffs.batch != 1:
            raise ValueError(f"LawZ takes the coefficients of one table, got a batch of {coeffs.batch}")
        rows = np.concatenate([coeffs.bend_sos[0], coeffs.est_sos[0], coeffs.lr_sos[0]])
        self.secs = np.ascontiguousarray(rows[:, None, :], dtype=float)
        self.c = np.array([coeffs.k_f[0], coeffs.kfb[0], coeffs.kv_lr[0], coeffs.kd_lr[0], coeffs.c_v[0],
                           coeffs.c_d[0], 1.0 / coeffs.T])

    def loop_on(self, w: np.ndarray, h: np.ndarray) -> np.ndarray:
        """L on a grid given its w-plane points ``w`` (z⁻¹ = (1 − w)/(1 + w)) and the plant rows ``h``."""
        zi = np.ascontiguousarray((1.0 - w) / (1.0 + w))
        return _law_loop_z(zi, h[0], h[1], h[2], self.secs, self.c)
