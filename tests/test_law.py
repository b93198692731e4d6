"""The control law's blocks, each checked against its definition (spec §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight_sw import law
from flight_sw.params import ParamError, default_table, make_table

T = 0.01


def _run(table, inputs):
    c = law.design(table, T)
    s = law.initial_state(c)
    outs = []
    for th, dv, dm in inputs:
        s, o = law.step(s, law.LawInputs(np.array([th]), np.array([dv]), np.array([dm])), c)
        outs.append(o)
    return outs


def test_complementary_estimator_returns_the_rate_when_both_paths_agree():
    """If the accelerometer path measures the same rate as Δθ_m/T, LP + HP = 1 returns it exactly."""
    c_v = 0.02
    table = default_table().replace(c_v=c_v, c_d=0.0, kv_lr=0.0, kd_lr=0.0, kfb=1.0, k_f=1.0)
    rng = np.random.default_rng(0)
    theta = np.cumsum(rng.normal(0, 1e-3, 300))
    rate = np.diff(np.concatenate([[0.0], theta])) / T          # r(k) = Δθ_m / T
    dv = np.diff(np.concatenate([[0.0], rate])) / c_v           # c_V·ΔV_N(k) = r(k) − r(k−1)
    outs = _run(table, zip(theta, dv, np.zeros_like(theta)))
    omega = np.array([o.omega_fb[0] for o in outs])
    np.testing.assert_allclose(omega, rate, rtol=1e-9, atol=1e-12)


def test_load_relief_settles_to_its_gains():
    table = default_table().replace(kv_lr=0.8, kd_lr=-2.0, tau_lr=0.5, c_v=0.0, c_d=0.0)
    outs = _run(table, [(0.0, 0.05, 0.01)] * 3000)
    assert outs[-1].theta_lr[0] == pytest.approx(0.8 * 0.05 - 2.0 * 0.01, rel=1e-9)
    # first-order lag: 63 % after τ_LR (bilinear image, to within a sample)
    k_tau = int(0.5 / T)
    frac = outs[k_tau].theta_lr[0] / outs[-1].theta_lr[0]
    assert frac == pytest.approx(1 - math.exp(-1), abs=0.01)


@pytest.mark.parametrize("unit_dc,dc_gain", [(1.0, 1.0), (0.0, 0.04 / 0.02)])
def test_error_sign_and_forward_gain(unit_dc, dc_gain):
    """A nose-up attitude error commands negative nozzle (attitude loop); DC gain = K_F with the
    filter scaled to unit DC gain, K_F·a/b with the filter as printed."""
    table = default_table().replace(filter_order=1.0, kv_lr=0.0, kd_lr=0.0, kfb=0.0, k_f=2.0,
                                    zero=0.04, pole1=0.02, filter_unit_dc=unit_dc)
    outs = _run(table, [(0.001, 0.0, 0.0)] * 3000)
    assert outs[-1].error[0] == -0.001
    assert outs[-1].delta_c[0] == pytest.approx(-0.001 * 2.0 * dc_gain, rel=1e-6)


def test_magnitude_and_bucket_limiters():
    table = default_table().replace(filter_order=1.0, kfb=0.0, kv_lr=0.0, kd_lr=0.0, k_f=5.0,
                                    zero=0.04, pole1=0.04, mag_limit=math.radians(3), filter_unit_dc=0.0)
    outs = _run(table, [(math.radians(-2), 0.0, 0.0)] * 10)
    assert outs[-1].mag_limited[0] is np.False_
    assert outs[-1].bucket_limited[0]  # 5 × 2° = 10° > 6°
    assert outs[-1].delta_c[0] == pytest.approx(math.radians(6))
    outs = _run(table, [(math.radians(-4), 0.0, 0.0)] * 10)
    assert outs[-1].mag_limited[0]
    assert outs[-1].filter_out[0] == pytest.approx(5 * math.radians(3))


def test_batch_equals_single_runs():
    t1 = default_table()
    t2 = t1.replace(k_f=2.5, tau_lr=2.0, kd_lr=0.3)
    rng = np.random.default_rng(3)
    inputs = rng.normal(0, 1e-3, (200, 3))
    c2 = law.design([t1, t2], T)
    s = law.initial_state(c2)
    batch = []
    for th, dv, dm in inputs:
        s, o = law.step(s, law.LawInputs(np.full(2, th), np.full(2, dv), np.full(2, dm)), c2)
        batch.append(o.delta_c.copy())
    batch = np.array(batch)
    for j, t in enumerate((t1, t2)):
        single = np.array([o.delta_c[0] for o in _run(t, inputs)])
        np.testing.assert_array_equal(batch[:, j], single)


def test_parameter_table_rejects_bad_values():
    good = default_table().as_dict()
    with pytest.raises(ParamError, match=r"'k_f' = 100.0 is out of range \[0.05, 10\]"):
        make_table({**good, "k_f": 100.0})
    with pytest.raises(ParamError, match="finite"):
        make_table({**good, "tau_lr": float("nan")})
    with pytest.raises(ParamError, match="missing parameter"):
        make_table({k: v for k, v in good.items() if k != "kfb"})
    with pytest.raises(ParamError, match="unknown parameter"):
        make_table({**good, "gain": 1.0})
    with pytest.raises(ParamError, match="1 or 4"):
        make_table({**good, "filter_order": 2.0})
    with pytest.raises(ParamError, match="0 or 1"):
        make_table({**good, "filter_unit_dc": 0.5})
