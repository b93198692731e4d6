"""``acldt optimize`` and ``acldt report``: JSON keys, progress display, the log, the report files,
and bad arguments (exit code 2, a clear message, no traceback)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import re

import pytest

from acldt_opt.cli import main


def _optimize_json(log, *more):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["optimize", "--case", "1", "--method", "acldt", "--max-major", "1", "--json", "--log", str(log),
                   *more])
    return rc, json.loads(out.getvalue()), err.getvalue(), log.read_text()


@pytest.fixture(scope="module")
def acldt_json(tmp_path_factory):
    """One short ACLDT run of case 1 through the command line, as the study ran it (the default):
    (rc, json, stderr, log text); module-scoped, so the output is captured by redirection rather than capsys."""
    return _optimize_json(tmp_path_factory.mktemp("opt") / "trace.log")


@pytest.fixture(scope="module")
def every_json(tmp_path_factory):
    """The same with ``--search every`` (the project's every-basis search)."""
    return _optimize_json(tmp_path_factory.mktemp("opt") / "trace.log", "--search", "every")


def test_optimize_json_has_the_issues_keys(acldt_json):
    rc, out, _, _ = acldt_json
    assert {"initial", "final", "evaluations", "wall_s", "history"} <= set(out)
    for key in ("initial", "final"):
        assert {"params", "margins", "max_alpha_deg", "constraints_met"} <= set(out[key])
        assert set(out[key]["margins"]) == {"gml", "pmr", "gmh", "pmb", "gmb"}
        assert set(out[key]["constraints_met"]) == {"gml", "pmr", "gmh", "pmb"}  # case 1: no GMB constraint
        assert math.isfinite(out[key]["max_alpha_deg"])
    assert set(out["evaluations"]) == {"frequency", "transient"}
    assert out["evaluations"]["transient"] >= 7 and out["wall_s"] > 0
    assert [row["iteration"] for row in out["history"]] == [0, 1]
    assert {"max_alpha_deg", "margins", "params"} <= set(out["history"][1])
    assert rc == (0 if out["final"]["all_constraints_met"] else 1)


def test_optimize_json_names_the_search(acldt_json, every_json):
    # the default is ACLDT as the study ran it: one run from the study's basis rule
    _, one, _, _ = acldt_json
    s = one["search"]
    assert s["name"] == "single" and s["label"].startswith("single (study basis rule: ") and s["runs"] == 1
    assert s["project_extension"] is False and s["basis_rule"] == "conditioned" and len(s["initial_basis"]) == 4
    assert s["major_loops"] == len(one["history"]) - 1 == 1
    assert "basis_starts" not in one and one["trace"][0]["basis"] == s["initial_basis"]
    # --search every: the project's extension, its bases, the winning run's major loops, every start's summary
    _, every, _, _ = every_json
    s, starts = every["search"], every["basis_starts"]
    assert s["name"] == "every" and s["project_extension"] is True and s["runs"] == len(starts) >= 10
    assert s["label"] == f"every (project extension: {len(starts)} bases, best kept)"
    assert s["major_loops"] == starts[every["chosen_basis_start"] - 1]["major_loops"] == 1
    assert s["major_loops_all_runs"] == len(starts)
    assert all({"basis", "final_max_alpha_deg", "all_constraints_met", "major_loops", "stop_reason", "evaluations"}
               <= set(st) for st in starts)
    assert every["evaluations"]["transient"] > sum(st["evaluations"]["transient"] for st in starts)
    # the study's one run is the search's first start (its best-conditioned basis); the search is no worse
    assert starts[0]["basis"] == one["search"]["initial_basis"]
    assert float.hex(starts[0]["final_max_alpha_deg"]) == float.hex(one["final"]["max_alpha_deg"])
    assert starts[0]["evaluations"] == one["evaluations"]
    assert every["final"]["max_alpha_deg"] <= one["final"]["max_alpha_deg"]


def test_search_every_is_the_every_basis_search_bit_for_bit(every_json):
    # `--search every` is what `--basis-rule every` (the default before) ran: run_every_basis
    from acldt_opt.optimize.acldt import AcldtOptions, run_every_basis
    from acldt_opt.optimize.methods import make_problem

    _, out, _, _ = every_json
    ref = run_every_basis(make_problem("acldt", 1), options=AcldtOptions(max_major=1))
    assert float.hex(out["final"]["max_alpha_deg"]) == float.hex(ref.final.cost)
    assert out["evaluations"] == ref.evaluations and out["basis_starts"] == ref.extra["basis_starts"]
    assert out["chosen_basis_start"] == ref.extra["chosen_basis_start"]


def test_optimize_shows_one_progress_line_per_major_loop(every_json):
    # --search every: each start's major loops, tagged, then its end
    _, out, err, _ = every_json
    n = len(out["basis_starts"])
    assert n >= 10 and 1 <= out["chosen_basis_start"] <= n
    for k in range(1, n + 1):
        lines = [ln for ln in err.splitlines() if ln.startswith(f"start {k:2d}/{n} major")]
        assert len(lines) == 2, k  # the start and one major loop
        assert "Max alpha" in lines[1] and "G [GML" in lines[1] and "X [k_f=" in lines[1]
        assert sum(ln.startswith(f"start {k:2d}/{n} ended (basis ") for ln in err.splitlines()) == 1
    assert err.splitlines()[-1].startswith(f"best of {n} starts: start {out['chosen_basis_start']} (basis ")


def test_optimize_with_one_basis_shows_untagged_major_loops(acldt_json):
    _, out, err, _ = acldt_json  # the default: one run
    lines = [ln for ln in err.splitlines() if ln.startswith("major")]
    assert len(lines) == 2 and len(err.splitlines()) == 2 and "basis_starts" not in out


def test_optimize_log_has_the_full_trace(acldt_json):
    _, _, _, log = acldt_json
    assert "== major 1" in log and "dGML" in log and "minor 1 (MLPL 2 %)" in log and "stop:" in log


def test_optimize_modern_method_text_output(capsys, tmp_path):
    p = tmp_path / "final.toml"
    rc = main(
        ["optimize", "--case", "5", "--method", "sqp", "--max-major", "2", "--quiet", "--save-params", str(p)]
    )
    out = capsys.readouterr()
    assert "case 5, method sqp: Max alpha" in out.out
    assert re.search(r"evaluations: \d+ frequency runs, \d+ transient runs;", out.out)
    assert out.err == ""  # --quiet
    # exit 0 exactly when the final design meets every constraint
    assert rc == (1 if "NOT MET" in out.out else 0)
    # the saved design is accepted by 'evaluate --params' and does not diverge (exit 0)
    assert main(["evaluate", "--case", "5", "--params", str(p), "--json"]) == 0


@pytest.mark.parametrize(
    "argv,message",
    [
        (["optimize", "--case", "9"], "the study has cases 1-6"),
        (["optimize", "--case", "x"], "expected a case number"),
        (["optimize", "--case", "1", "--method", "simplex"], "invalid choice: 'simplex'"),
        (["optimize", "--case", "1", "--basis-rule", "best"], "invalid choice: 'best'"),
        (["optimize", "--case", "1", "--basis-rule", "every"], "the search from every initial basis is --search every"),
        (["optimize", "--case", "1", "--search", "all"], "invalid choice: 'all'"),
        (["optimize", "--case", "1", "--method", "sqp", "--rtol", "1.5"], "not a fraction in [0, 1)"),
        (["optimize", "--case", "1", "--max-major", "0"], "must be at least 1"),
        (["optimize", "--case", "1", "--max-major", "two"], "expected a whole number"),
        (["optimize"], "--case"),
        (["report", "--cases", "7"], "the study has cases 1-6"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize("argv,message", [
    (["optimize", "--case", "1", "--rtol", "0.5"], "method 'acldt' takes no option rtol"),
    (["optimize", "--case", "1", "--method", "sqp", "--basis-rule", "data"],
     "method 'sqp' takes no option basis_rule"),
    (["optimize", "--case", "1", "--method", "sqp", "--search", "every"], "method 'sqp' takes no option search"),
    (["optimize", "--case", "1", "--search", "every", "--basis-rule", "data"],
     "--basis-rule data: the basis rule chooses the initial basis of one run; --search every runs from every"),
    (["optimize", "--case", "1", "--search", "every", "--basis-rule", "conditioned"], "give one or the other"),
])
def test_an_option_of_another_method_is_a_clear_error(capsys, argv, message):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err


def test_an_unwritable_log_is_a_clear_error(capsys, tmp_path):
    rc = main(["optimize", "--case", "1", "--log", str(tmp_path / "no" / "such" / "dir" / "x.log")])
    err = capsys.readouterr().err
    assert rc == 2 and "--log" in err and "does not exist" in err and "Traceback" not in err


def test_a_bad_params_file_is_a_clear_error(capsys, tmp_path):
    p = tmp_path / "p.toml"
    p.write_text("k_f = 1.0\n")
    rc = main(["optimize", "--case", "1", "--params", str(p)])
    err = capsys.readouterr().err
    assert rc == 2 and "missing key(s)" in err


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_report_from_runs_and_from_a_results_file(capsys, tmp_path):
    out1, out2 = tmp_path / "r1", tmp_path / "r2"
    rc = main(["report", "--cases", "1", "--max-major", "1", "--quiet", "--out", str(out1)])
    md = (out1 / "report.md").read_text()
    assert (out1 / "report.png").stat().st_size > 10_000
    results = json.loads((out1 / "results.json").read_text())
    # exit 0 exactly when every run's final design meets every constraint
    assert rc == (0 if all(r["final"]["all_constraints_met"] for r in results["runs"]) else 1)
    assert [(r["method"], r.get("search", {}).get("name")) for r in results["runs"]] == [
        ("acldt", "single"), ("acldt", "every"), ("sqp", None)]
    a, e, s = results["runs"]
    for heading in (
        "## Six cases",
        "## ACLDT as the study ran it, beside the study and the every-basis search",
        "## ACLDT from every initial basis (the project's extension)",
        "## SQP against ACLDT",
        "## Final designs on the same evaluator",
        "Alternative against conventional",
        "Weighting factor R",
        "## Targets",
        "### Case 1: first-order filter, conventional load relief",
    ):
        assert heading in md
    # headings for an engineer: no issue numbers, no code identifiers
    headings = [line for line in md.splitlines() if line.startswith("#")]
    assert not [h for h in headings if "issue" in h.lower() or "`" in h or "sqp" in h or "acldt" in h]
    # the picture of every case, from the final designs re-run on the evaluator
    assert (out1 / "case1.png").stat().st_size > 10_000 and "](case1.png)" in md
    # the table's numbers are the runs' numbers; the finals re-run on the evaluator give the same Max α
    section = md.split("## Final designs on the same evaluator")[1].split("\n## ")[0]
    row = next(line for line in section.splitlines() if line.startswith("| 1 |")).split("|")[1:-1]
    za, ze, zs = (f"{r['final']['max_alpha_deg']:.4f}" for r in (a, e, s))
    assert [c.strip() for c in row[1:4] + row[6:9]] == [za, ze, zs, za, ze, zs]
    # side by side: the study's final, the study's one run (major loops, met) and the project's search
    section = md.split("## ACLDT as the study ran it")[1].split("\n## ")[0]
    assert "the project's extension, not the study's tool" in section
    row = [c.strip() for c in next(ln for ln in section.splitlines() if ln.startswith("| 1 |")).split("|")[1:-1]]
    pub = a["published"]
    assert row[1] == f"{pub['initial']['max_alpha_deg']:.4f} → {pub['final']['max_alpha_deg']:.4f}"
    assert row[3:5] == [za, f"{a['improvement_pct']:.1f}"]
    assert row[6:9] == [str(a["search"]["major_loops"]), "4/4" if a["final"]["all_constraints_met"] else row[7],
                        str(a["evaluations"]["transient"])]
    assert row[9:11] == [ze, f"{e['improvement_pct']:.1f}"]
    assert row[12:14] == [str(e["search"]["major_loops"]), f"{len(e['basis_starts'])} ({e['chosen_basis_start']})"]
    assert float(row[5]) == pytest.approx(a["improvement_pct"] - 100 * (1 - pub["final"]["max_alpha_deg"]
                                                                         / pub["initial"]["max_alpha_deg"]), abs=0.051)
    assert f"{a['final']['max_alpha_deg']:.4f}" in md
    assert f"| {a['evaluations']['frequency']} / {a['evaluations']['transient']} |" in md
    # rebuilding from the saved results gives the same report, without running anything
    assert main(["report", "--results", str(out1 / "results.json"), "--out", str(out2)]) == rc
    assert (out2 / "report.md").read_text() == md
    capsys.readouterr()


def test_report_refuses_a_file_that_is_not_a_results_file(capsys, tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"a": 1}')
    rc = main(["report", "--results", str(p), "--out", str(tmp_path / "o")])
    assert rc == 2 and "not a results file" in capsys.readouterr().err


def test_optimize_trace_prints_one_table_row_per_minor_and_major_loop(capsys):
    rc = main(["optimize", "--case", "1", "--max-major", "1", "--quiet", "--trace"])
    out = capsys.readouterr().out
    table = [line for line in out.splitlines() if line.startswith("|")]
    assert rc in (0, 1)
    assert "LP: status; on bounds" in table[0] and "exchanges (x: undone)" in table[0]
    minors = [line for line in table[2:] if re.match(r"\| 1\.\d ", line)]
    majors = [line for line in table[2:] if line.startswith("| **1**")]
    assert len(minors) >= 1 and len(majors) == 1 and len(table) == 2 + len(minors) + len(majors)


def test_trace_is_refused_for_a_method_without_one(capsys):
    rc = main(["optimize", "--case", "1", "--method", "sqp", "--trace"])
    err = capsys.readouterr().err
    assert rc == 2 and "--trace" in err and "Traceback" not in err


def test_the_reports_modern_run_is_one_command(capsys):
    # `optimize --method sqp --feasibility auto --rtol 0` is the six-case report's modern run, bit for bit
    from acldt_opt.optimize.methods import make_problem
    from acldt_opt.report import MODERN_OPTIONS
    from acldt_opt.robustness.design import run_design

    rc = main(["optimize", "--case", "2", "--method", "sqp", "--feasibility", "auto", "--rtol", "0", "--json",
               "--quiet"])
    out = json.loads(capsys.readouterr().out)
    ref = run_design(make_problem("sqp", 2), "sqp", starts=("start",), **MODERN_OPTIONS)
    assert rc == 0 and out["feasibility"]["ran"] and out["final"]["all_constraints_met"]
    assert float.hex(out["final"]["max_alpha_deg"]) == float.hex(ref.final.cost)
    assert out["evaluations"] == ref.evaluations
    # the phase alone does not imply rtol 0: without --rtol the SQP keeps its 1 % rule
    main(["optimize", "--case", "2", "--method", "sqp", "--feasibility", "auto", "--json", "--quiet"])
    assert json.loads(capsys.readouterr().out)["evaluations"]["transient"] < out["evaluations"]["transient"]


def test_the_text_summary_names_the_search(capsys):
    main(["optimize", "--case", "1", "--max-major", "1", "--quiet"])
    out = capsys.readouterr().out
    assert re.search(r"search: single \(study basis rule: [^)]*\): basis \w+( \w+){3}, 1 major loops\n", out)
    main(["optimize", "--case", "1", "--max-major", "1", "--quiet", "--search", "every"])
    out = capsys.readouterr().out
    assert re.search(r"search: every \(project extension: (\d+) bases, best kept\): one ACLDT run from each of "
                     r"\1 initial bases, the best kept: start \d+ \(basis [\w ]+, 1 major loops\)", out)


def test_a_starting_design_without_usable_variables_is_a_clear_error(capsys, tmp_path):
    """The issue's one traceback among 116 probes: zero = pole1 (in range) has the ACLDT find no usable
    design variable for its basis; now exit 2 and a line that names the variables and the cause."""
    p = tmp_path / "cancelled.toml"
    p.write_text("k_f = 2.0634\nzero = 0.0001\npole1 = 0.0001\ntau_est = 0.2415\nkfb = 0.15102\nkv_lr = 0.1931\n"
                 "kd_lr = 0.0\ntau_lr = 1.0392\n")
    assert main(["optimize", "--case", "1", "--params", str(p)]) == 2
    err = capsys.readouterr().err
    assert "usable design variables" in err and "zero = pole1" in err and "Traceback" not in err
