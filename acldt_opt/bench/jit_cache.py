"""Fill numba's on-disk cache for every compiled entry point, before any bus process needs it.

``python -m acldt_opt.bench.jit_cache [--quiet]`` (run by ``tools/setup.sh``) loads or compiles: the
plant process's cycle (:class:`plant_sim.kernel.CompiledCycle`), the flight software's compiled
fixed-point step (``flight_sw.backends.get_compiled_backend("fixed")``), the compiled transient with
both laws, wire and noise on or off, and the batched margin refinement — the same signatures the
processes and ``acldt sil``'s in-process comparison call.

Why: a fresh checkout has no cache, and compiling the kernels costs ~20 s of CPU each time a process
meets them cold; inside the one-CPU User-Mode Linux guest, under a loaded host, the first flight
software then took longer than the tuner's 60 s heartbeat wait (seen 16 December 2026). With the
cache filled on the host, every process loads in ~1.5 s (docs/kernel.md). The cache lives next to
the sources (``__pycache__``), so it is per checkout; numba recompiles by itself when a source file
changes (and the fused transient loop when a kernel it calls changes: its dependency stamp,
docs/kernel.md "The numba cache"), so running this again is always safe (a few seconds when
everything is cached).
"""

from __future__ import annotations

import argparse
import sys
import time


def warm(say=lambda line: None) -> float:
    """Load or compile every entry point; return the seconds it took."""
    start = time.monotonic()
    from flight_sw.backends import COMPILED, get_compiled_backend
    from plant_sim.kernel import CompiledCycle
    from plant_sim.vehicle import default_vehicle
    from plant_sim.wind import DESIGN_WIND

    from ..analysis.cases import case_plant, fsw_table, get_case
    from ..analysis.evaluator import InProcessEvaluator
    from ..analysis.kernel_transient import simulate_compiled
    from ..analysis.transient import TransientConfig

    vehicle = default_vehicle()
    case = get_case(4)
    pm = case_plant(case, vehicle)
    table = fsw_table(case, case.point("final").params, pm)
    CompiledCycle(pm, DESIGN_WIND)
    say("plant cycle")
    for name in COMPILED:
        get_compiled_backend(name)
        say(f"flight-software step ({name})")
    for backend in ("float64", "fixed"):
        for cfg in (TransientConfig(wire=True, backend=backend), TransientConfig(backend=backend),
                    TransientConfig(noise=False, backend=backend)):
            simulate_compiled(pm, table, cfg)
            simulate_compiled(pm, [table, table], cfg)
        say(f"compiled transient ({backend})")
    InProcessEvaluator(case, vehicle).margins([table])
    say("margins")
    return time.monotonic() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m acldt_opt.bench.jit_cache", description=__doc__.splitlines()[0])
    parser.add_argument("-q", "--quiet", action="store_true", help="print only the total")
    args = parser.parse_args(argv)
    say = (lambda line: None) if args.quiet else (lambda line: print(f"jit cache: {line}", file=sys.stderr))
    seconds = warm(say)
    print(f"jit cache: every compiled entry point loaded in {seconds:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
