"""The loop-measurement injection point of the flight software (flight_sw/injection.py, docs/measure.md):
the integer sine, the dwell and chirp generators of both law backends, the headroom rule, the limiter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import point_table

from flight_sw import law, law_fixed
from flight_sw.injection import (
    HEADROOM,
    MAX_TONES,
    FixedSine,
    InjectionConfig,
    Injector,
    Tone,
    check,
    injected_omega,
    phase_increment,
    phase_turns,
)

T = 0.01


@pytest.fixture(scope="module")
def table(vehicle):
    return point_table(vehicle, 4, "final")[1]


def _dwell(*tones: Tone, ramp: int = 0, run: int = 1000) -> InjectionConfig:
    return InjectionConfig("DWELL", tones, ramp, run)


def test_the_integer_sine_is_within_3e_7_of_the_sine_and_exact_at_the_quarter_turns() -> None:
    p = np.random.default_rng(3).integers(0, 2 ** 32, 100_000)
    got = FixedSine.of(p) / 2.0 ** 30
    assert np.max(np.abs(got - np.sin(p * 2 * math.pi / 2 ** 32))) < 3e-7
    assert list(FixedSine.of(np.array([0, 1 << 30, 2 << 30, 3 << 30]))) == [0, 1 << 30, 0, -(1 << 30)]


def test_the_injected_frequency_is_the_32_bit_increments_and_the_phase_the_wires_step() -> None:
    for w in (0.37, 2.96, 63.06, 122.753, 300.0):
        inc = phase_increment(w, T)
        assert abs(injected_omega(w, T) - w) <= math.pi / (2 ** 32 * T)  # half an increment step
        assert injected_omega(injected_omega(w, T), T) == injected_omega(w, T)
        assert 0 < inc < 2 ** 31
    assert phase_turns(math.pi) == 1 << 31 and phase_turns(2 * math.pi) == 0


@pytest.mark.parametrize("arith", ["float64", "fixed"])
def test_a_dwell_is_the_sum_of_its_tones_at_their_injected_frequencies(table, arith: str) -> None:
    tones = (Tone(2.96, 1e-3, 0.5), Tone(63.06, 5e-4, 2.0), Tone(122.75, 2e-4, 4.0))
    coeffs = (law if arith == "float64" else law_fixed).design([table], T)
    inj = Injector(_dwell(*tones), T, coeffs)
    lsb = 2.0 ** -law_fixed.formats()["command"].frac_bits
    for k in range(400):
        u, e, limited = inj.step(0.0)
        ref = sum(t.amplitude * math.sin(injected_omega(t.omega, T) * k * T
                                         + phase_turns(t.phase) * 2 * math.pi / 2 ** 32)
                  for t in tones)
        assert abs(e - ref) < (1e-12 if arith == "float64" else 4 * lsb + 3e-7 * 1.7e-3)
        assert u == e and not limited
        if arith == "fixed":
            assert e / lsb == round(e / lsb), "a command-format value"


def test_the_fixed_and_float_injections_agree_to_a_few_command_lsbs(table) -> None:
    cfg = _dwell(*(Tone(w, 4e-4, i * 0.7) for i, w in enumerate(np.linspace(1.5, 130.0, MAX_TONES))), ramp=50)
    a = Injector(cfg, T, law.design([table], T))
    b = Injector(cfg, T, law_fixed.design([table], T))
    diff = max(abs(a.step(0.0)[1] - b.step(0.0)[1]) for _ in range(600))
    lsb = 2.0 ** -law_fixed.formats()["command"].frac_bits
    # each amplitude rounded to the command format, the sine table's 3e-7, the sum's and envelope's roundings
    assert diff < MAX_TONES * (lsb / 2 + 4e-4 * 3e-7) + 2 * lsb


def test_the_fade_in_starts_at_zero_and_reaches_full_amplitude_at_the_ramps_end(table) -> None:
    inj = Injector(_dwell(Tone(50.0, 1e-3, math.pi / 2), ramp=100), T, law_fixed.design([table], T))
    e = np.array([inj.step(0.0)[1] for _ in range(300)])
    assert e[0] == 0.0
    assert np.all(np.abs(e[:100]) <= 1e-3 + 1e-9)
    assert np.max(np.abs(e[100:])) == pytest.approx(1e-3, rel=1e-3)
    assert np.max(np.abs(e[:10])) < 1e-3 * math.sin(math.pi / 2 * 10 / 100) ** 2  # sin²: a soft start


def test_a_chirp_sweeps_from_tone_0_to_tone_1_over_the_run(table) -> None:
    cfg = InjectionConfig("CHIRP", (Tone(5.0, 1e-3), Tone(100.0, 0.0)), 0, 4000)
    inj = Injector(cfg, T, law.design([table], T))
    e = np.array([inj.step(0.0)[1] for _ in range(4000)])
    for start in (0, 1800, 3600):  # zero crossings in 4 s windows: π per crossing
        window = e[start + 1:start + 400]
        crossings = np.count_nonzero(np.diff(np.sign(window)) != 0)
        expected = 5.0 * (100.0 / 5.0) ** ((start + 200) / 4000)  # a logarithmic sweep
        assert math.pi * crossings / 4.0 == pytest.approx(expected, rel=0.15)
    assert inj._sweep_inc == pytest.approx(phase_increment(100.0, T), rel=1e-3)  # ends at tone 1


def test_the_bucket_limiter_still_bounds_the_plants_command(table) -> None:
    for mod in (law, law_fixed):
        inj = Injector(_dwell(Tone(10.0, 0.05, math.pi / 2)), T, mod.design([table], T))
        u, e, limited = inj.step(0.09)  # δc near the 0.105 rad bucket limit, e = +0.05
        assert u == pytest.approx(table.bucket_limit, abs=1e-8) and limited
        assert e == pytest.approx(0.05, abs=1e-8)


def test_the_headroom_rule_frequencies_and_the_configuration_are_checked(table) -> None:
    b = table.bucket_limit
    ok = _dwell(Tone(3.0, 0.25 * b), Tone(60.0, 0.25 * b))
    assert check(ok, b, T) == "OK"
    assert check(_dwell(Tone(3.0, 0.3 * b), Tone(60.0, 0.25 * b)), b, T) == "OVER_HEADROOM"
    assert HEADROOM == 0.5
    assert check(_dwell(Tone(math.pi / T, 1e-4)), b, T) == "BAD_FREQUENCY"  # Nyquist
    assert check(_dwell(Tone(0.0, 1e-4)), b, T) == "BAD_FREQUENCY"
    assert check(_dwell(*(Tone(1.0 + i, 1e-5) for i in range(MAX_TONES + 1))), b, T) == "BAD_CONFIG"
    assert check(_dwell(Tone(3.0, 1e-4), ramp=1000, run=1000), b, T) == "BAD_CONFIG"
    assert check(_dwell(Tone(3.0, 1e-4), run=20001), b, T) == "BAD_CONFIG"
    assert check(InjectionConfig("CHIRP", (Tone(3.0, 1e-4),), 0, 100), b, T) == "BAD_CONFIG"
    assert check(InjectionConfig("CHIRP", (Tone(3.0, 1e-4), Tone(9.0, 1e-4)), 0, 100), b, T) == "BAD_CONFIG"
    assert check(InjectionConfig("OFF", (), 0, 100), b, T) == "OK"
    assert check(InjectionConfig("OFF", (Tone(3.0, 1e-4),), 0, 100), b, T) == "BAD_CONFIG"
