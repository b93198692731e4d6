"""Benchmark: a lockstep 5 s transient through the bus vs the in-process evaluator, in one run.

``python -m acldt_opt.bench.benchmark [--runs N] [--case N] [--json]`` brings the bus up like
``acldt sil`` (host vcan, or one User-Mode Linux guest for the whole benchmark), starts the plant and
flight-software processes once, uploads the table, then times N lockstep runs (START → SIM_RESULT)
and N in-process wire runs (``simulate(..., TransientConfig(wire=True))``) in the same environment,
and prints median times and their ratio. Every bus run is also checked to be bit-exact.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from bus_defs import config as bus_config
from bus_defs import vcan
from flight_sw.backends import backend_names
from flight_sw.config import FSW_BACKEND

from ..analysis.cases import get_case
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.transient import TransientConfig
from .launcher import already_on_bus, on_bus, processes
from .sil import node_commands
from .tuner import SilError, TunerClient


def _on_bus(args: argparse.Namespace) -> int:
    from plant_sim.vehicle import default_vehicle

    case = get_case(args.case)
    vehicle = default_vehicle()
    ev = InProcessEvaluator(case, vehicle, TransientConfig(backend=args.backend))
    table = ev.table(case.point("final").params)
    wire = TransientConfig(wire=True, backend=args.backend)  # the FSW process's law
    cfg = bus_config.BusConfig(channel=args.channel)
    commands = node_commands(cfg, vehicle, ev.pm, backend=args.backend)
    in_process, through_bus = [], []
    ref = None
    bus = bus_config.open_bus(cfg)
    try:
        with processes(commands):
            client = TunerClient(bus)
            client.wait_nodes(timeout=60)
            crc = client.upload(table)
            for _ in range(args.runs):
                t0 = time.perf_counter()
                ref = float(ev.transients([table], wire).max_alpha_deg[0])
                in_process.append(time.perf_counter() - t0)
                client.reset(case=case.number, point="final", mode="lockstep", noise=True, seed=1)
                result = client.run(mode="lockstep", table_crc=crc)
                through_bus.append(result.wall_s)  # START sent -> SIM_RESULT received
                if not result.valid or result.max_alpha_deg != ref:
                    raise SilError(f"bus run not bit-exact: {result.max_alpha_deg!r} vs {ref!r} ({result.reason})")
    except SilError as exc:
        print(f"sil_bench: error: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
    where = "User-Mode Linux guest" if os.environ.get("BUS_DEFS_VCAN_GUEST") else "native vcan"
    t_bus, t_ip = statistics.median(through_bus), statistics.median(in_process)
    out = {"where": where, "case": case.number, "backend": args.backend, "runs": args.runs, "cycles": 500,
           "bus_s": through_bus, "in_process_s": in_process, "bus_median_s": t_bus,
           "in_process_median_s": t_ip, "ratio": t_bus / t_ip, "bus_ms_per_cycle": 1e3 * t_bus / 500}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"lockstep 5 s transient, case {case.number} final, {args.backend} law, {args.runs} runs, on {where}:")
        print(f"  through the bus : median {t_bus:.3f} s ({1e3 * t_bus / 500:.2f} ms per cycle)")
        print(f"  in-process wire : median {t_ip:.3f} s")
        print(f"  ratio bus / in-process: {t_bus / t_ip:.1f}x  (every bus run bit-exact)")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.benchmark", description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--case", type=int, default=4, choices=range(3, 5))
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--backend", choices=backend_names(), default=FSW_BACKEND,
                   help=f"the law of the FSW process and of the in-process runs (default {FSW_BACKEND})")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if already_on_bus(args.channel):
        return _on_bus(args)
    argv2 = [sys.executable, "-m", "acldt_opt.bench.benchmark", "--runs", str(args.runs), "--case", str(args.case),
             "--channel", args.channel, "--backend", args.backend] + (["--json"] if args.json else [])
    try:
        return on_bus(argv2, args.channel, timeout=1800)
    except (vcan.VcanError, subprocess.SubprocessError) as exc:
        print(f"sil_bench: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
