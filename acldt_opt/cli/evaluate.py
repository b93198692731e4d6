"""``acldt evaluate``, ``acldt evaluate-all`` and ``acldt bode``: judging designs in this process."""

from __future__ import annotations

import argparse
import json

from ..analysis.cases import CASE_NUMBERS, Case, constraints_text, get_case
from ..analysis.conditions import told_factors
from ..analysis.evaluator import Evaluation, InProcessEvaluator, evaluate
from ..analysis.true_margins import TrueMargins, true_margins
from ..analysis.true_margins import warnings as margin_warnings
from . import common


def _fmt_alpha(v: float, diverged: bool) -> str:
    return "diverged" if diverged else f"{v:.4f}"


def _told(condition: str) -> str:
    """What the flight software is told of ``condition`` (the TOLD quantities it changes), for the heading."""
    told = [k.replace("_", " ") for k, f in told_factors(condition).items() if f != 1.0]
    return f"flight software told its {', '.join(told)}" if told else "flight software nominal"


def _ordinal_order(case: Case) -> str:
    return f"{case.filter_order}{'st' if case.filter_order == 1 else 'th'}-order filter"


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``acldt evaluate``: margins, true margins and Max alpha of one design of a case (text or
    ``--json``; ``--rrd``/``--csv`` record it). Exit 0, 1 if the transient diverged, 2 for bad input."""
    case = get_case(args.case)
    design, point = common.design_of(args, case)
    evaluator = InProcessEvaluator(case, common.vehicle_of(args), common.config_of(args), condition=args.condition)
    csv_dir = common.output_folder(args.csv, "--csv") if args.csv else None
    if not common.records(args):
        return _evaluate(args, evaluator, design, point, csv_dir=csv_dir)
    from ..record.blueprint import evaluation_blueprint

    common.recording_target(args)  # check the file (and the viewer: recording_of) before the work
    with common.recording_of(args, f"evaluate_case{case.number}_{point}", evaluation_blueprint()) as rec:
        return _evaluate(args, evaluator, design, point, rec=rec, csv_dir=csv_dir)  # (--serve: served after)


def _evaluate(args: argparse.Namespace, evaluator: InProcessEvaluator, design: dict, point: str, *, rec=None,
              csv_dir=None) -> int:
    """Evaluate, record into ``rec`` and/or ``csv_dir``, and report (text or JSON); the exit status."""
    case = evaluator.case
    ev = evaluate(evaluator, design, point=point, record=rec is not None or csv_dir is not None)
    if rec is not None or csv_dir is not None:
        from ..record.evaluation import record_evaluation

        record_evaluation(ev, evaluator, rec=rec, csv_dir=csv_dir)
    true = true_margins(evaluator.engine, evaluator.table(design))
    notes = margin_warnings(ev.margins, dict(ev.constraints_met), true)
    published = case.points[point].published if point in case.points else {}
    if args.json:
        out = ev.to_json()
        out["true_margins"] = true.to_json()
        out["margin_warnings"] = notes
        if point in case.points:
            out["published"] = dict(published)
            out["published"]["kd_lr_as_printed"] = case.points[point].kd_lr_published
        print(json.dumps(out, indent=2))
        return 1 if ev.diverged else 0
    cfg = ev.config
    print(f"case {case.number} ({_ordinal_order(case)}, {case.load_relief} load relief, "
          f"Q = {case.q_psf:g} lb/ft^2), point: {point}")
    cond = "" if ev.condition == "nominal" else f"; off-nominal condition {ev.condition} ({_told(ev.condition)})"
    print(f"vehicle: {ev.vehicle}{cond}; backend {cfg.backend}; "
          f"noise {f'on (seed {cfg.seed:d})' if cfg.noise else 'off'}")
    print("parameters: " + ", ".join(f"{k} = {v:g}" for k, v in design.items()))
    print(margin_table(ev, case, published))
    pub = published.get("max_alpha_deg")
    line = f"Max alpha: {_fmt_alpha(ev.max_alpha_deg, ev.diverged)} deg"
    if pub is not None and not ev.diverged:
        line += f"   (published {pub:.4f} deg, {100 * (ev.max_alpha_deg / pub - 1):+.1f} %)"
    print(line)
    if ev.condition != "nominal" and not ev.diverged:
        flown = "" if abs(ev.normal_load_factor - ev.load_factor) < 5e-5 else \
            f"; the flown normal load's {ev.normal_load_factor:.4f}, C_Na following the speed"
        print(f"Max alpha_eff: {ev.max_alpha_eff_deg:.4f} deg (load factor {ev.load_factor:.4f} as the condition "
              f"states, spec §4{flown})")
    print(f"closed loop: {'stable' if ev.closed_loop_radius < 1 else 'UNSTABLE'} "
          f"(largest root {ev.closed_loop_radius:.6f})")
    print(true_margin_line(true))
    for note in notes:
        print(f"warning: {note}")
    met = ev.constraints_met
    print(constraints_text(met))
    return 1 if ev.diverged else 0


def true_margin_line(t: TrueMargins) -> str:
    """One line: the true gain margins up and down, the delay margin and the disk margin."""
    def at(v: float | None, w: float | None, fmt: str, unit: str) -> str:
        return "none" if v is None else f"{v:{fmt}} {unit} at {w:.1f} rad/s"

    d = t.disk
    delay = None if t.delay_margin_s is None else 1e3 * t.delay_margin_s
    return (f"true margins (whole range): gain {at(t.gain_up_db, t.gain_up_omega, '+.2f', 'dB')} up, "
            f"{at(t.gain_down_db, t.gain_down_omega, '+.2f', 'dB')} down; "
            f"delay {at(delay, t.delay_omega, '.1f', 'ms')}; "
            f"disk {d.alpha:.3f} (gain {d.gain_db[0]:+.2f}/{d.gain_db[1]:+.2f} dB, phase ±{d.phase_deg:.1f} deg "
            f"at {d.omega:.1f} rad/s)")


def _crossing_frequency(ev: Evaluation, name: str) -> float | None:
    """The frequency of the crossing that sets margin ``name`` (the worst one in its band)."""
    crossings = ev.margins.crossings.get(name) or []
    if not crossings:
        return None
    if name in ("gml", "gmb", "gmh"):
        pick = min if name == "gml" else max
        return pick(crossings, key=lambda c: c.gain_db).omega
    key = (lambda c: abs(c.phase_deg)) if name == "pmb" else (lambda c: c.phase_deg)
    return min(crossings, key=key).omega


def margin_table(ev: Evaluation, case: Case, published) -> str:
    """Plain-text margin table: value, constraint, error range, met, published, crossing frequency."""
    lines = [f"{'margin':<7}{'value':>9}{'':4}{'constraint':>11}{'range':>7}{'met':>5}{'published':>11}"
             f"{'at rad/s':>10}"]
    for name, value in ev.margins.as_dict().items():
        cons = case.constraints.values.get(name)
        rng = case.constraints.ranges.get(name)
        met = ev.constraints_met.get(name)
        at = _crossing_frequency(ev, name)
        gs = name == "pmb" and ev.margins.pmb_gain_stabilised
        val = ("no crossing" if gs else "none") if value is None else f"{value:.3f}"
        note = f" (gain-stabilised: peak {ev.margins.pmb_peak_db:.2f} dB)" if gs else ""
        lines.append(
            f"{name.upper():<7}{val:>9} {common.unit_of(name):<3}"
            f"{'-' if cons is None else f'{cons:.2f}':>11}{'-' if rng is None else f'{rng:.2f}':>7}"
            f"{'-' if met is None else ('yes' if met else 'NO'):>5}"
            f"{'-' if name not in published else f'{published[name]:.3f}':>11}"
            f"{'-' if at is None else f'{at:.2f}':>10}{note}")
    return "\n".join(lines)


def _all_row_text(n: int, point: str, ev: Evaluation, pub) -> str:
    def cell(k, v, p, w):
        none = "no crossing" if k == "pmb" and ev.margins.pmb_gain_stabilised else "none"
        txt = (none if v is None else f"{v:.3f}") + (f" ({p:.3f})" if p is not None else "")
        return " " + f"{txt:>{w}}"

    ma = _fmt_alpha(ev.max_alpha_deg, ev.diverged) + f" ({pub['max_alpha_deg']:.4f})"
    return (f"{n:<5}{point:<8}{ma:>20}"
            + "".join(cell(k, v, pub.get(k), 17 if k in ("pmb", "gmb") else 15)
                      for k, v in ev.margins.as_dict().items())
            + f"{sum(ev.constraints_met.values())}/{len(ev.constraints_met)}".rjust(6))


def cmd_evaluate_all(args: argparse.Namespace) -> int:
    """``acldt evaluate-all``: every published point of every case beside its published values. Exit
    0, 1 if any transient diverged, 2 for bad input."""
    vehicle = common.vehicle_of(args)
    cfg = common.config_of(args)
    rows = []
    if not args.json:
        print(f"vehicle {vehicle.name}; backend {cfg.backend}; noise "
              f"{f'on (seed {cfg.seed:d})' if cfg.noise else 'off'}; each cell: computed (published)")
        print(f"{'case':<5}{'point':<8}{'Max alpha deg':>20}{'GML dB':>16}{'PMR deg':>16}{'GMH dB':>16}"
              f"{'PMB deg':>17}{'GMB dB':>17}{'met':>6}")
    for n in CASE_NUMBERS:
        case = get_case(n)
        evaluator = InProcessEvaluator(case, vehicle, cfg, condition=args.condition)
        for point, dp in case.points.items():
            ev = evaluate(evaluator, dp.params, point=point)
            rows.append({"case": n, "point": point, "max_alpha_deg": None if ev.diverged else ev.max_alpha_deg,
                         "max_alpha_eff_deg": None if ev.diverged else ev.max_alpha_eff_deg,
                         "margins": ev.margins.as_dict(), "constraints_met": dict(ev.constraints_met),
                         "published": dict(dp.published)})
            if not args.json:
                print(_all_row_text(n, point, ev, dp.published), flush=True)
    if args.json:
        print(json.dumps({"vehicle": vehicle.name, "condition": args.condition, "backend": cfg.backend,
                          "noise": cfg.noise, "seed": cfg.seed, "points": rows}, indent=2))
    return 1 if any(r["max_alpha_deg"] is None for r in rows) else 0


def cmd_bode(args: argparse.Namespace) -> int:
    """``acldt bode``: write the Bode + Nichols figure of one design, margins marked. Exit 0, 2 for
    bad input."""
    from ..analysis.plots import bode_nichols

    case = get_case(args.case)
    design, point = common.design_of(args, case)
    out = common.output_file(args.out or f"bode_case{case.number}_{point}.png", "--out")
    evaluator = InProcessEvaluator(case, common.vehicle_of(args), common.config_of(args), condition=args.condition)
    table = evaluator.table(design)
    margins = evaluator.margins([table])[0]
    path = bode_nichols(evaluator.engine, table, margins, case,
                        f"case {case.number} {point}"
                        + ("" if args.condition == "nominal" else f" ({args.condition})")
                        + ": loop broken at the error point", out)
    print(f"wrote {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``evaluate``, ``evaluate-all`` and ``bode`` subcommands to ``sub``."""
    e = sub.add_parser("evaluate", help="margins and Max alpha of one design point of a case")
    common.add_case(e)
    common.add_design(e)
    common.add_noise(e)
    common.add_vehicle(e)
    common.add_condition(e)
    common.add_backend(e)
    common.add_json(e)
    common.add_recording(e, "the transient and the frequency response")
    e.add_argument("--csv", metavar="DIR", help="write the same histories as CSV (transient.csv, frequency.csv, "
                   "margins.csv) into DIR (created inside an existing folder)")
    e.set_defaults(func=cmd_evaluate)

    a = sub.add_parser("evaluate-all", help="all ten published points beside the published Max alpha")
    common.add_noise(a)
    common.add_vehicle(a)
    common.add_condition(a)
    common.add_backend(a)
    common.add_json(a)
    a.set_defaults(func=cmd_evaluate_all)

    bo = sub.add_parser("bode", help="Bode and Nichols plots of the loop with the margins marked")
    common.add_case(bo)
    common.add_design(bo)
    common.add_vehicle(bo)
    common.add_condition(bo)
    common.add_backend(bo)
    bo.add_argument("--out", metavar="FILE.png", help="output file (default bode_caseN_POINT.png); "
                    "its folder must exist")
    bo.set_defaults(func=cmd_bode, no_noise=True, seed=1)
