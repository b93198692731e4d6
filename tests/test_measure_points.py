"""The ten published points measured in lockstep (docs/measure.md, MEAS-5/MEAS-6): the measured
margins against the analytic ones, float64 and fixed-point law.

The record of a lockstep measurement run comes from the in-process wire loop here
(:func:`acldt_opt.measure.runner.simulated_record`: the bench's plant cycle, law, injection and wire
formats without the bus — ten points in seconds instead of many minutes in the one-CPU guest);
``tests/test_measure_vcan.py`` measures on the bus itself and checks it agrees. Stated tolerance:
0.2 dB (GML, GMH, GMB), 1° (PMR, PMB) against ``acldt evaluate``'s margins, with the plant integrated
at the measurement's 1.25 ms (``MEASURE_RK4_STEP_S``). On the vehicle's own 5 ms grid GMB is the
bench model's (the same engine on the plant as the bench integrates it) within 0.25 dB and 1.2–2.5 dB
below the exact model's: the RK4 integrator's damping of the second bending mode (docs/measure.md).
"""

from __future__ import annotations

import pytest
from conftest import PUBLISHED_POINTS

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.measure.runner import MEASURE_RK4_STEP_S, TOLERANCE, measure_in_process

GMB_BENCH_TOL = 0.25  # dB: the resonance fit through five points a bin apart, after 3.5 time constants
GMB_MODEL_GAP = (-2.5, -1.2)  # dB: measured − exact model, the integrator's extra damping of mode 2


#: the fixed-point law costs ~8x the float64 one per step in numpy: three points in CI (a first-order and a
#: fourth-order design, one of each load relief), all ten opt-in ("fixed-all": -m optin; docs/measure.md)
FIXED_POINTS = [(1, "initial"), (4, "final"), (5, "initial")]
WHICH = {"float64": PUBLISHED_POINTS, "fixed": FIXED_POINTS, "fixed-all": PUBLISHED_POINTS}


def _points(which):
    return [(n, p, dict(get_case(n).point(p).params)) for n, p in which]


@pytest.fixture(scope="module", params=["float64", "fixed", pytest.param("fixed-all", marks=pytest.mark.optin)])
def measured(request):
    return request.param, measure_in_process(_points(WHICH[request.param]), backend=request.param.split("-")[0])


def _table(backend: str, results) -> str:
    rows = [f"lockstep, {backend} law: measured − analytic (GMB: also − bench model); largest 1-σ of a point"]
    for r in results:
        d = r.to_json()
        cells = " ".join(f"{m.upper()} {d['difference'][m]:+.3f}" for m in MARGINS)
        rows.append(f"  case {r.case} {r.point:<7} {cells}  GMB−bench {d['difference_bench_model']['gmb']:+.3f}  "
                    f"σ ≤ {d['residual']['max_sigma_db']:.2f} dB / {d['residual']['max_sigma_deg']:.2f}°")
    return "\n".join(rows)


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_the_measured_margins_equal_the_analytic_ones_within_the_stated_tolerance(measured) -> None:
    backend, results = measured
    print("\n" + _table(backend, results))
    assert len(results) == len(WHICH[backend])
    for r in results:
        d = r.to_json()
        assert not r.warnings, (r.case, r.point, r.warnings)
        for m in ("gml", "gmh"):
            assert abs(d["difference"][m]) <= TOLERANCE["gain_db"], (r.case, r.point, m, d["difference"][m])
        for m in ("pmr", "pmb"):
            assert abs(d["difference"][m]) <= TOLERANCE["phase_deg"], (r.case, r.point, m, d["difference"][m])
        assert abs(d["difference"]["gmb"]) <= TOLERANCE["gain_db"], (r.case, r.point, d["difference"]["gmb"])
        assert r.rk4_step_s == MEASURE_RK4_STEP_S and all(d["within_tolerance"].values()), d["within_tolerance"]
        assert d["residual"]["max_sigma_db"] < 0.5 and d["residual"]["max_sigma_deg"] < 3.0
        assert abs(d["delay"]["effective_delay_ms"]) < 0.05  # lockstep: no delay beyond the model's


def test_every_crossing_the_model_has_is_measured(measured) -> None:
    _, results = measured
    for r in results:
        for name in ("gml", "pmr", "gmh", "pmb"):
            assert len(r.measured.crossings[name]) == len(r.analytic.crossings[name]), (r.case, r.point, name)


def test_on_the_vehicles_5_ms_grid_gmb_is_the_bench_models_and_below_the_exact_models() -> None:
    """What the first measurement found (docs/measure.md, MEAS-6): flown on the spec's RK4 step, the
    second bending mode is damped by the integrator, GMB lies 1.2–2.5 dB below the exact model and
    within the resonance fit's 0.25 dB of the bench model; the other margins do not move."""
    for r in measure_in_process(_points([(1, "final"), (4, "final")]), backend="float64", rk4_step_s=None):
        d = r.to_json()
        assert r.rk4_step_s == 0.005 and d["plant_rk4_step_s"] == 0.005
        assert abs(d["difference_bench_model"]["gmb"]) <= GMB_BENCH_TOL, (r.case, r.point, d["difference_bench_model"])
        assert GMB_MODEL_GAP[0] < d["difference"]["gmb"] < GMB_MODEL_GAP[1], (r.case, r.point, d["difference"])
        for m in ("gml", "gmh"):
            assert abs(d["difference"][m]) <= TOLERANCE["gain_db"], (r.case, r.point, m)
        for m in ("pmr", "pmb"):
            assert abs(d["difference"][m]) <= TOLERANCE["phase_deg"], (r.case, r.point, m)


def test_a_chirp_gives_the_overview_and_the_rigid_body_margins_coarsely() -> None:
    """MEAS-11: a 30 s logarithmic chirp on case 4 final, estimated by cross-spectra: every kept point
    coherent (γ² ≥ 0.5), the rigid-body margins within 0.5 dB / 1° of the bench model and PMB within
    5°; GMB is not claimed (the sweep passes the mode too fast: docs/measure.md)."""
    (r,) = measure_in_process([(4, "final", dict(get_case(4).point("final").params))], backend="float64",
                              signal="chirp", plan_options={"run_s": 30.0})
    d = r.to_json()
    assert len(d["points"]) > 50 and all(p["coherence"] >= 0.5 for p in d["points"])
    diff = d["difference_bench_model"]
    assert abs(diff["gml"]) < 0.5 and abs(diff["gmh"]) < 0.5 and abs(diff["pmr"]) < 1.0 and abs(diff["pmb"]) < 5.0
