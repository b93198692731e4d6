"""``acldt optimize --via-bus``: the optimisation with every transient on the running flight software.

The problem's evaluator becomes a :class:`~acldt_opt.bench.bus_evaluator.BusEvaluator` (margins
analytic, transients on ``--benches`` plant + flight-software pairs), every evaluation goes to a
journal (:class:`~acldt_opt.optimize.journal.Journal`), and ``--resume JOURNAL`` replays a journal's
evaluations so the optimiser follows the same path and continues where that run stopped. Ctrl-C
stops the benches and leaves a valid journal (exit 130 with the command to continue).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from bus_defs.freshness import state_path

from ..errors import UsageError

#: the environment variable of the kill-and-continue test hook: NODE:EVALUATION:CYCLE (e.g.
#: ``fsw:3:200``: SIGKILL the flight software at cycle 200 of the 3rd bus evaluation)
KILL_HOOK_ENV = "ACLDT_BUS_TEST_KILL"


def add_arguments(o: argparse.ArgumentParser, positive_int) -> None:
    """Add ``--via-bus``, ``--benches``, ``--journal``, ``--resume`` and ``--wire`` to ``o``."""
    g = o.add_argument_group("through the bus")
    g.add_argument("--via-bus", action="store_true",
                   help="run every transient on the plant and flight-software processes through the CAN bus "
                   "(vcan; a User-Mode Linux guest per bench where the kernel has none); margins stay analytic")
    g.add_argument("--benches", type=positive_int, metavar="N", default=None,
                   help="--via-bus: N benches side by side, each on its own bus "
                   f"(default: the cores, {os.cpu_count()})")
    g.add_argument("--journal", metavar="FILE.jsonl", default=None,
                   help="--via-bus: the evaluation journal, one line per evaluation (default: a new file in "
                   "journals/ of $ACLDT_STATE_DIR or the checkout's .acldt/, named in the output)")
    g.add_argument("--resume", metavar="JOURNAL", default=None,
                   help="--via-bus: continue the run of JOURNAL: its evaluations are replayed, not run again")
    o.add_argument("--wire", action="store_true",
                   help="in-process: apply the bus's wire rounding (binary32 table, DBC LSBs; what --via-bus "
                   "reproduces bit for bit)")


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse what the bus cannot do, before any work (exit 2)."""
    if not args.via_bus:
        for flag in ("benches", "journal", "resume"):
            if getattr(args, flag) is not None:
                raise UsageError(f"--{flag} applies to --via-bus only")
        return
    if args.condition != "nominal":
        raise UsageError("--via-bus: the plant process flies the nominal condition only (docs/plant_process.md)")
    if args.method != "acldt" and args.model == "smooth":
        raise UsageError("--via-bus: the smooth model (IMU noise and quantisation off) cannot be flown on the bus: "
                         "the plant always quantises and the wire rounds every value; use --model default "
                         "(the default with --via-bus)")
    if args.journal is not None and args.resume is not None:
        raise UsageError("give --journal or --resume, not both (--resume continues writing JOURNAL)")
    if args.resume is not None and not Path(args.resume).is_file():
        raise UsageError(f"--resume: no journal {args.resume}")


def method_options(args: argparse.Namespace, options: dict) -> dict:
    """The modern methods' model on the bus: ``default`` (the evaluator's own transient)."""
    if args.via_bus and args.method != "acldt" and "model" not in options:
        options = dict(options, model="default")
    return options


def kill_hook() -> tuple[str, int, int] | None:
    """The test hook ``$ACLDT_BUS_TEST_KILL`` as (node, evaluation, cycle), or None when unset; a
    malformed value is a usage error (exit 2)."""
    text = os.environ.get(KILL_HOOK_ENV)
    if not text:
        return None
    try:
        node, evaluation, cycle = text.split(":")
        if node not in ("fsw", "plant"):
            raise ValueError(node)
        return node, int(evaluation), int(cycle)
    except ValueError:
        raise UsageError(f"${KILL_HOOK_ENV} must be NODE:EVALUATION:CYCLE (node fsw or plant), not {text!r}") from None


def journal_header(args: argparse.Namespace, cfg, options: dict, design: dict, vehicle) -> dict[str, Any]:
    """The journal's header: what a resumed run must match (case, method, law, noise, seed,
    vehicle, options, start design as hex floats, major-iteration limit)."""
    return {"case": args.case, "method": args.method, "backend": cfg.backend, "noise": cfg.noise,
            "seed": cfg.seed, "vehicle": vehicle.name, "options": dict(sorted(options.items())),
            "start": {k: float.hex(float(v)) for k, v in sorted(design.items())}, "max_major": args.max_major}


def default_journal(case: int, method: str) -> Path:
    """A new journal file for ``case`` and ``method`` under ``journals/`` where the state lives
    (:mod:`bus_defs.state`), named by the time."""
    return state_path(f"journals/case{case}_{method}_{time.strftime('%Y%m%d-%H%M%S')}.jsonl")


def _terminate(*_: object) -> None:
    raise KeyboardInterrupt


def bus_problem(args: argparse.Namespace, problem, header: dict, progress):
    """(the problem on a bus evaluator, the evaluator, its journal) of ``--via-bus``."""
    from ..bench.bus_evaluator import BusEvaluator, BusOptions
    from ..optimize.journal import Journal
    from ..optimize.problem import Problem

    signal.signal(signal.SIGTERM, _terminate)  # like Ctrl-C: the benches stopped, the journal kept
    path = Path(args.resume or args.journal or default_journal(args.case, args.method))
    journal = Journal(path, header, resume=args.resume is not None)
    progress(f"bus: journal {path}" + (f" ({len(journal.entries)} evaluations to replay)" if args.resume else ""))
    opts = BusOptions(benches=args.benches or os.cpu_count() or 1, kill_node_at=kill_hook())
    ev = BusEvaluator(problem.evaluator, opts, journal=journal, vehicle_path=args.vehicle, progress=progress)
    return Problem(problem.case, evaluator=ev, setup=problem.setup), ev, journal


def interrupted(journal) -> int:
    """Ctrl-C: the benches are stopped, the journal holds every finished evaluation."""
    print(f"acldt optimize: interrupted; {len(journal.entries)} evaluations are in {journal.path}: continue with "
          f"the same arguments and --resume {journal.path}", file=sys.stderr)
    return 130
