"""``acldt measure``: the loop measured on the running bench, its margins beside the analytic ones.

Checks its arguments here, then re-executes itself on the bus (natively or in the User-Mode Linux
guest, as ``acldt sil``) and runs :func:`acldt_opt.measure.runner.measure` there: the injection armed
in the flight software, one wind-free run, the loop transfer estimated at each test frequency, the
five margins found from the measured points (docs/measure.md). Exit status 0 for a valid measurement,
1 for an invalid one (still reported: an attack on the bus, too many late commands) or when the bench
could not run, 2 for a usage error.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from bus_defs import config as bus_config
from flight_sw.config import FSW_BACKEND
from flight_sw.upload import BenchKeyError, default_key_path, load_key

from ..analysis.cases import MARGIN_UNITS, MARGINS, get_case
from ..bench.launcher import already_on_bus, on_bus
from ..errors import BenchError, UsageError
from ..measure.runner import MEASURE_RK4_STEP_S, MeasureResult, MeasureRun, engines, measure, measured_vehicle
from . import common


def _fsw_debug(args: argparse.Namespace) -> tuple[str, ...]:
    """The FSW process's debug arguments (command line only: nothing on the bus reaches them)."""
    if args.debug_delay_cycle is None:
        return ()
    every = ("--debug-delay-every",) if args.debug_delay_every else ()
    return ("--debug-delay-cycle", str(args.debug_delay_cycle), "--debug-delay-ms", repr(args.debug_delay_ms), *every)


def _rk4_step_s(args: argparse.Namespace) -> float | None:
    """The plant's integration step: ``--rk4-step-ms`` (0: the vehicle file's)."""
    return None if args.rk4_step_ms == 0 else args.rk4_step_ms / 1e3


def _plan_options(args: argparse.Namespace) -> dict:
    if args.signal == "chirp":
        return {"run_s": args.duration} if args.duration is not None else {}
    out = {"window_s": args.window}
    if args.settle is not None:
        out["settle_s"] = args.settle
    return out


def _say(quiet: bool):
    def say(line: str) -> None:
        if not quiet:
            print(f"acldt measure: {line}", file=sys.stderr, flush=True)
    return say


def _run_here(args: argparse.Namespace) -> int:
    case = get_case(args.case)
    design, point = common.design_of(args, case)
    run = MeasureRun(bus=bus_config.BusConfig.from_args(args), mode=args.mode, noise=args.noise, seed=args.seed,
                     backend=args.backend, vehicle_path=args.vehicle, rk4_step_s=_rk4_step_s(args),
                     fsw_debug=_fsw_debug(args),
                     node_output=not args.json, progress_timeout=args.progress_timeout,
                     key_file=args.key_file, state_file=args.state_file,
                     rrd=Path(args.rrd) if args.rrd else None, spawn=args.spawn, connect=args.connect,
                     serve=common.serve_of(args), forward=Path(args.forward_frames) if args.forward_frames else None)
    try:
        (result,) = measure(run, [(case.number, point, design)], signal=args.signal,
                            plan_options=_plan_options(args), progress=_say(args.quiet))
    except (BenchError, ValueError) as exc:
        print(f"acldt measure: error: {exc}", file=sys.stderr)
        return 1
    if args.out:
        _picture(args, result, design)
    if args.json:
        print(json.dumps({**result.to_json(), "margin_units": dict(MARGIN_UNITS)}, indent=2))
    else:
        print(report_text(result))
    return 0 if result.valid else 1  # invalid (an attack, too many late commands): reported, and exit 1


def _picture(args: argparse.Namespace, r: MeasureResult, design: dict) -> None:
    from ..analysis.cases import fsw_table
    from ..measure.plot import measurement_picture

    case = get_case(r.case)
    eng, bench = engines(r.case, measured_vehicle(args.vehicle, _rk4_step_s(args)), r.backend)
    table = fsw_table(case, design, eng.pm)
    title = f"case {r.case} {r.point}: measured on the bench ({r.mode}, {r.backend} law) over the analytic loop"
    path = measurement_picture(args.out, engine=eng, bench=bench, table=table, analytic=r.analytic,
                               measured=r.measured, points=r.points, case=case, title=title)
    print(f"acldt measure: picture written to {path}", file=sys.stderr)


def _fmt(v: float | None, digits: int = 3, sign: bool = False) -> str:
    return "none" if v is None else f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def report_text(r: MeasureResult) -> str:
    """The measurement in words and one table: measured, analytic and bench-model margins."""
    out = r.to_json()
    plan = r.plan
    lines = [f"case {r.case}, point {r.point}, {r.mode}, {r.backend} law: {plan.signal.lower()} of "
             f"{len(plan.tones)} tone(s), {plan.run_cycles} cycles, window from cycle {plan.settle_cycles} "
             f"(plant-input amplitude {plan.plant_amplitude:.2e} rad per tone, bound by the {plan.binding}); "
             f"plant RK4 step {1e3 * r.rk4_step_s:g} ms",
             f"{'margin':<7}{'measured':>10}{'analytic':>10}{'diff':>9}{'bench model':>13}{'diff':>9}{'tol':>6}  ok"]
    for m in MARGINS:
        unit = MARGIN_UNITS[m]
        ok = out["within_tolerance"][m]
        lines.append(f"{m.upper():<7}{_fmt(out['margins'][m]):>10}{_fmt(out['analytic'][m]):>10}"
                     f"{_fmt(out['difference'][m], sign=True):>9}{_fmt(out['bench_model'][m]):>13}"
                     f"{_fmt(out['difference_bench_model'][m], sign=True):>9}"
                     f"{(1.0 if unit == 'deg' else 0.2):>6.1f}  {'-' if ok is None else 'yes' if ok else 'NO'}  {unit}")
    if out["within_tolerance"]["gmb"] is False and out["within_tolerance_bench_model"]["gmb"]:
        lines.append("GMB: within tolerance of the bench model; the difference to the analytic model is the plant "
                     "simulation's RK4 damping of the second bending mode (docs/measure.md)")
    res = out["residual"]
    lines.append(f"residual: largest 1-sigma uncertainty of a point {_fmt(res['max_sigma_db'])} dB, "
                 f"{_fmt(res['max_sigma_deg'])} deg")
    d = out["delay"]
    lines.append(f"effective delay of the bench from the measured phase: {_fmt(d['effective_delay_ms'])} ms")
    for c in d["crossovers"] or [dict(c, margin=c["margin"] + ", the model's") for c in d["model_crossovers"]]:
        text = (f"  0 dB crossover ({c['margin'].upper()}) at {c['rad_s']:.2f} rad/s: phase {c['phase_deg']:+.2f} deg, "
                f"delay margin {c['delay_margin_ms']:.1f} ms")
        if "latency_phase_deg" in c:
            text += (f"; latency costs {c['latency_phase_deg']['p50']:.2f} deg (p50) / "
                     f"{c['latency_phase_deg']['p99']:.2f} deg (p99); remaining delay margin "
                     f"{c['remaining_delay_margin_ms']:.1f} ms")
        lines.append(text)
    if "latency_ms" in d:
        q = d["latency_ms"]
        lines.append(f"sensor-to-command latency (FSW_TLM_1): p50 {q['p50']:.2f} ms, p99 {q['p99']:.2f} ms, "
                     f"max {q['max']:.2f} ms; the model assumes {1e3 * r.computation_delay_s:.1f} ms")
    lines += [f"warning: {w}" for w in r.warnings]
    if not r.valid:
        lines.append(f"INVALID: {r.reason}")
    return "\n".join(lines)


def _argv_again(args: argparse.Namespace, channel: str, host=None) -> list[str]:
    """The arguments again (paths made absolute), to re-execute on the bus (the frames forwarded to
    ``host``, the recording made here, if any)."""
    out = common.bench_argv(args, channel) + common.recording_argv(args, host)
    out += ["--signal", args.signal, "--window", repr(args.window), "--rk4-step-ms", repr(args.rk4_step_ms)]
    for flag, value in (("--settle", args.settle), ("--duration", args.duration)):
        if value is not None:
            out += [flag, repr(value)]
    if args.out:
        out += ["--out", str(Path(args.out).resolve())]
    out += [f for f, on in (("--json", args.json), ("--noise", args.noise), ("--quiet", args.quiet)) if on]
    return out


def _check(args: argparse.Namespace) -> None:
    """What can be checked before a guest boots (usage errors: exit 2)."""
    if args.condition != "nominal":
        raise UsageError(f"acldt measure: --condition {args.condition}: the bench flies the nominal plant only")
    common.design_of(args)
    measured_vehicle(args.vehicle, _rk4_step_s(args))  # a bad file or step: DataError, exit 2
    if args.out:
        common.output_file(args.out, "--out")
    common.recording_target(args)
    for name, value, lo, hi in (("--window", args.window, 2.0, 60.0), ("--settle", args.settle, 1.0, 120.0),
                                ("--duration", args.duration, 5.0, 199.0)):
        if value is not None and not lo <= value <= hi:
            raise UsageError(f"{name} must be within {lo:g}..{hi:g} s, not {value:g}")
    if args.signal == "chirp" and args.settle is not None:
        raise UsageError("--settle applies to the dwell; the chirp's start is its own")
    if args.debug_delay_cycle is not None and (args.debug_delay_cycle < 0 or not 0 <= args.debug_delay_ms <= 1000):
        raise UsageError("--debug-delay-cycle needs a cycle >= 0 and --debug-delay-ms 0..1000")


def cmd_measure(args: argparse.Namespace) -> int:
    """``acldt measure``: measure the loop on the bench (on the bus, a guest booted where the kernel
    has no vcan). Exit 0, 1 if the bench could not run, has no key or the measurement is invalid (reported:
    an attack on the bus, too many late commands), 2 for bad input."""
    cfg = bus_config.BusConfig.from_args(args)
    if cfg.interface != "socketcan":
        raise UsageError(f"acldt measure runs on SocketCAN (vcan), not {cfg.interface!r}")
    if already_on_bus(cfg.channel):
        return _run_here(args)
    _check(args)
    try:
        load_key(args.key_file or default_key_path())
    except BenchKeyError as exc:
        print(f"acldt measure: error: {exc}", file=sys.stderr)
        return 1
    from acldt_opt.bus_host.vcan import VcanError

    host = common.host_recording(args, f"measure_case{args.case}_{common.design_of(args)[1]}",
                                 wall_time=args.mode == "realtime")  # made here from the forwarded frames
    try:
        with host or contextlib.nullcontext():
            return on_bus([sys.executable, "-m", "acldt_opt.cli", "measure", *_argv_again(args, cfg.channel, host)],
                          cfg.channel, timeout=args.timeout, realtime=args.mode == "realtime")
    except VcanError as exc:
        print(f"acldt measure: error: {exc}", file=sys.stderr)
        return 1


def _seconds(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``measure`` subcommand to ``sub``."""
    s = sub.add_parser("measure", help="measure the loop on the running bench (injected dwells): margins beside "
                       "the analytic ones")
    common.add_case(s)
    common.add_design(s)
    s.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    common.add_backend(s, FSW_BACKEND)
    common.add_json(s)
    common.add_recording(s, "every frame on the bus during the measurement", bus=True)
    s.add_argument("--out", metavar="FILE.png", help="the measured points over the analytic Bode and Nichols curves")
    s.add_argument("--signal", choices=("dwell", "chirp"), default="dwell",
                   help="dwell: tones at the analytic crossings and either side, at once (default); chirp: a "
                   "logarithmic sweep 1-150 rad/s, estimated by cross-spectra (coarse: an overview)")
    s.add_argument("--window", type=_seconds, default=8.0, metavar="S",
                   help="dwell: the estimate's window (default 8 s; the tones sit at least 2 pi/window apart)")
    s.add_argument("--settle", type=_seconds, metavar="S",
                   help="dwell: seconds before the window (default: 3.5 time constants of the slowest closed-loop "
                   "mode near a tone, 7-20 s)")
    s.add_argument("--duration", type=_seconds, metavar="S", help="chirp: the sweep's length (default 60 s)")
    s.add_argument("--noise", action="store_true", help="IMU noise on (default off: quantisation only)")
    s.add_argument("--seed", type=int, default=1, help="IMU noise seed (default 1)")
    common.add_vehicle(s)
    s.add_argument("--rk4-step-ms", type=float, default=1e3 * MEASURE_RK4_STEP_S, metavar="MS",
                   help=f"the plant's RK4 step (default {1e3 * MEASURE_RK4_STEP_S:g}: a quarter of the vehicle's 5 ms, "
                   "whose numerical damping of the second bending mode would lower GMB by 1.4-1.7 dB; "
                   "0: the vehicle file's step, the grid of every Max alpha)")
    common.add_condition(s)
    s.add_argument("--debug-delay-cycle", type=int, metavar="K",
                   help="debug: the FSW process makes cycle K take --debug-delay-ms longer (docs/timing.md)")
    s.add_argument("--debug-delay-ms", type=float, default=15.0, metavar="MS", help="debug: the delay (default 15)")
    s.add_argument("--debug-delay-every", action="store_true", help="debug: delay every cycle from K on")
    s.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    s.add_argument("--progress-timeout", type=float, default=20.0, metavar="S",
                   help="seconds without TRUTH before the run is invalid (default 20)")
    s.add_argument("--timeout", type=float, default=1800.0, metavar="S",
                   help="whole command, guest boot included (default 1800)")
    s.add_argument("--key-file", type=Path, default=None, metavar="FILE", help="the bench's secret key")
    s.add_argument("--state-file", type=Path, default=None, metavar="FILE",
                   help="the flight software's persisted counters")
    bus_config.add_bus_arguments(s)
    s.set_defaults(func=cmd_measure)
