"""Margins the study did not have: the loop's true gain margins, its delay margin and its disk margin.

The study's five margins are each searched in one band. The loop can be closer to instability
elsewhere: on this vehicle the first-order designs lose stability to bending mode 2 under a gain
*increase* before the reported rigid high-frequency margin is used up, and a pure delay destabilises
the first bending pair before the rigid loop. Over the whole frequency range (0, π/T), on the same
exact sampled loop L (broken at the error point, closed loop 1 + L):

* **True gain margins**: every real gain factor k at which a closed-loop root crosses the unit circle
  is 1/|L| at a −180° crossing of L; the smallest such factor above 1 (``gain_up_db`` > 0) and below
  1 (``gain_down_db`` < 0) that actually changes stability — checked on the closed loop's eigenvalues
  (:func:`acldt_opt.analysis.cycle_map`'s exact ZOH loop, which is affine in the loop gain).
* **Delay margin**: the smallest extra pure delay τ that puts L·e^{−jωτ} through −1: at every 0 dB
  crossing ω_c with phase distance φ above −180°, τ = φ/ω_c (φ > 0) or (φ + 2π)/ω_c (φ ≤ 0: the lag
  must go once round); the smallest over all crossings, with the frequency it happens at.
* **Disk margin** (symmetric, σ = 0, as robust-control tools report it): the largest α such that the
  loop stays stable for every simultaneous gain/phase perturbation f = (1 + δ)/(1 − δ), |δ| < α/2:
  α = 2·min_ω |1 + L| / |1 − L| (= 1/‖(S − T)/2‖∞). It guarantees gains in
  [(1 − α/2)/(1 + α/2), (1 + α/2)/(1 − α/2)] and phases within ±2·atan(α/2) at once.

:func:`warnings` names every study margin that is met while a true one is smaller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from flight_sw.params import ParamTable

from .cycle_map import closed_loop_matrix, neutral_directions
from .margins import MarginEngine, Margins, frequency_grid

__all__ = ["DiskMargin", "GainLoop", "TrueMargins", "delay_of_crossing", "true_margins", "warnings"]

OMEGA_MIN = 0.01  # rad/s: below the slowest rigid-body dynamics; ω = 0 is the drift pole


@dataclass(frozen=True)
class DiskMargin:
    """The symmetric disk margin: its size α, the gain range (dB) and phase (± deg) it guarantees,
    and where the disk touches the critical point (rad/s)."""
    alpha: float            # the symmetric disk size
    gain_db: tuple[float, float]  # the gain range it guarantees (dB)
    phase_deg: float        # the phase it guarantees, ± (deg)
    omega: float            # where the disk touches the critical point (rad/s)


@dataclass(frozen=True)
class TrueMargins:
    """The margins over the whole range: the smallest destabilising gain increase and decrease (dB),
    the delay margin (s), each with its frequency (rad/s), and the disk margin."""
    gain_up_db: float | None     # smallest destabilising gain increase (dB, > 0); None: none found
    gain_up_omega: float | None
    gain_down_db: float | None   # smallest destabilising gain decrease (dB, < 0)
    gain_down_omega: float | None
    delay_margin_s: float | None
    delay_omega: float | None
    disk: DiskMargin

    def to_json(self) -> dict:
        """The true margins as a JSON-ready dict (delay in ms, frequencies in rad/s)."""
        d = self.disk
        return {"gain_up_db": self.gain_up_db, "gain_up_rad_s": self.gain_up_omega,
                "gain_down_db": self.gain_down_db, "gain_down_rad_s": self.gain_down_omega,
                "delay_margin_ms": None if self.delay_margin_s is None else 1e3 * self.delay_margin_s,
                "delay_rad_s": self.delay_omega,
                "disk": {"alpha": d.alpha, "gain_db": list(d.gain_db), "phase_deg": d.phase_deg, "rad_s": d.omega}}


def _grid(engine: MarginEngine) -> np.ndarray:
    return frequency_grid(engine.pm, OMEGA_MIN, 0.9999 * math.pi / engine.T, n_log=4000, n_mode=400)


def _crossings(f, om: np.ndarray, values: np.ndarray, mask: np.ndarray) -> list[float]:
    idx = np.nonzero(mask[:-1] & mask[1:] & (np.sign(values[:-1]) != np.sign(values[1:])))[0]
    return [brentq(f, om[i], om[i + 1], xtol=1e-10, rtol=1e-12) if values[i] != 0 else float(om[i]) for i in idx]


class GainLoop:
    """Φ_cl(k) = Φ₀ + k·ΔΦ: the exact sampled closed loop (ZOH plant) with the loop gain scaled by a
    real or complex factor k, on the quotient by its two neutral directions. Exact: the loop gain
    multiplies δc, and everything δc reaches is linear in it."""

    def __init__(self, engine: MarginEngine, table: ParamTable) -> None:
        pm = engine.pm
        phi0 = closed_loop_matrix(pm, table, plant="zoh", gain=0.0)
        phi1 = closed_loop_matrix(pm, table, plant="zoh", gain=1.0)
        nd = neutral_directions(pm, table)
        q_full, _ = np.linalg.qr(np.concatenate([nd, np.eye(phi0.shape[0])], axis=1))
        q = q_full[:, nd.shape[1]:phi0.shape[0]]
        self.phi0 = q.T @ phi0 @ q
        self.dphi = q.T @ (phi1 - phi0) @ q
        self._cache: dict[complex, float] = {}

    def eigenvalues(self, k: complex) -> np.ndarray:
        """The eigenvalues of Φ_cl(k) = Φ₀ + k·ΔΦ."""
        return np.linalg.eigvals(self.phi0 + k * self.dphi)

    def radius(self, k: complex) -> float:
        """The spectral radius of Φ_cl(k) (cached per k; < 1: stable)."""
        if k not in self._cache:
            self._cache[k] = float(np.max(np.abs(self.eigenvalues(k))))
        return self._cache[k]


def _gain_margins(engine: MarginEngine, table: ParamTable, om: np.ndarray, L: np.ndarray):
    """(up dB, ω, down dB, ω): the first candidate 1/|L| at a −180° crossing, going up and going
    down from k = 1, beyond which the closed loop is unstable."""
    ph = np.angle(-L)

    def f(w: float) -> float:
        return float(np.angle(-engine.loop(table, np.array([w]))[0]))

    near = np.abs(ph) < math.pi / 2  # −180° crossings, not the ±180° wrap of angle(−L)
    cands = []
    for w in _crossings(f, om, ph, near):
        g = abs(complex(engine.loop(table, np.array([w]))[0]))
        cands.append((1.0 / g, w))
    gl = GainLoop(engine, table)
    stable = gl.radius(1.0) < 1.0
    up = down = (None, None)
    if not stable:
        return None, None, None, None
    for k, w in sorted(c for c in cands if c[0] > 1.0):
        if gl.radius(k * (1 + 1e-4)) >= 1.0:
            up = (20 * math.log10(k), w)
            break
    for k, w in sorted((c for c in cands if c[0] < 1.0), reverse=True):
        if gl.radius(k * (1 - 1e-4)) >= 1.0:
            down = (20 * math.log10(k), w)
            break
    return up[0], up[1], down[0], down[1]


def delay_of_crossing(omega: float, phi: float) -> float:
    """The pure delay (s) that puts a 0 dB crossing at ``omega`` (rad/s) with phase distance ``phi``
    above −180° (rad, angle(−L)) through −1: φ/ω, or (φ + 2π)/ω when φ ≤ 0 (the lag goes once round)."""
    return (phi if phi > 0 else phi + 2 * math.pi) / omega


def _delay_margin(engine: MarginEngine, table: ParamTable, om: np.ndarray, L: np.ndarray):
    gain = np.log10(np.abs(L))

    def f(w: float) -> float:
        return float(np.log10(abs(engine.loop(table, np.array([w]))[0])))

    best = (None, None)
    for w in _crossings(f, om, gain, np.ones_like(gain, dtype=bool)):
        tau = delay_of_crossing(w, float(np.angle(-engine.loop(table, np.array([w]))[0])))
        if best[0] is None or tau < best[0]:
            best = (tau, w)
    return best


def _disk(om: np.ndarray, L: np.ndarray, engine: MarginEngine, table: ParamTable) -> DiskMargin:
    ratio = np.abs(1 + L) / np.abs(1 - L)
    i = int(np.argmin(ratio))
    lo, hi = om[max(i - 1, 0)], om[min(i + 1, len(om) - 1)]
    fine = np.linspace(lo, hi, 401)
    Lf = engine.loop(table, fine)
    rf = np.abs(1 + Lf) / np.abs(1 - Lf)
    j = int(np.argmin(rf))
    alpha = 2.0 * float(rf[j])
    half = alpha / 2
    g = (20 * math.log10((1 - half) / (1 + half)) if half < 1 else -math.inf, 20 * math.log10((1 + half) / (1 - half))
         if half < 1 else math.inf)
    return DiskMargin(alpha=alpha, gain_db=g, phase_deg=math.degrees(2 * math.atan(half)), omega=float(fine[j]))


def true_margins(engine: MarginEngine, table: ParamTable) -> TrueMargins:
    """The true gain, delay and disk margins of ``table`` on ``engine``'s sampled plant."""
    om = _grid(engine)
    L = engine.loop(table, om)
    up, w_up, down, w_down = _gain_margins(engine, table, om, L)
    tau, w_tau = _delay_margin(engine, table, om, L)
    return TrueMargins(gain_up_db=up, gain_up_omega=w_up, gain_down_db=down, gain_down_omega=w_down,
                       delay_margin_s=tau, delay_omega=w_tau, disk=_disk(om, L, engine, table))


def warnings(study: Margins, met: dict[str, bool], true: TrueMargins) -> list[str]:
    """Every study margin that is met while the true one is smaller, in words."""
    out = []
    if met.get("gmh") and true.gain_up_db is not None and study.gmh is not None and true.gain_up_db < -study.gmh - 1e-9:
        out.append(f"GMH {study.gmh:.2f} dB is met, but a gain increase of {true.gain_up_db:.2f} dB destabilises "
                   f"the loop at {true.gain_up_omega:.1f} rad/s")
    if (met.get("gml") and true.gain_down_db is not None and study.gml is not None
            and -true.gain_down_db < study.gml - 1e-9):
        out.append(f"GML {study.gml:.2f} dB is met, but a gain decrease of {-true.gain_down_db:.2f} dB destabilises "
                   f"the loop at {true.gain_down_omega:.1f} rad/s")
    return out
