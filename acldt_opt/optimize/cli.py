"""``acldt optimize`` and ``acldt report``: the optimisers and the six-case report on the command line.

``register(subparsers)`` adds both subcommands to the ``acldt`` parser (``acldt_opt/cli.py``).
User mistakes raise :class:`UsageError` (exit code 2, one line, no traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flight_sw.params import ParamError

METHODS = ("acldt", "sqp", "slsqp", "trust-constr")


class UsageError(ParamError):
    """A bad command-line argument (reported like a bad parameter: exit code 2)."""


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _case_number(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a case number 1-6, got {text!r}") from None
    if not 1 <= v <= 6:
        raise argparse.ArgumentTypeError(f"the study has cases 1-6, got {v}")
    return v


def _open_log(path: str | None):
    if path is None:
        return None
    p = Path(path)
    try:
        return p.open("w", encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write the log file {p}: {exc.strerror}") from exc


def _vehicle(args: argparse.Namespace):
    from plant_sim.vehicle import load_vehicle

    return load_vehicle(args.vehicle) if getattr(args, "vehicle", None) else load_vehicle()


def run_method(
    problem,
    method: str,
    x0=None,
    max_major: int | None = None,
    progress=None,
    log=None,
    constraints: str = "inequality",
    model: str = "smooth",
):
    """Run one optimiser on ``problem``; ``max_major`` bounds ACLDT major loops or modern iterations."""
    from .acldt import AcldtOptions, run_acldt
    from .modern import ModernOptions, run_modern

    def quiet(_: str) -> None:
        pass

    progress = progress or quiet
    log = log or quiet
    if method == "acldt":
        opts = AcldtOptions(constraints=constraints, **({"max_major": max_major} if max_major else {}))
        return run_acldt(problem, x0, opts, progress=progress, log=log)
    opts = ModernOptions(method=method, model=model, **({"maxiter": max_major} if max_major else {}))
    return run_modern(problem, x0, opts, progress=progress, log=log)


def cmd_optimize(args: argparse.Namespace) -> int:
    from ..cases import get_case, load_params_file
    from ..transient import TransientConfig
    from .problem import Problem

    case = get_case(args.case)
    cfg = TransientConfig(noise=not args.no_noise, seed=args.seed)
    logf = _open_log(args.log)
    try:
        problem = Problem(case, _vehicle(args), cfg)
        x0 = None
        if args.params:
            x0 = problem.x_of(load_params_file(args.params, case))
        elif args.point != "initial":
            x0 = problem.x0(args.point)

        def progress(line: str) -> None:
            if not args.quiet:
                print(line, file=sys.stderr, flush=True)

        def log(line: str) -> None:
            if logf is not None:
                logf.write(line + "\n")
                logf.flush()

        res = run_method(
            problem, args.method, x0, args.max_major, progress, log, args.constraints, args.model
        )
    finally:
        if logf is not None:
            logf.close()
    out = res.to_json(problem)
    if args.save_params:
        _write_params(args.save_params, out["final"]["params"], case)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print_summary(out, problem)
    return 0 if out["final"]["all_constraints_met"] else 1


def _write_params(path: str, params: dict, case) -> None:
    names = [n for n in params if not (n == "pole2" and case.filter_order == 1)]
    text = "".join(f"{n} = {params[n]!r}\n" for n in names)
    try:
        Path(path).write_text(f"# final design of case {case.number} (acldt optimize)\n" + text)
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror}") from exc


def _print_summary(out: dict, problem) -> None:
    def z(v):
        return "diverged" if v is None else f"{v:.5f}"

    ini, fin = out["initial"], out["final"]
    print(
        f"case {out['case']}, method {out['method']}: Max alpha {z(ini['max_alpha_deg'])} -> "
        f"{z(fin['max_alpha_deg'])} deg"
        + (f" ({out['improvement_pct']:.1f} % lower)" if out["improvement_pct"] is not None else "")
    )
    for m in problem.margins:
        v = fin["margins"][m]
        print(
            f"  {m.upper():<4} {'none' if v is None else f'{v:9.3f}'}  constraint "
            f"{problem.case.constraints.values[m]:g} ± {problem.case.constraints.ranges[m]:g}  "
            f"{'met' if fin['constraints_met'][m] else 'NOT MET'}"
        )
    print("  X: " + ", ".join(f"{k} = {v:.6g}" for k, v in fin["params"].items()))
    ev = out["evaluations"]
    print(
        f"  evaluations: {ev['frequency']} frequency, {ev['transient']} transient; "
        f"wall {out['wall_s']:.1f} s; "
        f"stop: {out['stop_reason']}"
    )


def cmd_report(args: argparse.Namespace) -> int:
    from .report import build_report, run_cases

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the output folder {out}: {exc.strerror}") from exc
    if args.results:
        p = Path(args.results)
        try:
            results = json.loads(p.read_text())
        except OSError as exc:
            raise UsageError(f"cannot read {p}: {exc.strerror}") from exc
        except json.JSONDecodeError as exc:
            raise UsageError(f"{p}: not a results file of 'acldt report' ({exc})") from exc
        if not isinstance(results, dict) or "runs" not in results:
            raise UsageError(f"{p}: not a results file of 'acldt report' (no 'runs')")
    else:
        cases = sorted(set(args.cases)) if args.cases else list(range(1, 7))

        def progress(line: str) -> None:
            if not args.quiet:
                print(line, file=sys.stderr, flush=True)

        results = run_cases(
            cases, modern=args.modern, vehicle=_vehicle(args), max_major=args.max_major, progress=progress
        )
        (out / "results.json").write_text(json.dumps(results, indent=1))
    md, png = build_report(results, out)
    print(f"wrote {md} and {png}" + ("" if args.results else f" (runs in {out / 'results.json'})"))
    ok = all(r["final"]["all_constraints_met"] for r in results["runs"])
    return 0 if ok else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``optimize`` and ``report`` to the ``acldt`` command line."""
    o = sub.add_parser(
        "optimize",
        help="optimise a case's design parameters (ACLDT or a modern method)",
        description="Optimise the autopilot's design parameters of one case: minimise Max "
        "alpha subject to the case's margin constraints. Progress (one line per major loop "
        "or iteration: Max alpha, G, X) goes to stderr.",
    )
    o.add_argument("--case", type=_case_number, required=True, metavar="N", help="case 1-6")
    o.add_argument(
        "--method",
        choices=METHODS,
        default="acldt",
        help="acldt (the study's tool, default), sqp (the modern trust-region SQP), or SciPy's "
        "slsqp / trust-constr on the same formulation",
    )
    o.add_argument(
        "--max-major",
        type=_positive_int,
        metavar="K",
        help="at most K major loops (acldt, default 30) or iterations (modern, default 40)",
    )
    g = o.add_mutually_exclusive_group()
    g.add_argument(
        "--point",
        choices=("initial", "final"),
        default="initial",
        help="published starting point (default initial)",
    )
    g.add_argument("--params", metavar="FILE.toml", help="start from this design instead")
    o.add_argument(
        "--constraints",
        choices=("inequality", "equality"),
        default="inequality",
        help="acldt: margins must meet their constraints (default) or sit on them",
    )
    o.add_argument(
        "--model",
        choices=("smooth", "default"),
        default="smooth",
        help="modern: derivatives from the noise- and quantisation-free transient (default) "
        "or from the evaluator's own",
    )
    o.add_argument("--json", action="store_true", help="print one JSON object")
    o.add_argument("--log", metavar="FILE", help="write the full optimisation trace to FILE")
    o.add_argument(
        "--save-params", metavar="FILE.toml", help="write the final design (for evaluate --params)"
    )
    o.add_argument("--quiet", action="store_true", help="no progress display")
    o.add_argument("--no-noise", action="store_true", help="evaluate with IMU noise off")
    o.add_argument("--seed", type=int, default=1, help="IMU noise seed (default 1)")
    o.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
    o.set_defaults(func=cmd_optimize)

    r = sub.add_parser(
        "report",
        help="the six-case table: ACLDT and a modern method from the published "
        "starting points (report.md, report.png)",
    )
    r.add_argument(
        "--cases",
        type=_case_number,
        nargs="*",
        metavar="N",
        help="cases to run (default, or with no numbers: all six)",
    )
    r.add_argument(
        "--results",
        metavar="FILE.json",
        help="build the report from a previous run's results.json instead of running the optimisers",
    )
    r.add_argument("--out", default="report", metavar="DIR", help="output folder (default ./report)")
    r.add_argument("--modern", choices=METHODS[1:], default="sqp", help="the modern method (default sqp)")
    r.add_argument("--max-major", type=_positive_int, metavar="K", help="bound both methods' loops (testing)")
    r.add_argument("--quiet", action="store_true", help="no progress display")
    r.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
    r.set_defaults(func=cmd_report)
