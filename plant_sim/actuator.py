"""Nozzle actuator: linear second order (ωa, ζa) driven by δc, with deflection and rate limits.

The limits are modelled as stops on the two integrators of the second-order model:

* rate: the deflection rate used for dδ/dt is clipped to ±rate, and δ̈ is zeroed while the rate
  state sits on its limit and would be driven further out;
* deflection: at a stop the nozzle cannot move further out (its rate and acceleration outward are
  zeroed).

:func:`accelerations` is used inside every RK4 stage; :func:`project` puts the state back inside the
limits after each step. Both work elementwise on arrays (any batch shape).
"""

from __future__ import annotations

import numpy as np


def accelerations(d: np.ndarray, dd: np.ndarray, dc: np.ndarray, w: float, z: float, lim: float,
                  rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (dδ/dt, δ̈) for deflection ``d``, rate state ``dd`` and held command ``dc`` (rad)."""
    dd_eff = np.clip(dd, -rate, rate)
    ddd = w * w * (dc - d) - 2.0 * z * w * dd_eff
    # Rate stop: no acceleration further out while the rate is on its limit.
    ddd = np.where(((dd >= rate) & (ddd > 0.0)) | ((dd <= -rate) & (ddd < 0.0)), 0.0, ddd)
    # Deflection stop: no motion further out.
    at_hi = d >= lim
    at_lo = d <= -lim
    dd_eff = np.where(at_hi, np.minimum(dd_eff, 0.0), np.where(at_lo, np.maximum(dd_eff, 0.0), dd_eff))
    ddd = np.where(at_hi & (dd_eff >= 0.0), np.minimum(ddd, 0.0),
                   np.where(at_lo & (dd_eff <= 0.0), np.maximum(ddd, 0.0), ddd))
    return dd_eff, ddd


def project(d: np.ndarray, dd: np.ndarray, lim: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip the actuator state into its limits after an integration step."""
    dd = np.clip(dd, -rate, rate)
    hi = d >= lim
    lo = d <= -lim
    dd = np.where(hi & (dd > 0.0), 0.0, np.where(lo & (dd < 0.0), 0.0, dd))
    return np.clip(d, -lim, lim), dd
