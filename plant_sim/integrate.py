"""Classical fourth-order Runge-Kutta, one fixed step, for any ``f(t, x) -> dx/dt`` on arrays."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Deriv = Callable[[float, np.ndarray], np.ndarray]


def rk4_step(f: Deriv, t: float, x: np.ndarray, h: float) -> np.ndarray:
    """Advance ``x`` from ``t`` to ``t + h`` with one classical RK4 step."""
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, x + (0.5 * h) * k1)
    k3 = f(t + 0.5 * h, x + (0.5 * h) * k2)
    k4 = f(t + h, x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
