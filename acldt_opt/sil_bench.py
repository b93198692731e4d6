"""Benchmark: a lockstep 5 s transient through the bus vs the in-process evaluator, in one run.

``python -m acldt_opt.sil_bench [--runs N] [--case N] [--json]`` brings the bus up like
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

from .cases import case_plant, fsw_table, get_case
from .sil import _ON_BUS_MARKER, SilError, TunerClient, _processes
from .transient import TransientConfig, simulate


def _on_bus(args: argparse.Namespace) -> int:
    from plant_sim.vehicle import default_vehicle

    case = get_case(args.case)
    vehicle = default_vehicle()
    pm = case_plant(case, vehicle)
    table = fsw_table(case, case.point("final").params, pm)
    cfg = bus_config.BusConfig(channel=args.channel)
    bus_args = ["--can-interface", cfg.interface, "--can-channel", cfg.channel]
    py = sys.executable
    commands = [("plant", [py, "-m", "plant_sim", *bus_args, "--condition", pm.condition.name], None),
                ("fsw", [py, "-m", "flight_sw", *bus_args, "--period", repr(vehicle.timing.sample_period_s)], None)]
    in_process, through_bus = [], []
    ref = None
    bus = bus_config.open_bus(cfg)
    try:
        with _processes(commands):
            client = TunerClient(bus)
            client.wait_nodes(timeout=60)
            crc = client.upload(table)
            for _ in range(args.runs):
                t0 = time.perf_counter()
                ref = float(simulate(pm, table, TransientConfig(wire=True)).max_alpha_deg[0])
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
    out = {"where": where, "case": case.number, "runs": args.runs, "cycles": 500,
           "bus_s": through_bus, "in_process_s": in_process, "bus_median_s": t_bus,
           "in_process_median_s": t_ip, "ratio": t_bus / t_ip, "bus_ms_per_cycle": 1e3 * t_bus / 500}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"lockstep 5 s transient, case {case.number} final, {args.runs} runs, on {where}:")
        print(f"  through the bus : median {t_bus:.3f} s ({1e3 * t_bus / 500:.2f} ms per cycle)")
        print(f"  in-process wire : median {t_ip:.3f} s")
        print(f"  ratio bus / in-process: {t_bus / t_ip:.1f}x  (every bus run bit-exact)")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.sil_bench", description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--case", type=int, default=4, choices=range(3, 5))
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if os.environ.get(_ON_BUS_MARKER) == args.channel:
        return _on_bus(args)
    env = dict(os.environ, **{_ON_BUS_MARKER: args.channel})
    argv2 = [sys.executable, "-m", "acldt_opt.sil_bench", "--runs", str(args.runs), "--case", str(args.case),
             "--channel", args.channel] + (["--json"] if args.json else [])
    try:
        return vcan.run_on_vcan(argv2, channel=args.channel, env=env, timeout=1800)
    except (vcan.VcanError, subprocess.SubprocessError) as exc:
        print(f"sil_bench: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
