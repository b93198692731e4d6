"""Writing a file whole: a reader, or the next start after a crash, sees the old content or the new,
never a part of either.

One helper, :func:`write_atomic`, for every file of the project that is replaced while someone may
read it (counter files, job and request folders, heartbeats, campaign parts). It is the file
transport's (:mod:`bus_defs.mailbox`, where the steps are described), named here for the modules that
need only the write. It lives in ``bus_defs`` because that is the one package every other imports
(``bus_defs`` itself imports nothing of the project), so the nodes, the tuner and the bus host can all
use it; the User-Mode Linux guest's agent loads the same file by path.
"""

from __future__ import annotations

from .mailbox import write_atomic

__all__ = ["write_atomic"]
