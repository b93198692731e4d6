"""What a run saw of the load on the bench, and the rule that a real-time run whose timing did not
hold is invalid (docs/timing.md TIME-8, docs/security.md SEC-11).

A real-time result is the design's only while the loop ran on time: a command later than the plant's
frame deadline is not applied (the previous one is held for the cycle), so every late command moves
the trajectory away from the lockstep one (with none late the two are the same to the last bit).
The tuner therefore reports, beside Max α, what it saw of the load — the frames per second on the
interface (the kernel's counter: every sender and identifier, those the filters drop included), the
frames it received itself, its own CPU time, the plant's late commands (``PLANT_REPORT.LATE_CMDS``, authenticated)
and how much each node's fault counters grew — and :func:`judge` marks a real-time run invalid when
more than :data:`MAX_LATE_FRACTION` of its commands were late, saying why.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can

from bus_defs import dbc

from ..bus_host.host_watch import STALL_MS

__all__ = ["HOST_STALL_MS", "MAX_LATE_FRACTION", "NOMINAL_FRAMES_PER_S", "LoadProbe", "cause", "describe",
           "interface_frames", "judge", "late_spans", "load_report", "merge_hosts", "merge_loads"]

#: A real-time run with more late commands than this fraction of its cycles is invalid.
MAX_LATE_FRACTION: Final = 0.05
#: The bench's own traffic: every cyclic frame of the DBC at its cycle time (frames per second).
NOMINAL_FRAMES_PER_S: Final = sum(1.0 / ct for n in dbc.frame_names() if (ct := dbc.cycle_time(n)))
#: A host stall (ms taken from the guest in one 100 ms window of the host timeline: the timeline's own figure).
HOST_STALL_MS: Final = STALL_MS
#: How far (s) around a host stall a late command is held against it: the heartbeat that counts it
#: comes up to ten cycles later, and a bench catches up on the queue a stall left for some cycles more.
STALL_REACH_S: Final = (0.1, 0.2)
#: The counters of FAULTS_<node> (8 bits on the wire, saturating at 255).
FAULT_COUNTERS: Final = ("LOST", "STALE", "CRC_ERR", "CTR_ERR", "UNKNOWN_ID", "WRONG_DLC")
_LATE_TOP: Final = dbc.counter_modulus("PLANT_REPORT", "LATE_CMDS") - 1


def interface_frames(bus: can.BusABC) -> Callable[[], int | None]:
    """A reader of the frames sent on ``bus``'s network interface so far, by every sender (Linux's
    ``tx_packets`` of a SocketCAN interface); it returns None where there is no such counter
    (python-can ``virtual``, another kernel)."""
    channel = getattr(bus, "channel", None)
    path = Path("/sys/class/net") / str(channel) / "statistics" / "tx_packets"
    if not isinstance(channel, str) or not channel or "/" in channel or not path.exists():
        return lambda: None

    def read() -> int | None:
        try:
            return int(path.read_text())
        except (OSError, ValueError):
            return None

    return read


@dataclass(frozen=True)
class LoadProbe:
    """The counters at one moment: the interface's frames, the tuner's CPU time, the nodes' faults."""

    t: float
    bus_frames: int | None
    cpu_s: float
    faults: Mapping[str, Mapping[str, int]]

    @classmethod
    def take(cls, bus_frames: Callable[[], int | None], status: Mapping[str, Mapping[str, Any]],
             clock: Callable[[], float] = time.monotonic) -> LoadProbe:
        """Now (``status``: the tuner's last STATUS_*/FAULTS_* frames by name)."""
        faults = {node: {k: int(v) for k, v in status.get(f"FAULTS_{node}", {}).items()} for node in ("FSW", "PLANT")}
        return cls(clock(), bus_frames(), time.process_time(), faults)


def _grown(start: Mapping[str, int], end: Mapping[str, int]) -> dict[str, int]:
    """The counters that grew (end − start; 0 where a frame was missing), and SATURATED at the end."""
    out = {k: end.get(k, 0) - start.get(k, 0) for k in FAULT_COUNTERS if end.get(k, 0) > start.get(k, 0)}
    if end.get("SATURATED"):
        out["SATURATED"] = 1
    return out


def load_report(start: LoadProbe, end: LoadProbe, *, late_commands: int, cycles: int,
                tuner_frames: int, max_late_fraction: float = MAX_LATE_FRACTION) -> dict[str, Any]:
    """The load between two probes of one run (the JSON's ``load``)."""
    wall = max(end.t - start.t, 1e-9)
    frames = None if start.bus_frames is None or end.bus_frames is None else end.bus_frames - start.bus_frames
    return {"wall_s": wall, "bus_frames": frames, "bus_frames_per_s": None if frames is None else frames / wall,
            "nominal_frames_per_s": NOMINAL_FRAMES_PER_S, "tuner_frames": tuner_frames,
            "tuner_frames_per_s": tuner_frames / wall, "tuner_cpu_s": end.cpu_s - start.cpu_s,
            "late_commands": late_commands, "late_saturated": late_commands >= _LATE_TOP,
            "late_allowed": max_late_fraction * max(cycles, 1), "cycles": cycles,
            "faults_grown": {n: _grown(start.faults.get(n, {}), end.faults.get(n, {})) for n in ("FSW", "PLANT")}}


def merge_loads(loads: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Back-to-back runs' loads as one: counts and times summed, rates over the summed time."""
    if len(loads) == 1:
        return dict(loads[0])
    wall = sum(x["wall_s"] for x in loads)
    frames = [x["bus_frames"] for x in loads]
    bus = None if any(f is None for f in frames) else sum(frames)
    grown: dict[str, dict[str, int]] = {"FSW": {}, "PLANT": {}}
    for x in loads:
        for node, counters in x["faults_grown"].items():
            for k, v in counters.items():
                grown[node][k] = max(grown[node].get(k, 0), v) if k == "SATURATED" else grown[node].get(k, 0) + v
    tuner = sum(x["tuner_frames"] for x in loads)
    return {**dict(loads[-1]), "wall_s": wall, "bus_frames": bus,
            "bus_frames_per_s": None if bus is None else bus / wall,
            "tuner_frames": tuner, "tuner_frames_per_s": tuner / wall,
            "tuner_cpu_s": sum(x["tuner_cpu_s"] for x in loads),
            "late_commands": sum(x["late_commands"] for x in loads),
            "late_saturated": any(x["late_saturated"] for x in loads),
            "late_allowed": sum(x["late_allowed"] for x in loads), "cycles": sum(x["cycles"] for x in loads),
            "faults_grown": grown}


def describe(load: Mapping[str, Any]) -> str:
    """The load in words: late commands, bus load against the bench's own, the fault counters that grew."""
    late = f"{'at least ' if load['late_saturated'] else ''}{load['late_commands']} of {load['cycles']} commands late"
    fps = load["bus_frames_per_s"]
    bus = ("bus load not measured (no interface counter)" if fps is None else
           f"bus load {fps:,.0f} frames/s ({fps / load['nominal_frames_per_s']:.1f} x the bench's own "
           f"{load['nominal_frames_per_s']:,.0f})")
    grown = "; ".join(f"{node} " + ", ".join(f"{k} +{v}" for k, v in c.items() if k != "SATURATED")
                      + (" (saturated at 255)" if c.get("SATURATED") else "")
                      for node, c in load["faults_grown"].items() if c)
    return f"{late}, {bus}, fault counters grown: {grown or 'none'}"


def late_spans(beats: Sequence[tuple[int, int, float]], *, total: int, cycles: int, t0: float,
               period_s: float) -> list[list[float]]:
    """When a real-time run's commands were late, from the plant's authenticated heartbeats of the run
    (``(cycle, LATE_CMDS so far, wall-clock time taken in)``): ``[from_s, to_s, n]`` stretches (s after
    ``t0``, the wall-clock time of the START) in which ``n`` more commands were late, the last one
    closed by the run's ``total`` (its authenticated result: the heartbeat's count saturates at 255).
    A stretch runs from its first cycle, put at ``k·period_s`` after the heartbeat least delayed on its
    way (a plant that slipped its schedule puts it earlier still), to the later of its last cycle so
    put and the time the heartbeat that counted it was taken in: it holds the cycles, never less."""
    if not beats:
        return [[0.0, cycles * period_s, float(total)]] if total else []
    anchor = min(t - k * period_s for k, _, t in beats) - t0
    spans, k0, n0, seen = [], 0, 0, anchor
    for k, n, t in sorted(beats):
        if n > n0:
            spans.append([round(anchor + k0 * period_s, 3), round(max(anchor + k * period_s, t - t0), 3),
                          float(n - n0)])
        k0, n0, seen = k, max(n0, n), max(seen, t - t0)
    if total > n0:
        spans.append([round(anchor + k0 * period_s, 3), round(max(anchor + max(cycles, k0) * period_s, seen), 3),
                      float(total - n0)])
    return spans


def cause(host: Mapping[str, Any] | None, load: Mapping[str, Any] | None = None,
          late: Sequence[Sequence[float]] | None = None) -> str:
    """Whose fault late commands were, from what the host did during the run
    (:func:`acldt_opt.bus_host.host_watch.host_during`). With the run's ``load`` and when its commands
    were late (:func:`late_spans`): the host's when the commands late outside its stalls (widened by
    :data:`STALL_REACH_S`) were no more than the run allows, else the bench's, saying how many the host's
    stalls explain. Without them: the host's when its worst window took at least :data:`HOST_STALL_MS`."""
    if not host or not host.get("measured"):
        return f"cause not measured ({(host or {}).get('why', 'no host figures')})"
    worst = (f"worst {1e3 * host['window_s']:.0f} ms: {host['worst_window_ms']:g} ms waiting for a host CPU, "
             f"stolen by the hypervisor or blocked in the host's I/O, at {host['worst_window_at_s']} s; whole run: "
             f"{host['guest_wait_ms']:g} ms waiting, {host['steal_ms']:g} ms stolen, "
             f"{host.get('io_blocked_ms', 0.0):g} ms blocked; guest {host['scheduling']}")
    bench = ("the bench's: the host gave the guest its CPU, and the guest's kernel throttled its real-time "
             "tasks (its RT throttling, 950 ms a second, stops them for the rest of the second)"
             if host.get("guest_rt_throttled") else "the bench's: the host gave the guest its CPU")
    if load is None or late is None or host.get("stalls") is None:
        if host["worst_window_ms"] >= HOST_STALL_MS:
            return f"the host's: it stalled the guest ({worst})"
        return f"{bench} ({worst})"
    before, after = STALL_REACH_S
    stalls = host["stalls"]
    held = sum(n for a, b, n in late if any(a <= hi + after and b >= lo - before for lo, hi, _ in stalls))
    total = sum(n for _, _, n in late)
    if stalls and total - held <= load["late_allowed"]:
        return f"the host's: it stalled the guest when the commands were late ({worst})"
    if held:
        return (f"{bench} for {total - held:g} of the {total:g} late commands; the host's stalls explain "
                f"{held:g} ({worst})")
    return f"{bench} ({worst})"


def merge_hosts(hosts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Back-to-back runs' host figures as one: totals summed, the worst window of any run."""
    measured = [h for h in hosts if h.get("measured")]
    if len(hosts) == 1 or not measured:
        return dict(hosts[-1]) if hosts else {}
    worst = max(measured, key=lambda h: h["worst_window_ms"])
    return {**worst, "samples": sum(h["samples"] for h in measured),
            "steal_ms": round(sum(h["steal_ms"] for h in measured), 1),
            "guest_wait_ms": round(sum(h["guest_wait_ms"] for h in measured), 1),
            "io_blocked_ms": round(sum(h.get("io_blocked_ms", 0.0) for h in measured), 1),
            "largest_sample_gap_ms": max((h["largest_sample_gap_ms"] or 0.0) for h in measured),
            "guest_rt_throttled": any(h.get("guest_rt_throttled") for h in measured),
            "stalls": None}  # each run's stalls are times in that run: they do not add up


def judge(valid: bool, reason: str, load: Mapping[str, Any],
          host: Mapping[str, Any] | None = None, late: Sequence[Sequence[float]] | None = None) -> tuple[bool, str]:
    """A real-time run's validity and reason: invalid when more commands were late than allowed; an
    invalid run's reason ends with the load it saw (never a silently wrong result), and a run invalid
    for its timing says whose fault it was (:func:`cause`)."""
    if valid and load["late_commands"] > load["late_allowed"]:
        return False, (f"timing did not hold: more than {load['late_allowed']:g} commands late, the result is "
                       f"not the design's ({describe(load)}); cause: {cause(host, load, late)}")
    if not valid:
        return False, f"{reason} ({describe(load)})"
    return True, reason
