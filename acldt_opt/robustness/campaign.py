"""Running a campaign: chunks of draws on Dask (or serially), streamed to a Parquet dataset, resumable.

The results are a Parquet *dataset*: the folder ``FILE.parquet`` holds one ``part-NNNNNNN.parquet``
per finished chunk (written to a hidden temporary file and renamed, so a part is complete or absent)
and ``_campaign.json``, the campaign's identity. pyarrow, pandas and Dask read the folder as one
table, one row per (draw, delay scenario): the ``delay_ms`` column names the scenario, and a chunk's
part holds every scenario of its draws. An interrupted campaign keeps every finished chunk;
:func:`run_campaign` with ``resume=True`` computes exactly the draws that are missing (a draw's numbers
do not depend on its chunk, its worker or the order); a folder of other delay scenarios is another
campaign and is refused, and a draw stored twice or without all its scenarios is refused too.

Schedulers: ``"serial"`` (this process), ``None`` (a local Dask cluster of ``workers`` processes, one
thread each) or the address of a running scheduler (``tcp://HOST:PORT``), whose workers must be able
to import this project.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from bus_defs.atomic import write_atomic

from ..cluster import LOCAL, SERIAL, completed, dask_client, workers_of
from ..errors import UsageError
from .montecarlo import CampaignSpec, Transient, chunks, evaluate_draws

IDENTITY_FILE = "_campaign.json"


def read_results(out: Path) -> dict[str, list]:
    """Every finished draw of the dataset ``out`` as columns (empty dict when there is none)."""
    import pyarrow.parquet as pq

    if not any(out.glob("part-*.parquet")):
        return {}
    return pq.read_table(out).to_pydict()


def _write_part(out: Path, cols: dict[str, list]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    name = f"part-{min(cols['draw']):07d}-{len(set(cols['draw'])):05d}.parquet"
    buf = pa.BufferOutputStream()
    pq.write_table(pa.table(cols), buf)
    write_atomic(out / name, buf.getvalue().to_pybytes())


def prepare_output(out: Path, spec: CampaignSpec, resume: bool) -> list[int]:
    """Check or create the dataset folder; the draw indices still to compute."""
    identity = spec.identity()
    ident_file = out / IDENTITY_FILE
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a campaign folder")
    if out.exists() and any(out.iterdir()):
        if not resume:
            raise UsageError(f"--out {out} already holds results; add --resume to finish that campaign, "
                             "or choose another --out")
        try:
            stored = json.loads(ident_file.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"--out {out}: no readable {IDENTITY_FILE} ({exc}); "
                             "not a campaign of acldt montecarlo") from exc
        diff = sorted(k for k in set(identity) | set(stored) if k != "runs" and stored.get(k) != identity.get(k))
        if diff:
            raise UsageError(f"--resume: {out} is a different campaign (differs in {', '.join(diff)}); "
                             "use the same case, design, seed, vehicle, noise, dispersions, --delay-ms and "
                             "--via-bus or not")
        for tmp in out.glob(".*.tmp"):
            tmp.unlink()
    elif not out.parent.is_dir():
        raise UsageError(f"--out {out}: the folder {out.parent} does not exist")
    out.mkdir(exist_ok=True)
    ident_file.write_text(json.dumps(identity, indent=1), encoding="utf-8")
    got = read_results(out)
    pairs = list(zip(got.get("draw", []), got.get("delay_ms", [])))
    if len(pairs) != len(set(pairs)):
        raise UsageError(f"--out {out}: some draws are stored twice; the folder was edited by hand")
    scenarios = set(spec.delays_ms)
    per_draw: dict[int, set[float]] = {}
    for i, d in pairs:
        per_draw.setdefault(int(i), set()).add(float(d))
    partial = sorted(i for i, ds in per_draw.items() if ds != scenarios)
    if partial:
        raise UsageError(f"--out {out}: draw {partial[0]} (and {len(partial) - 1} more) does not hold exactly the "
                         f"delay scenarios {sorted(scenarios)} ms; the folder was edited by hand")
    return [i for i in range(spec.runs) if i not in per_draw]


class Progress:
    """A one-line progress bar on stderr: draws done, rate, time left."""

    def __init__(self, total: int, already: int = 0, quiet: bool = False, stream=None) -> None:
        self.total, self.done, self.quiet = total, already, quiet
        self.stream = stream or sys.stderr
        self.t0, self.start_done, self.last = time.perf_counter(), already, 0.0
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def update(self, n: int) -> None:
        self.done += n
        now = time.perf_counter()
        if self.quiet or (not self.tty and now - self.last < 5.0 and self.done < self.total):
            return
        self.last = now
        rate = (self.done - self.start_done) / max(now - self.t0, 1e-9)
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        line = (f"montecarlo [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} draws, "
                f"{rate:.1f} draws/s, {left:.0f} s left")
        self.stream.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        if self.tty and self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def _serial(spec: CampaignSpec, parts: list[list[int]], transient: Transient | None) -> Iterable[dict[str, list]]:
    for part in parts:
        yield evaluate_draws(spec, part, transient)


#: tasks in flight per worker (the submission window, :func:`acldt_opt.cluster.completed`): enough that
#: a worker never waits for its next task, few enough that the client and the scheduler hold a few
#: futures per worker, not one per draw of the campaign (docs/scaling.md, SCALE-9)
WINDOW_PER_WORKER = 4


@dataclass(frozen=True)
class DaskOptions:
    """How a campaign runs on Dask beyond the scheduler: a worker ``plugin`` registered first (the
    benches: :class:`acldt_opt.bench.dask_bench.BenchPlugin`), ``retries`` of a task that failed or
    whose worker died, and (a scheduler at an address) how long to wait for it when it went away:
    the client connects again and submits what is missing."""

    plugin: object | None = None
    retries: int = 0
    reconnect_s: float = 0.0


def _scheduler_lost() -> tuple[type[BaseException], ...]:
    import asyncio
    import concurrent.futures

    from distributed.comm.core import CommClosedError

    return (CommClosedError, concurrent.futures.CancelledError, asyncio.CancelledError, OSError, TimeoutError)


def _dask(spec: CampaignSpec, parts: list[list[int]], scheduler: str | None, workers: int,
          transient: Transient | None, opts: DaskOptions) -> Iterable[dict[str, list]]:
    """The parts on Dask (:mod:`acldt_opt.cluster`), each as it finishes; with ``opts.reconnect_s``, a
    running scheduler that went away is connected to again (for that long) and the parts not yet
    returned are submitted again."""
    fn = evaluate_draws if transient is None else functools.partial(evaluate_draws, transient=transient)
    todo = dict(enumerate(parts))
    remote = scheduler is not None and scheduler != LOCAL
    deadline = time.monotonic()  # the first connection: the cluster module's timeout only
    while todo:
        try:
            with dask_client(scheduler, workers) as client:
                if opts.plugin is not None:
                    client.register_plugin(opts.plugin)
                if remote and opts.reconnect_s > 0:
                    client.wait_for_workers(1, timeout=max(10.0, opts.reconnect_s))
                keys = list(todo)
                window = lambda c=client: WINDOW_PER_WORKER * max(workers_of(c), 1)  # noqa: E731 - asked at each refill
                for i, cols in completed(client, fn, spec, [todo[k] for k in keys], retries=opts.retries,
                                         window=window):
                    del todo[keys[i]]
                    yield cols
        except UsageError:
            if not remote or time.monotonic() > deadline:
                raise
            time.sleep(1.0)  # the scheduler is not back yet
        except _scheduler_lost() as exc:
            if not remote or opts.reconnect_s <= 0:
                raise
            print(f"montecarlo: the scheduler {scheduler} was lost ({type(exc).__name__}: {exc}); "
                  f"connecting again to submit the {sum(len(p) for p in todo.values())} draws still missing",
                  file=sys.stderr, flush=True)
            deadline = time.monotonic() + opts.reconnect_s


def run_campaign(spec: CampaignSpec, out: Path | None, *, scheduler: str | None = None, workers: int = 2,
                 chunk: int = 25, resume: bool = False, quiet: bool = False,
                 on_part: Callable[[dict[str, list]], None] | None = None,
                 transient: Transient | None = None, dask: DaskOptions = DaskOptions()) -> dict[str, list]:
    """Compute the campaign's missing draws in chunks of ``chunk`` and return every draw's columns.

    With ``out``, each finished chunk is written at once (see the module doc); without, the results
    are only returned. ``transient``: where the transients fly (default in process; the bus:
    :class:`acldt_opt.bench.dask_bench.BusTransient`, with its plugin in ``dask``).
    """
    todo = prepare_output(out, spec, resume) if out is not None else list(range(spec.runs))
    parts = chunks(todo, chunk)
    progress = Progress(spec.runs, spec.runs - len(todo), quiet)
    if not parts:
        stream: Iterable[dict[str, list]] = iter(())
    else:
        stream = (_serial(spec, parts, transient) if scheduler == SERIAL
                  else _dask(spec, parts, scheduler, workers, transient, dask))
    collected: dict[str, list] = {}
    for cols in stream:
        if out is not None:
            _write_part(out, cols)
        else:
            for k, v in cols.items():
                collected.setdefault(k, []).extend(v)
        if on_part is not None:
            on_part(cols)
        progress.update(len(set(cols["draw"])))
    return read_results(out) if out is not None else collected
