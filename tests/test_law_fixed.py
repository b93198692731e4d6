"""The fixed-point backend of the control law (docs/fixed_point.md, FXP-*)."""

from __future__ import annotations

import numpy as np
import pytest

from acldt_opt.analysis.cases import CASE_NUMBERS, case_plant, fsw_table, get_case
from acldt_opt.analysis.transient import TransientConfig, simulate
from flight_sw import law
from flight_sw import law_fixed as lf
from flight_sw.backends import get_backend
from flight_sw.errors import ParamError
from flight_sw.params import default_table
from plant_sim.vehicle import default_vehicle

T = 0.01
WIRE_DC_LSB = 2.0 ** -20  # ACT_CMD.DELTA_C
POINTS = [(n, p) for n in CASE_NUMBERS for p in ("initial", "final") if p in get_case(n).points]


def _table(n, point):
    case = get_case(n)
    pm = case_plant(case, default_vehicle())
    return pm, fsw_table(case, case.point(point).params, pm)


def test_fixed_is_a_registered_backend():
    assert get_backend("fixed") is lf


@pytest.mark.parametrize("word", [12, 16, 24, 32])
def test_formats_follow_from_the_word_length_and_the_declared_ranges(word):
    q = lf.formats(word)
    assert set(q) == {x.name for x in lf.QUANTITIES}
    for quantity in lf.QUANTITIES:
        f = q[quantity.name]
        guard = lf.guard_bits(word) if quantity.kind == "coefficient" else 0
        assert f.word == word and f.int_bits == quantity.range_exp and f.guard == guard
        assert f.int_bits + f.frac_bits + guard == word - 1
        assert f.max == 2.0 ** quantity.range_exp - f.lsb


def test_five_full_scale_products_fit_the_accumulator():
    for word in range(lf.MIN_WORD_BITS, lf.MAX_WORD_BITS + 1):
        q = lf.formats(word)
        for coef in (x for x in lf.QUANTITIES if x.kind == "coefficient"):
            c = q[coef.name]
            for sig in (x for x in lf.QUANTITIES if x.kind == "signal"):
                s = q[sig.name]
                assert 5 * (-c.raw_min) * (-s.raw_min) < 2 ** 63, (word, coef.name, sig.name)


def test_rounding_is_to_nearest_with_ties_toward_plus_infinity():
    q = lf.formats(16)["angle"]
    half = q.lsb / 2
    raw, _ = lf.quantise(np.array([half, -half, 3 * half, -3 * half, 0.49 * q.lsb]), q)
    assert raw.tolist() == [1, 0, 2, -1, 0]


def test_out_of_range_values_saturate_and_are_counted_never_wrap():
    c = lf.design(default_table(), T)
    s = lf.initial_state(c)
    big = law.LawInputs(np.array([50.0]), np.array([1e6]), np.array([-1e3]))
    s, out = lf.step(s, big, c)
    sat = dict(zip(lf.SATURATION_SIGNALS, s.saturations[0]))
    assert sat["theta_m"] == sat["dv_n"] == sat["delta_m"] == 1
    assert abs(out.delta_c[0]) <= default_table().bucket_limit + 1e-12
    # a huge positive attitude gives a negative (nose-down) command, as in float: no wrap-around
    assert out.error[0] < 0 and out.delta_c[0] <= 0


def test_nan_inputs_are_counted_and_held_at_zero():
    c = lf.design(default_table(), T)
    s, out = lf.step(lf.initial_state(c), law.LawInputs(np.array([np.nan]), np.array([0.0]), np.array([0.0])), c)
    assert s.saturations[0][lf.SATURATION_SIGNALS.index("theta_m")] == 1 and np.isfinite(out.delta_c[0])


def test_a_coefficient_outside_its_format_is_refused():
    with pytest.raises(ParamError, match="does not fit"):
        lf.design(default_table().replace(filter_order=1.0, zero=1e-4, pole1=5.0, filter_unit_dc=1.0), T)


def test_the_step_is_integer_arithmetic():
    c = lf.design(default_table(), T)
    s, _ = lf.step(lf.initial_state(c), law.LawInputs(np.array([0.01]), np.array([0.1]), np.array([0.001])), c)
    for field in s:
        assert field.dtype == np.int64
    for name in ("k_f", "kfb", "lr_sos", "bend_sos", "inv_t"):
        assert getattr(c, name).dtype == np.int64


def test_effective_coefficients_are_within_half_an_lsb_of_the_exact_ones():
    c = lf.design(_table(4, "final")[1], T)
    eff = lf.effective_coefficients(c)
    lsb = c.q["biquad"].lsb
    for name in ("lr_sos", "est_sos", "bend_sos"):
        assert np.max(np.abs(getattr(eff, name) - getattr(c.exact, name))) <= lsb / 2


@pytest.mark.parametrize("n,point", POINTS)
def test_open_loop_command_error_is_bounded_in_wire_lsbs(n, point):
    """Fed the float loop's own recorded sensor sequence, the 32-bit law's δc stays within 0.25 of
    the wire's δc LSB (2^-20 rad) of the float law's at every cycle."""
    pm, table = _table(n, point)
    h = simulate(pm, table, TransientConfig(), record=True).history
    cf, cx = law.design(table, T), lf.design(table, T)
    sf, sx = law.initial_state(cf), lf.initial_state(cx)
    worst = 0.0
    for k in range(h["theta_m"].shape[0]):
        inp = law.LawInputs(h["theta_m"][k], h["dv_n"][k], h["delta_m"][k])
        sf, of = law.step(sf, inp, cf)
        sx, ox = lf.step(sx, inp, cx)
        worst = max(worst, float(np.abs(ox.delta_c - of.delta_c)[0]))
    assert worst <= 0.25 * WIRE_DC_LSB
    assert sx.saturations.sum() == 0


@pytest.mark.parametrize("n,point", POINTS)
def test_max_alpha_of_the_fixed_law_is_within_half_a_percent_of_float64(n, point):
    pm, table = _table(n, point)
    a = simulate(pm, table, TransientConfig()).max_alpha_deg[0]
    b = simulate(pm, table, TransientConfig(backend="fixed")).max_alpha_deg[0]
    assert abs(b / a - 1) < 0.005


def test_without_sensor_quantisation_fixed_follows_float_to_a_few_ppm():
    pm, table = _table(3, "final")
    cfg = dict(noise=False, quantise=False)
    a = simulate(pm, table, TransientConfig(**cfg)).max_alpha_deg[0]
    b = simulate(pm, table, TransientConfig(backend="fixed", **cfg)).max_alpha_deg[0]
    assert abs(b / a - 1) < 1e-5
