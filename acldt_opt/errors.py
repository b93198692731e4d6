"""The exceptions of ``acldt_opt``: one base, and the two kinds a user meets.

:class:`UsageError` is a mistake in what the user asked for (a bad argument, an unreadable file);
the command line reports it in one line and exits with code 2. :class:`BenchError` means the SIL
bench could not do its work (a node silent, an upload refused); exit code 1. The mapping of every
package's error base to an exit code lives in one place, :mod:`acldt_opt.cli.errors`.
"""

from __future__ import annotations


class AcldtError(Exception):
    """Base of every error raised by ``acldt_opt``."""


class UsageError(AcldtError):
    """A bad argument or input file: exit code 2, one clear line, no traceback."""


class BenchError(AcldtError):
    """The bench could not run (a node missing, an upload refused, a reset not echoed)."""


class VcanError(AcldtError, RuntimeError):
    """A vcan bus cannot be provided here (:mod:`acldt_opt.bus_host`); the message says what to do about it."""


class DesignError(UsageError, ValueError):
    """A starting design the optimiser cannot work from (e.g. too few design variables whose
    perturbation gives finite margins): names the variables and what to change."""


class OptionsError(UsageError, ValueError):
    """Bad optimiser options (``AcldtOptions``, ``ModernOptions``): names the option and its range."""


def check_option(owner: str, name: str, value: object, ok: bool, allowed: str) -> None:
    """Raise :class:`OptionsError` ``"<owner>.<name> must be <allowed>, got <value>"`` unless ``ok``."""
    if not ok:
        raise OptionsError(f"{owner}.{name} must be {allowed}, got {value!r}")
