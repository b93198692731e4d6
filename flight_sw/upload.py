"""Authentication of a parameter commit (PARAM_COMMIT.AUTH_MAC): a bench placeholder, not security.

The 24-bit ``AUTH_MAC`` of PARAM_COMMIT is the 24 most significant bits of

    HMAC-SHA-256(key, PARAM_TXN ‖ PARAM_COUNT ‖ TABLE_CRC)

over 6 bytes: the staged transaction id (1 byte, the id carried by the PARAM_SETs of the upload, the
freshness value), the parameter count (1 byte) and the table CRC-32 (4 bytes, little endian), in the
style of an AUTOSAR SecOC truncated MAC. The key comes from configuration: the environment variable
``ACLDT_PARAM_KEY`` (text, UTF-8) or, if unset, :data:`BENCH_KEY`, a published bench key.

This only shows that the protocol has an authentication step with a defined NACK
(NOT_AUTHENTICATED); a published key, an 8-bit freshness value and 24 bits of MAC protect nothing
against an attacker on the bus.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from collections.abc import Mapping
from typing import Final

__all__ = ["BENCH_KEY", "ENV_KEY", "MAC_BITS", "commit_mac", "key_from_env"]

#: Environment variable holding the commit key (text).
ENV_KEY: Final = "ACLDT_PARAM_KEY"
#: The default key of the bench: public, a placeholder.
BENCH_KEY: Final = b"acldt-sil bench key (placeholder, not a secret)"
#: Width of PARAM_COMMIT.AUTH_MAC.
MAC_BITS: Final = 24


def key_from_env(environ: Mapping[str, str] | None = None) -> bytes:
    """The commit key: ``$ACLDT_PARAM_KEY`` (UTF-8) if set and non-empty, else :data:`BENCH_KEY`."""
    env = os.environ if environ is None else environ
    text = env.get(ENV_KEY)
    return text.encode() if text else BENCH_KEY


def commit_mac(key: bytes, txn: int, count: int, table_crc: int) -> int:
    """The 24-bit AUTH_MAC of a commit of ``count`` parameters with ``table_crc`` in transaction ``txn``."""
    message = bytes([txn & 0xFF, count & 0xFF]) + (table_crc & 0xFFFFFFFF).to_bytes(4, "little")
    digest = hmac.new(key, message, hashlib.sha256).digest()
    return int.from_bytes(digest[: MAC_BITS // 8], "big")
