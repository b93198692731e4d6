"""The exceptions of ``flight_sw``: one base, :class:`FlightSwError`."""

from __future__ import annotations


class FlightSwError(Exception):
    """Base of every error raised by ``flight_sw``."""


class ParamError(FlightSwError, ValueError):
    """A parameter set is incomplete or has a bad value; the message names the key and the range."""
