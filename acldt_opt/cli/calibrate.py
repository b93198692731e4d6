"""``acldt calibrate``: fit the vehicle to the study's published sets (docs/vehicle.md)."""

from __future__ import annotations

import argparse
import sys

from ..errors import UsageError
from . import common


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``acldt calibrate``: fit the vehicle to the study's published sets and write ``--out`` (and
    ``--report``). Exit 0; bad ``--delays``/``--starts`` or output paths exit with 2."""
    from plant_sim.vehicle import vehicle_toml

    from ..vehicle.calibrate import report, run_fit

    base = common.vehicle_of(args)
    try:
        delays = tuple(float(x) / 1000.0 for x in args.delays.split(","))
    except ValueError:
        raise UsageError(f"--delays must be comma-separated milliseconds, got {args.delays!r}") from None
    for d in delays:
        if d not in (0.0, 0.005, 0.01):
            raise UsageError(f"--delays: {1e3 * d:g} ms is not a whole number of 5 ms RK4 steps in [0, 10]")
    if args.starts < 1:
        raise UsageError("--starts must be at least 1")
    out = common.output_file(args.out, "--out")
    rep = common.output_file(args.report, "--report") if args.report else None

    def progress(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    fit = run_fit(base, starts=args.starts, delays=delays, max_nfev=args.max_nfev, seed=args.seed,
                  progress=progress, offnominal=not args.nominal_only)
    vehicle = fit["vehicle"]
    what = "the study's ten published sets" + ("" if args.nominal_only else " and its cases 3-4 off-nominal tables")
    header = (f"Vehicle calibrated by `acldt calibrate` to {what}\n"
              f"(sum of squared normalised residuals {fit['cost']:.2f}; see docs/vehicle.md).")
    out.write_text(vehicle_toml(vehicle, header))
    print(f"wrote {out}")
    if rep is not None:
        rep.write_text(report(vehicle, fit))
        print(f"wrote {rep}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``calibrate`` subcommand to ``sub``."""
    c = sub.add_parser("calibrate", help="fit the vehicle to the study's published margins and Max alpha")
    c.add_argument("--out", default="vehicle.toml", metavar="FILE.toml", help="fitted vehicle (default vehicle.toml)")
    c.add_argument("--report", metavar="FILE.md", help="write the calibration report")
    c.add_argument("--starts", type=common.positive_int, default=2,
                   help="starts per delay: the current vehicle + random ones")
    c.add_argument("--delays", default="5", help="computation delays to try, ms (0, 5, 10), comma-separated")
    c.add_argument("--max-nfev", type=common.positive_int, default=60, help="least-squares evaluations per start")
    c.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    c.add_argument("--nominal-only", action="store_true",
                   help="fit the ten published sets only, not the off-nominal tables of cases 3-4")
    c.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    common.add_vehicle(c)
    c.set_defaults(func=cmd_calibrate)
