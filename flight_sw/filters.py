"""Discrete filters defined in the w-plane and run as difference equations (spec §2).

The w-plane is the bilinear image of the z-plane, w = (1 − z⁻¹)/(1 + z⁻¹), so a filter D(w) becomes
D(z) by substitution, and on the unit circle z = e^{jωT} ↦ w = j·tan(ωT/2). Filters are cascades of
sections of order one or two; each section is stored as a normalised biquad
(b0, b1, b2, a1, a2) with y = b0·u + b1·u⁻¹ + b2·u⁻² − a1·y⁻¹ − a2·y⁻² (a first-order section has
b2 = a2 = 0: the first-order map is used for it, so no pole–zero pair at z = −1 is introduced).
Sections run in transposed direct form II (two states each).
"""

from __future__ import annotations

import numpy as np

from . import law_cycle

# The fixed notch at the second bending mode (spec §2; study's values; defined with the law's arithmetic).
from .law_cycle import NOTCH_DEN_W, NOTCH_NUM_W, NOTCH_WN_DEN, NOTCH_WN_NUM, NOTCH_ZETA_DEN, NOTCH_ZETA_NUM

__all__ = ["NOTCH_WN_DEN", "NOTCH_WN_NUM", "NOTCH_ZETA_DEN", "NOTCH_ZETA_NUM", "bending_filter_w", "bilinear_w",
           "eval_w", "eval_z", "lowpass_w", "sos_step"]


def bilinear_w(num_w: np.ndarray | list[float], den_w: np.ndarray | list[float]) -> np.ndarray:
    """Map D(w) = num(w)/den(w) (coefficients, highest power first) to a normalised biquad.

    The order n = max(deg num, deg den) ≤ 2; both polynomials are multiplied by (1 + z⁻¹)^n, so
    Σ c_k·w^k ↦ Σ c_k·(1 − z⁻¹)^k·(1 + z⁻¹)^(n−k). Returns ``[b0, b1, b2, a1, a2]``.
    """
    num = np.trim_zeros(np.asarray(num_w, dtype=float), "f")
    den = np.trim_zeros(np.asarray(den_w, dtype=float), "f")
    n = max(len(num), len(den)) - 1
    if n > 2 or n < 0:
        raise ValueError(f"section order must be 1 or 2, got {n}")

    # the map itself is law_cycle.bilinear_1 / bilinear_2, the one the law's design runs and compiles
    num = [float(c) for c in np.concatenate([np.zeros(n + 1 - len(num)), num])]
    den = [float(c) for c in np.concatenate([np.zeros(n + 1 - len(den)), den])]
    if n == 0:
        return np.array([(0.0 + num[0] * 1.0) / (0.0 + den[0] * 1.0), 0.0, 0.0, 0.0, 0.0])
    to_z, bilinear = (law_cycle._to_z1, law_cycle.bilinear_1) if n == 1 else (law_cycle._to_z2, law_cycle.bilinear_2)
    if to_z(*den)[0] == 0.0:
        raise ValueError("the w-plane denominator maps to a non-causal section (pole at w = -1)")
    return np.array(bilinear(*num, *den), dtype=float)


def lowpass_w(tau: float, T: float) -> tuple[list[float], list[float]]:
    """w-plane form of the bilinear image of 1/(τs + 1): 1/((2τ/T)·w + 1)."""
    return [1.0], [2.0 * tau / T, 1.0]


def bending_filter_w(order: int, zero: float, pole1: float, pole2: float | None, unit_dc: bool = False
                     ) -> list[tuple[list[float], list[float]]]:
    """The bending filter D(w) as w-plane sections (spec §2).

    First order: (w + a)/(w + b). Fourth order: (w + a)/((w + b)(w + c)) times the fixed notch
    (w² + 2ζ·w_n·w + w_n²)/(w² + 2ζ'·w'_n·w + w'_n²) (the notch is the second section).
    ``unit_dc`` scales the first section so that D(0) = 1 (K_F is then the loop's low-frequency
    gain, as the study's K_o analysis takes it; docs/flight_sw.md says why the project uses it).
    """
    if order not in (1, 4):
        raise ValueError(f"filter order must be 1 or 4, got {order}")
    if order == 4 and pole2 is None:
        raise ValueError("a fourth-order filter needs pole2")
    # the first section's coefficients (and its D(0) = 1 scaling) are law_cycle.bending_lead, the design's
    with np.errstate(divide="ignore", invalid="ignore"):  # D(0) of a section that is not scaled is unused
        n0, n1, d1, d2 = (float(v) for v in law_cycle.bending_lead(
            order, np.float64(zero), np.float64(pole1), np.float64(0.0 if pole2 is None else pole2), bool(unit_dc)))
    if order == 1:
        return [([n0, n1], [1.0, d1])]
    return [([n0, n1], [1.0, d1, d2]), (list(NOTCH_NUM_W), list(NOTCH_DEN_W))]


def eval_w(sections: list[tuple[list[float], list[float]]], w: np.ndarray) -> np.ndarray:
    """Evaluate a cascade of w-plane sections at complex ``w``."""
    out = np.ones_like(w, dtype=complex)
    for num, den in sections:
        out *= np.polyval(num, w) / np.polyval(den, w)
    return out


def eval_z(sos: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Evaluate a cascade of biquads (rows [b0, b1, b2, a1, a2]) at complex ``z``."""
    zi = 1.0 / z
    out = np.ones_like(z, dtype=complex)
    for b0, b1, b2, a1, a2 in np.atleast_2d(sos):
        out *= (b0 + b1 * zi + b2 * zi * zi) / (1.0 + a1 * zi + a2 * zi * zi)
    return out


def sos_step(sos: np.ndarray, state: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run one sample through a cascade in transposed direct form II.

    ``sos`` has shape (..., nsec, 5), ``state`` (..., nsec, 2), ``u`` (...). Returns (y, new state).
    """
    c = np.moveaxis(sos, (-2, -1), (0, 1))  # (nsec, 5, ...): the sections of law_cycle.biquad
    s = np.moveaxis(state, (-2, -1), (0, 1)).copy()
    x = u
    for i in range(sos.shape[-2]):
        x = law_cycle.biquad(c[i], s[i], 0, x)
    return x, np.moveaxis(s, (0, 1), (-2, -1))
