"""The bus evaluator: every transient on the running flight software, behind the evaluator seam.

:class:`BusEvaluator` implements :class:`~acldt_opt.analysis.evaluator.Evaluator`. Its margins, its
closed-loop radius and its tables are those of the in-process evaluator it wraps (analytic: the
output says ``"margins_source": "analytic"``); its transients run on N benches, each a plant +
flight-software pair on its own bus (host vcan0 … vcanN-1 natively; under User-Mode Linux each in its
own one-CPU guest), driven by a :mod:`~acldt_opt.bench.worker` through request and reply files in a
run folder (the project's one file transport, :mod:`bus_defs.mailbox`). A batch of tables (the SQP's
finite differences) is spread over the benches, each bench taking the next table as soon as it is
free, so they run side by side.

The bus reproduces ``InProcessEvaluator`` with ``TransientConfig(wire=True)`` bit for bit: Max α is
the plant's binary64, the α history that of TRUTH_2 (which the in-process wire evaluator rounds the
same way), so an optimiser on this evaluator follows the path of the in-process wire run.

Faults: the worker retries an evaluation (restarting its nodes) up to
:data:`~acldt_opt.bench.worker.ATTEMPTS` times; a worker that died, stopped beating or overran
``eval_timeout`` is killed and started again, up to ``restarts`` times per bench; after that, or
when a worker reports that the evaluation failed every attempt, :class:`~acldt_opt.errors.BenchError`
says what happened and where the logs are. Every evaluation goes to the ``journal`` (if given) as it
completes, and one found there is not run again (``--resume``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from bus_defs.mailbox import Flag, HeartbeatWatcher, post_json, read_json
from flight_sw.freshness import default_state_path
from flight_sw.params import PARAMS, ParamTable
from plant_sim.node import default_state_path as plant_state_path
from plant_sim.wind import DESIGN_WIND

from ..analysis.evaluator import InProcessEvaluator
from ..analysis.margins import Margins
from ..analysis.transient import RAD2DEG, TransientConfig, TransientResult
from ..errors import BenchError, UsageError
from .launcher import die_with_parent

Progress = Callable[[str], None]


class EvaluationStore(Protocol):
    """Where finished evaluations are kept (:class:`acldt_opt.optimize.journal.Journal`)."""

    def get(self, key: str) -> dict[str, Any] | None: ...

    def add(self, key: str, row: Mapping[str, Any]) -> None: ...


def table_key(table: ParamTable, noise: bool, seed: int) -> str:
    """SHA-256 of the table's values (their exact bits, in parameter-index order), noise and seed."""
    text = ",".join(float.hex(float(getattr(table, p.name))) for p in PARAMS) + f"|{int(noise)}|{seed}"
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class BusOptions:
    benches: int = 1
    run_dir: Path | None = None  # the request folders (None: a temporary one, removed at close)
    boot_timeout: float = 300.0  # a worker's start: guest boot, node start, first heartbeats
    eval_timeout: float = 300.0  # one evaluation, the worker's own retries included
    beat_timeout: float = 30.0  # a worker whose status did not change for this long is hung
    restarts: int = 2  # worker restarts per bench before BenchError
    kill_node_at: tuple[str, int, int] | None = None  # test hook: (node, evaluation number, cycle)


class BenchProcess:
    """One bench's worker process (and its guest), its folder and its request sequence: the host side
    of :mod:`acldt_opt.bench.worker`, used by :class:`BusEvaluator` (N at once, polled) and by the Dask
    bench plugin (one per Dask worker, :meth:`call`)."""

    def __init__(self, index: int, folder: Path, argv: list[str], env: dict[str, str]) -> None:
        self.index = index
        self.folder = folder
        self.argv = argv
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.seq = 0
        self.restarts = 0
        self.pending: tuple[int, str, dict, float] | None = None  # (batch slot, key, request, sent at)
        self._beat = HeartbeatWatcher(0.0, initial=-1)  # status.json's beat, judged by change

    def start(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        for f in self.folder.iterdir():
            if f.is_file() and f.name != "worker.log":
                f.unlink()
        logf = (self.folder / "worker.log").open("ab")
        self.proc = subprocess.Popen(self.argv, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=self.env, start_new_session=True, preexec_fn=die_with_parent)
        logf.close()
        self.seq = 0
        self._beat.restart(initial=-1)

    def status(self) -> dict[str, Any]:
        return read_json(self.folder / "status.json") or {}

    def alive(self, beat_timeout: float) -> str | None:
        """None while the worker runs and beats; else why it is taken for dead."""
        assert self.proc is not None
        if self.proc.poll() is not None:
            err = self.status().get("error")
            return f"worker exited with status {self.proc.returncode}" + (f": {err}" if err else "")
        if self._beat.stale(int(self.status().get("beat", -1)), timeout=beat_timeout):
            return f"worker status unchanged for {beat_timeout:g} s"
        return None

    def overdue(self, beat_timeout: float, eval_timeout: float) -> str | None:
        """None while the pending request may still be answered; else why the worker is taken for
        dead (it exited, stopped beating, or the request is older than ``eval_timeout``)."""
        why = self.alive(beat_timeout)
        if why is None and self.pending is not None and time.monotonic() - self.pending[3] > eval_timeout:
            why = f"no reply within {eval_timeout:g} s"
        return why

    def wait_ready(self, boot_timeout: float) -> None:
        """Wait until the worker serves; :class:`BenchError` (the worker killed) if it failed, died or
        did not get ready within ``boot_timeout``."""
        deadline = time.monotonic() + boot_timeout
        while True:
            st = self.status()
            if st.get("state") == "ready":
                return
            dead = self.alive(boot_timeout)
            if st.get("state") == "failed" or dead is not None or time.monotonic() > deadline:
                why = st.get("error") or dead or f"not ready within {boot_timeout:g} s"
                self.kill()
                raise BenchError(f"bench {self.index} did not start: {why} (log: {self.folder / 'worker.log'})")
            time.sleep(0.05)

    def call(self, req: dict, *, beat_timeout: float, eval_timeout: float, poll_s: float = 0.005) -> dict | str:
        """Send ``req`` and wait for its reply; the reply, or (a string) why the worker is taken for
        dead before it answered (the caller replaces the bench)."""
        self.send(0, "", req)
        while True:
            rep = self.reply()
            if rep is not None:
                self.pending = None
                return rep
            why = self.overdue(beat_timeout, eval_timeout)
            if why is not None:
                self.pending = None
                return why
            time.sleep(poll_s)

    def send(self, slot: int, key: str, req: dict) -> None:
        self.seq += 1
        req = dict(req, seq=self.seq)
        post_json(self.folder / f"req-{self.seq:06d}.json", req)
        self.pending = (slot, key, req, time.monotonic())

    def reply(self) -> dict | None:
        rep = read_json(self.folder / f"rep-{self.seq:06d}.json")
        if rep is not None:
            (self.folder / f"rep-{self.seq:06d}.json").unlink(missing_ok=True)
        return rep

    def stop(self, grace: float = 10.0) -> None:
        if self.proc is None:
            return
        Flag(self.folder / "stop").set()
        try:
            self.proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            self.kill()
        self.proc = None

    def terminate(self) -> None:
        """Ask the worker to stop (its stop flag, SIGTERM to its process group) without waiting: its
        guest halts on its own (a Dask worker's teardown has a few seconds only)."""
        if self.proc is None:
            return
        Flag(self.folder / "stop").set()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        self.proc = None

    def kill(self) -> None:
        if self.proc is None:
            return
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=10.0)
                break
            except subprocess.TimeoutExpired:
                continue


def _bench_state(path: Path, index: int) -> str:
    """A bench's own persisted counter file beside the configured one (``name.benchK.json``)."""
    return str(path.with_name(f"{path.stem}.bench{index}{path.suffix}"))


def bench_process(index: int, folder: Path, *, case: int, channel: str, backend: str,
                  vehicle_path: str | None = None, env: Mapping[str, str | None] | None = None) -> BenchProcess:
    """The (not yet started) worker of bench ``index`` serving ``folder`` on ``channel``; ``env``
    changes this process's environment for it (None removes a variable)."""
    argv = [sys.executable, "-m", "acldt_opt.bench.worker", "--dir", str(folder), "--case", str(case),
            "--channel", channel, "--backend", backend]
    if vehicle_path:
        argv += ["--vehicle", str(Path(vehicle_path).resolve())]
    environ = dict(os.environ)
    for k, v in (env or {}).items():
        if v is None:
            environ.pop(k, None)
        else:
            environ[k] = v
    environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(__file__).resolve().parents[2]),
                                                        environ.get("PYTHONPATH")) if p)
    return BenchProcess(index, folder, argv, environ)


class BusEvaluator:
    """Transients on N benches through the bus, margins analytic (see the module doc)."""

    name = "bus"
    margins_source = "analytic"
    transients_source = "bus"

    def __init__(self, inner: InProcessEvaluator, options: BusOptions = BusOptions(), *,
                 journal: EvaluationStore | None = None, vehicle_path: str | None = None,
                 progress: Progress | None = None) -> None:
        if not inner.cfg.wire:
            raise UsageError("the bus evaluator wraps an in-process evaluator with TransientConfig(wire=True)")
        if inner.condition != "nominal":
            raise UsageError("the plant process flies the nominal condition only (docs/plant_process.md, PLANT-6)")
        if options.benches < 1:
            raise UsageError(f"--benches must be at least 1, got {options.benches}")
        self.inner = inner
        self.case, self.vehicle, self.pm, self.cfg = inner.case, inner.vehicle, inner.pm, inner.cfg
        self.condition = inner.condition
        self.load_factor = inner.load_factor
        self.options = options
        self.journal = journal
        self.say = progress or (lambda _: None)
        self._cache: dict[str, dict[str, Any]] = {}
        self._tmp = None if options.run_dir is not None else tempfile.mkdtemp(prefix="acldt-bus-")
        self.run_dir = Path(options.run_dir or self._tmp)  # type: ignore[arg-type]
        self.stats = {"bus_runs": 0, "replayed": 0, "attempts": 0, "node_restarts": 0, "worker_restarts": 0,
                      "run_s": 0.0, "serve_s": 0.0, "round_trip_s": 0.0}
        self.workers = [self._worker(i, vehicle_path) for i in range(options.benches)]
        self._started = False
        self.failed = False  # a BenchError was raised: the run folder (the logs) is kept

    # -- the evaluator interface ---------------------------------------------------------------
    def table(self, design: Mapping[str, float]) -> ParamTable:
        return self.inner.table(design)

    def margins(self, tables: Sequence[ParamTable]) -> list[Margins]:
        return self.inner.margins(tables)

    def closed_loop_radius(self, table: ParamTable) -> float:
        return self.inner.closed_loop_radius(table)

    def transients(self, tables: Sequence[ParamTable], cfg: TransientConfig | None = None,
                   record: bool = False) -> TransientResult:
        """Max α of every table from the bus (and, ``record``, the α history TRUTH_2 carries)."""
        cfg = cfg or self.cfg
        self._check(cfg)
        keys = [table_key(t, cfg.noise, cfg.seed) for t in tables]
        todo: dict[str, ParamTable] = {}
        for k, t in zip(keys, tables):
            if k not in self._cache:
                row = self.journal.get(k) if self.journal is not None else None
                if row is not None:
                    self._cache[k] = row
                    self.stats["replayed"] += 1
                else:
                    todo.setdefault(k, t)
        if todo:
            self._run(todo, cfg)
        return self._result([self._cache[k] for k in keys], record, self.vehicle.timing.sample_period_s)

    # -- running -------------------------------------------------------------------------------
    def _check(self, cfg: TransientConfig) -> None:
        base = self.cfg
        if not cfg.wire or not cfg.quantise:
            raise BenchError("the bus cannot fly this transient: the plant process always quantises its IMU and "
                             "every value crosses the wire (for the modern methods use --model default)")
        if (cfg.backend, cfg.word_bits, cfg.wind, cfg.divergence_alpha_rad) != (
                base.backend, base.word_bits, DESIGN_WIND, 1.0):
            raise BenchError("the bus flies the design wind on the flight software's backend "
                             f"{base.backend!r} only (asked: {cfg.backend!r}, word bits {cfg.word_bits})")

    def _worker(self, i: int, vehicle_path: str | None) -> BenchProcess:
        env = {"ACLDT_FSW_STATE": _bench_state(default_state_path(), i),
               "ACLDT_PLANT_STATE": _bench_state(plant_state_path(), i)}
        return bench_process(i, self.run_dir / f"bench{i}", case=self.case.number, channel=f"vcan{i}",
                             backend=self.cfg.backend, vehicle_path=vehicle_path, env=env)

    def start(self) -> None:
        """Start every bench and wait until each serves (the guests boot side by side)."""
        if self._started:
            return
        self._started = True
        self.say(f"bus: starting {len(self.workers)} bench(es) (plant + flight software, {self.cfg.backend} "
                 f"law) in {self.run_dir}")
        for w in self.workers:
            w.start()
        t0 = time.monotonic()
        for w in self.workers:
            w.wait_ready(self.options.boot_timeout)
        self.say(f"bus: {len(self.workers)} bench(es) ready in {time.monotonic() - t0:.1f} s")

    def _request(self, table: ParamTable, cfg: TransientConfig) -> dict:
        req: dict[str, Any] = {"table": {p.name: float.hex(float(getattr(table, p.name))) for p in PARAMS},
                               "noise": cfg.noise, "seed": cfg.seed}
        hook = self.options.kill_node_at
        if hook is not None and self.stats["bus_runs"] + self.stats["replayed"] + 1 == hook[1]:
            req["kill"] = {"node": hook[0], "at_cycle": hook[2]}
            self.options = dataclasses.replace(self.options, kill_node_at=None)
        return req

    def _run(self, todo: dict[str, ParamTable], cfg: TransientConfig) -> None:
        """Every table of ``todo`` on the benches, each bench taking the next as soon as it is free."""
        try:
            self._run_all(todo, cfg)
        except BenchError:
            self.failed = True
            raise

    def _run_all(self, todo: dict[str, ParamTable], cfg: TransientConfig) -> None:
        self.start()
        queue = list(todo.items())
        busy = True
        while queue or busy:
            for w in self.workers:
                if w.pending is None and queue:
                    key, table = queue.pop(0)
                    w.send(0, key, self._request(table, cfg))
                elif w.pending is not None:
                    self._poll(w, todo)
            busy = any(w.pending is not None for w in self.workers)
            if busy:
                time.sleep(0.005)

    def _poll(self, w: BenchProcess, todo: dict[str, ParamTable]) -> None:
        assert w.pending is not None
        _, key, req, sent = w.pending
        rep = w.reply()
        if rep is None:
            why = w.overdue(self.options.beat_timeout, self.options.eval_timeout)
            if why is not None:
                self._restart(w, why, req)
            return
        w.pending = None
        if rep.get("refused"):
            raise BenchError(f"bench {w.index}: {rep.get('error')}")
        if not rep.get("ok"):
            raise BenchError(f"bench {w.index}: the transient failed on every attempt: {rep.get('error')} "
                             f"(log: {w.folder / 'worker.log'})")
        round_trip = time.monotonic() - sent
        row = {k: rep[k] for k in ("max_alpha_rad", "valid", "diverged", "reason", "cycles", "alpha_rad",
                                   "table_crc")}
        row["table"] = req["table"]  # what was run (float.hex), so a journal can be audited
        row.update(bench=w.index, attempts=rep["attempts"], run_s=round(rep["run_s"], 4),
                   serve_s=round(rep["serve_s"], 4), round_trip_s=round(round_trip, 4), phases=rep.get("phases", {}),
                   errors=rep.get("errors", []))
        for k, v in rep.get("phases", {}).items():
            self.stats[k] = self.stats.get(k, 0.0) + v
        for k, n in (("attempts", rep["attempts"]), ("node_restarts", rep["restarts"]),
                     ("run_s", rep["run_s"]), ("serve_s", rep["serve_s"]), ("round_trip_s", round_trip)):
            self.stats[k] += n
        self.stats["bus_runs"] += 1
        z = "diverged" if row["diverged"] else f"{float.fromhex(row['max_alpha_rad']) * RAD2DEG:.6f} deg"
        self.say(f"bus: evaluation {self.stats['bus_runs']} on bench {w.index}: Max alpha {z}, "
                 f"{rep['serve_s']:.1f} s (round trip {round_trip:.2f} s)")
        if rep["restarts"]:
            self.say(f"bus: bench {w.index} restarted its nodes {rep['restarts']} time(s) and ran the transient "
                     f"again ({rep['attempts']} attempts: {'; '.join(rep.get('errors', []))})")
        self._cache[key] = row
        if self.journal is not None:
            self.journal.add(key, row)

    def _restart(self, w: BenchProcess, why: str, req: dict) -> None:
        if w.restarts >= self.options.restarts:
            raise BenchError(f"bench {w.index} is broken: {why}; restarted {w.restarts} time(s) already "
                             f"(log: {w.folder / 'worker.log'})")
        w.restarts += 1
        self.stats["worker_restarts"] += 1
        self.say(f"bus: bench {w.index}: {why}; restarting it ({w.restarts} of {self.options.restarts})")
        slot, key, _, _ = w.pending  # type: ignore[misc]
        w.kill()
        w.pending = None
        w.start()
        w.wait_ready(self.options.boot_timeout)
        w.send(slot, key, {k: v for k, v in req.items() if k not in ("seq", "kill")})

    @staticmethod
    def _result(rows: list[dict[str, Any]], record: bool, T: float) -> TransientResult:
        diverged = np.array([bool(r["diverged"]) for r in rows])
        alpha = np.array([math.inf if r["diverged"] or r["max_alpha_rad"] is None else float.fromhex(r["max_alpha_rad"])
                          for r in rows])
        res = TransientResult(max_alpha_deg=np.where(diverged, np.inf, alpha * RAD2DEG), diverged=diverged)
        if record:
            n = max(len(r["alpha_rad"]) for r in rows)
            hist = np.full((n, len(rows)), np.nan)
            for j, r in enumerate(rows):
                hist[: len(r["alpha_rad"]), j] = [float.fromhex(a) for a in r["alpha_rad"]]
            res.t = np.arange(n) * T
            res.history = {"alpha": hist}
        return res

    # -- reporting and closing -------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """What the output says about the bus: sources, benches, runs, restarts, per-evaluation times."""
        s = dict(self.stats)
        n = max(1, s["bus_runs"])
        return {"margins_source": self.margins_source, "transients_source": self.transients_source,
                "benches": len(self.workers), "bus_runs": s["bus_runs"], "replayed": s["replayed"],
                "node_restarts": s["node_restarts"], "worker_restarts": s["worker_restarts"],
                "attempts": s["attempts"], "mean_run_s": s["run_s"] / n, "mean_serve_s": s["serve_s"] / n,
                "mean_round_trip_s": s["round_trip_s"] / n,
                "mean_transport_overhead_s": (s["round_trip_s"] - s["serve_s"]) / n,
                **{f"mean_{k}": s[k] / n for k in ("upload_s", "reset_s", "lockstep_s") if k in s},
                "run_dir": str(self.run_dir)}

    def close(self) -> None:
        """Stop every bench; the temporary run folder is removed unless a bench failed (its logs)."""
        for w in self.workers:
            w.stop()
        if self._tmp is not None and not self.failed:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> BusEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

