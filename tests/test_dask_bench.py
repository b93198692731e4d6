"""Benches on Dask workers and Monte Carlo campaigns through the bus (docs/scaling.md).

The bus tests run real Dask (a local cluster, or a scheduler and a worker started as processes),
real benches (the plant and flight-software processes in a User-Mode Linux guest each) and real
signals (SIGKILL of a Dask worker or of a guest, SIGSTOP of a guest, SIGKILL of the scheduler); each
flies few draws. The fast ones check what needs no bus: the dispersed vehicle's hand-over file, the
campaign identity, the summary and the command line's refusals.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from acldt_opt.analysis.cases import case_plant, get_case
from acldt_opt.errors import UsageError
from acldt_opt.robustness.campaign import DaskOptions, prepare_output, read_results, run_campaign
from acldt_opt.robustness.dispersion import dispersed_plant, draw, load_dispersions
from acldt_opt.robustness.montecarlo import CampaignSpec, evaluate_draws, result_columns
from plant_sim.vehicle import load_vehicle, plant_model, vehicle_toml

ROOT = Path(__file__).resolve().parents[1]


def _spec(runs: int, evaluator: str = "bus", seed: int = 1) -> CampaignSpec:
    case = get_case(3)
    return CampaignSpec(case=3, point="initial", design=dict(case.point("initial").params), runs=runs, seed=seed,
                        vehicle=load_vehicle(), dispersions=load_dispersions(), evaluator=evaluator)


# -- what needs no bus ------------------------------------------------------------------------------

def test_a_dispersed_vehicle_reaches_the_plant_process_bit_for_bit_through_its_toml(tmp_path):
    """The hand-over of a draw's vehicle: the TOML the bench worker gives the plant process loads into
    the very plant model the in-process campaign flies (every field, every bit), delay scenario included."""
    nominal = case_plant(get_case(3), load_vehicle())
    for index, delay in ((0, None), (7, 5.0)):
        pm = dispersed_plant(nominal, draw(load_dispersions(), 1, index, nominal.n_modes), delay)
        path = tmp_path / f"draw{index}.toml"
        path.write_text(vehicle_toml(pm.vehicle))
        back = plant_model(load_vehicle(path), pm.condition.name)
        assert back.vehicle == pm.vehicle and back.condition == pm.condition
        for name, value in vars(pm).items():
            other = getattr(back, name)
            same = np.array_equal(value, other) if isinstance(value, np.ndarray) else value == other
            assert same, name


def test_a_bus_campaign_and_an_in_process_one_never_resume_each_other(tmp_path):
    """--resume of a folder of the other evaluator is refused (exit 2), naming the difference."""
    for first, second in (("in-process", "bus"), ("bus", "in-process")):
        out = tmp_path / f"{first}.parquet"
        prepare_output(out, _spec(4, first), resume=False)
        (out / "part-0000000-00001.parquet").write_bytes(b"")  # the folder now holds results
        with pytest.raises(UsageError, match="differs in evaluator"):
            prepare_output(out, _spec(4, second), resume=True)


def test_a_transient_given_to_a_campaign_flies_every_draw_and_adds_its_columns():
    """The seam the bus campaign uses: each draw's evaluator (the dispersed plant, the draw's noise
    seed) and the nominal table go to the transient; its Max α and columns land in the rows; the
    margins stay those of the in-process campaign."""
    spec = _spec(2, "in-process")
    seen = []

    class Probe:
        columns = ("evaluator", "probe_seed")

        def __call__(self, ev, table, index):
            seen.append((index, ev.cfg.seed, ev.pm.condition.name))
            res = ev.transients([table])
            return float(res.max_alpha_deg[0]), bool(res.diverged[0]), {"evaluator": "probe", "probe_seed": ev.cfg.seed}

    plain = evaluate_draws(spec, [0, 1])
    probed = evaluate_draws(spec, [0, 1], Probe())
    nominal = case_plant(get_case(3), spec.vehicle)
    assert [s[1] for s in seen] == [draw(spec.dispersions, 1, i, nominal.n_modes)["noise_seed"] for i in (0, 1)]
    assert {s[2] for s in seen} == {"q4670/dispersed"}
    assert tuple(probed) == result_columns(3, nominal.n_modes, ("evaluator", "probe_seed"))
    for c in plain:
        if not c.endswith("_ms"):
            assert probed[c] == plain[c] or all(math.isnan(a) and math.isnan(b) for a, b in zip(probed[c], plain[c])), c
    assert probed["probe_seed"] == [s[1] for s in seen]


def test_montecarlo_via_bus_refuses_what_it_cannot_run(capsys):
    from acldt_opt.cli import main

    for argv, what in ((["--scheduler", "serial"], "--scheduler local or tcp"),
                       (["--draw", "1"], "--draw runs in process")):
        assert main(["montecarlo", "--case", "3", "--runs", "2", "--via-bus", *argv]) == 2
        assert what in capsys.readouterr().err


# -- on the bus ------------------------------------------------------------------------------------

def _procs() -> dict[int, tuple[int, str]]:
    """pid -> (ppid, command line) of every process."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            out[int(d.name)] = (ppid, (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
    return out


def _descendants(pid: int, procs: dict[int, tuple[int, str]]) -> list[int]:
    kids, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c, (pp, _) in procs.items():
            if pp == p:
                kids.append(c)
                todo.append(c)
    return kids


def _busy_bench(root: Path, timeout: float = 240.0, bench: str = "bench*") -> tuple[int, int, list[int]]:
    """Once a bench under ``root`` (its folder ``bench``: bench1 the first of a worker, bench2 its
    replacement) is flying a draw: (its bench worker's host pid, that process's parent: the Dask
    worker, its guest's host processes)."""
    from bus_defs.mailbox import read_json

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for status in root.glob(f"acldt-dask-benches/bench-*/{bench}/status.json"):
            if (read_json(status) or {}).get("state") != "busy":
                continue
            procs = _procs()
            for pid, (ppid, cmd) in procs.items():
                if "acldt_opt.bench.worker" in cmd and f"--dir {status.parent} " in cmd + " " \
                        and "linux.uml" not in cmd and ppid != 1:
                    guest = [p for p in _descendants(pid, procs) if "linux.uml" in procs[p][1]]
                    if guest:
                        return pid, ppid, guest
        time.sleep(0.2)
    raise AssertionError(f"no bench under {root} flew a draw within {timeout:g} s")


class _Background:
    """``run_campaign`` in a thread of this process; ``result()`` its columns or its exception."""

    def __init__(self, **kwargs) -> None:
        self.value, self.error = None, None
        self.thread = threading.Thread(target=self._run, kwargs=kwargs, daemon=True)
        self.thread.start()

    def _run(self, **kwargs) -> None:
        try:
            self.value = run_campaign(**kwargs)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc

    def result(self, timeout: float) -> dict:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), f"the campaign did not end within {timeout:g} s"
        if self.error is not None:
            raise self.error
        return self.value


def _bus_campaign(tmp_path: Path, runs: int, *, workers: int = 2, scheduler: str | None = None,
                  beat_timeout: float = 30.0, reconnect_s: float = 0.0, check_every: int = 1) -> dict:
    from acldt_opt.bench.dask_bench import BenchPlugin, BenchSpec, BusTransient

    plugin = BenchPlugin(BenchSpec(case=3, root=str(tmp_path), beat_timeout=beat_timeout, eval_timeout=120.0))
    return dict(spec=_spec(runs), out=tmp_path / "c.parquet", scheduler=scheduler, workers=workers, chunk=1,
                quiet=True, transient=BusTransient(check_every=check_every),
                dask=DaskOptions(plugin=plugin, retries=3, reconnect_s=reconnect_s))


def _check_complete(cols: dict, runs: int) -> None:
    """Every draw once, flown on the bus, each checked draw equal to the wire evaluator bit for bit."""
    assert sorted(cols["draw"]) == list(range(runs))
    assert set(cols["evaluator"]) == {"bus"}
    assert all(cols["check_match"][i] for i in range(runs) if cols["checked"][i])
    assert all(math.isfinite(a) and 0.1 < a < 2.0 for a in cols["max_alpha_deg"])


def _gone(pids: list[int], timeout: float = 60.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        procs = _procs()
        if not any(p in procs for p in pids):
            return True
        time.sleep(0.2)
    return False


#: the lines of the README's bus example whose figures are times (they differ from run to run)
TIMED = ("case 3, point initial:", "time per draw and scenario", "per draw on the bus")


def _readme_bus_example() -> tuple[str, list[str]]:
    import re

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"^```console-bus\n(.*?)^```", text, flags=re.M | re.S)
    assert block, "README.md has no ```console-bus block"
    lines = block.group(1).splitlines()
    assert lines[0].startswith("$ acldt montecarlo ") and "--via-bus" in lines[0]
    return lines[0][2:], [x.rstrip() for x in lines[1:]]


def _untimed(lines: list[str]) -> list[str]:
    import re

    return [re.sub(r"\d+(\.\d+)?", "N", x) if x.startswith(TIMED) else x for x in lines]


@pytest.mark.vcan
@pytest.mark.campaign
@pytest.mark.slow
def test_a_campaign_on_two_benches_is_bit_exact_and_survives_a_dask_worker_killed_mid_draw(tmp_path, capsys):
    """The README's bus campaign (three draws of case 3 on two Dask workers, a bench each), with one
    Dask worker SIGKILLed while its bench flies a draw: its guest goes with it, the nanny starts a new
    worker (a new bench), the draw runs again. The output is the README's but for the times (the
    figures do not depend on who flew a draw); every draw is stored once, flew on the flight
    software (the dispersed vehicle in a new plant process, the one nominal table authenticated) and
    equals the in-process wire evaluator bit for bit; the rows are the in-process campaign's columns
    and the bus's; no bench outlives the campaign."""
    import shlex
    import tempfile

    from acldt_opt.bench.dask_bench import BusTransient
    from acldt_opt.cli import main

    command, expected = _readme_bus_example()
    out = tmp_path / "c.parquet"
    root = Path(tempfile.gettempdir())
    killed: list = []

    def kill_a_worker() -> None:
        _, dask_worker, guest = _busy_bench(root)
        os.kill(dask_worker, signal.SIGKILL)
        killed.append((dask_worker, guest))

    killer = threading.Thread(target=kill_a_worker, daemon=True)
    killer.start()
    assert main([*shlex.split(command)[1:], "--out", str(out)]) == 0
    killer.join(1.0)
    assert killed, "no Dask worker was killed"
    assert _gone(killed[0][1]), "the killed worker's guest is still running"
    printed = [x.rstrip() for x in capsys.readouterr().out.splitlines()]
    assert printed[-1] == f"results: {out} (Parquet dataset, one row per draw)"
    assert _untimed(printed[:-1]) == _untimed(expected)
    cols = read_results(out)
    _check_complete(cols, 3)
    assert all(cols["checked"])
    nominal = case_plant(get_case(3), load_vehicle())
    assert set(cols) == set(result_columns(3, nominal.n_modes, BusTransient.columns))
    assert len(set(cols["table_crc"])) == 1  # the one nominal table flew every draw
    assert all(p > 0 for p in cols["vehicle_handover_ms"])  # each draw's vehicle in a new plant process
    benches = str(root / "acldt-dask-benches")
    assert _gone([p for p, (_, cmd) in _procs().items() if "acldt_opt.bench.worker" in cmd and benches in cmd
                  and "linux.uml" not in cmd]), "a bench outlived its worker"


@pytest.mark.vcan
@pytest.mark.campaign
@pytest.mark.slow
def test_a_bench_guest_killed_and_a_hung_one_are_replaced_and_the_draw_retried(tmp_path):
    """SIGKILL of a bench's guest mid-draw: the task sees its bench exit, the bench is replaced and the
    draw runs again; then SIGSTOP of the new bench's guest mid-draw: its heartbeat stops, the task
    gives up on it after the beat timeout, the hung guest is killed, a third bench flies the draw.
    Every draw stored once, bit-exact."""
    run = _Background(**_bus_campaign(tmp_path, 2, workers=1, beat_timeout=8.0))
    _, _, first = _busy_bench(tmp_path, bench="bench1")
    for p in first:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    _, _, second = _busy_bench(tmp_path, bench="bench2")
    try:
        for p in second:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGSTOP)
        cols = run.result(600.0)
        assert _gone(second, 30.0), "the hung guest was not killed"
    finally:
        for p in second:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
    _check_complete(cols, 2)
    assert max(cols["bench_start"]) == 3
    assert cols["bench_start"][cols["draw"].index(0)] == 3  # draw 0 flew on the third bench


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask_cli(*argv: str, log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([str(Path(sys.executable).with_name("dask")), *argv], stdout=log.open("ab"),
                            stderr=subprocess.STDOUT, env=env, start_new_session=True)


@pytest.mark.vcan
@pytest.mark.campaign
@pytest.mark.slow
def test_the_scheduler_restarted_the_client_reconnects_and_submits_what_is_missing(tmp_path, capsys):
    """SIGKILL of the scheduler after the first draw is stored, a new scheduler on the same address
    and a new worker (as a supervisor would start them): the client connects again, registers the
    bench plugin again and submits the draws not stored; every draw stored once."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = tmp_path / "dask.log"
    sched = ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]
    worker = ["worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
    procs = [_dask_cli(*sched, log=log)]
    try:
        procs.append(_dask_cli(*worker, log=log))
        run = _Background(**_bus_campaign(tmp_path, 2, workers=1, scheduler=address, reconnect_s=240.0))
        out = tmp_path / "c.parquet"
        end = time.monotonic() + 300.0
        while not list(out.glob("part-*.parquet")) and time.monotonic() < end and run.thread.is_alive():
            time.sleep(0.2)
        assert list(out.glob("part-*.parquet")), "no draw was stored"
        os.killpg(procs[0].pid, signal.SIGKILL)
        procs[0].wait()
        time.sleep(1.0)
        procs.append(_dask_cli(*sched, log=log))
        procs.append(_dask_cli(*worker, log=log))
        cols = run.result(600.0)
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30.0)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
    _check_complete(cols, 2)
    assert "the scheduler " + address + " was lost" in capsys.readouterr().err
