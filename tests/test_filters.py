"""Bilinear w-plane filters: the difference equations reproduce D(w) at w = j·tan(ωT/2)."""

from __future__ import annotations

import numpy as np
import pytest

from acldt_opt.analysis.cases import CASE_NUMBERS, get_case
from flight_sw.filters import bending_filter_w, bilinear_w, eval_w, eval_z, lowpass_w, sos_step

T = 0.01
OMEGA = np.concatenate([np.linspace(0.05, 300.0, 400), [67.7, 122.742]])


def _filters():
    out = []
    for n in CASE_NUMBERS:
        case = get_case(n)
        for point, dp in case.points.items():
            p = dp.params
            out.append(pytest.param(case.filter_order, p["zero"], p["pole1"], p.get("pole2"),
                                    id=f"case{n}-{point}"))
    return out


@pytest.mark.parametrize("order,zero,pole1,pole2", _filters())
def test_z_response_equals_w_response_on_the_unit_circle(order, zero, pole1, pole2):
    sections = bending_filter_w(order, zero, pole1, pole2)
    sos = np.array([bilinear_w(n, d) for n, d in sections])
    hz = eval_z(sos, np.exp(1j * OMEGA * T))
    hw = eval_w(sections, 1j * np.tan(OMEGA * T / 2))
    np.testing.assert_allclose(hz, hw, rtol=1e-11)
    # DC gain of the w-plane form: a/b (first order) or a·wn²/(b·c·wn'²) (fourth order)
    assert eval_z(sos, np.array([1.0 + 0j]))[0].real == pytest.approx(eval_w(sections, np.array([0j]))[0].real)


@pytest.mark.parametrize("order,zero,pole1,pole2", _filters()[::3])
def test_running_the_difference_equation_gives_that_response(order, zero, pole1, pole2):
    """Drive the transposed-direct-form cascade with sinusoids and measure gain and phase."""
    sections = bending_filter_w(order, zero, pole1, pole2)
    sos = np.array([bilinear_w(n, d) for n, d in sections])[None]
    omegas = np.array([0.5, 3.0, 10.0, 67.7, 122.742, 250.0])
    n = 4000
    k = np.arange(n)
    u = np.cos(np.outer(k * T, omegas)).T  # (6, n)
    state = np.zeros((len(omegas), sos.shape[1], 2))
    sos_b = np.repeat(sos, len(omegas), axis=0)
    y = np.empty_like(u)
    for i in range(n):
        y[:, i], state = sos_step(sos_b, state, u[:, i])
    tail = k >= n // 2  # the slowest filter pole has decayed by then
    measured = []
    for j, w in enumerate(omegas):
        # steady state y = Re(G·e^{jωt}) = G_r·cos ωt − G_i·sin ωt: least squares is exact
        basis = np.stack([np.cos(w * k[tail] * T), -np.sin(w * k[tail] * T)], axis=1)
        gr, gi = np.linalg.lstsq(basis, y[j, tail], rcond=None)[0]
        measured.append(gr + 1j * gi)
    expected = eval_w(sections, 1j * np.tan(omegas * T / 2))
    np.testing.assert_allclose(np.array(measured), expected, rtol=1e-8)


def test_lowpass_is_the_bilinear_image_of_a_first_order_lag():
    tau = 0.3335
    sos = bilinear_w(*lowpass_w(tau, T))[None]
    z = np.exp(1j * OMEGA * T)
    s_tustin = (2 / T) * (1 - 1 / z) / (1 + 1 / z)
    np.testing.assert_allclose(eval_z(sos, z), 1 / (tau * s_tustin + 1), rtol=1e-12)
    assert eval_z(sos, np.array([1.0 + 0j]))[0] == pytest.approx(1.0)
    # close to the continuous lag well below the sampling frequency
    w = np.array([0.1, 1.0, 5.0])
    np.testing.assert_allclose(eval_z(sos, np.exp(1j * w * T)), 1 / (1j * w * tau + 1), rtol=1e-3)


def test_notch_sits_on_the_second_bending_mode():
    sections = bending_filter_w(4, 0.05, 0.02, 1.3, )
    notch = [sections[1]]
    w_mode = 122.742
    mag = np.abs(eval_w(notch, 1j * np.tan(np.array([w_mode * T / 2]))))[0]
    assert 20 * np.log10(mag) < -5.5  # depth ζ/ζ' ≈ 0.507 → −5.9 dB at the mode


@pytest.mark.parametrize("order,zero,pole1,pole2", _filters())
def test_unit_dc_scaling_changes_only_the_gain(order, zero, pole1, pole2):
    raw = bending_filter_w(order, zero, pole1, pole2)
    unit = bending_filter_w(order, zero, pole1, pole2, unit_dc=True)
    w = 1j * np.tan(OMEGA * T / 2)
    dc = eval_w(raw, np.array([0j]))[0].real
    assert eval_w(unit, np.array([0j]))[0].real == pytest.approx(1.0, rel=1e-14)
    np.testing.assert_allclose(eval_w(unit, w) * dc, eval_w(raw, w), rtol=1e-12)


def test_bad_sections_are_refused():
    with pytest.raises(ValueError, match="order"):
        bilinear_w([1, 0, 0, 0], [1, 0, 0, 1])
    with pytest.raises(ValueError, match="pole2"):
        bending_filter_w(4, 0.05, 0.02, None)
    with pytest.raises(ValueError, match="1 or 4"):
        bending_filter_w(2, 0.05, 0.02, None)
