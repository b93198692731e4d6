"""OPZ-22: ACLDT's every-basis search with its runs as tasks (``starts_map``; ``acldt optimize --scheduler``) is
the serial search bit for bit, whatever order the runs finish in; what it cannot do exits 2 with one line."""

from __future__ import annotations

import contextlib
import io
import json
import re

import pytest

from acldt_opt.cli import main
from acldt_opt.optimize.acldt import AcldtOptions, run_every_basis
from acldt_opt.optimize.methods import make_problem


def _exact(o):
    """``o`` without its wall times (a row's, a run's), every float as its hex: equal means bit for bit."""
    if isinstance(o, dict):
        return {k: _exact(v) for k, v in o.items() if k != "wall_s"}
    if isinstance(o, list):
        return [_exact(v) for v in o]
    return float.hex(o) if isinstance(o, float) else o


def _no_clock(lines):
    """Log lines without the elapsed time a progress row ends with (``... 0.4 s``)."""
    return [re.sub(r"  [0-9.]+ s$", "", line) for line in lines]


def _search(starts_map=None):
    problem = make_problem("acldt", 1)
    said = {"progress": [], "log": [], "history": []}
    res = run_every_basis(problem, options=AcldtOptions(search="every", max_major=1), progress=said["progress"].append,
                          log=said["log"].append, history=said["history"], starts_map=starts_map)
    return _exact(res.to_json(problem)), said


def _finish_backwards(fn, shared, items):
    """A stand-in for a cluster: every run here, handed back last first."""
    done = [(i, fn(shared, item)) for i, item in enumerate(items)]
    return reversed(done)


def test_the_search_as_tasks_is_the_serial_search_whatever_order_the_runs_finish_in():
    serial, s_said = _search()
    mapped, m_said = _search(_finish_backwards)
    assert mapped == serial  # the final, every run's final, the chosen run, its trace and history, the counts
    assert _no_clock(m_said["log"]) == _no_clock(s_said["log"])  # the log in the order of the starts
    assert _exact(m_said["history"]) == _exact(s_said["history"])
    # progress as the runs finish: the last start's lines come first, each run's lines, then the count
    runs = len(serial["basis_starts"])
    assert m_said["progress"][0].startswith(f"start {runs:2d}/{runs} major   0")
    assert [line for line in m_said["progress"] if line.startswith("runs done")] == \
        [f"runs done: {k}/{runs}" for k in range(1, runs + 1)]
    assert sorted(_no_clock(line for line in m_said["progress"] if not line.startswith("runs done"))) == \
        sorted(_no_clock(s_said["progress"]))


def _optimize(tmp_path, name, *more):
    log = tmp_path / f"{name}.log"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["optimize", "--case", "1", "--search", "every", "--max-major", "1", "--json", "--log", str(log),
                   *more])
    return rc, json.loads(out.getvalue()), err.getvalue(), log.read_text().splitlines()


@pytest.mark.campaign
def test_the_search_on_two_local_dask_workers_is_the_serial_search_bit_for_bit(tmp_path):
    rc, serial, _, s_log = _optimize(tmp_path, "serial")
    rc_d, dask, err, d_log = _optimize(tmp_path, "dask", "--scheduler", "local", "--workers", "2")
    assert rc_d == rc
    assert _exact(dask) == _exact(serial)
    assert _no_clock(d_log) == _no_clock(s_log)
    runs = len(serial["basis_starts"])
    assert "dask: 2 worker(s) at tcp://" in err and f"runs done: {runs}/{runs}" in err
    assert err.count(" ended (basis ") == runs


def test_an_unreachable_scheduler_is_one_line_and_exit_2(capsys, monkeypatch):
    from acldt_opt import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 0.5)
    assert main(["optimize", "--case", "1", "--search", "every", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("acldt: error: --scheduler tcp://127.0.0.1:1: cannot connect"), err


@pytest.mark.parametrize("more,message", [
    (["--scheduler", "local"], "give --method acldt --search every (one run has one start)"),
    (["--method", "sqp", "--scheduler", "local"], "give --method acldt --search every"),
    (["--search", "every", "--workers", "3"], "--workers 3: the size of the local cluster; give --scheduler local"),
    (["--search", "every", "--scheduler", "tcp://127.0.0.1:1", "--workers", "3"], "give --scheduler local with it"),
    (["--search", "every", "--scheduler", "local", "--via-bus"], "--scheduler local with --via-bus"),
    (["--search", "every", "--scheduler", "local", "--robust"], "--scheduler local with --robust"),
])
def test_a_scheduler_where_it_does_nothing_is_exit_2(capsys, more, message):
    assert main(["optimize", "--case", "1", *more]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_one_run_refuses_a_starts_map():
    from acldt_opt.errors import OptionsError
    from acldt_opt.optimize.acldt import run_acldt

    with pytest.raises(OptionsError, match="starts_map runs the starts of search='every'"):
        run_acldt(make_problem("acldt", 1), starts_map=_finish_backwards)
