"""Benchmark: the bare exchange of the bench's frames (the floor) against the lockstep bench, in one run.

``python -m acldt_opt.bench.exchange_baseline [--cycles N] [--runs R] [--backend fixed,float64] [--json]``

Brought up like ``acldt sil`` (host vcan, or ONE User-Mode Linux guest for the whole benchmark, so
both halves share the same single CPU):

1. *The floor*: two processes exchange exactly the frames of a lockstep cycle, in the bench's
   pattern and with no computation — the "plant" sends its heartbeat frames every tenth cycle, its
   cyclic frames (TRUTH …) and the SENSORS set, then blocks until ACT_CMD; the "flight software"
   blocks until it has the SENSORS set, sends its telemetry, its heartbeat every tenth cycle, then
   ACT_CMD. The frame lists come from the DBC (sender, cycle time, cycle sets). Variants: bare
   ``AF_CAN`` sockets with kernel filters, each process waking only for what it consumes (``raw``,
   the floor); the same without filters (``raw-nofilter``: each reads and drops every frame); and
   python-can ``Bus.send``/``Bus.recv`` with the same kernel filters (``python-can``); and the floor
   with each side's frames of a cycle in one ``sendmmsg`` (``raw-mmsg``), as the nodes send them.
2. *The bench*: the plant and flight-software processes and the tuner, as ``acldt sil`` runs them;
   ``R`` lockstep 5 s transients (500 cycles, START → SIM_RESULT), each compared with the others
   and the in-process wire evaluator (:mod:`acldt_opt.bench.lockstep_benchmark`).

It prints ms per cycle of each and the ratio bench / floor (the floor measured before and after the
bench; its median). docs/bus.md ("The fast path") records the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from acldt_opt.bus_host import vcan
from bus_defs import dbc, rawcan, secoc

from .launcher import already_on_bus, on_bus
from .lockstep_benchmark import time_bench_runs

VARIANTS = ("raw", "raw-nofilter", "python-can", "raw-mmsg")
_HEARTBEAT_EVERY = 10  # cycles per 100 ms heartbeat (STATUS/FAULTS/SEC_STATUS)


@dataclass(frozen=True)
class CyclePlan:
    """The frames of one lockstep cycle, from the DBC: what each side sends, in the bench's order,
    and what each consumes."""

    plant_cyclic: tuple[str, ...]  # TRUTH_*, TRUTH_AUTH, then the SENSORS set and SENSORS_AUTH
    plant_heartbeat: tuple[str, ...]
    fsw_cyclic: tuple[str, ...]  # FSW_TLM_*, FSW_TLM_AUTH, then ACT_CMD and ACT_AUTH
    fsw_heartbeat: tuple[str, ...]
    sensors: tuple[str, ...]  # what the flight software waits for: the SENSORS set and its authenticator
    command: tuple[str, ...] = ("ACT_CMD", "ACT_AUTH")  # what the plant waits for

    @property
    def frames_per_cycle(self) -> float:
        return (len(self.plant_cyclic) + len(self.fsw_cyclic)
                + (len(self.plant_heartbeat) + len(self.fsw_heartbeat)) / _HEARTBEAT_EVERY)


def cycle_plan() -> CyclePlan:
    def sent(node: str, period_s: float) -> list[str]:
        return [n for n in dbc.frame_names() if node in dbc.message(n).senders and dbc.cycle_time(n) == period_s]

    sensors = (*dbc.cycle_set_frames("SENSORS"), "SENSORS_AUTH")  # the authenticator frames are the bench's
    command = ("ACT_CMD", "ACT_AUTH")                                  # too (docs/security.md): in the floor
    plant = [n for n in sent("PLANT", 0.01) if n not in sensors] + list(sensors)
    fsw = [n for n in sent("FSW", 0.01) if n not in command] + list(command)
    return CyclePlan(tuple(plant), tuple(sent("PLANT", 0.1)), tuple(fsw), tuple(sent("FSW", 0.1)), sensors, command)


class _Link:
    """One side's bus for the floor: bare AF_CAN socket, or python-can, as the variant says."""

    def __init__(self, variant: str, channel: str, consumes: tuple[str, ...]) -> None:
        ids = [dbc.frame_id(n) for n in consumes]
        self.variant = variant
        if variant == "python-can":
            self.bus = can.Bus(interface="socketcan", channel=channel, can_filters=rawcan.exact_filters(ids))
        else:
            self.sock = rawcan.raw_socket(channel, None if variant == "raw-nofilter" else ids)
            self.multi = rawcan._MultiSend(self.sock.fileno()) if variant == "raw-mmsg" else None
        self.wanted = frozenset(ids)

    def frames(self, names: tuple[str, ...]) -> list[Any]:
        """Ready-to-send frames (fixed bytes: the floor computes nothing)."""
        if self.variant == "python-can":
            return [can.Message(arbitration_id=dbc.frame_id(n), data=bytes(8), is_extended_id=False) for n in names]
        return [rawcan.CAN_FRAME.pack(dbc.frame_id(n), 8, bytes(8)) for n in names]

    def send_all(self, frames: list[Any]) -> None:
        if self.variant == "python-can":
            for m in frames:
                self.bus.send(m)
        elif self.multi is not None:
            assert self.multi.send(b"".join(frames), len(frames)) == len(frames)
        else:
            for f in frames:
                self.sock.send(f)

    def wait(self, count: int) -> None:
        """Block until ``count`` wanted frames arrived (dropping the others: no filters)."""
        got = 0
        while got < count:
            if self.variant == "python-can":
                got += self.bus.recv() is not None
            else:
                got += rawcan.CAN_FRAME.unpack(self.sock.recv(16))[0] in self.wanted

    def close(self) -> None:
        if self.variant == "python-can":
            self.bus.shutdown()
        else:
            self.sock.close()


def _fsw_side(variant: str, channel: str, cycles: int) -> int:
    """The echoing side (a process of its own): SENSORS in, telemetry and ACT_CMD out."""
    plan = cycle_plan()
    link = _Link(variant, channel, plan.sensors)
    cyclic, beat = link.frames(plan.fsw_cyclic), link.frames(plan.fsw_heartbeat)
    ready = link.frames(plan.command)
    link.send_all(ready)  # tells the plant side this socket is bound
    n_cmd = len(plan.command)
    for k in range(cycles):
        link.wait(len(plan.sensors))
        if k % _HEARTBEAT_EVERY == 0:
            link.send_all(cyclic[:-n_cmd] + beat + cyclic[-n_cmd:])  # the command last, as the node does
        else:
            link.send_all(cyclic)
    link.close()
    return 0


def floor_ms_per_cycle(variant: str, channel: str, cycles: int) -> float:
    """Time ``cycles`` lockstep cycles of the bare exchange; ms per cycle."""
    plan = cycle_plan()
    link = _Link(variant, channel, plan.command)
    cyclic, beat = link.frames(plan.plant_cyclic), link.frames(plan.plant_heartbeat)
    child = subprocess.Popen([sys.executable, "-m", "acldt_opt.bench.exchange_baseline", "--fsw-side", variant,
                              "--channel", channel, "--cycles", str(cycles)])
    try:
        link.wait(len(plan.command))  # the other side is up
        t0 = time.perf_counter()
        for k in range(cycles):
            link.send_all(beat + cyclic if k % _HEARTBEAT_EVERY == 0 else cyclic)
            link.wait(len(plan.command))
        elapsed = time.perf_counter() - t0
        if child.wait(timeout=30) != 0:
            raise RuntimeError(f"the echoing side of the {variant} exchange failed")
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        link.close()
    return 1e3 * elapsed / cycles


def private_bench(folder: Path) -> None:
    """A bench key and counter files of this benchmark's own (never the user's, nor another
    bench's on a shared machine): set in this process's environment, which the bus command inherits."""
    secoc.init_key(folder / "bench.key")
    os.environ[secoc.ENV_KEY_FILE] = str(folder / "bench.key")
    os.environ["ACLDT_FSW_STATE"] = str(folder / "fsw_counters.json")
    os.environ["ACLDT_PLANT_STATE"] = str(folder / "plant_freshness.json")


def _measure(args: argparse.Namespace) -> dict[str, Any]:
    plan = cycle_plan()
    out: dict[str, Any] = {"where": "User-Mode Linux guest" if os.environ.get("BUS_DEFS_VCAN_GUEST") else "native vcan",
                           "frames_per_cycle": plan.frames_per_cycle, "cycles": args.cycles, "floor_ms": {},
                           "bench": {}}
    floors: dict[str, list[float]] = {v: [] for v in args.variants}
    for v in args.variants:  # before the bench …
        floors[v].append(floor_ms_per_cycle(v, args.channel, args.cycles))
    for backend in args.backend:
        runs = time_bench_runs(args.case, backend, args.runs, args.channel)
        out["bench"][backend] = {"ms_per_cycle": [1e3 * s / 500 for s in runs.bus_s],
                                 "median_ms_per_cycle": 1e3 * statistics.median(runs.bus_s) / 500,
                                 "max_alpha_deg_hex": runs.bus_alpha_hex, "in_process_hex": runs.in_process_alpha_hex,
                                 "deterministic": runs.deterministic, "bit_exact": runs.bit_exact}
    for v in args.variants:  # … and after it
        floors[v].append(floor_ms_per_cycle(v, args.channel, args.cycles))
    for v, ms in floors.items():
        out["floor_ms"][v] = {"runs": ms, "median": statistics.median(ms)}
    floor = out["floor_ms"]["raw"]["median"] if "raw" in floors else None
    for b in out["bench"].values():
        b["ratio_to_floor"] = b["median_ms_per_cycle"] / floor if floor else None
    return out


def _print(out: dict[str, Any], args: argparse.Namespace) -> None:
    print(f"bare exchange vs lockstep bench, {out['frames_per_cycle']:.1f} frames per cycle, on {out['where']}:")
    for v, f in out["floor_ms"].items():
        runs = " / ".join(f"{x:.3f}" for x in f["runs"])
        print(f"  floor {v:13s}: {f['median']:.3f} ms per cycle ({runs}; {args.cycles} cycles, before / after)")
    for backend, b in out["bench"].items():
        runs = " / ".join(f"{x:.3f}" for x in b["ms_per_cycle"])
        ratio = f"{b['ratio_to_floor']:.2f}x the raw floor" if b["ratio_to_floor"] else ""
        exact = ("bit-exact" if b["bit_exact"] else f"all {b['max_alpha_deg_hex'][0]}, in-process {b['in_process_hex']}"
                 if b["deterministic"] else f"runs DIFFER {b['max_alpha_deg_hex']}")
        print(f"  bench {backend:13s}: {b['median_ms_per_cycle']:.3f} ms per cycle ({runs}) = {ratio} [{exact}]")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.exchange_baseline",
                                description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=2000, help="cycles of each bare exchange (default 2000)")
    p.add_argument("--runs", type=int, default=3, help="lockstep 5 s runs of the bench per law (default 3)")
    p.add_argument("--case", type=int, default=4, choices=range(3, 5))
    p.add_argument("--backend", default="fixed,float64", help="the FSW process's laws, comma-separated")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"floor variants (of {', '.join(VARIANTS)})")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--json", action="store_true")
    p.add_argument("--fsw-side", choices=VARIANTS, help=argparse.SUPPRESS)  # the child of the exchange
    args = p.parse_args(argv)
    if args.fsw_side:
        return _fsw_side(args.fsw_side, args.channel, args.cycles)
    args.backend = [b for b in args.backend.split(",") if b]
    args.variants = [v for v in args.variants.split(",") if v]
    if bad := set(args.variants) - set(VARIANTS):
        p.error(f"unknown variant(s) {', '.join(sorted(bad))}")
    if not already_on_bus(args.channel):
        with tempfile.TemporaryDirectory(prefix="acldt-exchange-") as tmp:
            private_bench(Path(tmp))
            try:
                return on_bus([sys.executable, "-m", "acldt_opt.bench.exchange_baseline", *(argv or sys.argv[1:])],
                              args.channel, timeout=1800)
            except (vcan.VcanError, subprocess.SubprocessError) as exc:
                print(f"exchange_baseline: error: {exc}", file=sys.stderr)
                return 1
    out = _measure(args)
    print(json.dumps(out, indent=2)) if args.json else _print(out, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
