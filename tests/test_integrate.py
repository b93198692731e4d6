"""RK4: fourth-order convergence on a linear test problem with a known solution."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from plant_sim.integrate import rk4_step


def test_rk4_converges_at_fourth_order():
    a = np.array([[0.0, 1.0], [-40.0, -0.8]])  # a lightly damped oscillator
    x0 = np.array([1.0, 0.0])
    t_end = 1.0
    exact = expm(a * t_end) @ x0
    errors = []
    for n in (20, 40, 80, 160):
        h = t_end / n
        x = x0.copy()
        for k in range(n):
            x = rk4_step(lambda t, y: a @ y, k * h, x, h)
        errors.append(np.linalg.norm(x - exact))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(orders - 4.0) < 0.15), orders


def test_rk4_time_argument_is_used():
    # dx/dt = cos t: RK4 is exact to O(h^5) per step for a pure quadrature.
    h, x = 0.01, np.zeros(1)
    for k in range(100):
        x = rk4_step(lambda t, y: np.array([np.cos(t)]), k * h, x, h)
    assert abs(x[0] - np.sin(1.0)) < 1e-10
