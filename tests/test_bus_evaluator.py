"""The bus evaluator, its journal and ``acldt optimize --via-bus`` (docs/bus_evaluator.md).

The first tests need no bus: the journal, the table key, the wire α history, the refusals, and the
host side's fault handling against a stand-in worker (a small script that answers requests from the
in-process wire evaluator, or dies, or hangs). The ``vcan`` tests run real benches: one ACLDT major
loop through the bus, and one short SQP through the bus that survives a SIGKILLed flight software, is
interrupted (SIGINT) and resumed from its journal; both end at the in-process wire run's design and
Max α, and every journaled transient (two benches side by side) is the wire evaluator's bit for bit:
Max α, the α history and the table's CRC.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from acldt_opt.analysis.cases import get_case
from acldt_opt.analysis.evaluator import InProcessEvaluator, wire_alpha_history
from acldt_opt.analysis.transient import RAD2DEG, TransientConfig
from acldt_opt.bench import bus_evaluator as be
from acldt_opt.bench.bus_evaluator import BusEvaluator, BusOptions, table_key
from acldt_opt.bus_host import uml, vcan
from acldt_opt.errors import BenchError, UsageError
from acldt_opt.optimize.journal import Journal
from bus_defs import dbc
from flight_sw.params import PARAMS, ParamTable, make_table

ROOT = Path(__file__).resolve().parent.parent
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()


@pytest.fixture(scope="module")
def inner():
    return InProcessEvaluator(get_case(1), cfg=TransientConfig(wire=True))


def _tables(inner, n=3):
    p0 = get_case(1).point("initial").params
    return [inner.table(dict(p0, k_f=p0["k_f"] * (1 + 0.01 * i))) for i in range(n)]


# ---------------------------------------------------------------------------------- no bus needed

def test_a_worker_request_with_an_out_of_range_value_is_refused_with_a_clear_message(inner):
    """Every table is built through flight_sw.params.make_table, also the bench worker's from a request:
    an out-of-range value is refused before anything runs (no attempt, no restart), and says which."""
    from acldt_opt.bench import worker

    spec = PARAMS[0]
    values = {p.name: float.hex(float(getattr(_tables(inner, 1)[0], p.name))) for p in PARAMS}
    good = {"seq": 7, "table": values, "noise": False, "seed": 0}
    assert isinstance(worker.request_table(good), ParamTable)
    bad = dict(good, table=dict(values, **{spec.name: float.hex(spec.hi * 10 + 1)}))

    class NoBench:  # a refused request must not touch the bench
        def __getattr__(self, name):
            raise AssertionError(f"the bench was used ({name}) for a refused request")

    rep = worker.evaluate(NoBench(), bad)
    assert rep["ok"] is False and rep["refused"] is True and rep["attempts"] == 0 and rep["restarts"] == 0
    assert rep["error"].startswith("request 7 refused: ")
    assert f"'{spec.name}'" in rep["error"] and "out of range" in rep["error"]
    missing = dict(good, table={k: v for k, v in values.items() if k != spec.name})
    assert "missing parameter(s): " + spec.name in worker.evaluate(NoBench(), missing)["error"]
    assert "not name -> float.hex" in worker.evaluate(NoBench(), dict(good, table={spec.name: 1.5}))["error"]


def test_journal_round_trip_partial_last_line_and_header_check(tmp_path):
    path = tmp_path / "j.jsonl"
    j = Journal(path, {"case": 1, "method": "sqp"})
    j.add("k1", {"max_alpha_rad": float.hex(0.1)})
    j.add("k2", {"max_alpha_rad": float.hex(0.2)})
    with path.open("a") as f:
        f.write('{"key": "k3", "max_al')  # killed while writing
    with pytest.raises(UsageError, match="exists"):
        Journal(path, {"case": 1, "method": "sqp"})
    with pytest.raises(UsageError, match="another run"):
        Journal(path, {"case": 2, "method": "sqp"}, resume=True)
    r = Journal(path, {"case": 1, "method": "sqp"}, resume=True)
    assert set(r.entries) == {"k1", "k2"}
    assert float.fromhex(r.get("k2")["max_alpha_rad"]) == 0.2 and r.get("k2") is not None
    assert r.replayed == 1  # a replayed evaluation counts once
    r.add("k3", {"max_alpha_rad": float.hex(0.3)})
    lines = path.read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line) for line in lines)


def test_table_key_sees_one_ulp_and_the_noise(inner):
    t = _tables(inner, 1)[0]
    k = table_key(t, True, 1)
    assert k == table_key(inner.table(get_case(1).point("initial").params), True, 1)
    bumped = t.__class__(**{**t.__dict__, "k_f": np.nextafter(t.k_f, 10.0)})
    assert table_key(bumped, True, 1) != k
    assert table_key(t, False, 1) != k and table_key(t, True, 2) != k


def test_the_wire_evaluator_records_alpha_as_truth_2_carries_it(inner):
    res = inner.transients(_tables(inner, 1), record=True)
    a = res.history["alpha"]
    lsb = 2.0 ** -20
    assert np.array_equal(a, np.rint(a / lsb) * lsb)
    ideal = InProcessEvaluator(get_case(1)).transients(_tables(inner, 1), record=True).history["alpha"]
    assert np.array_equal(wire_alpha_history(a), a) and not np.array_equal(ideal, np.rint(ideal / lsb) * lsb)


def test_the_bus_evaluator_refuses_what_the_bus_cannot_fly(inner, tmp_path):
    with pytest.raises(UsageError, match="wire=True"):
        BusEvaluator(InProcessEvaluator(get_case(1)))
    ev = BusEvaluator(inner, BusOptions(run_dir=tmp_path))
    with pytest.raises(BenchError, match="quantises"):
        ev.transients(_tables(inner, 1), TransientConfig(wire=True, quantise=False, noise=False))
    with pytest.raises(BenchError, match="backend"):
        ev.transients(_tables(inner, 1), TransientConfig(wire=True, backend="fixed"))
    assert ev.margins(_tables(inner, 1)) == inner.margins(_tables(inner, 1))


@pytest.mark.parametrize("argv, message", [
    (["--via-bus", "--model", "smooth"], "smooth model"),
    (["--benches", "2"], "--via-bus only"),
    (["--via-bus", "--condition", "high_aero"], "nominal"),
    (["--via-bus", "--resume", "/nonexistent/j.jsonl"], "no journal"),
    (["--via-bus", "--benches", "0"], "at least 1"),
])
def test_optimize_via_bus_usage_errors_exit_2(argv, message, capsys):
    from acldt_opt.cli import main

    try:
        code = main(["optimize", "--case", "1", "--method", "sqp", *argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err


STAND_IN = r'''
import json, os, sys, time
from pathlib import Path
from acldt_opt.analysis.cases import get_case
from acldt_opt.analysis.evaluator import InProcessEvaluator
from acldt_opt.analysis.transient import RAD2DEG, TransientConfig
from bus_defs.mailbox import post_json, read_json
from flight_sw.params import make_table
folder = Path(sys.argv[sys.argv.index("--dir") + 1])
mode = os.environ["STAND_IN_MODE"]
count = folder.parent / "starts"
starts = int(count.read_text()) + 1 if count.exists() else 1
count.write_text(str(starts))
ev = InProcessEvaluator(get_case(1), cfg=TransientConfig(wire=True))
post_json(folder / "status.json", {"beat": 1, "state": "ready"})
seq, beat = 1, 1
while not (folder / "stop").exists():
    req = read_json(folder / f"req-{seq:06d}.json")
    if req is None:
        beat += 1
        post_json(folder / "status.json", {"beat": beat, "state": "ready"})
        time.sleep(0.01)
        continue
    if mode == "die" or (mode == "die-once" and starts == 1):
        sys.exit(9)
    if mode == "hang":
        time.sleep(3600)
    t = make_table({k: float.fromhex(v) for k, v in req["table"].items()})
    r = ev.transients([t], record=True)
    post_json(folder / f"rep-{seq:06d}.json", {"seq": seq, "ok": mode != "fail", "error": "stand-in fails",
        "valid": True, "diverged": False, "reason": "completed", "cycles": 500,
        "max_alpha_rad": float.hex(float(r.max_alpha_deg[0]) / (180.0 / 3.141592653589793)),
        "alpha_rad": [float.hex(float(a)) for a in r.history["alpha"][:, 0]], "attempts": 1, "restarts": 0,
        "run_s": 0.0, "serve_s": 0.0, "table_crc": "0x0"})
    seq += 1
'''


def _stand_in(tmp_path, monkeypatch, mode, **options):
    script = tmp_path / "stand_in.py"
    script.write_text(STAND_IN)
    monkeypatch.setenv("STAND_IN_MODE", mode)
    real = be.BenchProcess.__init__

    def init(self, index, folder, argv, env):
        real(self, index, folder, [sys.executable, str(script), *argv[3:]], dict(env, PYTHONPATH=str(ROOT)))

    monkeypatch.setattr(be.BenchProcess, "__init__", init)
    options.setdefault("beat_timeout", 2.0 if mode == "hang" else 20.0)  # a loaded machine: no false "hung"
    opts = BusOptions(run_dir=tmp_path / "run", boot_timeout=120, eval_timeout=120, **options)
    return BusEvaluator(InProcessEvaluator(get_case(1), cfg=TransientConfig(wire=True)), opts)


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_a_worker_that_dies_is_restarted_and_the_evaluation_completes(inner, tmp_path, monkeypatch):
    with _stand_in(tmp_path, monkeypatch, "die-once", benches=2) as ev:
        got = ev.transients(_tables(inner), record=True)
        assert ev.summary()["worker_restarts"] >= 1
    ref = inner.transients(_tables(inner), record=True)
    assert np.array_equal(got.max_alpha_deg, ref.max_alpha_deg)
    assert np.array_equal(got.history["alpha"], ref.history["alpha"])


@pytest.mark.parametrize("mode, message", [("die", "exited with status 9"),
                                           pytest.param("hang", "unchanged for 2 s", marks=pytest.mark.slow),
                                           ("fail", "failed on every attempt")])
def test_a_broken_bench_raises_a_clear_bench_error_after_bounded_restarts(inner, tmp_path, monkeypatch, mode, message):
    with _stand_in(tmp_path, monkeypatch, mode, restarts=1) as ev, pytest.raises(BenchError, match=message) as err:
        ev.transients(_tables(inner, 1))
    assert "worker.log" in str(err.value)
    starts = int((tmp_path / "run" / "starts").read_text())
    assert starts == (1 if mode == "fail" else 2)  # one restart, then the error


def test_cached_and_journaled_evaluations_are_not_run_again(inner, tmp_path, monkeypatch):
    j = Journal(tmp_path / "j.jsonl", {"case": 1})
    with _stand_in(tmp_path, monkeypatch, "ok") as ev:
        ev.journal = j
        first = ev.transients(_tables(inner))
        again = ev.transients(_tables(inner), record=True)
        assert ev.summary()["bus_runs"] == 3
    resumed = Journal(tmp_path / "j.jsonl", {"case": 1}, resume=True)
    with _stand_in(tmp_path, monkeypatch, "die") as ev:  # would fail if it ran anything
        ev.journal = resumed
        replay = ev.transients(_tables(inner), record=True)
        assert ev.summary()["bus_runs"] == 0 and ev.summary()["replayed"] == 3
    assert np.array_equal(first.max_alpha_deg, replay.max_alpha_deg)
    assert np.array_equal(again.history["alpha"], replay.history["alpha"])


# ---------------------------------------------------------------------------------- on the bus

def _optimize(*args, method="sqp"):
    return [sys.executable, "-m", "acldt_opt.cli", "optimize", "--case", "1", "--method", method, "--max-major", "1",
            "--json", *args]


def _in_process_wire_run(method="sqp"):
    model = ("--model", "default") if method != "acldt" else ("--basis-rule", "conditioned")
    out = subprocess.run(_optimize("--wire", *model, "--quiet", method=method), cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    return json.loads(out.stdout)


@pytest.mark.vcan
@pytest.mark.slow
@pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")
def test_acldt_through_the_bus_ends_where_the_in_process_wire_run_does(tmp_path):
    """One ACLDT major loop (14 transients) with every transient on two benches: the in-process wire
    run's design, counts and Max α, bit for bit; the journal has a line per bus evaluation."""
    journal = tmp_path / "acldt.jsonl"
    run = subprocess.run(_optimize("--via-bus", "--benches", "2", "--journal", str(journal),
                                   "--basis-rule", "conditioned", method="acldt"),
                         cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                         timeout=900)
    assert run.returncode == 0, run.stderr
    bus, ref = json.loads(run.stdout), _in_process_wire_run("acldt")
    assert bus["final"]["params"] == ref["final"]["params"] and bus["evaluations"] == ref["evaluations"]
    assert float.hex(bus["final"]["max_alpha_deg"]) == float.hex(ref["final"]["max_alpha_deg"])
    assert bus["evaluator"] == "bus" and bus["bus"]["benches"] == 2
    assert len(journal.read_text().splitlines()) == 1 + bus["bus"]["bus_runs"]


@pytest.mark.vcan
@pytest.mark.slow
@pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")
def test_kill_the_flight_software_interrupt_and_resume(tmp_path):
    """A short SQP through the bus: the flight software SIGKILLed mid-run at the 3rd evaluation (the
    bench restarts its nodes and runs it again; the hook counts one bench's evaluations and fires when
    the tuner hears cycle 5 — the tuner is not in the lockstep loop and lags the nodes, so a later
    cycle could come after the run), the optimisation interrupted with SIGINT once the journal holds
    6 evaluations, then resumed: nothing journaled is run again, and the result is the
    in-process wire run's, bit for bit."""
    journal = tmp_path / "run.jsonl"
    env = dict(os.environ, ACLDT_BUS_TEST_KILL="fsw:3:5", PYTHONPATH=str(ROOT))
    first = subprocess.Popen(_optimize("--via-bus", "--benches", "2", "--journal", str(journal)), cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             # even if started in the background
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and first.poll() is None:
        lines = journal.read_text().splitlines() if journal.exists() else []
        rows = [json.loads(line) for line in lines[1:-1]]  # the last line may be half written
        # interrupted once the killed run was redone (the hook counts one bench's evaluations) and
        # at least 6 evaluations are journaled
        if len(rows) >= 6 and any(r["attempts"] > 1 for r in rows):
            first.send_signal(signal.SIGINT)
            break
        time.sleep(0.2)
    out1, err1 = first.communicate(timeout=120)
    assert first.returncode == 130, err1
    assert f"--resume {journal}" in err1
    assert "restarted its nodes" in err1  # the killed flight software was detected and the run redone
    rows = [json.loads(line) for line in journal.read_text().splitlines()]
    done = {r["key"] for r in rows[1:]}
    assert len(done) == len(rows) - 1 >= 6
    assert any(r["attempts"] > 1 for r in rows[1:])

    second = subprocess.run(_optimize("--via-bus", "--benches", "2", "--resume", str(journal)), cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stderr
    resumed = json.loads(second.stdout)
    rows2 = [json.loads(line) for line in journal.read_text().splitlines()]
    keys2 = [r["key"] for r in rows2[1:]]
    assert len(keys2) == len(set(keys2))  # no finished evaluation was redone
    assert resumed["bus"]["replayed"] == len(done) and resumed["bus"]["bus_runs"] == len(keys2) - len(done)
    ref = _in_process_wire_run()
    assert resumed["final"]["params"] == ref["final"]["params"]
    assert float.hex(resumed["final"]["max_alpha_deg"]) == float.hex(ref["final"]["max_alpha_deg"])
    assert resumed["evaluations"] == ref["evaluations"]
    assert resumed["margins_source"] == "analytic" and resumed["transients_source"] == "bus"
    # every journaled transient, from both benches, is the in-process wire evaluator's, bit for bit
    inner = InProcessEvaluator(get_case(1), cfg=TransientConfig(wire=True))
    tables = [make_table({k: float.fromhex(v) for k, v in r["table"].items()}) for r in rows2[1:]]
    ref_runs = inner.transients(tables, record=True)
    assert {r["bench"] for r in rows2[1:]} == {0, 1}
    for j, r in enumerate(rows2[1:]):
        assert float.fromhex(r["max_alpha_rad"]) * RAD2DEG == ref_runs.max_alpha_deg[j]
        assert [float.fromhex(a) for a in r["alpha_rad"]] == list(ref_runs.history["alpha"][:, j])
        assert r["table_crc"] == f"0x{dbc.param_table_crc([getattr(tables[j], p.name) for p in PARAMS]):08X}"


def test_the_report_shows_the_bus_run_beside_the_in_process_one(tmp_path):
    from acldt_opt.report.bus import append_bus_sections

    def run(z, transients, **extra):
        return {"case": 1, "method": "sqp", "backend": "float64", "wall_s": 12.5, "evaluations":
                {"frequency": 80, "transient": transients}, "final": {"max_alpha_deg": z, "all_constraints_met": True,
                                                                       "params": {"k_f": 2.0}}, **extra}

    bus = run(0.338, 66, model="default", margins_source="analytic", transients_source="bus",
              bus={"benches": 2, "bus_runs": 60, "replayed": 0, "node_restarts": 0, "worker_restarts": 0,
                   "mean_serve_s": 6.0, "mean_upload_s": 0.2, "mean_lockstep_s": 5.7,
                   "mean_transport_overhead_s": 0.03})
    (tmp_path / "case1_sqp_bus.json").write_text(json.dumps(bus))
    (tmp_path / "case1_sqp_wire.json").write_text(json.dumps(run(0.338, 66, model="default")))
    md = tmp_path / "report.md"
    md.write_text("# report\n")
    assert append_bus_sections(md, tmp_path, {"runs": [run(0.3458, 55)]}) == 1
    text = md.read_text()
    assert "## Through the bus: case 1, sqp" in text and "equals the in-process wire run's" in text
    assert "| via bus | bus, 2 bench(es) | 0.3380000000 |" in text
    assert "| in process (the report's run) |" in text and "smooth model" in text
    with pytest.raises(UsageError, match="no folder"):
        append_bus_sections(md, tmp_path / "missing", {})
