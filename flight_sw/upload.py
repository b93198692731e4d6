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
import struct
from collections.abc import Sequence
from typing import Final

from bus_defs.secoc import (
    BENCH_KEY,
    ENV_KEY_FILE,
    KEY_BYTES,
    MAC_BITS,
    BenchKeyError,
    default_key_path,
    init_key,
    load_key,
    resolve_key,
)

__all__ = ["BENCH_KEY", "DOMAIN", "ENV_KEY_FILE", "KEY_BYTES", "MAC_BITS", "BenchKeyError", "commit_mac",
           "default_key_path", "init_key", "load_key", "resolve_key", "staged_bytes"]  # key: bus_defs.secoc

#: Domain separation of the commit MAC (the protocol's version).
DOMAIN: Final = b"acldt-param-commit/2"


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
