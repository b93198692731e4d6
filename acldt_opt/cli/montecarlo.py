"""``acldt montecarlo``: a Monte Carlo dispersion campaign of one design (docs/robustness.md)."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

from plant_sim.schema import DataError

from ..analysis.cases import get_case
from ..errors import UsageError
from ..robustness.campaign import SERIAL, DaskOptions, run_campaign
from ..robustness.dispersion import delay_steps, load_dispersions
from ..robustness.figures import figures_table, summarise
from ..robustness.montecarlo import CampaignSpec, evaluate_draws
from . import common


def delays_of(text: str | None, vehicle) -> tuple[float, ...]:
    """``--delay-ms A,B,...`` as delays in ms (empty: the vehicle's own); each a whole number of RK4
    steps within the sample period, else a usage error (exit 2) naming the allowed values."""
    if text is None:
        return ()
    out: list[float] = []
    for part in text.split(","):
        try:
            d = float(part)
        except ValueError:
            raise UsageError(f"--delay-ms {text}: {part.strip()!r} is not a number of milliseconds") from None
        try:
            delay_steps(d, vehicle.timing)
        except DataError as exc:
            raise UsageError(f"--delay-ms {text}: {exc}") from None
        if d in out:
            raise UsageError(f"--delay-ms {text}: {d:g} ms is given twice")
        out.append(d)
    return tuple(out)


def _spec(args: argparse.Namespace) -> CampaignSpec:
    case = get_case(args.case)
    design, point = common.design_of(args, case)
    dispersions = load_dispersions(Path(args.dispersions).read_text() if args.dispersions else None,
                                   args.dispersions or "acldt_opt/data/dispersions.toml")
    vehicle = common.vehicle_of(args)
    return CampaignSpec(case=case.number, point=point, design=design, runs=args.runs, seed=args.seed,
                        vehicle=vehicle, dispersions=dispersions, noise=not args.no_noise,
                        delays_ms=delays_of(args.delay_ms, vehicle),
                        evaluator="bus" if getattr(args, "via_bus", False) else "in-process")


def print_summary(s: dict, spec: CampaignSpec, wall: float | None = None) -> None:
    """The campaign's figures as text: one column per delay scenario, then the worst draws."""
    n_rows = s["runs"] * len(s["scenarios"])
    rate = "" if wall is None else f" in {wall:.1f} s = {n_rows / max(wall, 1e-9):.1f} draw-scenarios/s"
    print(f"case {spec.case}, point {spec.point}: {s['runs']} draws (seed {spec.seed}) x "
          f"{len(s['scenarios'])} delay scenario(s){rate}")
    print("\n".join(figures_table(s)))
    print("(percentages: 95 % Wilson interval in brackets; percentiles over the draws that have the margin)")
    for sc in s["scenarios"]:
        print(f"delay {sc['delay_ms']:g} ms, worst draws by Max alpha_eff:")
        for w in sc["worst"]:
            a = "diverged" if w["max_alpha_eff_deg"] is None else f"{w['max_alpha_eff_deg']:.4f} deg"
            print(f"  draw {w['draw']:>6}: {a}{'; UNSTABLE' if w['unstable'] else ''}; misses nominal: "
                  f"{', '.join(w['violated']) or 'none'};  {w['rerun']}")
        for u in sc["unstable_draws"]:
            print(f"  unstable draw {u['draw']:>6}: |z| {u['closed_loop_radius']:.5f} at {u['root_rad_s']:.1f} rad/s;"
                  f"  {u['rerun']}")
    t = s["scenarios"][0]["time_ms_per_draw"] if s["scenarios"] else {}
    if t:
        print(f"time per draw and scenario (one worker): build {t['build_ms']:.1f} ms (plant + margin engine), "
              f"margins {t['margins_ms']:.2f} ms, closed-loop roots {t['roots_ms']:.2f} ms, "
              f"transient {t['transient_ms']:.2f} ms")


def _benchmark(spec: CampaignSpec, args: argparse.Namespace) -> int:
    from ..robustness.campaign_benchmark import measure

    b = measure(spec, chunk=args.chunk)
    if args.json:
        print(json.dumps(b, indent=2))
        return 0
    t = b["ms_per_draw"]
    print(f"{b['runs']} draws of case {spec.case} x {len(spec.delays_ms)} delay scenario(s), chunks of {b['chunk']}; "
          f"one draw and scenario: build {t['build_ms']:.1f} ms (plant + margin engine), margins "
          f"{t['margins_ms']:.2f} ms, closed-loop roots {t['roots_ms']:.2f} ms, transient {t['transient_ms']:.2f} ms")
    print(f"serial              {b['serial_draws_per_s']:7.1f} draws/s   1.00x (baseline)")
    for w in (1, 2):
        print(f"local cluster, {w} w  {b[f'local_{w}_draws_per_s']:7.1f} draws/s   {b[f'local_{w}_ratio']:.2f}x"
              f"   (wall {b[f'local_{w}_wall_s']:.1f} s, first task back after {b[f'local_{w}_first_task_s']:.1f} s)")
    return 0


def _bus_benchmark(spec: CampaignSpec, args: argparse.Namespace) -> int:
    from ..robustness.campaign_benchmark import measure_bus

    transient, dask = _bus(args, spec)
    b = measure_bus(spec, transient, lambda: _bus(args, spec)[1].plugin)
    b["load_average"] = list(os.getloadavg())
    if args.json:
        print(json.dumps(b, indent=2))
        return 0
    print(f"{b['runs']} draws of case {spec.case} through the bus, one draw a task, a bench per worker "
          f"({BUS_BACKEND} law); load average {' '.join(f'{x:.2f}' for x in b['load_average'])} (1, 5, 15 min)")
    for w in b["workers"]:
        r = b[f"w{w}"]
        print(f"{w} worker(s): {r['draws_per_s']:.3f} draws/s ({r['ratio']:.2f}x), "
              f"steady {r['steady_draws_per_s']:.3f} draws/s ({r['steady_ratio']:.2f}x); wall {r['wall_s']:.1f} s, "
              f"first draw back after {r['first_draw_s']:.1f} s (the benches' boot); checked {r['checked']}, "
              f"{'all bit for bit' if r['checked_all_match'] else 'SOME DIFFER'}")
        m = r["ms_per_draw"]
        print(f"   per draw (ms): lockstep run {m['lockstep']:.0f}, vehicle hand-over {m['vehicle_handover']:.0f}, "
              f"rest of the bench {m['bench_other']:.0f}, file transport {m['transport']:.0f}, "
              f"in process (margins, check) {m['in_process']:.0f}, scheduler and idle {m['scheduler_idle']:.0f}")
    print(f"Parquet: {b['parquet_ms_per_part']:.1f} ms per part (one draw)")
    return 0


def cmd_montecarlo(args: argparse.Namespace) -> int:
    """``acldt montecarlo``: the dispersion campaign of one design (or ``--draw I`` alone, or
    ``--benchmark``), its summary as text or ``--json``. Exit 0, 2 for bad input."""
    if args.resume and not args.out:
        raise UsageError("--resume finishes the campaign in --out FILE.parquet: give --out")
    alone = "--draw" if args.draw is not None else "--benchmark" if args.benchmark else None
    if alone and (args.out or args.resume):
        raise UsageError(f"{alone} writes no campaign: it takes neither --out nor --resume")
    if args.draw is not None and args.via_bus:
        raise UsageError("--draw runs in process: without --via-bus (its row beside the bus's: --check-every)")
    spec = _spec(args)
    if args.benchmark and args.via_bus:
        return _bus_benchmark(spec, args)
    if args.benchmark:
        return _benchmark(spec, args)
    if args.draw is not None:
        cols = evaluate_draws(spec, [args.draw])
        rows = [{k: (None if isinstance(v[i], float) and not math.isfinite(v[i]) else v[i]) for k, v in cols.items()}
                for i in range(len(cols["draw"]))]
        head = {"case": spec.case, "point": spec.point, "seed": spec.seed}
        print(json.dumps({**head, **rows[0]} if len(rows) == 1 else {**head, "scenarios": rows}, indent=2))
        return 0
    out = Path(args.out) if args.out else None
    scheduler = args.scheduler
    transient, dask = _bus(args, spec) if args.via_bus else (None, DaskOptions())
    t0 = time.perf_counter()
    cols = run_campaign(spec, out, scheduler=None if scheduler == "local" else scheduler, workers=args.workers,
                        chunk=args.chunk or (1 if args.via_bus else 25), resume=args.resume,
                        quiet=args.quiet or args.json, transient=transient, dask=dask)
    wall = time.perf_counter() - t0
    s = summarise(cols, spec.case, spec.seed, spec.point, n_worst=args.worst)
    bus = bus_summary(cols) if args.via_bus else None
    if args.json:
        print(json.dumps({"case": spec.case, "point": spec.point, "seed": spec.seed, "scheduler": scheduler,
                          "out": str(out) if out else None, "wall_s": wall, **({"bus": bus} if bus else {}), **s},
                         indent=2))
    else:
        print_summary(s, spec, wall)
        if bus is not None:
            print_bus(bus)
        if out:
            print(f"results: {out} (Parquet dataset, one row per draw)")
    return 0


def _bus(args: argparse.Namespace, spec: CampaignSpec):
    """The bus campaign's transient and its Dask options (a bench per worker, retries, reconnection)."""
    from ..bench.dask_bench import BenchPlugin, BenchSpec, BusTransient

    if args.scheduler == SERIAL:
        raise UsageError("--via-bus runs on Dask workers (a bench each): --scheduler local or tcp://HOST:PORT, "
                         f"not {SERIAL}")
    bench = BenchSpec(case=spec.case, backend=BUS_BACKEND, beat_timeout=args.bench_beat_timeout,
                      eval_timeout=args.bench_eval_timeout)
    return (BusTransient(check_every=args.check_every, backend=BUS_BACKEND),
            DaskOptions(plugin=BenchPlugin(bench), retries=args.retries, reconnect_s=args.reconnect_s))


#: the law the flight software flies in a campaign on the bus (the in-process campaign's, bit-exact)
BUS_BACKEND = "float64"


def bus_summary(cols: dict[str, list]) -> dict:
    """What the campaign's rows say about the bus: draws flown there, the table CRCs that flew, the
    draws checked against the in-process wire evaluator and whether every one matched bit for bit."""
    rows = range(len(cols.get("draw", [])))
    checked = [i for i in rows if cols["checked"][i]]
    differ = sorted({int(cols["draw"][i]) for i in checked if not cols["check_match"][i]})
    return {"margins_source": "analytic", "transients_source": "bus", "backend": BUS_BACKEND,
            "rows": len(rows), "on_bus": sum(1 for i in rows if cols["evaluator"][i] == "bus"),
            "table_crcs": sorted(set(cols["table_crc"])), "workers": sorted(set(cols["bus_worker"])),
            "checked": len(checked), "checked_all_match": not differ, "checked_differ": differ,
            "node_restarts": int(sum(cols["node_restarts"])),
            "mean_ms": {k: sum(cols[k]) / max(1, len(rows))
                        for k in ("bus_lockstep_ms", "vehicle_handover_ms", "bus_round_trip_ms", "transient_ms")}}


def print_bus(b: dict) -> None:
    """The bus lines of the text summary."""
    m = b["mean_ms"]
    print(f"transients on the bus: {b['on_bus']} of {b['rows']} draw-scenarios on the flight software "
          f"({b['backend']} law, table {', '.join(b['table_crcs'])}); margins analytic (in process)")
    print(f"per draw on the bus ({len(b['workers'])} bench(es)): lockstep run {m['bus_lockstep_ms']:.0f} ms, the "
          f"draw's vehicle handed to the plant {m['vehicle_handover_ms']:.0f} ms, round trip "
          f"{m['bus_round_trip_ms']:.0f} ms")
    verdict = ("all bit for bit (float.hex of Max alpha)" if b["checked_all_match"]
               else f"{len(b['checked_differ'])} DIFFER (draws {b['checked_differ'][:10]})")
    print(f"checked against the in-process wire evaluator: {b['checked']} draw-scenario(s), {verdict}")


def _draw_index(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a draw index (0 or more), got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"a draw index is 0 or more, got {v}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``montecarlo`` subcommand to ``sub``."""
    m = sub.add_parser("montecarlo", help="Monte Carlo dispersion campaign of one design (on Dask)",
                       description="Draw dispersed vehicles (acldt_opt/data/dispersions.toml), fly the design on "
                       "each under every computation-delay scenario (--delay-ms), and report per scenario the "
                       "probability of instability (closed-loop roots), per margin the probability of losing it, "
                       "its worst 1 %% / 5 %% against its floor (acldt_opt/data/robustness_floors.toml) and the "
                       "probability of missing the nominal constraint (95 %% Wilson intervals), and the worst draws.")
    common.add_case(m)
    common.add_design(m)
    m.add_argument("--runs", type=common.positive_int, default=1000, metavar="K", help="number of draws (default 1000)")
    m.add_argument("--seed", type=int, default=1,
                   help="campaign seed (default 1); draw I uses SeedSequence(S, spawn_key=(I,))")
    m.add_argument("--draw", type=_draw_index, metavar="I", help="re-run draw I of the campaign alone and print it")
    m.add_argument("--delay-ms", metavar="D[,D...]",
                   help="computation-delay scenarios in ms, each flown on every draw (e.g. 0,5,10; each a whole "
                   "number of RK4 steps within the sample period; default the vehicle's own delay)")
    m.add_argument("--scheduler", default="local", metavar="ADDRESS",
                   help=f"'local' (a local Dask cluster, default), '{SERIAL}' (in this process) or a running "
                   "scheduler's address tcp://HOST:PORT")
    m.add_argument("--workers", type=common.positive_int, default=2, help="workers of the local cluster (default 2)")
    m.add_argument("--chunk", type=common.positive_int, default=None,
                   help="draws per task (default 25; with --via-bus 1)")
    m.add_argument("--out", metavar="FILE.parquet", help="stream the results into this Parquet dataset (a folder)")
    m.add_argument("--resume", action="store_true", help="finish the campaign already in --out")
    m.add_argument("--worst", type=common.positive_int, default=5, help="how many worst draws to list (default 5)")
    m.add_argument("--dispersions", metavar="FILE.toml", help="dispersions file (default the package's)")
    m.add_argument("--no-noise", action="store_true", help="turn IMU noise off (quantisation stays)")
    m.add_argument("--quiet", action="store_true", help="no progress bar")
    m.add_argument("--benchmark", action="store_true", help="instead: draws/s serially and on a local cluster of "
                   "1 and 2 workers (--runs draws each), ratios to serial")
    b = m.add_argument_group("through the bus (docs/scaling.md)")
    b.add_argument("--via-bus", action="store_true",
                   help="fly every draw's transient on the flight software through the bus: a bench (plant + flight "
                   "software on their own vcan) on each Dask worker, the draw's dispersed vehicle in the plant "
                   "process, the nominal table uploaded and authenticated; margins stay analytic")
    b.add_argument("--check-every", type=common.non_negative_int, default=10, metavar="K",
                   help="with --via-bus: fly draws 0, K, 2K, ... in process too (the wire evaluator) and compare "
                   "Max alpha bit for bit (default 10; 0: none)")
    b.add_argument("--retries", type=common.non_negative_int, default=2,
                   help="with --via-bus: a draw whose bench or worker was lost runs again this many times (default 2)")
    b.add_argument("--reconnect-s", type=float, default=300.0, metavar="S",
                   help="with --via-bus and tcp://: wait this long for a scheduler that went away, then submit what "
                   "is missing (default 300)")
    b.add_argument("--bench-beat-timeout", type=float, default=30.0, metavar="S",
                   help="a bench whose heartbeat stops for this long is hung: replaced, the draw retried (default 30)")
    b.add_argument("--bench-eval-timeout", type=float, default=120.0, metavar="S",
                   help="a draw on a bench that takes longer is retried on a new bench (default 120)")
    common.add_vehicle(m)
    common.add_json(m)
    m.set_defaults(func=cmd_montecarlo)
