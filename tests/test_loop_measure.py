"""The loop transfer and its margins from a measurement's record (acldt_opt/measure/estimate.py,
docs/measure.md), on synthetic records and on the analytic loop at the planned points."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PUBLISHED_POINTS, point_table

from acldt_opt.analysis.cases import MARGINS
from acldt_opt.analysis.margins import MarginEngine, load_bands
from acldt_opt.measure.estimate import (
    MeasuredPoint,
    chirp_points,
    delay_margins,
    fit_dwell,
    measured_margins,
    resonance_peak,
)
from acldt_opt.measure.plan import plan_dwell

T = 0.01


def _record(L: np.ndarray, omega: np.ndarray, n: int, noise: float, seed: int, delay_s: float = 0.0):
    """u: tones of 1e-3 with Schroeder phases, a slow drift and noise; r = −L·u per tone (+ noise)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    t = k * T
    ph = -math.pi * np.arange(len(omega)) * (np.arange(len(omega)) - 1) / len(omega)
    U = 1e-3 * np.exp(1j * ph)
    R = -L * np.exp(-1j * omega * delay_s) * U
    u = np.real(U[None, :] * np.exp(1j * np.outer(t, omega))).sum(axis=1) + 2e-4 * (t / t[-1]) ** 2
    r = np.real(R[None, :] * np.exp(1j * np.outer(t, omega))).sum(axis=1) - 1e-4 * t / t[-1]
    return k, r + noise * rng.standard_normal(n), u + noise * rng.standard_normal(n)


def test_a_dwell_fit_recovers_every_tone_within_its_stated_uncertainty() -> None:
    omega = np.array([2.9, 11.6, 38.1, 63.0, 70.8, 122.75])
    L = np.array([2.0, 1.0 * np.exp(-2.6j), 0.5, 1.0 * np.exp(1.7j), 1.0 * np.exp(-0.4j), 0.26 * np.exp(2.5j)])
    errors, sigmas = [], []
    for seed in range(8):
        k, r, u = _record(L, omega, 800, 2e-5, seed)
        pts = fit_dwell(k, r, u, omega, T)
        for p, exact_l in zip(pts, L):
            errors.append(abs(p.L - exact_l) / abs(exact_l))
            sigmas.append(math.radians(p.sigma_deg))
    errors, sigmas = np.array(errors), np.array(sigmas)
    assert np.all(errors < 4 * sigmas)
    assert 0.5 < np.sqrt(np.mean(errors ** 2)) / np.sqrt(np.mean(sigmas ** 2)) < 2.0  # the figure is honest
    k, r, u = _record(L, omega, 800, 0.0, 0)
    exact = fit_dwell(k, r, u, omega, T)
    # trend and tones separate exactly
    assert max(abs(p.L - exact_l) / abs(exact_l) for p, exact_l in zip(exact, L)) < 1e-9


def test_a_delay_in_the_loop_shows_as_its_phase_at_every_frequency() -> None:
    omega = np.array([3.0, 11.6, 38.1, 63.0])
    L = np.array([2.0, 1.0, 0.5, 1.0 + 0j])
    k, r, u = _record(L, omega, 800, 0.0, 0, delay_s=0.01)
    for p, w in zip(fit_dwell(k, r, u, omega, T), omega):
        assert math.degrees(np.angle(p.L)) == pytest.approx(-math.degrees(w * 0.01), abs=1e-6)


def test_a_chirp_in_closed_loop_gives_the_loop_from_the_cross_spectra_with_the_excitation() -> None:
    n = 8000
    t = np.arange(n) * T
    w0, w1 = 2.0, 150.0
    e = 1e-3 * np.sin(w0 * t + (w1 - w0) * t * t / (2 * t[-1]))
    # L(z) = 0.5 z^-2: r(k) = -0.5 u(k-2), u = e + r (the loop closed through the break point)
    u = np.zeros(n)
    for i in range(n):
        u[i] = e[i] - 0.5 * (u[i - 2] if i >= 2 else 0.0)
    r = u - e
    r += 1e-7 * np.random.default_rng(1).standard_normal(n)
    pts = chirp_points(e, r, u, T, lo=5.0, hi=140.0, nperseg=512, min_coherence=0.9)
    assert len(pts) > 50
    for p in pts:
        ref = 0.5 * np.exp(-2j * p.omega * T)
        assert abs(p.L - ref) < 0.02 and p.coherence > 0.9


def test_the_resonance_fit_finds_a_lightly_damped_peak_between_points_a_bin_apart() -> None:
    wn, sigma = 122.63, 0.25
    fine = np.linspace(120, 125, 50001)

    def loop(w):
        s = 1j * np.asarray(w)
        return 0.05 * np.exp(0.3j) + 0.001 * (s - 1j * 122) + 2.0 / (s - (-sigma + 1j * wn)) * np.exp(1.1j)

    peak = 20 * np.log10(np.max(np.abs(loop(fine))))
    w = 122.75 + 0.785 * np.arange(-2, 3)
    got = resonance_peak([MeasuredPoint(omega=x, L=complex(loop(x))) for x in w])
    assert got.gain_db == pytest.approx(peak, abs=0.05)
    assert got.omega == pytest.approx(fine[np.argmax(np.abs(loop(fine)))], abs=0.05)
    assert resonance_peak([MeasuredPoint(omega=x, L=complex(loop(x))) for x in w[:3]]) is None


@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_the_margins_of_the_planned_points_on_the_analytic_loop_are_the_analytic_margins(vehicle, n, point) -> None:
    """The margin-finding on measured points alone (interpolation, the resonance fit) loses nothing
    measurable when the points are exact: the planned points suffice."""
    pm, table = point_table(vehicle, n, point)
    engine = MarginEngine(pm, load_bands(n))
    plan = plan_dwell(engine, table, settle_s=7.0)
    omega = np.array([t.omega for t in plan.tones])
    points = [MeasuredPoint(omega=w, L=complex(lw), role=t.role)
              for w, lw, t in zip(omega, engine.loop(table, omega), plan.tones)]
    got, ref = measured_margins(points, engine.bands), engine.margins(table)
    for m in MARGINS:
        tol = 0.02 if m in ("pmr", "pmb") else 0.005
        assert getattr(got, m) == pytest.approx(getattr(ref, m), abs=tol if m != "gmb" else 0.03), m
    assert len(delay_margins(got)) == len(ref.crossings["pmr"]) + len(ref.crossings["pmb"])
