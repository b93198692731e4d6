"""The campaign benchmark: draws per second serially and on a local Dask cluster of 1 and 2 workers,
in process (:func:`measure`) or through the bus, a bench per worker (:func:`measure_bus`,
``acldt montecarlo --via-bus --benchmark``, docs/scaling.md).

Every figure is measured in the same run; the ratios are against the serial baseline of that run.
The cluster figures include starting the cluster and the workers' first call (the numba kernels
load from the on-disk JIT cache, so no worker compiles); ``first_task_s`` isolates that cost.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from .campaign import SERIAL, run_campaign
from .montecarlo import CampaignSpec, Transient, evaluate_draws


def measure(spec: CampaignSpec, chunk: int = 25, workers: tuple[int, ...] = (1, 2)) -> dict:
    """``serial_draws_per_s`` (a draw: every delay scenario of it), per worker count ``local_N_draws_per_s``
    and its ratio to serial, the split of one draw-scenario's time (build, margins, closed-loop roots,
    transient), and the cluster start-up cost."""
    evaluate_draws(spec, [0])  # warm this process (JIT cache, imports) before the baseline
    t0 = time.perf_counter()
    cols = run_campaign(spec, None, scheduler=SERIAL, chunk=chunk, quiet=True)
    serial = spec.runs / (time.perf_counter() - t0)
    n = len(cols["draw"])
    out = {"runs": spec.runs, "chunk": chunk, "serial_draws_per_s": serial,
           "ms_per_draw": {k: sum(cols[k]) / n for k in ("build_ms", "margins_ms", "roots_ms", "transient_ms")}}
    for w in workers:
        first: list[float] = []
        t0 = time.perf_counter()
        run_campaign(spec, None, workers=w, chunk=chunk, quiet=True,
                     on_part=lambda _c, first=first, t0=t0: (first.append(time.perf_counter() - t0)
                                                             if not first else None))
        wall = time.perf_counter() - t0
        out[f"local_{w}_draws_per_s"] = spec.runs / wall
        out[f"local_{w}_ratio"] = out[f"local_{w}_draws_per_s"] / serial
        out[f"local_{w}_first_task_s"] = first[0] if first else None
        out[f"local_{w}_wall_s"] = wall
    return out


def _parquet_ms(cols: dict[str, list], repeat: int = 20) -> float:
    """Milliseconds to write one campaign part of one draw (the client's share of a draw)."""
    import tempfile
    from pathlib import Path

    from .campaign import _write_part

    one = {k: v[:1] for k, v in cols.items()}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for i in range(repeat):
            _write_part(Path(tmp), dict(one, draw=[i]))
        return 1e3 * (time.perf_counter() - t0) / repeat


def measure_bus(spec: CampaignSpec, transient: Transient, plugin_of: Callable[[], object],
                workers: tuple[int, ...] = (1, 2)) -> dict:
    """A campaign through the bus on a local cluster of each worker count (a new cluster and new
    benches each: ``plugin_of()``), one draw per task: draws/s overall (the benches' boot included)
    and in the steady state (from the w-th draw back to the last), each as a ratio to the first
    worker count's, and the cost of a draw: on the bench (lockstep run, the draw's vehicle handed to
    the plant, the rest of the bench worker's serve time), the file transport, the in-process
    part of the task (plant and margin engine build, margins, roots, the wire check), the scheduler's
    share and the Parquet write."""
    from .campaign import DaskOptions, run_campaign

    out: dict = {"runs": spec.runs, "workers": list(workers)}
    for w in workers:
        back: list[float] = []
        t0 = time.perf_counter()
        cols = run_campaign(spec, None, workers=w, chunk=1, quiet=True, transient=transient,
                            dask=DaskOptions(plugin=plugin_of(), retries=2),
                            on_part=lambda _c, back=back: back.append(time.perf_counter()))
        wall = time.perf_counter() - t0
        n = len(cols["draw"])
        # the steady state: without each bench's first draw (it waited for the guest's boot and loaded
        # the margin kernels), and from the w-th draw back (the first wave) to the last
        seen: set = set()
        steady_rows = [i for i, b in enumerate(cols["bus_worker"]) if b in seen or seen.add(b)] or list(range(n))
        mean = {k: sum(cols[k][i] for i in steady_rows) / len(steady_rows)
                for k in ("bus_lockstep_ms", "vehicle_handover_ms", "bus_serve_ms", "bus_round_trip_ms", "build_ms",
                          "margins_ms", "roots_ms", "transient_ms")}
        task_ms = mean["build_ms"] + mean["margins_ms"] + mean["roots_ms"] + mean["transient_ms"]
        steady = (n - w) / (back[-1] - back[w - 1]) if n > w and back[-1] > back[w - 1] else float("nan")
        # the workers' time not spent in a task, per draw, in the steady state (the scheduler, the
        # client taking the result, a worker waiting for its next task)
        idle_ms = 1e3 * w / steady - task_ms if steady == steady else float("nan")
        out[f"w{w}"] = {
            "steady_draws": len(steady_rows), "wall_s": wall, "first_draw_s": back[0] - t0, "draws_per_s": n / wall,
            "steady_draws_per_s": steady,
            "ms_per_draw": {
                "lockstep": mean["bus_lockstep_ms"], "vehicle_handover": mean["vehicle_handover_ms"],
                "bench_other": mean["bus_serve_ms"] - mean["bus_lockstep_ms"] - mean["vehicle_handover_ms"],
                "transport": mean["bus_round_trip_ms"] - mean["bus_serve_ms"],
                "in_process": task_ms - mean["bus_round_trip_ms"], "task": task_ms, "scheduler_idle": idle_ms},
            "checked": sum(1 for c in cols["checked"] if c),
            "checked_all_match": all(m for c, m in zip(cols["checked"], cols["check_match"]) if c),
        }
        out.setdefault("parquet_ms_per_part", _parquet_ms(cols))
    base = out[f"w{workers[0]}"]
    for w in workers:
        r = out[f"w{w}"]
        r["ratio"] = r["draws_per_s"] / base["draws_per_s"]
        r["steady_ratio"] = r["steady_draws_per_s"] / base["steady_draws_per_s"]
    return out
