"""The exceptions of ``bus_defs``: one base, :class:`BusDefsError`.

Each also derives from the library exception callers already catch, so ``except can.CanError`` and
``except cantools...EncodeError`` keep working.
"""

from __future__ import annotations

import can
from cantools.database.errors import EncodeError as CantoolsEncodeError


class BusDefsError(Exception):
    """Base of every error raised by ``bus_defs``."""


class EncodeError(BusDefsError, CantoolsEncodeError):
    """A frame cannot be encoded: a signal missing, unknown, NaN, out of range or not in its table."""


class BusOpenError(BusDefsError, can.CanInitializationError):
    """The configured bus cannot be opened; the message names the bus and what to do."""
