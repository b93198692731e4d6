"""Authentication of a parameter commit, SecOC style: the bench key, the MAC, the key file.

A commit is two frames (docs/security.md): PARAM_COMMIT (PARAM_COUNT, ROLLBACK, TABLE_VERSION,
FRESHNESS) then PARAM_AUTH (AUTH_MAC). ``AUTH_MAC`` is the 64 most significant bits of

    HMAC-SHA-256(key, "acldt-param-commit/2" ‖ FRESHNESS ‖ TABLE_VERSION ‖ PARAM_COUNT ‖ ROLLBACK
                      ‖ the staged values)

with FRESHNESS 4 bytes, TABLE_VERSION 2 bytes (both little endian), PARAM_COUNT and ROLLBACK 1 byte
each, and the staged values as bytes 4..7 of their PARAM_SET frames (IEEE-754 binary32 little
endian) in index order: the MAC covers the freshness value, the complete staged table and its
version (AUTOSAR SecOC: authenticator over data ‖ freshness value, truncated MAC; here 64 bits).

The key is a per-bench secret in a file outside the repository (:func:`default_key_path`), created
by ``acldt key init`` (:func:`init_key`, mode 0600). :data:`BENCH_KEY` is public: the flight software
refuses it unless started with ``--insecure-bench-key`` (:func:`resolve_key`).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Final

from .errors import ParamError

__all__ = ["BENCH_KEY", "DOMAIN", "ENV_KEY_FILE", "KEY_BYTES", "MAC_BITS", "BenchKeyError", "commit_mac",
           "default_key_path", "init_key", "load_key", "resolve_key", "staged_bytes"]

#: Environment variable naming the bench key file (default :func:`default_key_path`).
ENV_KEY_FILE: Final = "ACLDT_BENCH_KEY"
#: The published bench key: not a secret. Accepted only with ``--insecure-bench-key``.
BENCH_KEY: Final = b"acldt-sil bench key (placeholder, not a secret)"
#: Width of PARAM_AUTH.AUTH_MAC.
MAC_BITS: Final = 64
#: Random bytes of a key made by :func:`init_key`.
KEY_BYTES: Final = 32
#: Domain separation of the commit MAC (the protocol's version).
DOMAIN: Final = b"acldt-param-commit/2"


class BenchKeyError(ParamError):
    """No usable bench key (missing, unreadable, too open, or the public one)."""


def default_key_path(environ: Mapping[str, str] | None = None) -> Path:
    """``$ACLDT_BENCH_KEY`` if set, else ``$XDG_CONFIG_HOME/acldt/bench.key`` (``~/.config/...``)."""
    env = os.environ if environ is None else environ
    if env.get(ENV_KEY_FILE):
        return Path(env[ENV_KEY_FILE])
    base = Path(env["XDG_CONFIG_HOME"]) if env.get("XDG_CONFIG_HOME") else Path.home() / ".config"
    return base / "acldt" / "bench.key"


def init_key(path: Path, *, exist_ok: bool = False) -> bool:
    """Write a new random key (hex text) to ``path`` with mode 0600; True if one was written.

    An existing file is never overwritten: :class:`BenchKeyError`, or (``exist_ok``) False after checking
    that it is a usable key."""
    path = Path(path)
    if path.exists():
        if not exist_ok:
            raise BenchKeyError(f"{path} exists; remove it first to make a new bench key (every tuner and "
                            "flight software of this bench must then use the new one)")
        load_key(path)
        return False
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(path, 0o600)
    return True


def load_key(path: Path) -> bytes:
    """The key in ``path``: refused if missing, readable by group or others, short, or public."""
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        raise BenchKeyError(f"no bench key at {path}: create one with `acldt key init` "
                        f"(or name another file with ${ENV_KEY_FILE})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BenchKeyError(f"bench key {path} cannot be read: {exc}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise BenchKeyError(f"bench key {path} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): "
                        f"`chmod 600 {path}`")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise BenchKeyError(f"bench key {path} is not hex text (make one with `acldt key init`)") from None
    if len(key) < 16:
        raise BenchKeyError(f"bench key {path} has {len(key)} bytes; at least 16 are needed")
    if hmac.compare_digest(key, BENCH_KEY):
        raise BenchKeyError(f"bench key {path} is the published default key")
    return key


def resolve_key(path: Path | None, *, insecure: bool) -> bytes:
    """The flight software's key: the public :data:`BENCH_KEY` only when ``insecure``, else the
    key file (``path`` or :func:`default_key_path`)."""
    if insecure:
        return BENCH_KEY
    return load_key(path if path is not None else default_key_path())


def staged_bytes(values: Sequence[float]) -> bytes:
    """The values as the PARAM_SET frames carry them: binary32 little endian, index order."""
    return b"".join(struct.pack("<f", float(v)) for v in values)


def commit_mac(key: bytes, *, freshness: int, version: int, count: int, rollback: bool,
               values: Sequence[float]) -> int:
    """The 64-bit AUTH_MAC of a commit (see the module doc)."""
    message = (DOMAIN + struct.pack("<IHBB", freshness & 0xFFFFFFFF, version & 0xFFFF, count & 0xFF,
                                     int(bool(rollback))) + staged_bytes(values))
    digest = hmac.new(key, message, hashlib.sha256).digest()
    return int.from_bytes(digest[: MAC_BITS // 8], "big")
