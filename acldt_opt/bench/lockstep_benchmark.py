"""Benchmark: a lockstep 5 s transient through the bus vs the in-process evaluator, in one run.

``python -m acldt_opt.bench.lockstep_benchmark [--runs N] [--case N] [--json]`` brings the bus up like
``acldt sil`` (host vcan, or one User-Mode Linux guest for the whole benchmark), starts the plant and
flight-software processes once, uploads the table, then times N lockstep runs (START → SIM_RESULT)
and N in-process wire runs (``simulate(..., TransientConfig(wire=True))``) in the same environment,
and prints median times and their ratio. Every bus run's Max α is compared with the others (lockstep
is deterministic) and with the in-process wire evaluator's (bit-exact).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field

from acldt_opt.bus_host import vcan
from bus_defs import config as bus_config
from flight_sw.backends import backend_names
from flight_sw.config import FSW_BACKEND

from ..analysis.cases import get_case
from ..analysis.evaluator import InProcessEvaluator
from ..analysis.transient import TransientConfig
from .launcher import already_on_bus, on_bus, processes
from .sil import node_commands
from .tuner import SilError, TunerClient


@dataclass
class BenchRuns:
    """Lockstep runs of the bench: wall times (START sent → SIM_RESULT received, s), Max α of each
    bus run and of the in-process wire evaluator (hex), the in-process evaluator's times."""

    bus_s: list[float] = field(default_factory=list)
    bus_alpha_hex: list[str] = field(default_factory=list)
    in_process_alpha_hex: str = ""
    in_process_s: list[float] = field(default_factory=list)

    @property
    def deterministic(self) -> bool:
        """Every bus run gave the same Max α to the last bit."""
        return len(set(self.bus_alpha_hex)) == 1

    @property
    def bit_exact(self) -> bool:
        """... and it is the in-process wire evaluator's."""
        return self.deterministic and self.bus_alpha_hex[0] == self.in_process_alpha_hex


def time_bench_runs(case_number: int, backend: str, runs: int, channel: str) -> BenchRuns:
    """On a bus that exists: start the plant and flight-software processes once, upload the case's
    final table, then time ``runs`` lockstep runs, each compared with the in-process wire evaluator.

    :raises SilError: the bench did not run, or a run was invalid."""
    from plant_sim.vehicle import default_vehicle

    case = get_case(case_number)
    vehicle = default_vehicle()
    ev = InProcessEvaluator(case, vehicle, TransientConfig(backend=backend))
    table = ev.table(case.point("final").params)
    wire = TransientConfig(wire=True, backend=backend)  # the FSW process's law
    cfg = bus_config.BusConfig(channel=channel)
    commands = node_commands(cfg, vehicle, ev.pm, backend=backend)
    out = BenchRuns()
    bus = bus_config.open_bus(cfg)
    try:
        with processes(commands):
            client = TunerClient(bus, watch_all=False)  # as acldt sil runs it
            client.wait_nodes(timeout=60)
            crc = client.upload(table)
            for _ in range(runs):
                t0 = time.perf_counter()
                out.in_process_alpha_hex = float.hex(float(ev.transients([table], wire).max_alpha_deg[0]))
                out.in_process_s.append(time.perf_counter() - t0)
                client.reset(case=case.number, point="final", mode="lockstep", noise=True, seed=1)
                result = client.run(mode="lockstep", table_crc=crc)
                if not result.valid or result.max_alpha_deg is None:
                    raise SilError(f"bus run invalid: {result.reason}")
                out.bus_s.append(result.wall_s)  # START sent -> SIM_RESULT received
                out.bus_alpha_hex.append(float.hex(result.max_alpha_deg))
    finally:
        bus.shutdown()
    return out


def _on_bus(args: argparse.Namespace) -> int:
    try:
        runs = time_bench_runs(args.case, args.backend, args.runs, args.channel)
    except SilError as exc:
        print(f"sil_bench: error: {exc}", file=sys.stderr)
        return 1
    through_bus, in_process = runs.bus_s, runs.in_process_s
    case = get_case(args.case)
    where = "User-Mode Linux guest" if os.environ.get("BUS_DEFS_VCAN_GUEST") else "native vcan"
    t_bus, t_ip = statistics.median(through_bus), statistics.median(in_process)
    out = {"where": where, "case": case.number, "backend": args.backend, "runs": args.runs, "cycles": 500,
           "bus_s": through_bus, "in_process_s": in_process, "bus_median_s": t_bus,
           "in_process_median_s": t_ip, "ratio": t_bus / t_ip, "bus_ms_per_cycle": 1e3 * t_bus / 500,
           "deterministic": runs.deterministic, "bit_exact": runs.bit_exact}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"lockstep 5 s transient, case {case.number} final, {args.backend} law, {args.runs} runs, on {where}:")
        print(f"  through the bus : median {t_bus:.3f} s ({1e3 * t_bus / 500:.2f} ms per cycle)")
        print(f"  in-process wire : median {t_ip:.3f} s")
        print(f"  ratio bus / in-process: {t_bus / t_ip:.1f}x  ({_exactness(runs)})")
    return 0


def _exactness(runs: BenchRuns) -> str:
    if runs.bit_exact:
        return "every bus run bit-exact with the in-process wire evaluator"
    if runs.deterministic:
        return (f"every bus run gave {runs.bus_alpha_hex[0]}; NOT the in-process wire evaluator's "
                f"{runs.in_process_alpha_hex}")
    return f"bus runs DIFFER: {sorted(set(runs.bus_alpha_hex))}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.lockstep_benchmark",
                                description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--case", type=int, default=4, choices=range(3, 5))
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--backend", choices=backend_names(), default=FSW_BACKEND,
                   help=f"the law of the FSW process and of the in-process runs (default {FSW_BACKEND})")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if already_on_bus(args.channel):
        return _on_bus(args)
    argv2 = [sys.executable, "-m", "acldt_opt.bench.lockstep_benchmark", "--runs", str(args.runs),
             "--case", str(args.case), "--channel", args.channel,
             "--backend", args.backend] + (["--json"] if args.json else [])
    try:
        return on_bus(argv2, args.channel, timeout=1800)
    except (vcan.VcanError, subprocess.SubprocessError) as exc:
        print(f"sil_bench: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
