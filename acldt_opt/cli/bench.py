"""``acldt bench``: the in-process evaluator's speed (and with ``--optimize`` both optimisers on case
3), ratios against baselines measured in the same run. A benchmark: it prints, it asserts nothing."""

from __future__ import annotations

import argparse
import json


def cmd_bench(args: argparse.Namespace) -> int:
    """``acldt bench``: time the evaluator (and with ``--optimize`` both optimisers on case 3);
    print the figures or one JSON object. Exit 0."""
    from ..analysis.evaluator_benchmark import measure, print_figures
    from ..optimize.optimizer_benchmark import measure_optimizers

    r = measure(quick=args.quick, jit=not args.quick)
    if args.optimize:
        r["optimize"] = measure_optimizers(3)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print_figures(r)
    for o in r.get("optimize", []):
        ev = o["evaluations"]
        print(f"optimize case {o['case']} {o['method']:<6}: {o['wall_s']:6.2f} s wall, {ev['frequency']} frequency "
              f"and {ev['transient']} transient runs, Max alpha {o['initial_max_alpha_deg']:.4f} -> "
              f"{o['final_max_alpha_deg']:.4f} deg, "
              + ("all constraints met" if o["all_constraints_met"] else "constraints NOT met"))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand to ``sub``."""
    b = sub.add_parser("bench", help="the evaluator's speed: compiled vs numpy transient, batched vs scalar "
                       "margins, JIT first-call cost (--optimize: both optimisers on case 3)")
    b.add_argument("--quick", action="store_true", help="fewer repetitions, no fresh-process JIT figures")
    b.add_argument("--optimize", action="store_true", help="also time both optimisers on case 3")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=cmd_bench)
