"""Writing a file whole: a reader, or the next start after a crash, sees the old content or the new,
never a part of either.

One helper, :func:`write_atomic`, for every file of the project that is replaced while someone may
read it (counter files, job and request folders, heartbeats, campaign parts). It lives in
``bus_defs`` because that is the one package every other imports (``bus_defs`` itself imports nothing
of the project), so the nodes, the tuner and the bus host can all use it.

The steps: a temporary file beside the target (same folder, so the rename cannot cross file
systems; a dot name ``.<name>.<pid>.<random>.tmp`` that folder watchers skip and that two writers
never share), write, ``fsync`` the file, ``os.replace`` onto the target, ``fsync`` the folder (the
rename itself is durable). If anything fails before the rename, the temporary file is removed and
the target is untouched. ``durable=False`` skips both ``fsync`` calls: still atomic for readers, for
files that are worthless after a crash (a heartbeat, terminal input).

The User-Mode Linux guest's agent (``acldt_opt/bus_host/uml/agent.py``) keeps a copy of its own: it
runs inside the guest as ``python -I agent.py`` (isolated, by path, standard library only) and must
not depend on the project being importable there.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

__all__ = ["write_atomic"]


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened or synced
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_atomic(path: str | os.PathLike[str], data: bytes | str, *, encoding: str = "utf-8",
                 durable: bool = True, mode: int | None = None) -> None:
    """Replace ``path`` by ``data`` (``str``: encoded with ``encoding``) all at once.

    ``durable``: ``fsync`` the file before the rename and its folder after it (default). ``mode``:
    the new file's permission bits (default: ``0o666`` less the umask, like ``open``). Raises what
    the writing raised; the old file (if any) is then unchanged and no temporary file is left.
    """
    path = Path(path)
    payload = data.encode(encoding) if isinstance(data, str) else bytes(data)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if durable:
        _fsync_folder(path.parent)
