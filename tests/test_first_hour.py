"""A first hour without friction (issue 25; docs/acldt_opt.md ARC-8…ARC-12): ``acldt --help`` loads no
command, bad input exits 2 everywhere, reports land in the git-ignored ``out/``, the bench's state is
per checkout (or in one ``ACLDT_STATE_DIR``) and the commands' help names where it lives."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from acldt_opt.cli import COMMAND_HELP, PASS_THROUGH, _top_level, build_parser, main
from bus_defs import state

ROOT = Path(__file__).resolve().parent.parent
#: what `acldt --help` must not load (each costs 0.1-2 s; the command modules load them)
HEAVY = ("numpy", "scipy", "can", "cantools", "numba", "matplotlib", "acldt_opt.analysis", "bus_defs.dbc")


def test_the_top_level_help_loads_no_command_module_and_is_fast():
    code = ("import sys, time; t = time.perf_counter(); from acldt_opt.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            f"print(time.perf_counter() - t); print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    *_, took, loaded = out.stdout.splitlines()
    assert loaded == "", f"acldt --help imported {loaded}"
    assert float(took) < 0.5, f"acldt --help took {float(took):.2f} s"


def test_the_top_level_help_is_the_full_parsers_with_every_commands_own_line():
    # COMMAND_HELP (the fast help) says what each module's own help= says, in the same order
    assert _top_level().format_help() == build_parser().format_help()
    assert list(COMMAND_HELP) + list(PASS_THROUGH) == list(_top_level()._subparsers._group_actions[0].choices)


@pytest.mark.parametrize("argv, message", [
    (["sil", "--case", "1", "--key-file", "{tmp}/no.key"], "acldt key init"),
    (["montecarlo", "--case", "3", "--runs", "2", "--resume"], "give --out"),
    (["montecarlo", "--case", "3", "--draw", "1", "--out", "{tmp}/c.parquet"], "writes no campaign"),
    (["report", "--robustness", "--bus", "{tmp}"], "not of --robustness"),
    (["report", "--robustness", "--modern", "slsqp"], "not of --robustness"),
    (["report", "--cases", "1", "--robust-method", "sqp"], "add --robust-design"),
    ([], "required: COMMAND"),
    (["no-such-command"], "invalid choice"),
], ids=["sil-without-key", "resume-without-out", "draw-with-out", "robustness-with-bus", "robustness-with-modern",
        "robust-option-without-robust-design", "no-command", "unknown-command"])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err, err


def test_reports_go_to_the_git_ignored_out_folder_by_default(tmp_path, monkeypatch):
    from acldt_opt.cli.common import report_folder

    monkeypatch.chdir(tmp_path)
    assert report_folder(None, "robustness") == Path("out") / "robustness" and (tmp_path / "out/robustness").is_dir()
    assert report_folder(str(tmp_path / "mine"), "report") == tmp_path / "mine"
    ignored = (ROOT / ".gitignore").read_text().split()
    assert "out/" in ignored and ".acldt/" in ignored
    help_text = build_parser()._subparsers._group_actions[0].choices["report"].format_help()
    assert "default out/report" in " ".join(help_text.split())


def test_the_state_is_the_checkouts_or_one_folder_or_each_files_own(monkeypatch, tmp_path):
    from acldt_opt.bus_host.uml.shared_guest import host_root
    from acldt_opt.cli.via_bus import default_journal
    from bus_defs.secoc import default_key_path
    from flight_sw.freshness import default_state_path as fsw_state
    from plant_sim.config import default_state_path as plant_state

    for var in ("ACLDT_BENCH_KEY", "ACLDT_FSW_STATE", "ACLDT_PLANT_STATE", "BUS_DEFS_BENCH_DIR", state.ENV_STATE_DIR):
        monkeypatch.delenv(var, raising=False)
    here = ROOT / ".acldt"
    assert state.checkout_root() == ROOT
    assert (default_key_path(), fsw_state(), plant_state(), host_root()) == (
        here / "bench.key", here / "fsw_counters.json", here / "plant_freshness.json", here / "bench")
    assert default_journal(1, "sqp").parent == here / "journals"
    monkeypatch.setenv(state.ENV_STATE_DIR, str(tmp_path / "all"))
    assert (default_key_path(), fsw_state(), host_root()) == (
        tmp_path / "all" / "bench.key", tmp_path / "all" / "fsw_counters.json", tmp_path / "all" / "bench")
    monkeypatch.setenv("ACLDT_PLANT_STATE", str(tmp_path / "p.json"))  # each file's own variable wins
    assert plant_state() == tmp_path / "p.json"
    monkeypatch.delenv(state.ENV_STATE_DIR)
    monkeypatch.setattr(state, "checkout_root", lambda: None)  # an installed package: per user
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xstate"))
    assert default_key_path() == tmp_path / "config" / "acldt" / "bench.key"
    assert fsw_state() == tmp_path / "xstate" / "acldt" / "fsw_counters.json"


def test_sil_help_names_every_state_variable(capsys):
    with pytest.raises(SystemExit):
        main(["sil", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for var in ("ACLDT_STATE_DIR", "ACLDT_BENCH_KEY", "ACLDT_FSW_STATE", "ACLDT_PLANT_STATE", "BUS_DEFS_BENCH_DIR"):
        assert f"${var}" in text, var
    assert "checkout's .acldt/" in text


def test_the_main_jobs_summary_lines_come_from_what_each_step_wrote(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import main_summary
    finally:
        sys.path.remove(str(ROOT / "tools"))
    run = tmp_path / "run.json"
    run.write_text('{"initial": {"max_alpha_deg": 0.7341}, "final": {"max_alpha_deg": 0.347, '
                   '"all_constraints_met": true}, "evaluations": {"transient": 62}, "wall_s": 171.6}')
    assert main_summary.main(["optimize", str(run), "through the bus"]) == 0
    assert capsys.readouterr().out == ("through the bus: Max alpha 0.7341 -> 0.3470 deg, every constraint met, "
                                       "62 transients, 172 s\n")
    assert main_summary.main(["optimize", str(tmp_path / "missing.json"), "x"]) == 1  # the step failed
    log = tmp_path / "step.log"
    log.write_text("noise\ncase 1 sqp: Max alpha 1 -> 0.5 deg\nwrote out/report/report.md\nmore noise\n")
    assert main_summary.main(["lines", str(log), "^(case [1-6] |wrote )"]) == 0
    assert capsys.readouterr().out == "case 1 sqp: Max alpha 1 -> 0.5 deg\nwrote out/report/report.md\n"
    assert main_summary.main(["lines", str(log), "^nothing"]) == 1
    text = (ROOT / "tools" / "main.sh").read_text()
    assert text.count("\nstep ") == 6 and "out/<step>.log" in text and "in all" in text
