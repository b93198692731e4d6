"""The package's TOML data (published cases, bands, optimiser setup) through the one schema: the files
load; broken text gets a DataError naming the file, the table, the key and the allowed range."""

from __future__ import annotations

import re
from importlib import resources

import pytest

from acldt_opt.analysis.cases import get_case, load_cases
from acldt_opt.analysis.margins import load_bands
from acldt_opt.optimize.problem import load_setup
from plant_sim.errors import PlantSimError
from plant_sim.schema import DataError


def _text(name: str) -> str:
    return resources.files("acldt_opt").joinpath(f"data/{name}").read_text()


CASES, BANDS, SETUP = _text("published_cases.toml"), _text("bands.toml"), _text("acldt.toml")


def _edit(text: str, old: str, new: str) -> str:
    assert text.count(old) >= 1, f"fixture text {old!r} not in the packaged file"
    return text.replace(old, new, 1)


def test_data_error_is_the_plant_sim_base():
    assert issubclass(DataError, PlantSimError)


def test_packaged_files_load():
    assert sorted(load_cases()) == [1, 2, 3, 4, 5, 6]
    assert load_bands(3).pmb == (55.0, 85.0)
    assert load_setup(get_case(3)).basis == ("k_f", "zero", "pole1", "tau_est", "kfb")


# -- published_cases.toml -------------------------------------------------------------------------
CASE_ERRORS = {
    "unknown key": (_edit(CASES, "q_psf = 4670\n", "q_psf = 4670\nmach = 1.2\n"),
                    r"published_cases.toml \[case.1\]: unknown key\(s\) 'mach'"),
    "missing key": (_edit(CASES, "k_f = 2.0634\n", ""),
                    r"\[case.1.initial\]: missing key 'k_f' \(allowed \[0.05, 10\]"),
    "out of range": (_edit(CASES, "q_psf = 6000", "q_psf = -6000"),
                     r"\[case.5\]: 'q_psf' = -6000 is out of range; allowed \(0, 20000\] lb/ft\^2"),
    "wrong type": (_edit(CASES, "tau_lr = 1.0392", 'tau_lr = "long"'),
                   r"\[case.1.initial\]: 'tau_lr' must be a number in \[0.01, 30\] s, got 'long'"),
    "bad choice": (_edit(CASES, 'filter = "first_order"', 'filter = "third_order"'),
                   r"\[case.1\]: 'filter' must be one of 'first_order', 'fourth_order'"),
    "unknown case": (_edit(CASES, "[case.6]\n", "[case.7]\n"), r"\[case\]: unknown table\(s\) '7'"),
    "constraint without range": (_edit(CASES, "ranges = { gml = 0.05, pmr = 0.05, gmh = 0.05, pmb = 0.05 }",
                                       "ranges = { gml = 0.05, pmr = 0.05, gmh = 0.05 }"),
                                 r"\[constraints.first_order_nominal\] constrains gml, pmr, gmh, pmb"),
    "positive GMH constraint": (_edit(CASES, "gmh = -6.05", "gmh = 6.05"),
                                r"\[constraints.first_order_nominal\]: 'gmh' = 6.05 is out of range; "
                                r"allowed \[-40, 0\] dB"),
    "unknown constraint set": (_edit(CASES, 'constraints = "fourth_order_worst"', 'constraints = "worst"'),
                               r"\[case.5\]: 'constraints' must name a \[constraints.NAME\] table"),
    "fourth order without pole2": (_edit(CASES, "pole2 = 1.1332\n", ""),
                                   r"\[case.5.initial\]: missing key 'pole2'"),
    "notch differs from the FSW": (_edit(CASES, "wn_num = 0.70088", "wn_num = 0.7"),
                                   r"\[notch\]: 'wn_num' = 0.7 differs"),
    "not TOML": ("case = [", r"published_cases.toml: not valid TOML"),
}


@pytest.mark.parametrize("text, message", CASE_ERRORS.values(), ids=CASE_ERRORS.keys())
def test_broken_published_cases_name_the_key(text, message):
    with pytest.raises(DataError, match=message):
        load_cases(text)


# -- bands.toml -----------------------------------------------------------------------------------
BAND_ERRORS = {
    "unknown key": (BANDS + "[case.5]\ngmh = [10.0, 55.0]\ngmx = [1.0, 2.0]\n",
                    r"bands.toml \[case.5\]: unknown key\(s\) 'gmx'; allowed: gmb, gmh, gml, pmb, pmr"),
    "missing key": (_edit(BANDS, "pmr = [3.0, 50.0]\n", ""), r"bands.toml \[default\]: missing key 'pmr'"),
    "out of range": (_edit(BANDS, "gml = [0.05, 8.0]", "gml = [0.0, 8.0]"),
                     r"\[default\]: 'gml\[0\]' = 0.0 is out of range; allowed \(0, 10000\] rad/s"),
    "wrong type": (_edit(BANDS, "gml = [0.05, 8.0]", "gml = 8.0"),
                   r"\[default\]: 'gml' must be a pair \[lo, hi\] in \(0, 10000\] rad/s, got 8.0"),
    "lo >= hi": (BANDS + "[case.5]\ngmh = [55.0, 10.0]\n", r"\[case.5\]: 'gmh' = \[55.0, 10.0\] needs lo < hi"),
    "unknown case": (BANDS + "[case.9]\ngmh = [10.0, 55.0]\n", r"bands.toml \[case\]: unknown table\(s\) '9'"),
}


@pytest.mark.parametrize("text, message", BAND_ERRORS.values(), ids=BAND_ERRORS.keys())
def test_broken_bands_name_the_key(text, message):
    with pytest.raises(DataError, match=message):
        load_bands(5, text)


def test_band_override_applies_to_its_case_only():
    text = BANDS + "[case.5]\ngmh = [10.0, 55.0]\n"
    assert load_bands(5, text).gmh == (10.0, 55.0)
    assert load_bands(4, text) == load_bands(4)


# -- acldt.toml -----------------------------------------------------------------------------------
SETUP_ERRORS = {
    "unknown key": (_edit(SETUP, "[variable.k_f]\n", "[variable.k_f]\nstep = 0.1\n"),
                    r"acldt.toml \[variable.k_f\]: unknown key\(s\) 'step'; allowed: floor, hi, lo"),
    "unknown variable": (_edit(SETUP, "[variable.k_f]\n", "[variable.k_g]\nlo = 1.0\n[variable.k_f]\n"),
                         r"acldt.toml \[variable\]: unknown table\(s\) 'k_g'"),
    "missing key": (_edit(SETUP, "lo = 0.05\nhi = 3.0\n", "hi = 3.0\n"),
                    r"\[variable.tau_est\]: missing key\(s\) 'lo'"),
    "out of range": (_edit(SETUP, "hi = 1.5\n", "hi = 2.5\n"),
                     r"\[variable.kfb\]: bounds 'lo' = 0.02, 'hi' = 2.5 of 'kfb' must satisfy lo < hi inside "
                     r"the flight software's range \[0, 2\] s"),
    "lo >= hi": (_edit(SETUP, "lo = 1.0\nhi = 4.0\n", "lo = 4.0\nhi = 1.0\n"),
                 r"\[variable.k_f\]: bounds 'lo' = 4, 'hi' = 1 of 'k_f' must satisfy lo < hi"),
    "zero floor": (_edit(SETUP, "floor = 0.05\n", "floor = 0\n"),
                   r"\[variable.tau_est\]: 'floor' = 0 is out of range; allowed \(0, 1000\]"),
    "wrong type": (_edit(SETUP, "floor = 1.0\n", 'floor = "one"\n'),
                   r"\[variable.k_f\]: 'floor' must be a number"),
    "basis of the wrong size": (_edit(SETUP, 'basis = ["k_f", "zero", "pole1", "tau_est", "kfb"]',
                                      'basis = ["k_f", "zero", "pole1", "tau_est"]'),
                                r"acldt.toml \[case.3\]: 'basis' needs 5 distinct free variables of case 3"),
    "basis not free": (_edit(SETUP, 'basis = ["k_f", "zero", "pole1", "tau_est", "kfb"]',
                             'basis = ["k_f", "zero", "pole1", "tau_est", "kd_lr"]'),
                       r"\[case.3\]: 'basis' needs 5 distinct free variables of case 3 \(one per constraint, "
                       r"from k_f, zero, pole1, pole2, tau_est, kfb, kv_lr, tau_lr\)"),
    "basis repeats": (_edit(SETUP, 'basis = ["k_f", "zero", "pole1", "tau_est", "kfb"]',
                            'basis = ["k_f", "zero", "pole1", "kfb", "kfb"]'),
                      r"\[case.3\]: 'basis' repeats 'kfb'"),
    "basis unknown name": (_edit(SETUP, 'basis = ["k_f", "zero", "pole1", "tau_est", "kfb"]',
                                 'basis = ["k_f", "zero", "pole1", "tau_est", "kff"]'),
                           r"\[case.3\]: 'basis' has unknown name\(s\) 'kff'"),
}


@pytest.mark.parametrize("text, message", SETUP_ERRORS.values(), ids=SETUP_ERRORS.keys())
def test_broken_setup_names_the_key(text, message):
    with pytest.raises(DataError, match=message):
        load_setup(get_case(3), text)


def test_setup_case_override_of_one_bound():
    text = SETUP.replace("[case.3]\n", "[case.3.variable.k_f]\nhi = 3.0\n\n[case.3]\n", 1)
    assert re.search(r"\[case.3.variable.k_f\]", text)
    setup = load_setup(get_case(3), text)
    assert (setup.variables["k_f"].lo, setup.variables["k_f"].hi) == (1.0, 3.0)
    assert load_setup(get_case(4), text).variables["k_f"].hi == 4.0
