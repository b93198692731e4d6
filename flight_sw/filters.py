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

# The fixed notch at the second bending mode (spec §2; study's values).
NOTCH_ZETA_NUM = 0.11168
NOTCH_WN_NUM = 0.70088
NOTCH_ZETA_DEN = 0.22042
NOTCH_WN_DEN = 0.70530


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

    def to_z(p: np.ndarray) -> np.ndarray:
        p = np.concatenate([np.zeros(n + 1 - len(p)), p])  # highest power first, length n+1
        out = np.zeros(n + 1)
        for i, c in enumerate(p):
            k = n - i  # power of w
            term = np.array([1.0])
            for _ in range(k):
                term = np.convolve(term, [1.0, -1.0])
            for _ in range(n - k):
                term = np.convolve(term, [1.0, 1.0])
            out += c * term
        return out

    b = to_z(num)
    a = to_z(den)
    if a[0] == 0.0:
        raise ValueError("the w-plane denominator maps to a non-causal section (pole at w = -1)")
    b = b / a[0]
    a = a / a[0]
    b = np.concatenate([b, np.zeros(3 - len(b))])
    a = np.concatenate([a, np.zeros(3 - len(a))])
    return np.array([b[0], b[1], b[2], a[1], a[2]])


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
    if order == 1:
        sections = [([1.0, zero], [1.0, pole1])]
    elif order == 4:
        if pole2 is None:
            raise ValueError("a fourth-order filter needs pole2")
        lead = ([1.0, zero], list(np.convolve([1.0, pole1], [1.0, pole2])))
        notch = ([1.0, 2 * NOTCH_ZETA_NUM * NOTCH_WN_NUM, NOTCH_WN_NUM ** 2],
                 [1.0, 2 * NOTCH_ZETA_DEN * NOTCH_WN_DEN, NOTCH_WN_DEN ** 2])
        sections = [lead, notch]
    else:
        raise ValueError(f"filter order must be 1 or 4, got {order}")
    if unit_dc:
        dc = float(np.real(eval_w(sections, np.array([0j]))[0]))
        num, den = sections[0]
        sections[0] = ([c / dc for c in num], den)
    return sections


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
    new = np.empty_like(state)
    x = u
    for i in range(sos.shape[-2]):
        b0, b1, b2, a1, a2 = (sos[..., i, j] for j in range(5))
        s1 = state[..., i, 0]
        s2 = state[..., i, 1]
        y = b0 * x + s1
        new[..., i, 0] = b1 * x - a1 * y + s2
        new[..., i, 1] = b2 * x - a2 * y
        x = y
    return x, new
