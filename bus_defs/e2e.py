"""End-to-end (E2E) protection of frames: AUTOSAR E2E profile 2, bit-identical to cantools'.

Layout of a protected frame (classic CAN, 8 data bytes, Intel byte order):

* byte 0 — CRC-8/AUTOSAR (polynomial 0x2F, initial value 0xFF, final XOR 0xFF) over bytes 1..7
  followed by one data-ID byte, table-driven here and equal to
  :func:`cantools.autosar.end_to_end.compute_profile2_crc` (the reference in the tests);
* byte 1, bits 0..3 — the sequence counter, incremented by one on every transmission of that frame
  and wrapping 15 → 0.

The data ID of a frame is the DBC message attribute ``E2EDataID`` (an 8-bit value, unique per
frame). AUTOSAR profile 2 allows one data ID per counter value (a 16-entry ``DataIDList``); this bus
uses the same data ID for all sixteen counter values, which is what cantools does when it is given
a plain integer. The data ID never travels on the bus: it makes a frame that was sent under another
identifier (or by a sender using another DBC) fail the CRC check (masquerade detection).

The receiver side is :class:`CounterChecker`: it keeps the last counter value per frame and
classifies each new frame as ok, repeated, lost(n) or CRC error, following the profile 2 receive
state machine (without its resynchronisation thresholds: every frame with a good CRC and a new
counter is accepted, and the number of frames lost is reported).

This module knows frames only as cantools :class:`~cantools.database.can.Message` objects or plain
data IDs; it knows no frame names.
"""

from __future__ import annotations

import enum
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Final

from cantools.database.can import Message

__all__ = [
    "COUNTER_MODULO",
    "DATA_ID_ATTRIBUTE",
    "CounterChecker",
    "E2EResult",
    "E2EStatus",
    "compute_crc",
    "counter_of",
    "data_id_of",
    "protect",
    "verify_crc",
]

#: DBC message attribute holding the 8-bit E2E data ID; frames without it are not protected.
DATA_ID_ATTRIBUTE: Final = "E2EDataID"
#: The profile 2 counter is 4 bits wide.
COUNTER_MODULO: Final = 16
_CRC_BYTE: Final = 0
_COUNTER_BYTE: Final = 1
_COUNTER_MASK: Final = 0x0F
_MIN_LENGTH: Final = 2


def data_id_of(message: Message) -> int | None:
    """Return the E2E data ID of a DBC message, or ``None`` when the frame is not E2E protected.

    :param message: a message of a database loaded from a DBC file.
    """
    dbc = message.dbc
    if dbc is None:
        return None
    attribute = dbc.attributes.get(DATA_ID_ATTRIBUTE)
    if attribute is None:
        return None
    return int(attribute.value)


def counter_of(payload: bytes) -> int:
    """Return the sequence counter of a protected payload (low nibble of byte 1)."""
    return payload[_COUNTER_BYTE] & _COUNTER_MASK


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: CRC-8/AUTOSAR (polynomial 0x2F, not reflected), one entry per byte value: the table-driven form
#: of ``cantools.autosar.end_to_end.compute_profile2_crc`` (crccheck's ``Crc8Autosar``, bit by bit),
#: held equal to it over every data ID and random payloads by tests/test_e2e.py.
_CRC8_TABLE: Final = _crc8_table(0x2F)


def compute_crc(payload: bytes, data_id: int) -> int:
    """Return the profile 2 CRC of ``payload`` (bytes 1.. of it) for ``data_id``: CRC-8/AUTOSAR
    (initial value 0xFF, final XOR 0xFF) over bytes 1..n−1 followed by the data-ID byte.

    :raises ValueError: if the payload is shorter than two bytes or the data ID is not 8 bits.
    """
    if not 0 <= data_id <= 0xFF:
        raise ValueError(f"E2E data ID must be 0..255, got {data_id}")
    if len(payload) < _MIN_LENGTH:
        raise ValueError(f"E2E profile 2 needs at least {_MIN_LENGTH} bytes, got {len(payload)}")
    table = _CRC8_TABLE
    crc = 0xFF
    for byte in payload[1:]:
        crc = table[crc ^ byte]
    return table[crc ^ data_id] ^ 0xFF


def protect(payload: bytes, data_id: int, counter: int) -> bytes:
    """Return ``payload`` with the counter written into byte 1 and the CRC into byte 0.

    The high nibble of byte 1 and bytes 2.. are left as they are (they belong to the signals).

    :param payload: the encoded frame (byte 0 and the low nibble of byte 1 are overwritten).
    :param data_id: the frame's 8-bit data ID.
    :param counter: the sequence counter; only its value modulo 16 is used.
    """
    data = bytearray(payload)
    if len(data) < _MIN_LENGTH:
        raise ValueError(f"E2E profile 2 needs at least {_MIN_LENGTH} bytes, got {len(data)}")
    data[_COUNTER_BYTE] = (data[_COUNTER_BYTE] & ~_COUNTER_MASK & 0xFF) | (counter % COUNTER_MODULO)
    data[_CRC_BYTE] = compute_crc(bytes(data), data_id)
    return bytes(data)


def verify_crc(payload: bytes, data_id: int) -> bool:
    """Return whether byte 0 of ``payload`` is the profile 2 CRC of the rest for ``data_id``."""
    if len(payload) < _MIN_LENGTH:
        return False
    return compute_crc(payload, data_id) == payload[0]


class E2EStatus(enum.Enum):
    """Receiver-side classification of one protected frame."""

    #: CRC good, counter = previous + 1 (or the first frame seen).
    OK = "ok"
    #: CRC good, counter = previous + n with n ≥ 2: n − 1 frames were lost; the data is fresh.
    LOST = "lost"
    #: CRC good, counter equal to the previous one: a repeated (stale) frame; drop the data.
    REPEATED = "repeated"
    #: CRC wrong: corrupted or masqueraded frame; drop the data, the counter history is unchanged.
    CRC_ERROR = "crc_error"


@dataclass(frozen=True, slots=True)
class E2EResult:
    """The outcome of :meth:`CounterChecker.check`.

    :ivar status: the classification.
    :ivar counter: the frame's counter value (0..15).
    :ivar lost: number of frames missing before this one (> 0 only with :attr:`E2EStatus.LOST`).
    """

    status: E2EStatus
    counter: int
    lost: int = 0

    @property
    def accepted(self) -> bool:
        """Whether the frame's data may be used (ok, or fresh after a gap)."""
        return self.status in (E2EStatus.OK, E2EStatus.LOST)


class CounterChecker:
    """Track the last good counter of each frame and classify new frames.

    A counter jump of n (n = 2..15, modulo 16) reports n − 1 frames lost; a jump of 0 is a repeat.
    More than 15 consecutive losses alias to a smaller number: that is inherent to a 4-bit counter
    and is caught by the receivers' staleness timeouts. Keys are whatever identifies a frame to
    the caller (frame name or identifier).
    """

    def __init__(self) -> None:
        self._last: dict[Hashable, int] = {}

    def check(self, key: Hashable, payload: bytes, data_id: int) -> E2EResult:
        """Check one received payload of the frame ``key`` protected with ``data_id``."""
        if len(payload) < _MIN_LENGTH:
            return E2EResult(E2EStatus.CRC_ERROR, 0)
        counter = counter_of(payload)
        if not verify_crc(payload, data_id):
            return E2EResult(E2EStatus.CRC_ERROR, counter)
        last = self._last.get(key)
        if last is None:
            self._last[key] = counter
            return E2EResult(E2EStatus.OK, counter)
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            return E2EResult(E2EStatus.REPEATED, counter)
        self._last[key] = counter
        if delta == 1:
            return E2EResult(E2EStatus.OK, counter)
        return E2EResult(E2EStatus.LOST, counter, lost=delta - 1)

    def last_counter(self, key: Hashable) -> int | None:
        """The last accepted counter of ``key``, or ``None`` if none was seen."""
        return self._last.get(key)

    def reset(self, key: Hashable | None = None) -> None:
        """Forget the history of one frame (or of all frames): the next frame is accepted as first."""
        if key is None:
            self._last.clear()
        else:
            self._last.pop(key, None)
