"""The loop measurement on the bus in lockstep (docs/measure.md): ``acldt measure`` in one User-Mode
Linux guest — case 4 final with the process's default (fixed-point) law and with float64.

The measured margins are within the stated tolerance of ``acldt evaluate`` (GMB of the bench model,
docs/measure.md), and equal to the last bit to the in-process twin of the same run
(:func:`acldt_opt.measure.runner.measure_in_process`) — so the ten-point test in process is the bus's.
Lockstep runs need no wall clock, so they are not ``realtime``: they run in the bus lane beside the
host's tests; the real-time measurements are ``tests/test_measure_realtime_vcan.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from measure_driver import CASE_4_FINAL, SHORT, measure_on_bus, twin

from acldt_opt.analysis.cases import MARGINS, get_case
from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import run_on_vcan
from acldt_opt.measure.runner import MEASURE_RK4_STEP_S, TOLERANCE, measure_in_process

ROOT = Path(__file__).resolve().parent.parent
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
pytestmark = [pytest.mark.vcan, pytest.mark.slow,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    return measure_on_bus(tmp_path_factory.mktemp("measure"),
                          {"fixed": CASE_4_FINAL, "float64": (*CASE_4_FINAL, "--backend", "float64", *SHORT)})


def _evaluate(backend: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "acldt_opt.cli", "evaluate", "--case", "4", "--point", "final",
                           "--json", "--backend", backend], capture_output=True, text=True, cwd=ROOT, timeout=300)
    return json.loads(proc.stdout)["margins"]


def test_acldt_measure_case_4_final_gives_the_margins_of_acldt_evaluate_within_tolerance(runs) -> None:
    """The issue's criterion, as typed: the process's default law (fixed), the default plan."""
    backend = "fixed"
    r = runs[backend]
    assert "margins" in r, r
    print(json.dumps({k: r[k] for k in ("margins", "analytic", "difference", "difference_bench_model")}, indent=1))
    evaluate = _evaluate(backend)
    assert set(r["margins"]) == set(evaluate) == set(MARGINS)
    assert r["analytic"] == pytest.approx(evaluate, abs=1e-9)  # the analytic column is acldt evaluate's
    for m in ("gml", "gmh", "gmb"):  # all five (the plant at the measurement's 1.25 ms RK4 step)
        assert abs(r["margins"][m] - evaluate[m]) <= TOLERANCE["gain_db"], m
    for m in ("pmr", "pmb"):
        assert abs(r["margins"][m] - evaluate[m]) <= TOLERANCE["phase_deg"], m
    assert r["plant_rk4_step_s"] == MEASURE_RK4_STEP_S and all(r["within_tolerance"].values()), r["within_tolerance"]
    assert not r["warnings"] and r["record"]["limited_cycles"] == 0 and r["record"]["late_commands"] == 0


@pytest.mark.parametrize("backend", ["fixed", "float64"])
def test_the_bus_measurement_equals_its_in_process_twin_to_the_last_bit(runs, backend) -> None:
    got = runs[backend]["margins"]
    want = twin(backend, short=backend == "float64")
    assert {m: float.hex(got[m]) for m in MARGINS} == {m: float.hex(want[m]) for m in MARGINS}


@pytest.mark.optin  # ~15 min in the guest
@pytest.mark.parametrize("backend", ["float64", "fixed"])
def test_the_ten_points_on_the_bus_equal_their_in_process_twins(tmp_path, backend) -> None:
    """MEAS-7 for all ten published points, in one bench: the bus's measured margins are the in-process
    twin's to the last bit (so MEAS-6, measured in process, holds on the bus)."""
    out = tmp_path / "ten.json"
    run_on_vcan([sys.executable, str(ROOT / "tests" / "measure_driver.py"), backend, str(out)], cwd=ROOT, timeout=7200)
    bus = json.loads(out.read_text())
    twins = measure_in_process([(r["case"], r["point"], dict(get_case(r["case"]).point(r["point"]).params))
                                for r in bus], backend=backend)
    for r, t in zip(bus, twins, strict=True):
        want = t.measured.as_dict()
        assert {m: float.hex(r["margins"][m]) for m in MARGINS} == {m: float.hex(want[m]) for m in MARGINS}, r["case"]
