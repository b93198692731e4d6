"""The seams the next capabilities plug into (docs/acldt_opt.md, ARC-*): one evaluator behind every
user of it, registries of optimiser methods and control-law backends, every command's --help, and
the new-user defects of the architecture issue."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from acldt_opt.analysis.cases import get_case
from acldt_opt.analysis.evaluator import Evaluator, InProcessEvaluator, evaluate
from acldt_opt.analysis.transient import TransientConfig
from acldt_opt.cli import PASS_THROUGH, build_parser, command_names, main
from acldt_opt.errors import UsageError
from acldt_opt.optimize.methods import METHODS, get_runner, run_method
from acldt_opt.optimize.problem import Problem
from flight_sw.backends import BACKENDS, LawBackend, check_backend, get_backend
from flight_sw.errors import FlightSwError
from flight_sw.params import ParamError


class CountingEvaluator:
    """An evaluator that wraps the in-process one and counts what it is asked: stands for the
    future bus evaluator."""

    name = "counting"

    def __init__(self, inner: InProcessEvaluator) -> None:
        self.inner = inner
        self.case, self.vehicle, self.pm, self.cfg = inner.case, inner.vehicle, inner.pm, inner.cfg
        self.calls = {"margins": 0, "transients": 0, "tables": 0}

    def table(self, design):
        return self.inner.table(design)

    def margins(self, tables):
        self.calls["margins"] += 1
        self.calls["tables"] += len(tables)
        return self.inner.margins(tables)

    def transients(self, tables, cfg=None, record=False):
        self.calls["transients"] += 1
        self.calls["tables"] += len(tables)
        return self.inner.transients(tables, cfg, record)

    def closed_loop_radius(self, table):
        return self.inner.closed_loop_radius(table)


@pytest.fixture(scope="module")
def case1_evaluator():
    return InProcessEvaluator(get_case(1), cfg=TransientConfig(noise=False))


def test_the_optimisers_go_through_the_evaluator_they_are_given(case1_evaluator):
    counting = CountingEvaluator(case1_evaluator)
    problem = Problem(get_case(1), evaluator=counting)
    res = run_method(problem, "acldt", max_major=1)
    assert counting.calls["margins"] == res.evaluations["frequency"] > 0
    assert counting.calls["transients"] >= 1 and res.evaluations["transient"] > 0
    assert problem.point_json(res.final)["max_alpha_deg"] is not None


def test_evaluate_through_a_wrapped_evaluator_gives_the_same_numbers(case1_evaluator):
    design = dict(get_case(1).point("initial").params)
    a = evaluate(case1_evaluator, design, point="initial")
    b = evaluate(CountingEvaluator(case1_evaluator), design, point="initial")
    assert a.max_alpha_deg == b.max_alpha_deg and a.margins.as_dict() == b.margins.as_dict()
    assert b.to_json()["evaluator"] == "counting" and b.to_json()["backend"] == "float64"


def test_the_in_process_evaluator_satisfies_the_protocol(case1_evaluator):
    for name in ("name", "case", "vehicle", "pm", "cfg", "table", "margins", "transients", "closed_loop_radius"):
        assert hasattr(case1_evaluator, name), name
    assert Evaluator.__doc__


def test_the_linear_transient_model_agrees_with_the_simulation_without_noise(case1_evaluator):
    lin = InProcessEvaluator(get_case(1), cfg=TransientConfig(noise=False), transient_model="linear")
    table = case1_evaluator.table(get_case(1).point("initial").params)
    a = float(case1_evaluator.transients([table]).max_alpha_deg[0])
    b = float(lin.transients([table]).max_alpha_deg[0])
    assert abs(a / b - 1) < 2e-3  # the simulation quantises the IMU; the linear loop does not


def test_every_registered_method_has_a_runner():
    for name in METHODS:
        assert callable(get_runner(name))
    with pytest.raises(UsageError, match="unknown optimisation method 'nope'"):
        get_runner("nope")


def test_a_method_refuses_an_option_it_does_not_have():
    problem = Problem(1, cfg=TransientConfig(noise=False))
    with pytest.raises(UsageError, match="takes no option model"):
        run_method(problem, "acldt", max_major=1, model="smooth")


def test_the_float64_backend_is_registered_and_satisfies_the_protocol():
    assert "float64" in BACKENDS
    assert isinstance(get_backend("float64"), LawBackend)
    with pytest.raises(ParamError, match="unknown control-law backend 'q15'"):
        check_backend("q15")
    with pytest.raises(FlightSwError):
        TransientConfig(backend="q15")


@pytest.mark.parametrize("command", command_names())
def test_help_works_for_every_command(command):
    proc = subprocess.run([sys.executable, "-m", "acldt_opt.cli", command, "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "usage" in proc.stdout.lower()


def test_pass_through_commands_are_listed_in_the_top_level_help():
    proc = subprocess.run([sys.executable, "-m", "acldt_opt.cli", "--help"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0
    for name in PASS_THROUGH:
        assert name in proc.stdout


@pytest.mark.parametrize("argv", [
    ["evaluate", "--case", "1", "--backend", "float64", "--json"],
    ["optimize", "--case", "1", "--backend", "float64", "--max-major", "1", "--quiet", "--json"],
])
def test_backend_float64_is_accepted(argv, capsys):
    assert main(argv) == 0
    assert '"backend": "float64"' in capsys.readouterr().out


@pytest.mark.parametrize("command", ["evaluate", "optimize", "sil", "bode"])
def test_an_unknown_backend_is_a_usage_error(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--case", "1", "--backend", "q15"])
    assert exc.value.code == 2
    assert "invalid choice: 'q15'" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["evaluate", "optimize", "bode", "sil"])
def test_a_binary_params_file_is_a_clear_error(command, tmp_path, capsys):
    p = tmp_path / "design.toml"
    p.write_bytes(bytes(range(256)) * 4)
    assert main([command, "--case", "3", "--params", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not a text file" in err and "Traceback" not in err


def test_optimize_refuses_kd_lr_on_a_conventional_case_like_evaluate(tmp_path, capsys):
    p = tmp_path / "design.toml"
    design = dict(get_case(3).point("initial").params, kd_lr=0.5)
    p.write_text("".join(f"{k} = {v!r}\n" for k, v in design.items()))
    for command in ("evaluate", "optimize"):
        assert main([command, "--case", "3", "--params", str(p)]) == 2
        assert "kd_lr must be 0" in capsys.readouterr().err


def test_bode_does_not_create_missing_folders(tmp_path, capsys):
    out = tmp_path / "no" / "such" / "bode.png"
    assert main(["bode", "--case", "1", "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


def test_sil_and_evaluate_default_to_the_same_point():
    parser = build_parser()
    assert parser.parse_args(["sil", "--case", "5"]).point == parser.parse_args(["evaluate", "--case", "5"]).point


def test_every_json_output_of_evaluate_names_its_backend_and_evaluator(capsys):
    assert main(["evaluate", "--case", "2", "--no-noise", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["backend"] == "float64" and out["evaluator"] == "in-process"
    assert np.isfinite(out["max_alpha_deg"])


def test_every_method_runs_on_the_batched_margin_refinement():
    from acldt_opt.optimize.methods import ACLDT_MARGIN_REFINE, make_problem

    assert ACLDT_MARGIN_REFINE == "batch"
    assert make_problem("acldt", 3).evaluator.engine.refine == "batch"
    for name in ("sqp", "slsqp", "trust-constr"):
        assert make_problem(name, 3).evaluator.engine.refine == "batch"


@pytest.mark.slow
def test_acldt_case3_reproduces_the_published_report():
    """docs/optimizer_report: ACLDT case 3 as the study ran it (one run from the study's basis rule, the
    default) ends at 0.3537 deg after 581 frequency and 128 transient runs on the batched margin
    refinement, on issue 23's vehicle as refitted at 6f6f692 on 25 December 2026 (the every-basis search:
    0.3455 deg after 10822/2678). On the vehicles before, the one run ended at 0.3542 deg after 575/149
    (refitted at d0a6be1), 0.3501 deg after 797/198 (issue 23's first vehicle) and 0.3620 deg after
    1309/339 (issue 4's). The golden below is still the d0a6be1 report's (0.3542 after 575/149): this
    report's run is within its 1 % and its budget.

    The run is deterministic on one host (held here: a second run in the same process is bit-equal),
    but its path is not portable at the last bit: the LP's exchanges branch on margins that differ at
    rounding level between BLAS kernels (an AMD EPYC host, 16 December 2026: 0.36325 deg after 713/176
    for one run on issue 4's vehicle). Across hosts the contract is the stopping point within ACLDT's
    documented scatter (~1 %, docs/optimizer.md) of the report's, every constraint met, within the
    report's evaluation budget."""
    from acldt_opt.optimize.methods import make_problem

    problem = make_problem("acldt", 3)
    res = run_method(problem, "acldt")
    again = run_method(make_problem("acldt", 3), "acldt")
    assert float.hex(again.final.cost) == float.hex(res.final.cost)
    assert again.evaluations == res.evaluations
    assert res.final.cost == pytest.approx(0.3542, rel=0.01)
    assert res.evaluations["frequency"] <= 1.5 * 575 and res.evaluations["transient"] <= 1.5 * 149
    assert res.final.all_met(problem)
