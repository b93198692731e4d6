"""Benches on Dask workers: a worker plugin brings up one bench per worker; a task flies one transient on it.

:class:`BenchPlugin` (a :class:`distributed.WorkerPlugin`) gives every Dask worker its own bench: the
project's one bench worker (:mod:`acldt_opt.bench.worker`, the plant and flight-software processes on
their own bus, natively or in their own one-CPU User-Mode Linux guest) driven through the project's
one file transport (:mod:`bus_defs.mailbox`) by a :class:`~acldt_opt.bench.bus_evaluator.BenchProcess`.
Each bench has its own folder, its own bench key and freshness counters (``$ACLDT_STATE_DIR`` = its
``state/`` folder: no two benches share a key or a counter) and its own channel on the machine (a
``vcanK`` claimed with an advisory lock, released when the worker goes, however it goes). The bench
starts with the worker (setup: the guest boots while the worker waits for tasks), stops with it
(teardown) and is replaced when it dies or hangs.

:func:`run_on_bench` is the task: one request (the table as ``float.hex``, noise, seed and, for a
Monte Carlo draw, the vehicle as TOML text with the condition to fly) on this worker's bench, the
bench worker's reply back. A bench that died (its worker process or its guest killed), stopped
beating (its guest stopped) or overran ``eval_timeout`` is killed and :class:`BenchLost` raised: the
scheduler runs the task again (``retries``), on this worker's new bench or elsewhere; nothing of the
lost attempt is kept. :class:`BusTransient` is what a campaign calls for each draw's transient
(:func:`acldt_opt.robustness.montecarlo.evaluate_draws`): Max α from the bus and, every
``check_every`` draws, the in-process wire evaluator's on the same dispersed plant, noise and seed,
compared bit for bit (``float.hex``).

Popen of a bench happens on one long-lived thread of the plugin: the bench worker is started with
``PR_SET_PDEATHSIG`` (it is stopped when the thread that started it ends), and a Dask task thread may
end before the worker does.
"""

from __future__ import annotations

import fcntl
import hashlib
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from distributed import WorkerPlugin

from bus_defs.atomic import write_atomic
from bus_defs.secoc import init_key
from bus_defs.state import ENV_STATE_DIR
from flight_sw.params import PARAMS, ParamTable
from plant_sim.vehicle import PlantModel, vehicle_toml

from ..analysis.evaluator import InProcessEvaluator
from ..analysis.transient import RAD2DEG, TransientConfig
from ..errors import BenchError
from .bus_evaluator import BenchProcess, bench_process

PLUGIN_NAME = "acldt-bench"
#: the state variables that would win over the bench's own ``$ACLDT_STATE_DIR`` (README, "State")
STATE_VARS = ("ACLDT_BENCH_KEY", "ACLDT_FSW_STATE", "ACLDT_PLANT_STATE", "BUS_DEFS_BENCH_DIR")


class BenchLost(BenchError):
    """The worker's bench died or hung before it answered: killed, replaced; the task is to run again."""


@dataclass(frozen=True)
class BenchSpec:
    """What every bench of a cluster flies, and its timeouts."""

    case: int
    backend: str = "float64"  # the flight software's law (bit-exact against the wire evaluator: float64)
    root: str | None = None  # the benches' folders go under it (default: the temporary folder)
    boot_timeout: float = 300.0  # guest boot, node start, first heartbeats
    eval_timeout: float = 120.0  # one request, the bench worker's own retries included
    beat_timeout: float = 30.0  # a bench whose status.json stops changing for this long is hung


def _lock(path: Path) -> Any:
    """``path`` opened and locked (an advisory lock the kernel releases when the holder exits), or
    None when another process holds it."""
    f = path.open("a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    return f


def _claim_channel(root: Path) -> tuple[str, Any]:
    """The first ``vcanK`` no other bench on this machine holds (``root/vcanK.lock``) and its lock."""
    for k in range(256):
        f = _lock(root / f"vcan{k}.lock")
        if f is not None:
            return f"vcan{k}", f
    raise BenchError(f"no free vcan channel under {root} (256 benches hold one)")


def _sweep(root: Path) -> None:
    """Remove the folders of benches whose worker is gone without its teardown (killed): their
    ``owner.lock`` is free."""
    for folder in root.glob("bench-*"):
        lock = folder / "owner.lock"
        f = _lock(lock) if lock.exists() else None
        if f is not None:
            shutil.rmtree(folder, ignore_errors=True)
            f.close()


class BenchPlugin(WorkerPlugin):
    """One bench per Dask worker (see the module doc): started at setup, stopped at teardown, replaced
    when it dies or hangs."""

    name: ClassVar[str] = PLUGIN_NAME  # one bench plugin per worker: registering again replaces it

    def __init__(self, spec: BenchSpec) -> None:
        self.spec = spec
        self.bench: BenchProcess | None = None
        self.starts = 0  # benches started on this worker (the first and each replacement)
        self.worker_name = ""

    # -- the plugin's life -----------------------------------------------------------------------
    def setup(self, worker: Any) -> None:
        self.worker_name = str(worker.name)
        self._launcher = ThreadPoolExecutor(1, thread_name_prefix="acldt-bench")  # lives as long as the plugin
        root = Path(self.spec.root or tempfile.gettempdir()) / "acldt-dask-benches"
        root.mkdir(parents=True, exist_ok=True)
        _sweep(root)
        self.channel, self._lock = _claim_channel(root)
        safe = "".join(c if c.isalnum() else "-" for c in self.worker_name)[:40]
        self.folder = Path(tempfile.mkdtemp(prefix=f"bench-{safe}-", dir=root))
        self._owner = _lock(self.folder / "owner.lock")
        state = self.folder / "state"
        init_key(state / "bench.key")  # its own key: no bench shares one
        self.env: dict[str, str | None] = {ENV_STATE_DIR: str(state), **dict.fromkeys(STATE_VARS)}
        self.failed = False
        self._start()  # the guest boots while the worker waits for its first task

    def teardown(self, worker: Any) -> None:
        if self.bench is not None:
            self.bench.terminate()  # the guest halts on its own: the nanny gives a closing worker 4 s
            self.bench = None
        self._launcher.shutdown(wait=False)
        self._lock.close()
        if not self.failed:
            shutil.rmtree(self.folder, ignore_errors=True)
        self._owner.close()

    def _start(self) -> None:
        def start() -> None:
            self.starts += 1
            self.bench = bench_process(self.starts, self.folder / f"bench{self.starts}", case=self.spec.case,
                                       channel=self.channel, backend=self.spec.backend, env=self.env)
            self.bench.start()

        self._launcher.submit(start).result()

    def _kill(self) -> None:
        bench, self.bench = self.bench, None
        if bench is not None:
            self._launcher.submit(bench.kill).result()

    # -- serving a task --------------------------------------------------------------------------
    def ready(self) -> BenchProcess:
        """This worker's bench once it serves (a new one if the last died or was killed)."""
        if self.bench is None or self.bench.proc is None or self.bench.proc.poll() is not None:
            self._kill()
            self._start()
        assert self.bench is not None
        try:
            self.bench.wait_ready(self.spec.boot_timeout)
        except BenchError:
            self.bench, self.failed = None, True  # wait_ready killed it; its folder (the log) is kept
            raise
        return self.bench

    def run(self, request: dict) -> dict:
        """One request on this worker's bench; the reply (``ok``), else :class:`BenchLost` (the bench
        replaced) or :class:`BenchError` (the transient failed on every attempt, or was refused)."""
        bench = self.ready()
        req = {k: v for k, v in request.items() if k not in ("vehicle_toml", "condition")}
        vehicle = None
        if request.get("vehicle_toml") is not None:
            text = str(request["vehicle_toml"])
            vehicle = self.folder / f"vehicle-{hashlib.sha256(text.encode()).hexdigest()[:16]}.toml"
            write_atomic(vehicle, text.encode())
            req["vehicle"] = {"path": str(vehicle), "condition": str(request["condition"])}
        t0 = time.monotonic()
        rep = bench.call(req, beat_timeout=self.spec.beat_timeout, eval_timeout=self.spec.eval_timeout)
        if isinstance(rep, str):
            self._kill()
            raise BenchLost(f"the bench of Dask worker {self.worker_name} was lost: {rep}; it is replaced and the "
                            f"task runs again (log: {bench.folder / 'worker.log'})")
        if not rep.get("ok"):
            raise BenchError(f"the bench of Dask worker {self.worker_name}: {rep.get('error')} "
                             f"(log: {bench.folder / 'worker.log'})")
        for old in self.folder.glob("vehicle-*.toml"):
            if old != vehicle:
                old.unlink(missing_ok=True)
        return dict(rep, worker=self.worker_name, bench_start=self.starts, round_trip_s=time.monotonic() - t0)


def run_on_bench(request: dict) -> dict:
    """The task: ``request`` on the bench of the Dask worker that runs it (:meth:`BenchPlugin.run`)."""
    from distributed import get_worker

    plugin = get_worker().plugins.get(PLUGIN_NAME)
    if not isinstance(plugin, BenchPlugin):
        raise BenchError("this Dask worker has no bench: register a BenchPlugin first (client.register_plugin)")
    return plugin.run(request)


def bench_request(table: ParamTable, cfg: TransientConfig, pm: PlantModel | None = None) -> dict:
    """The request of one transient: ``table`` (``float.hex``), noise and seed of ``cfg`` and, with
    ``pm``, its vehicle (TOML) and flight condition for the plant to fly."""
    req: dict[str, Any] = {"table": {p.name: float.hex(float(getattr(table, p.name))) for p in PARAMS},
                           "noise": cfg.noise, "seed": cfg.seed}
    if pm is not None:
        req.update(vehicle_toml=vehicle_toml(pm.vehicle), condition=pm.condition.name)
    return req


@dataclass(frozen=True)
class BusTransient:
    """A campaign's transient on the Dask worker's bench (see the module doc); ``check_every`` K: the
    in-process wire evaluator flies draws 0, K, 2K, … too (0: none), compared bit for bit."""

    check_every: int = 10
    backend: str = "float64"

    #: the columns it adds to a campaign's rows
    columns: ClassVar[tuple[str, ...]] = (
        "evaluator", "table_crc", "bus_worker", "bench_start", "attempts", "node_restarts", "bus_lockstep_ms",
        "vehicle_handover_ms", "bus_serve_ms", "bus_round_trip_ms", "checked", "check_match", "max_alpha_hex",
        "check_alpha_hex")

    def __call__(self, ev: InProcessEvaluator, table: ParamTable, draw: int) -> tuple[float, bool, dict]:
        """(Max α in degrees, diverged, the extra columns) of ``table`` flown on the plant of ``ev``
        (a draw's dispersed plant) with the noise and seed of its configuration."""
        cfg = TransientConfig(noise=ev.cfg.noise, seed=ev.cfg.seed, wire=True, backend=self.backend)
        rep = run_on_bench(bench_request(table, cfg, ev.pm))
        diverged = bool(rep["diverged"])
        alpha = float("inf") if diverged else float.fromhex(rep["max_alpha_rad"]) * RAD2DEG
        checked = self.check_every > 0 and draw % self.check_every == 0
        ref = float(ev.transients([table], cfg).max_alpha_deg[0]) if checked else None
        phases = rep.get("phases", {})
        extra = {"evaluator": "bus", "table_crc": rep["table_crc"], "bus_worker": rep["worker"],
                 "bench_start": int(rep["bench_start"]), "attempts": int(rep["attempts"]),
                 "node_restarts": int(rep["restarts"]), "bus_lockstep_ms": 1e3 * float(phases.get("lockstep_s", 0.0)),
                 "vehicle_handover_ms": 1e3 * float(phases.get("vehicle_handover_s", 0.0)),
                 "bus_serve_ms": 1e3 * float(rep["serve_s"]),
                 "bus_round_trip_ms": 1e3 * float(rep["round_trip_s"]), "checked": checked,
                 "check_match": None if ref is None else float.hex(ref) == float.hex(alpha),
                 "max_alpha_hex": float.hex(alpha), "check_alpha_hex": None if ref is None else float.hex(ref)}
        return alpha, diverged, extra
