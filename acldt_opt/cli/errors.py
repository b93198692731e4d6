"""The one place that maps each package's error base class to the command line's exit code.

User mistakes (a bad argument, an unreadable or invalid input file, a bad parameter value) exit
with code 2 and one line naming what is wrong; a bench that could not run exits with 1. Never a
traceback for either.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable


@functools.cache
def exit_codes() -> tuple[tuple[type[BaseException], int], ...]:
    """(error base, exit code) pairs, the first match wins. Imported when an error is met, not before:
    ``acldt --help`` loads none of the packages (python-can and cantools among them)."""
    from bus_defs.errors import BusDefsError
    from bus_defs.secoc import BenchKeyError
    from flight_sw.errors import FlightSwError
    from plant_sim.errors import PlantSimError

    from ..errors import BenchError, UsageError, VcanError

    return (
        (UsageError, 2),
        (BenchKeyError, 2),   # no usable bench key: `acldt key init` (a set-up mistake, like a bad argument)
        (FlightSwError, 2),   # ParamError: a parameter value or file out of range
        (PlantSimError, 2),   # DataError: a vehicle file that does not validate
        (BenchError, 1),      # the SIL bench could not run
        (VcanError, 1),       # no vcan bus can be hosted here (acldt_opt.bus_host)
        (BusDefsError, 1),    # a bus that cannot be opened
    )


def exit_code_of(exc: BaseException) -> int | None:
    """The exit code of ``exc`` by :func:`exit_codes` (2 or 1), or None for an error the map does
    not know (it propagates as a traceback)."""
    for base, code in exit_codes():
        if isinstance(exc, base):
            return code
    return None


def run_reporting_errors(prog: str, func: Callable[[], int]) -> int:
    """``func()``'s exit status; a known error becomes one ``prog: error: ...`` line and its code."""
    try:
        return int(func())
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`
        sys.stderr.close()
        return 0
    except Exception as exc:
        code = exit_code_of(exc)
        if code is None:
            raise
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return code
