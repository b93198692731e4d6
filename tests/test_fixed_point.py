"""The fixed-point law analysed (docs/fixed_point.md, FXP-*): Q-format table, quantised filter
responses, the margins of the law the backend runs, the word-length study, the regression goldens."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from acldt_opt.analysis import quantisation as qz
from acldt_opt.analysis.cases import CASE_NUMBERS, MARGINS, case_plant, fsw_table, get_case
from acldt_opt.analysis.law_z import accumulator_highpass, combine_z, estimator_dc_error, law_coefficients
from acldt_opt.analysis.margins import MarginEngine, load_bands
from acldt_opt.analysis.transient import TransientConfig, simulate
from acldt_opt.cli import main
from flight_sw import law
from flight_sw import law_fixed as lf
from flight_sw.errors import ParamError
from flight_sw.params import default_table
from plant_sim.vehicle import default_vehicle
from plant_sim.wind import RampWind

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden" / "fixed_law_delta_c.npz"
T = 0.01
POINTS = [(n, p) for n in CASE_NUMBERS for p in ("initial", "final") if p in get_case(n).points]
CMD_LSB = lf.formats(32)["command"].lsb

# the stated bounds (docs/fixed_point.md)
FILTER_DB_BOUND, FILTER_DEG_BOUND = 1e-4, 1e-4     # quantised vs exact filter response, 32 bits
MARGIN_DB_BOUND, MARGIN_DEG_BOUND = 1e-3, 1e-3     # fixed vs float64 margins, 32 bits
Z_VS_W_REL = 1e-9                                  # z-domain law with float coefficients vs w-plane law
CANNED_LSB_BOUND = 128                             # per-cycle |δc_fixed − δc_float|, canned inputs, command LSBs
DEAD_BAND_LSB = 32                                 # zero wind, zero noise: |δc_fixed − δc_float| once settled


def _engine_and_tables(n):
    case = get_case(n)
    pm = case_plant(case, default_vehicle())
    return pm, MarginEngine(pm, load_bands(n)), {p: fsw_table(case, case.point(p).params, pm) for p in case.points}


def test_the_docs_q_format_table_is_the_declared_one():
    text = (ROOT / "docs" / "fixed_point.md").read_text(encoding="utf-8")
    assert qz.q_format_markdown(32) in text


@pytest.mark.parametrize("n,point", POINTS)
def test_quantised_filter_responses_are_within_the_stated_bound(n, point):
    _, engine, tables = _engine_and_tables(n)
    errs = qz.filter_response_errors(tables[point], T, 32)
    assert set(errs) == {label for _, label in qz.FILTERS}
    for db, deg in errs.values():
        assert 0.0 <= db <= FILTER_DB_BOUND and 0.0 <= deg <= FILTER_DEG_BOUND
    # at 16 bits the same filters are visibly off: the measure is not blind
    assert max(db for db, _ in qz.filter_response_errors(tables[point], T, 16).values()) > 100 * FILTER_DB_BOUND


@pytest.mark.parametrize("n", CASE_NUMBERS)
def test_z_domain_law_with_the_float_coefficients_equals_the_w_plane_law(n):
    _, engine, tables = _engine_and_tables(n)
    z_engine = MarginEngine(engine.pm, engine.bands, sp=engine.sp, z_domain=True)
    omega = np.logspace(-1, math.log10(0.99 * math.pi / T), 500)
    for table in tables.values():
        assert np.max(np.abs(z_engine.loop(table) / engine.loop(table) - 1.0)) < Z_VS_W_REL
        assert np.max(np.abs(z_engine.loop(table, omega) / engine.loop(table, omega) - 1.0)) < Z_VS_W_REL
        a, b = engine.margins(table).as_dict(), z_engine.margins(table).as_dict()
        for m in MARGINS:
            assert abs(a[m] - b[m]) < Z_VS_W_REL * max(1.0, abs(a[m]))
        # the numpy reference of the z-domain loop is the compiled one
        z = np.exp(1j * omega * T)
        ref = combine_z(engine.sp.responses(z)[:3], law.design(table, T), z).loop
        assert np.max(np.abs(ref / z_engine.loop(table, omega) - 1.0)) < 1e-12


@pytest.mark.parametrize("n", CASE_NUMBERS)
def test_fixed_backend_margins_agree_with_float64_within_the_stated_bound(n):
    _, engine, tables = _engine_and_tables(n)
    fx = MarginEngine(engine.pm, engine.bands, sp=engine.sp, backend="fixed")
    for table in tables.values():
        a, b = engine.margins(table).as_dict(), fx.margins(table).as_dict()
        for m in MARGINS:
            bound = MARGIN_DEG_BOUND if m in ("pmr", "pmb") else MARGIN_DB_BOUND
            assert abs(b[m] - a[m]) <= bound, (m, a[m], b[m])
        assert any(b[m] != a[m] for m in MARGINS)  # the quantised law, not the float one


def test_the_quantised_estimator_keeps_the_accumulator_leak_uncancelled():
    """With quantised coefficients LP(1) ≠ 1: (1 − LP)/(1 − z⁻¹) keeps a pole at z = 1 of residue −ε."""
    case = get_case(2)
    table = fsw_table(case, case.point("final").params, case_plant(case, default_vehicle()))
    exact, quant = law.design(table, T).est_sos[0], law_coefficients(table, T, "fixed").est_sos[0]
    eps = estimator_dc_error(quant)
    assert abs(estimator_dc_error(exact)) < 1e-14 and abs(eps) > 1e-8
    z = np.exp(1j * np.array([1e-4, 1e-5]) * T)
    # (1 − LP(z)) → −ε + j·ωτ·(…) as z → 1: the real part is the leak
    assert np.allclose(np.real(accumulator_highpass(quant, z) * (1 - 1 / z)), -eps, rtol=1e-2)
    finite = accumulator_highpass(exact, z)
    assert np.allclose(finite, table.tau_est / T, rtol=1e-3)  # cancelled: the finite (τ/T)(1 + w)/(…) at DC


def test_a_word_length_applies_to_fixed_point_backends_only():
    with pytest.raises(ParamError, match="fixed-point backend only"):
        TransientConfig(word_bits=16)
    with pytest.raises(ParamError, match="fixed-point backend only"):
        law_coefficients(default_table(), T, "float64", 16)


def test_evaluate_with_the_fixed_backend_reports_the_quantised_margins(capsys):
    argv = ["evaluate", "--case", "1", "--point", "final", "--no-noise", "--json"]
    assert main(argv) == 0
    flt = json.loads(capsys.readouterr().out)
    assert main(argv + ["--backend", "fixed"]) == 0
    fx = json.loads(capsys.readouterr().out)
    assert fx["backend"] == "fixed" and flt["backend"] == "float64"
    assert fx["margins"] != flt["margins"]
    for m in MARGINS:
        assert abs(fx["margins"][m] - flt["margins"][m]) <= MARGIN_DB_BOUND
    assert abs(fx["max_alpha_deg"] / flt["max_alpha_deg"] - 1) < 0.005


def test_bode_with_the_fixed_backend_draws_the_quantised_loop(tmp_path, capsys):
    out = tmp_path / "b.png"
    assert main(["bode", "--case", "3", "--point", "final", "--backend", "fixed", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000 and "wrote" in capsys.readouterr().out


def test_quantisation_command_reports_every_word_length(tmp_path, capsys):
    png = tmp_path / "q.png"
    assert main(["quantisation", "--case", "1", "--point", "final", "--no-noise", "--bits", "10,16,32",
                 "--json", "--out", str(png)]) == 0
    text = capsys.readouterr().out
    out = json.loads(text[:text.rindex("}") + 1])
    rows = {r["bits"]: r for r in out["rows"]}
    assert sorted(rows) == [10, 16, 32] and all(r["fits"] for r in rows.values())
    assert rows[32]["within_tolerance"] and not rows[10]["within_tolerance"]
    assert out["bits_needed"] == 32
    # the errors shrink with the word length
    assert rows[10]["dc_error_open_loop"] > rows[16]["dc_error_open_loop"] > rows[32]["dc_error_open_loop"]
    assert rows[32]["dc_error_open_loop"] <= CANNED_LSB_BOUND * CMD_LSB
    assert png.stat().st_size > 10_000


def test_quantisation_rejects_bad_word_lengths(capsys):
    assert main(["quantisation", "--case", "1", "--bits", "4..40"]) == 2
    assert "word lengths must be 8-32 bits" in capsys.readouterr().err


def test_a_design_that_does_not_fit_is_reported_not_crashed():
    case = get_case(1)
    pm = case_plant(case, default_vehicle())
    table = default_table().replace(filter_order=1.0, zero=1e-4, pole1=5.0, filter_unit_dc=1.0)
    engine = MarginEngine(pm, load_bands(1))
    study = qz.word_length_study(engine, table, TransientConfig(noise=False), [16, 32])
    assert [r.fits for r in study.rows] == [False, False] and study.bits_needed() is None
    assert all("does not fit" in r.reason for r in study.rows)


def test_the_rate_accumulator_stays_far_inside_its_range():
    """θ̇_high integrates c_V·ΔV_N + c_D·δ_m: the body rate plus the accumulated model error. Over the
    published transient it stays below 0.05 rad/s of its ±8 rad/s (case 1 initial, the largest of
    the ten points)."""
    case = get_case(1)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("initial").params, pm)
    h = simulate(pm, table, TransientConfig(backend="fixed"), record=True).history
    r = qz.replay(table, T, {k: h[k][:, 0] for k in ("theta_m", "dv_n", "delta_m")}, 32)
    assert 0.005 < r.rate_acc_max < 0.05 and sum(r.saturations.values()) == 0


GOLD = np.load(GOLDEN) if GOLDEN.exists() else None


@pytest.mark.parametrize("n,point", POINTS)
def test_fixed_law_matches_the_golden_delta_c_bit_for_bit(n, point):
    """The canned inputs (both limiters saturated, a chirp through the bending filter's band, inputs
    beyond their ranges) give exactly the recorded δc words; the float law stays within the stated
    LSB bound of them."""
    assert GOLD is not None and int(GOLD["word_bits"]) == 32
    case = get_case(n)
    table = fsw_table(case, case.point(point).params, case_plant(case, default_vehicle()))
    inputs = qz.canned_inputs(T)
    r = qz.replay(table, T, inputs, 32)
    raw = np.rint(r.delta_c[:, 0] / CMD_LSB).astype(np.int64)
    assert np.array_equal(raw * CMD_LSB, r.delta_c[:, 0])  # whole words
    assert np.array_equal(raw, GOLD[f"case{n}_{point}_delta_c"])
    assert [r.saturations[s] for s in lf.SATURATION_SIGNALS] == GOLD[f"case{n}_{point}_saturations"].tolist()
    assert np.max(np.abs(r.delta_c)) == pytest.approx(table.bucket_limit, abs=CMD_LSB)  # bucket limiter reached
    # beyond the declared ranges: clamped and counted, never wrapped
    assert min(r.saturations[s] for s in ("theta_m", "dv_n", "delta_m")) > 0
    t = np.arange(len(raw)) * T
    f = qz.replay(table, T, inputs).delta_c[:, 0]
    assert np.max(np.abs(r.delta_c)) <= table.bucket_limit + CMD_LSB  # clamped inputs: bounded, no wrap
    ok = t < 1.0  # before the 11° step (whose Δθ/T clamps the rate signal: the laws part there)
    assert np.max(np.abs(f[ok] - r.delta_c[ok, 0])) <= CANNED_LSB_BOUND * CMD_LSB


@pytest.mark.parametrize("n,point", [(1, "final"), (3, "final")])
def test_without_wind_or_noise_the_fixed_loop_settles_with_the_float_loop(n, point):
    """A 1° attitude command, zero wind, no noise, no sensor quantisation, 10 s: over the last 2 s
    the fixed loop's δc stays within the stated dead band of the float loop's (no limit cycle)."""
    case = get_case(n)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point(point).params, pm).replace(theta_c=math.radians(1.0))
    cfg = dict(noise=False, quantise=False, wind=RampWind(peak_deg=0.0, rise_s=5.0, fall_s=5.0))
    a = simulate(pm, table, TransientConfig(**cfg), record=True).history["delta_c"][-200:, 0]
    b = simulate(pm, table, TransientConfig(backend="fixed", **cfg), record=True).history["delta_c"][-200:, 0]
    assert np.max(np.abs(b - a)) <= DEAD_BAND_LSB * CMD_LSB
    assert np.ptp(b - a) <= DEAD_BAND_LSB * CMD_LSB
