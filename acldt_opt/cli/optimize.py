"""``acldt optimize`` and ``acldt report``: the optimisers and the six-case report on the command line."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import sys
from pathlib import Path

from ..analysis.cases import CASE_NUMBERS
from ..cluster import LOCAL, SERIAL
from ..errors import UsageError
from ..optimize.acldt import BASIS_RULES, SEARCHES, met_finals
from ..optimize.methods import METHODS, make_problem, run_method
from ..optimize.problem import evaluations_text
from . import common, via_bus
from . import robustness as robustness_cli


def _open_log(path: str | None):
    if path is None:
        return None
    p = common.output_file(path, "--log")
    try:
        return p.open("w", encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write the log file {p}: {exc.strerror}") from exc


def _method_options(args: argparse.Namespace) -> dict:
    """The method's own options that the user set (a foreign one is refused by the registry)."""
    opts = {}
    if args.constraints is not None:
        opts["constraints"] = args.constraints
    if args.search == "every" and args.basis_rule is not None:
        raise UsageError(f"--basis-rule {args.basis_rule}: the basis rule chooses the initial basis of one run; "
                         "--search every runs from every admissible basis: give one or the other")
    if args.basis_rule is not None:
        opts["basis_rule"] = args.basis_rule
    if args.search is not None:
        opts["search"] = args.search
    if args.model is not None:
        opts["model"] = args.model
    if args.rtol is not None:
        opts["rtol"] = args.rtol
    return opts


def _check_scheduler(args: argparse.Namespace, robust: dict | None) -> None:
    """Refuse ``--scheduler``/``--workers`` where they do nothing (exit 2, before any work): they run the
    starts of ACLDT's every-basis search as Dask tasks, in process."""
    if args.workers is not None and args.scheduler != LOCAL:
        raise UsageError(f"--workers {args.workers}: the size of the local cluster; give --scheduler local with it "
                         "(a running scheduler has its own workers)")
    if args.scheduler == SERIAL:
        return
    if args.method != "acldt" or args.search != "every":
        raise UsageError(f"--scheduler {args.scheduler}: runs the starts of ACLDT's every-basis search as Dask tasks; "
                         "give --method acldt --search every (one run has one start)")
    other = [flag for flag, on in (("--via-bus", args.via_bus), ("--robust", robust),
                                   ("--feasibility", args.feasibility is not None)) if on]
    if other:
        raise UsageError(f"--scheduler {args.scheduler} with {other[0]}: the search on Dask runs in process, on the "
                         "nominal problem; give one or the other")


@contextlib.contextmanager
def _starts_map(args: argparse.Namespace, options: dict, progress):
    """``options`` with the search's ``starts_map`` on the cluster of ``--scheduler`` (as is: serial)."""
    if args.scheduler == SERIAL:
        yield options
        return
    from ..cluster import completed, dask_client, workers_of

    with dask_client(args.scheduler, args.workers or 2) as client:
        progress(f"dask: {workers_of(client)} worker(s) at {client.scheduler.address}; one task per start")
        yield dict(options, starts_map=functools.partial(completed, client))


def cmd_optimize(args: argparse.Namespace) -> int:
    """``acldt optimize``: optimise one case from a design (in process, robust, or ``--via-bus``). Exit
    0 if the final design meets every constraint, 1 if not, 2 for bad input."""
    from ..analysis.cases import get_case

    case = get_case(args.case)
    if args.trace and args.method != "acldt":
        raise UsageError(f"--trace: the per-loop trace is the ACLDT's; method {args.method!r} has none "
                         "(its iterations are in --json's 'history')")
    via_bus.check_arguments(args)
    cfg = common.config_of(args)
    if args.via_bus or args.wire:
        cfg = dataclasses.replace(cfg, wire=True)
    options = via_bus.method_options(args, _method_options(args))
    save = common.output_file(args.save_params, "--save-params") if args.save_params else None
    design, point = common.design_of(args, case)
    common.recording_target(args)  # check --rrd before the work
    robust = _robust_args(args)
    _check_scheduler(args, robust)
    if robust and args.via_bus:
        raise UsageError("--robust cannot run --via-bus: a robust design flies every off-nominal condition, the "
                         "plant process flies one vehicle; run the robust design in process")
    logf = _open_log(args.log)

    def progress(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    def log(line: str) -> None:
        if logf is not None:
            logf.write(line + "\n")
            logf.flush()

    bus = journal = None
    try:
        problem = make_problem(args.method, case, common.vehicle_of(args), cfg, condition=args.condition,
                               **({k: robust[k] for k in ("robust", "conditions", "constraint_set")} if robust else {}))
        x0 = None if point == "initial" else problem.x_of(design)
        if args.via_bus:
            header = via_bus.journal_header(args, cfg, options, design, problem.vehicle)
            problem, bus, journal = via_bus.bus_problem(args, problem, header, progress)
        with _starts_map(args, options, progress) as run_options:
            res = _run_recorded(args, problem, x0, progress, log, run_options, robust)
    except KeyboardInterrupt:
        if journal is None:
            raise
        return via_bus.interrupted(journal)
    finally:
        if logf is not None:
            logf.close()
        if bus is not None:
            bus.close()
    out = res.to_json(problem)
    if robust:
        from ..robustness.design import robust_json

        out["robust"] = robust_json(problem, res)
    out.update(wire=cfg.wire, margins_source="analytic", transients_source="bus" if bus else "in-process")
    if bus is not None and journal is not None:
        out.update(model=options.get("model"), bus=bus.summary(), journal=journal.summary())
    if save is not None:
        _write_params(save, out["final"]["params"], case)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print_summary(out, problem)
        if robust:
            _print_robust(out)
    if args.trace and not args.json:
        from ..optimize.trace import trace_table

        print("\n".join(trace_table(res.trace, problem.margins)))
    return 0 if out["final"]["all_constraints_met"] else 1


ROBUST_OPTIONS = ("robust_cost", "conditions", "offnominal_constraints", "starts", "feasibility")


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not a fraction in [0, 1)")
    return v


def _basis_rule(text: str) -> str:
    if text == "every":
        raise argparse.ArgumentTypeError("'every' is not a basis rule: the search from every initial basis is "
                                         "--search every (the project's extension)")
    return text


def _robust_args(args: argparse.Namespace) -> dict | None:
    """The robust design's settings, or None; its options without ``--robust`` are a usage error."""
    given = [f"--{k.replace('_', '-')}" for k in ROBUST_OPTIONS if getattr(args, k) is not None and k != "feasibility"]
    if not args.robust:
        if given:
            raise UsageError(f"{', '.join(given)}: these set up a robust design; add --robust")
        return None
    if args.condition != "nominal":
        raise UsageError("--robust covers every condition; do not give --condition with it "
                         "(choose the off-nominal ones with --conditions)")
    return {"robust": args.robust_cost or "worst", "conditions": args.conditions,
            "constraint_set": args.offnominal_constraints or "nominal",
            "starts": tuple(args.starts) if args.starts else None, "feasibility": args.feasibility or "auto"}


def _run_recorded(args: argparse.Namespace, problem, x0, progress, log, options, robust=None):
    """``run_method`` (``run_design`` for a robust design), with the Rerun telemetry of
    ``--rrd``/``--spawn``/``--connect`` listening."""
    from ..record.blueprint import optimizer_blueprint
    from ..record.optimizer import OptimizerTelemetry

    with common.recording_of(args, f"optimize_case{problem.case.number}_{args.method}",
                             optimizer_blueprint()) as rec:
        observe = OptimizerTelemetry(rec, problem) if rec is not None else None
        if robust:
            from ..robustness.design import STARTS, run_design

            res = run_design(problem, args.method, x0, starts=robust["starts"] or STARTS,
                             feasibility=robust["feasibility"], max_major=args.max_major, progress=progress,
                             log=log, observe=observe, **options)
        elif args.feasibility is not None:  # a nominal design through the feasibility phase: one start
            from ..robustness.design import run_design

            res = run_design(problem, args.method, x0, starts=("start",), feasibility=args.feasibility,
                             max_major=args.max_major, progress=progress, log=log, observe=observe, **options)
        else:
            res = run_method(problem, args.method, x0, max_major=args.max_major, progress=progress, log=log,
                             observe=observe, **options)
        if observe is not None and observe.starts:  # ACLDT's search over every basis: the chosen run in full
            observe.replay(res.history)
        return res


def _write_params(path: Path, params: dict, case) -> None:
    names = [n for n in params if not (n == "pole2" and case.filter_order == 1)]
    text = "".join(f"{n} = {params[n]!r}\n" for n in names)
    try:
        path.write_text(f"# final design of case {case.number} (acldt optimize)\n" + text)
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror}") from exc


def _print_summary(out: dict, problem) -> None:
    def z(v):
        return "diverged" if v is None else f"{v:.5f}"

    ini, fin = out["initial"], out["final"]
    cost = getattr(problem.evaluator, "cost", None)
    what = {"worst": "worst-case Max alpha_eff", "nominal": "nominal Max alpha"}.get(cost, "Max alpha")
    print(
        f"case {out['case']}, method {out['method']}: {what} {z(ini['max_alpha_deg'])} -> "
        f"{z(fin['max_alpha_deg'])} deg"
        + (f" ({out['improvement_pct']:.1f} % lower)" if out["improvement_pct"] is not None else "")
    )
    if cost is not None:
        print("  margins: the worst over the conditions" + (" (referred to the nominal constraints)"
                                                            if problem.evaluator.constraint_set != "nominal" else ""))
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
        f"  evaluations: {evaluations_text(ev)}; "
        f"wall {out['wall_s']:.1f} s; "
        f"stop: {out['stop_reason']}"
    )
    search = out.get("search")
    if out.get("basis_starts"):
        starts, k = out["basis_starts"], out["chosen_basis_start"]
        met = met_finals(starts)
        print(f"  search: {search['label'] if search else 'every'}: one ACLDT run from each of {len(starts)} "
              f"initial bases, the best kept: start {k} (basis {' '.join(starts[k - 1]['basis'])}, "
              f"{starts[k - 1]['major_loops']} major loops); finals "
              + (f"{met[0]:.4f}-{met[-1]:.4f} deg" if met else "none")
              + f" meeting every constraint, {len(starts) - len(met)} not (the study's tool is one run: "
              "--search single, the default)")
    elif search:
        print(f"  search: {search['label']}: basis {' '.join(search['initial_basis'])}, "
              f"{search['major_loops']} major loops")
    if "bus" in out:
        b, j = out["bus"], out["journal"]
        print(f"  transients through the bus on {b['benches']} bench(es): {b['bus_runs']} run, {b['replayed']} "
              f"replayed from the journal, {b['node_restarts']} node and {b['worker_restarts']} bench restarts; "
              f"margins analytic (in-process); journal {j['path']}")


def _print_robust(out: dict) -> None:
    """The robust design's per-condition table: Max α, Max α_eff and every margin, '*' where not met."""
    r = out["robust"]
    fin = r["final"]
    margins = list(r["ranges"])
    print(f"  robust design ({r['cost']} Max alpha_eff over {', '.join(r['conditions'])}; off-nominal "
          f"constraints '{r['constraint_set']}'; chosen start '{out['chosen_start']}'):")
    print(f"    {'condition':<12} {'Max a':>8} {'Max a_eff':>9} " + " ".join(f"{m.upper():>9}" for m in margins))
    for c, e in fin["per_condition"].items():
        cells = []
        for m in margins:
            v = e["margins"][m]
            cells.append(f"{'none' if v is None else f'{v:.3f}':>8}{' ' if e['constraints_met'][m] else '*'}")
        a, ae = e["max_alpha_deg"], e["max_alpha_eff_deg"]
        print(f"    {c:<12} {'-' if a is None else f'{a:.5f}':>8} {'-' if ae is None else f'{ae:.5f}':>9} "
              + " ".join(cells))
    print("    constraint   " + " ".join(f"{m.upper()} {r['constraints']['nominal'][m]:g}"
                                           + (f" (off-nominal {r['constraints'][r['conditions'][-1]][m]:g})"
                                              if r["constraint_set"] != "nominal" else "") for m in margins))
    print("    " + ("every constraint met at every condition" if fin["all_constraints_met"]
                    else "NOT MET (*): " + ", ".join(fin["not_met"])))


def cmd_report(args: argparse.Namespace) -> int:
    """``acldt report``: the six-case report (or ``--robustness``). Exit 0 if every final design meets
    its constraints, 1 if not, 2 for bad input."""
    if not args.robustness and args.robust_design:
        raise UsageError("--robust-design is a section of the robustness report: give --robustness with it")
    robustness_cli.check_montecarlo_options(args)
    if args.robustness:
        ignored = [flag for flag, value in (("--results", args.results), ("--bus", args.bus), ("--modern", args.modern))
                   if value is not None]
        if ignored:
            raise UsageError(f"{', '.join(ignored)}: part of the six-case report, not of --robustness")
        from .robustness import cmd_robustness_report

        return cmd_robustness_report(args)
    robustness_cli.robust_design_settings(args)  # its options without --robust-design: exit 2
    from ..report import build_report, run_cases

    out = common.report_folder(args.out, "report")
    if args.results:
        p = Path(args.results)
        try:
            results = json.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise UsageError(f"cannot read {p}: {exc.strerror}") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UsageError(f"{p}: not a results file of 'acldt report' ({exc})") from exc
        if not isinstance(results, dict) or "runs" not in results:
            raise UsageError(f"{p}: not a results file of 'acldt report' (no 'runs')")
    else:
        cases = sorted(set(args.cases)) if args.cases else list(CASE_NUMBERS)

        def progress(line: str) -> None:
            if not args.quiet:
                print(line, file=sys.stderr, flush=True)

        results = run_cases(
            cases, modern=args.modern or "sqp", vehicle=common.vehicle_of(args), max_major=args.max_major,
            progress=progress,
        )
        (out / "results.json").write_text(json.dumps(results, indent=1))
    md, png = build_report(results, out, vehicle=common.vehicle_of(args))
    if args.bus:
        from ..report.bus import append_bus_sections

        append_bus_sections(md, args.bus, results)
    print(f"wrote {md} and {png}" + ("" if args.results else f" (runs in {out / 'results.json'})"))
    ok = all(r["final"]["all_constraints_met"] for r in results["runs"])
    return 0 if ok else 1


def _add_robust(o: argparse.ArgumentParser) -> None:
    """``--robust`` and its settings (docs/robustness.md, "Robust design")."""
    from ..analysis.conditions import NOMINAL, condition_names, constraint_set_names
    from ..robustness.design import FEASIBILITY, STARTS

    g = o.add_argument_group("robust design (docs/robustness.md)")
    g.add_argument("--robust", action="store_true",
                   help="constrain every margin at the nominal and the off-nominal conditions at once")
    g.add_argument("--robust-cost", choices=("worst", "nominal"), default=None,
                   help="minimise the worst-case Max alpha_eff over the conditions (default) or the nominal Max alpha")
    g.add_argument("--conditions", nargs="+", metavar="NAME", default=None,
                   choices=[c for c in condition_names() if c != NOMINAL],
                   help="the off-nominal conditions to constrain (default all: "
                        f"{', '.join(c for c in condition_names() if c != NOMINAL)}); nominal always is")
    g.add_argument("--offnominal-constraints", choices=constraint_set_names(), default=None,
                   help="the constraint values off-nominal: 'nominal' = the case's own (default); 'study' = relaxed by "
                        "the study's worst-case-trajectory allowance (offnominal.toml)")
    g.add_argument("--starts", nargs="+", choices=STARTS, default=None,
                   help="run from each and keep the best (default all: the given start, the published final, "
                        "the nominal-only design)")
    g.add_argument("--feasibility", choices=FEASIBILITY, default=None,
                   help="the feasibility phase: where a start violates a constraint (auto, default with --robust), "
                        "always, or never; without --robust: a nominal design from the start through the phase "
                        "(the six-case report runs the modern method with --feasibility auto --rtol 0)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``optimize`` and ``report`` to the ``acldt`` command line."""
    o = sub.add_parser(
        "optimize",
        help="optimise a case's design parameters (ACLDT or a modern method)",
        description="Optimise the autopilot's design parameters of one case: minimise Max "
        "alpha subject to the case's margin constraints. Progress (one line per major loop "
        "or iteration: Max alpha, G, X) goes to stderr.",
    )
    common.add_case(o)
    o.add_argument("--method", choices=tuple(METHODS), default="acldt",
                   help="; ".join(f"{m.name}: {m.summary}" for m in METHODS.values()) + " (default acldt)")
    o.add_argument("--max-major", type=common.positive_int, metavar="K",
                   help="at most K major loops (acldt, default 30) or iterations (modern, default 40)")
    common.add_design(o, "starting")
    o.add_argument("--constraints", choices=("inequality", "equality"), default=None,
                   help="acldt only: margins must meet their constraints (default inequality) or sit on them")
    o.add_argument("--search", choices=SEARCHES, default=None,
                   help="acldt only: one run from the study's basis rule, as the study ran its tool (single, "
                        "default), or the project's extension: one run from every admissible initial basis, the "
                        "best final kept (every: 15-21 runs, one progress line per start)")
    o.add_argument("--basis-rule", type=_basis_rule, choices=BASIS_RULES, default=None,
                   help="acldt only, one run: its initial basis: the study's rule, the best-conditioned one "
                        "without the load-relief gains (conditioned, default), or acldt.toml's per-case one (data)")
    o.add_argument("--scheduler", default=SERIAL, metavar="ADDRESS",
                   help=f"acldt --search every only: where its runs go, one Dask task per start: '{SERIAL}' (one "
                   f"after the other in this process, default), '{LOCAL}' (a local cluster of --workers processes) "
                   "or a running scheduler's address tcp://HOST:PORT; the same result either way")
    o.add_argument("--workers", type=common.positive_int, default=None, metavar="N",
                   help="with --scheduler local: its worker processes (default 2)")
    o.add_argument("--rtol", type=_fraction, default=None, metavar="R",
                   help="modern methods only: stop when a step gains less than this fraction of Max alpha "
                        "(default 0.01; 0: iterate until the method stalls, as the six-case report runs it)")
    o.add_argument("--model", choices=("smooth", "default"), default=None,
                   help="modern methods only: derivatives from the noise- and quantisation-free transient "
                   "(default smooth) or from the evaluator's own")
    o.add_argument("--json", action="store_true", help="print one JSON object")
    o.add_argument("--log", metavar="FILE", help="write the full optimisation trace to FILE")
    o.add_argument("--trace", action="store_true",
                   help="acldt: print the per-loop trace table (basis, LP bounds hit, predicted and achieved "
                        "changes, exchanges made/undone, why each loop ended) on stdout")
    o.add_argument(
        "--save-params", metavar="FILE.toml", help="write the final design (for evaluate --params)"
    )
    o.add_argument("--quiet", action="store_true", help="no progress display")
    common.add_recording(o, "every iteration (Max alpha, margins, parameters, Bode and Nichols)")
    common.add_noise(o)
    common.add_vehicle(o)
    common.add_condition(o)
    _add_robust(o)
    common.add_backend(o)
    via_bus.add_arguments(o, common.positive_int)
    o.set_defaults(func=cmd_optimize)

    r = sub.add_parser(
        "report",
        help="the six-case table: ACLDT and a modern method from the published "
        "starting points (report.md, report.png)",
    )
    r.add_argument(
        "--cases",
        type=common.case_number,
        nargs="*",
        metavar="N",
        help="cases to run (default, or with no numbers: all six)",
    )
    r.add_argument(
        "--results",
        metavar="FILE.json",
        help="build the report from a previous run's results.json instead of running the optimisers",
    )
    r.add_argument("--out", metavar="DIR", help="output folder (default out/report; with --robustness out/robustness; "
                   "out/ is git-ignored)")
    r.add_argument("--modern", choices=tuple(m for m in METHODS if m != "acldt"), default=None,
                   help="the modern method (default sqp)")
    r.add_argument("--max-major", type=common.positive_int, metavar="K", help="bound both methods' loops (testing)")
    r.add_argument("--robustness", action="store_true", help="instead: each case's initial and final design under "
                   "nominal and the four off-nominal conditions (robustness.md, robustness.png; docs/robustness.md)")
    r.add_argument("--robust-design", action="store_true",
                   help="with --robustness: also run each case's nominal-only and robust design (acldt optimize "
                        "--robust) and compare them at every condition (a section of robustness.md, robust_design.png)")
    r.add_argument("--robust-method", choices=tuple(METHODS), default=None,
                   help="with --robust-design: the method of both designs (default sqp)")
    r.add_argument("--offnominal-constraints", choices=_constraint_sets(), default=None,
                   help="with --robust-design: the off-nominal constraint values (default nominal: the case's own)")
    r.add_argument("--robust-cost", choices=("worst", "nominal"), default=None,
                   help="with --robust-design: minimise the worst-case Max alpha_eff (default) "
                   "or the nominal Max alpha")
    r.add_argument("--bus", metavar="DIR",
                   help="add a section per optimisation through the bus: DIR/caseN_METHOD_bus.json "
                   "(acldt optimize --via-bus --json) beside DIR/caseN_METHOD_wire.json (the same in process, --wire)")
    r.add_argument("--quiet", action="store_true", help="no progress display")
    robustness_cli.add_montecarlo_options(r)
    common.add_vehicle(r)
    r.set_defaults(func=cmd_report)


def _constraint_sets() -> tuple[str, ...]:
    from ..analysis.conditions import constraint_set_names

    return constraint_set_names()
