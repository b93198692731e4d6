"""The ``acldt`` command line.

Subcommands: ``evaluate`` (one design point), ``evaluate-all`` (the ten published points),
``bench`` (transient throughput), ``vcan`` (the bus bring-up). User mistakes exit with code 2 and
one clear message; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence

from flight_sw.params import ParamError
from plant_sim.schema import DataError
from plant_sim.vehicle import load_vehicle

from .cases import get_case, load_params_file
from .evaluate import evaluate
from .transient import TransientConfig


class UsageError(Exception):
    pass


def _vehicle(args: argparse.Namespace):
    return load_vehicle(args.vehicle) if getattr(args, "vehicle", None) else load_vehicle()


def _config(args: argparse.Namespace) -> TransientConfig:
    return TransientConfig(noise=not args.no_noise, seed=args.seed)


def _fmt_alpha(v: float, diverged: bool) -> str:
    return "diverged" if diverged else f"{v:.4f}"


def cmd_evaluate(args: argparse.Namespace) -> int:
    case = get_case(args.case)
    design, point = _design_from_args(args, case)
    ev = evaluate(case, design, point=point, vehicle=_vehicle(args), cfg=_config(args))
    if args.json:
        out = ev.to_json()
        if point in case.points:
            out["published"] = dict(case.points[point].published)
            out["published"]["kd_lr_as_printed"] = case.points[point].kd_lr_published
        print(json.dumps(out, indent=2))
    else:
        print(f"case {case.number} ({case.filter_order}{'st' if case.filter_order == 1 else 'th'}-order filter, "
              f"{case.load_relief} load relief, Q = {case.q_psf:g} lb/ft^2), point: {point}")
        print(f"vehicle: {ev.vehicle}; backend float64; noise {'on (seed %d)' % ev.config.seed if ev.config.noise else 'off'}")
        print("parameters: " + ", ".join(f"{k} = {v:g}" for k, v in design.items()))
        published = case.points[point].published if point in case.points else {}
        print(margin_table(ev, case, published))
        pub = published.get("max_alpha_deg")
        line = f"Max alpha: {_fmt_alpha(ev.max_alpha_deg, ev.diverged)} deg"
        if pub is not None and not ev.diverged:
            line += f"   (published {pub:.4f} deg, {100 * (ev.max_alpha_deg / pub - 1):+.1f} %)"
        print(line)
        print(f"closed loop: {'stable' if ev.closed_loop_radius < 1 else 'UNSTABLE'} "
              f"(largest root {ev.closed_loop_radius:.6f})")
        met = ev.constraints_met
        print(f"constraints met: {sum(met.values())} of {len(met)}"
              + ("" if all(met.values()) else "  (not met: " + ", ".join(k.upper() for k, v in met.items() if not v) + ")"))
    return 1 if ev.diverged else 0


def margin_table(ev, case, published) -> str:
    """Plain-text margin table: value, constraint, error range, met, published, crossing frequency."""
    units = {"gml": "dB", "pmr": "deg", "gmh": "dB", "pmb": "deg", "gmb": "dB"}
    lines = [f"{'margin':<7}{'value':>9}{'':4}{'constraint':>11}{'range':>7}{'met':>5}{'published':>11}"
             f"{'at rad/s':>10}"]
    for name, value in ev.margins.as_dict().items():
        cons = case.constraints.values.get(name)
        rng = case.constraints.ranges.get(name)
        met = ev.constraints_met.get(name)
        crossings = ev.margins.crossings.get(name) or []
        if name in ("gml", "gmb", "gmh"):
            pick = min if name == "gml" else max
            at = pick(crossings, key=lambda c: c.gain_db).omega if crossings else None
        else:
            key = (lambda c: abs(c.phase_deg)) if name == "pmb" else (lambda c: c.phase_deg)
            at = min(crossings, key=key).omega if crossings else None
        val = "none" if value is None else f"{value:.3f}"
        note = " (gain-stabilised)" if name == "pmb" and ev.margins.pmb_gain_stabilised else ""
        lines.append(
            f"{name.upper():<7}{val:>9} {units[name]:<3}"
            f"{'-' if cons is None else f'{cons:.2f}':>11}{'-' if rng is None else f'{rng:.2f}':>7}"
            f"{'-' if met is None else ('yes' if met else 'NO'):>5}"
            f"{'-' if name not in published else f'{published[name]:.3f}':>11}"
            f"{'-' if at is None else f'{at:.2f}':>10}{note}")
    return "\n".join(lines)


def cmd_evaluate_all(args: argparse.Namespace) -> int:
    vehicle = _vehicle(args)
    cfg = _config(args)
    rows = []
    if not args.json:
        print(f"vehicle {vehicle.name}; noise {'on (seed %d)' % cfg.seed if cfg.noise else 'off'}; "
              "each cell: computed (published)")
        print(f"{'case':<5}{'point':<8}{'Max alpha deg':>20}{'GML dB':>16}{'PMR deg':>16}{'GMH dB':>16}"
              f"{'PMB deg':>17}{'GMB dB':>17}{'met':>6}")
    for n in range(1, 7):
        case = get_case(n)
        for point, dp in case.points.items():
            ev = evaluate(case, dp.params, point=point, vehicle=vehicle, cfg=cfg)
            pub = dp.published
            row = {"case": n, "point": point, "max_alpha_deg": None if ev.diverged else ev.max_alpha_deg,
                   "margins": ev.margins.as_dict(), "constraints_met": dict(ev.constraints_met),
                   "published": dict(pub)}
            rows.append(row)
            if not args.json:
                def cell(v, p, w=16):
                    txt = ("none" if v is None else f"{v:.3f}") + (f" ({p:.3f})" if p is not None else "")
                    return " " + f"{txt:>{w}}"
                ma = ("diverged" if ev.diverged else f"{ev.max_alpha_deg:.4f}") + f" ({pub['max_alpha_deg']:.4f})"
                print(f"{n:<5}{point:<8}{ma:>20}"
                      + "".join(cell(v, pub.get(k), 17 if k in ("pmb", "gmb") else 15)
                                for k, v in ev.margins.as_dict().items())
                      + f"{sum(ev.constraints_met.values())}/{len(ev.constraints_met)}".rjust(6), flush=True)
    if args.json:
        print(json.dumps({"vehicle": vehicle.name, "noise": cfg.noise, "seed": cfg.seed, "points": rows},
                         indent=2))
    return 1 if any(r["max_alpha_deg"] is None for r in rows) else 0


def _design_from_args(args: argparse.Namespace, case) -> tuple[dict, str]:
    if args.params:
        return load_params_file(args.params, case), "custom"
    return dict(case.point(args.point).params), args.point


def cmd_bode(args: argparse.Namespace) -> int:
    from .cases import case_plant, fsw_table
    from .margins import MarginEngine, load_bands
    from .plots import bode_nichols

    case = get_case(args.case)
    design, point = _design_from_args(args, case)
    pm = case_plant(case, _vehicle(args))
    table = fsw_table(case, design, pm)
    engine = MarginEngine(pm, load_bands(case.number))
    margins = engine.margins(table)
    out = args.out or f"bode_case{case.number}_{point}.png"
    path = bode_nichols(engine, table, margins, case, f"case {case.number} {point}: loop broken at the error point",
                        out)
    print(f"wrote {path}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .calibrate import report, run_fit, vehicle_toml

    base = _vehicle(args)
    try:
        delays = tuple(float(x) / 1000.0 for x in args.delays.split(","))
    except ValueError:
        raise UsageError(f"--delays must be comma-separated milliseconds, got {args.delays!r}") from None
    for d in delays:
        if d not in (0.0, 0.005, 0.01):
            raise UsageError(f"--delays: {1e3 * d:g} ms is not a whole number of 5 ms RK4 steps in [0, 10]")
    if args.starts < 1:
        raise UsageError("--starts must be at least 1")
    fit = run_fit(base, starts=args.starts, delays=delays, max_nfev=args.max_nfev, seed=args.seed)
    vehicle = fit["vehicle"]
    header = (f"Vehicle calibrated by `acldt calibrate` to the study's ten published sets\n"
              f"(sum of squared normalised residuals {fit['cost']:.2f}; see docs/vehicle.md).")
    out = Path(args.out)
    out.write_text(vehicle_toml(vehicle, header))
    print(f"wrote {out}")
    if args.report:
        Path(args.report).write_text(report(vehicle, fit))
        print(f"wrote {args.report}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import main as bench_main

    return bench_main(["--quick"] if args.quick else [])


def cmd_vcan(args: argparse.Namespace) -> int:
    try:
        from bus_defs.vcan import vcan_main
    except ImportError as exc:  # pragma: no cover - during development only
        raise UsageError(f"the vcan tools are not available: {exc}") from exc
    return vcan_main(args.rest)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="acldt", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--no-noise", action="store_true", help="turn IMU noise off (quantisation stays)")
        sp.add_argument("--seed", type=int, default=1, help="IMU noise seed (default 1)")
        sp.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
        sp.add_argument("--json", action="store_true", help="print one JSON object")

    e = sub.add_parser("evaluate", help="Max alpha of one design point of a case")
    e.add_argument("--case", type=int, required=True, choices=range(1, 7), metavar="N")
    g = e.add_mutually_exclusive_group()
    g.add_argument("--point", choices=("initial", "final"), default="initial")
    g.add_argument("--params", metavar="FILE.toml", help="design parameters: k_f, zero, pole1, "
                   "pole2 (fourth order only), tau_est, kfb, kv_lr, kd_lr, tau_lr")
    common(e)
    e.set_defaults(func=cmd_evaluate)

    a = sub.add_parser("evaluate-all", help="all ten published points beside the published Max alpha")
    common(a)
    a.set_defaults(func=cmd_evaluate_all)

    bo = sub.add_parser("bode", help="Bode and Nichols plots of the loop with the margins marked")
    bo.add_argument("--case", type=int, required=True, choices=range(1, 7), metavar="N")
    g = bo.add_mutually_exclusive_group()
    g.add_argument("--point", choices=("initial", "final"), default="initial")
    g.add_argument("--params", metavar="FILE.toml")
    bo.add_argument("--vehicle", metavar="FILE.toml")
    bo.add_argument("--out", metavar="FILE.png", help="output file (default bode_caseN_POINT.png)")
    bo.set_defaults(func=cmd_bode)

    c = sub.add_parser("calibrate", help="fit the vehicle to the study's published margins and Max alpha")
    c.add_argument("--out", default="vehicle.toml", metavar="FILE.toml", help="fitted vehicle (default vehicle.toml)")
    c.add_argument("--report", metavar="FILE.md", help="write the calibration report")
    c.add_argument("--starts", type=int, default=2, help="starts per delay: the current vehicle + random ones")
    c.add_argument("--delays", default="5", help="computation delays to try, ms (0, 5, 10), comma-separated")
    c.add_argument("--max-nfev", type=int, default=60, help="least-squares evaluations per start")
    c.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    c.add_argument("--vehicle", metavar="FILE.toml", help="starting vehicle (default: the package's)")
    c.set_defaults(func=cmd_calibrate)

    b = sub.add_parser("bench", help="transient runs per second (single and batched)")
    b.add_argument("--quick", action="store_true")
    b.set_defaults(func=cmd_bench)

    v = sub.add_parser("vcan", help="bring the vcan bus up/down, status, shell", add_help=False)
    v.add_argument("rest", nargs=argparse.REMAINDER)
    v.set_defaults(func=cmd_vcan)
    from .sil import register as register_sil
    register_sil(sub)
    from .optimize.cli import register as register_optimize
    register_optimize(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ParamError, DataError, UsageError) as exc:
        print(f"acldt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("acldt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
