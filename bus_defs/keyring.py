"""The bench key as a node and the tuner hold it: a key ring over the key file, and its rotation.

The key file (:func:`bus_defs.secoc.default_key_path`) holds one hex key a line, the newest first;
``acldt key rotate`` (:func:`rotate_key`) replaces it, atomically and with mode 0600, by a new random
key followed by the one it replaces (only that one: the previous key of a previous rotation is
dropped). docs/security.md, "Key rotation".

A :class:`KeyRing` is what a node signs and checks with: :attr:`KeyRing.current`, read at each use
by every holder (the parameter store, the command gate, the result check, the measurement gate), so
that a key adopted is used by all of them at once. :meth:`KeyRing.candidates` is the current key and,
when the file's newest key differs (the file is re-read when it changed: inode, size, times), that
one too; a node tries them only for a RESET (:func:`command_keys`) and adopts the key the RESET
was authenticated with (:meth:`KeyRing.adopt`, :func:`take_released_key`). The tuner signs
everything with its current key and takes the file's newest at each RESET and when the nodes have
(re)started (:meth:`KeyRing.adopt_newest`).

Pure (it logs only through the logger it is given, :func:`take_released_key`); no message and no
``repr`` shows a key.
"""

from __future__ import annotations

import hmac
import logging
import secrets
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Final

from . import dbc
from .atomic import write_atomic
from .secoc import KEY_BYTES, BenchKeyError, default_key_path, load_keys, resolve_key

__all__ = ["ADOPTED", "KeyRing", "as_ring", "command_keys", "resolve_ring", "rotate_key", "take_released_key"]

#: What a node logs when it takes a rotated key (never the key).
ADOPTED: Final = "took the rotated bench key at RESET; the previous key is no longer accepted"

_RESET: Final = dbc.enum_value("SIM_CTRL", "CMD", "RESET")


def _signature(path: Path) -> tuple[int, ...] | None:
    """What tells a replaced or rewritten file (None: none there). The inode changes at every atomic
    replace, also where times have whole seconds (the UML guest's hostfs view of the host's file)."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_dev, st.st_size, st.st_mtime_ns, st.st_ctime_ns


class KeyRing:
    """The key a node (or the tuner) uses now, and the key file's keys it may move to.

    ``KeyRing(path)`` starts on the file's newest key (:class:`~bus_defs.secoc.BenchKeyError` when
    there is no usable one); ``KeyRing.fixed(key)`` holds one key and no file (tests, the public key
    with ``--insecure-bench-key``).
    """

    def __init__(self, path: Path | None, *, key: bytes | None = None) -> None:
        self.path = None if path is None else Path(path)
        if self.path is None:
            if not key:
                raise ValueError("no bench key given (docs/security.md)")
            self._file_keys: tuple[bytes, ...] = (bytes(key),)
            self._signature: tuple[int, ...] | None = None
        else:
            self._signature = _signature(self.path)
            self._file_keys = load_keys(self.path)
        self._current = bytes(key) if key else self._file_keys[0]
        #: the last reload's refusal (the file was there but unusable: the keys held are kept), or None
        self.reload_error: str | None = None

    @classmethod
    def fixed(cls, key: bytes) -> KeyRing:
        return cls(None, key=key)

    @property
    def current(self) -> bytes:
        """The key every MAC made or checked uses now."""
        return self._current

    @property
    def newest(self) -> bytes:
        """The newest key of the file (re-read if it changed), the current one without a file."""
        self.reload()
        return self._file_keys[0]

    def reload(self) -> bool:
        """Re-read the file if it changed since it was read; True if its keys changed. An unusable
        file (being replaced by hand, too open…) keeps the keys held (:attr:`reload_error`)."""
        if self.path is None:
            return False
        sig = _signature(self.path)
        if sig == self._signature:
            return False
        try:
            keys = load_keys(self.path)
        except BenchKeyError as exc:
            self.reload_error = str(exc)  # names the file and the fault, never a key
            return False
        self._signature, self.reload_error = sig, None
        changed = keys != self._file_keys
        self._file_keys = keys
        return changed

    def candidates(self) -> tuple[bytes, ...]:
        """The keys an authenticated RESET may use: the current one, then the file's newest if it
        is another (after ``acldt key rotate``)."""
        newest = self.newest
        return (self._current,) if hmac.compare_digest(newest, self._current) else (self._current, newest)

    def adopt(self, key: bytes) -> bool:
        """Use ``key`` from now on (True if it is a change); only the current key or one of the file's
        (:class:`ValueError` otherwise). The old key is dropped: nothing made with it verifies any more."""
        if hmac.compare_digest(key, self._current):
            return False
        if not any(hmac.compare_digest(key, k) for k in self._file_keys):
            raise ValueError("a key ring adopts only a key of its file")
        self._current = bytes(key)
        return True

    def adopt_newest(self) -> bool:
        """Use the file's newest key from now on (the tuner's RESET); True if it is a change."""
        return self.adopt(self.newest)

    def __repr__(self) -> str:  # never a key
        where = "no file" if self.path is None else str(self.path)
        return f"KeyRing({where}, {len(self._file_keys)} key(s) in the file)"


def as_ring(key: bytes | KeyRing) -> KeyRing:
    """``key`` as a key ring (bytes: :meth:`KeyRing.fixed`)."""
    return key if isinstance(key, KeyRing) else KeyRing.fixed(key)


def resolve_ring(path: Path | None, *, insecure: bool) -> KeyRing:
    """A node's key ring: the public key only when ``insecure`` (no file, no rotation), else the key
    file ``path`` (default :func:`~bus_defs.secoc.default_key_path`)."""
    if insecure:
        return KeyRing.fixed(resolve_key(None, insecure=True))
    return KeyRing(path if path is not None else default_key_path())


def command_keys(ring: KeyRing) -> Callable[[Mapping], tuple[bytes, ...]]:
    """The keys a node's :class:`~bus_defs.secoc.CommandGate` tries for a SIM_CTRL: the ring's
    candidates for a RESET (the one handshake at which a rotated key is taken), the current key only
    for any other command."""
    return lambda values: ring.candidates() if int(values["CMD"]) == _RESET else (ring.current,)


def take_released_key(ring: KeyRing, key: bytes | None, logger: logging.Logger) -> bool:
    """After a command the node's :class:`~bus_defs.secoc.CommandGate` released with ``key``
    (:attr:`~bus_defs.secoc.CommandGate.last_key`): the ring adopts it (only a RESET may have used
    another key than the current one, :func:`command_keys`); True, and :data:`ADOPTED` logged, if it
    is a change."""
    if key is None or not ring.adopt(key):
        return False
    logger.info(ADOPTED)
    return True


def rotate_key(path: Path) -> None:
    """Replace the key file by a new random key followed by the current one (the previous), mode
    0600, atomically (a reader sees the old file or the new one). :class:`BenchKeyError` when there is
    no usable key to rotate (then nothing is written)."""
    path = Path(path)
    old = load_keys(path)[0]
    write_atomic(path, f"{secrets.token_hex(KEY_BYTES)}\n{old.hex()}\n", encoding="ascii", mode=0o600)
