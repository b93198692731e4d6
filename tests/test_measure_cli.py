"""``acldt measure`` without the bus (docs/measure.md, MEAS-10): bad input is a message and exit 2 before any
guest boots; the picture draws the measured points over the analytic curves."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
from conftest import point_table

from acldt_opt.analysis.cases import get_case
from acldt_opt.analysis.frequency import sample_plant_rk4
from acldt_opt.analysis.margins import MarginEngine, load_bands
from acldt_opt.cli import command_names, main
from acldt_opt.measure.estimate import MeasuredPoint, measured_margins
from acldt_opt.measure.plan import plan_dwell
from acldt_opt.measure.plot import draw_measurement

matplotlib.use("Agg")


@pytest.mark.parametrize("extra, fragment", [
    (["--window", "1"], "--window must be within 2..60 s"),
    (["--settle", "500"], "--settle must be within 1..120 s"),
    (["--signal", "chirp", "--settle", "5"], "--settle applies to the dwell"),
    (["--signal", "chirp", "--duration", "400"], "--duration must be within 5..199 s"),
    (["--condition", "high_aero"], "the bench flies the nominal plant only"),
    (["--debug-delay-cycle", "-1"], "--debug-delay-cycle needs a cycle >= 0"),
    (["--out", "/no/such/folder/x.png"], "--out"),
    (["--can-interface", "virtual"], "runs on SocketCAN"),
    (["--rk4-step-ms", "3"], "--rk4-step-ms: sample_period_s (0.01) must be a whole multiple of rk4_step_s (0.003)"),
    (["--rk4-step-ms", "-1"], "--rk4-step-ms: 'rk4_step_s' = -0.001 is out of range; allowed [0.0001, 0.1] s"),
])
def test_bad_measure_arguments_are_a_message_and_exit_2(capsys, extra, fragment) -> None:
    assert "measure" in command_names()
    rc = main(["measure", "--case", "4", "--point", "final", *extra])
    assert rc == 2
    assert fragment in capsys.readouterr().err


def test_the_picture_draws_the_measured_points_over_the_analytic_curves(vehicle) -> None:
    import matplotlib.pyplot as plt

    pm, table = point_table(vehicle, 4, "final")
    engine = MarginEngine(pm, load_bands(4))
    bench = MarginEngine(pm, load_bands(4), sp=sample_plant_rk4(pm))
    plan = plan_dwell(engine, table, settle_s=7.0)
    omega = np.array([t.omega for t in plan.tones])
    points = [MeasuredPoint(omega=w, L=complex(lw), role=t.role, sigma_db=0.05, sigma_deg=0.3)
              for w, lw, t in zip(omega, bench.loop(table, omega), plan.tones)]
    fig = plt.figure()
    drawn = draw_measurement(fig, engine=engine, bench=bench, table=table, analytic=engine.margins(table),
                             measured=measured_margins(points, engine.bands), points=points, case=get_case(4),
                             title="t")
    plt.close(fig)
    assert drawn["points"].shape == (len(points), 3)
    curve = np.interp(drawn["points"][:, 0], drawn["bench_curves"]["omega"], drawn["bench_curves"]["gain_db"])
    assert np.max(np.abs(drawn["points"][:, 1] - curve)) < 0.5  # the points sit on the bench model's curve
    phase = np.interp(drawn["points"][:, 0], drawn["curves"]["omega"], drawn["curves"]["phase_deg"])
    assert np.max(np.abs(drawn["points"][:, 2] - phase)) < 30.0  # on the analytic curve's branch
