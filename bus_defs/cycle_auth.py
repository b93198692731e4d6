"""Authenticated cyclic data, pure: one authenticator frame per sender, group and cycle (SecOC style).

Which frame authenticates which is the DBC's (attribute ``Authenticates`` of each authenticator frame,
the covered frames in MAC order): SENSORS_AUTH covers SENSORS_IMU and SENSORS_NOZ, ACT_AUTH covers
ACT_CMD, TRUTH_AUTH the nine TRUTH frames, FSW_TLM_AUTH the six FSW_TLM frames (and FSW_TLM_MEAS when
its ``MEAS`` bit is set). The sender sends a cycle's covered frames, then their authenticator:

    AUTH_MAC = the 32 most significant bits of HMAC-SHA-256(key,
               domain ‖ 0 ‖ run freshness (4 bytes LE) ‖ k mod 2¹⁶ (2 bytes LE) ‖ flags (1 byte) ‖
               each covered frame's bytes 1..7 with the E2E counter nibble zeroed, in MAC order)

with ``domain`` = ``"acldt-cycle/1/" + the authenticator's name`` (so no authenticator is valid as
another's, and none as a command's or a result's), the run freshness the freshness value of the run's
START (both nodes act on START only when it is authentic and fresh, so a frame of another run never
verifies) and the cycle k (so a frame of another cycle never verifies either). docs/security.md.

The receiver's :class:`CycleVerifier` keeps, per cycle and covered frame, up to :data:`KEEP` distinct
payloads (a second, different payload for the same frame and cycle is a *conflict*: counted); on the
authenticator it tries the combinations (at most :data:`TRY_BUDGET` MACs) and releases the set the MAC
vouches for — so a forged frame that arrived first is dropped and the genuine one still used. A
failed authenticator (no combination verifies) is counted and the candidates are kept for the genuine
one. Nothing of the receiver's state (E2E counters, the cycle it expects) advances before a release.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import itertools
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Final

from .codec import decode
from .database import CYCLE_TAG_SIGNAL, counter_modulus, frame_id, frame_names, message

__all__ = ["AUTHENTICATES", "CYCLE_MAC_BITS", "KEEP", "OPTIONAL", "RECENT", "TRY_BUDGET", "AuthCounters", "CycleSigner",
           "CycleVerifier", "authenticated_bytes", "authenticated_frames", "authenticator_of", "covered",
           "mac_covered_frames", "merged", "saturated"]

#: The DBC attribute of an authenticator frame: the frames it covers, in MAC order.
AUTHENTICATES: Final = "Authenticates"
#: Width of a cyclic authenticator's MAC (AUTH_MAC of SENSORS_AUTH, ACT_AUTH, TRUTH_AUTH, FSW_TLM_AUTH).
CYCLE_MAC_BITS: Final = 32
#: Distinct payloads kept per frame and cycle (more: dropped, and counted as conflicts).
KEEP: Final = 4
#: MACs tried at most for one authenticator frame (the combinations of the candidates).
TRY_BUDGET: Final = 64
#: Covered frames that are present only when the authenticator's flag says so (bit 0: FSW_TLM_MEAS).
OPTIONAL: Final = {"FSW_TLM_AUTH": ("FSW_TLM_MEAS",)}
#: Cycles with candidates kept at most (older ones are dropped: their authenticator is overdue).
_PENDING_CYCLES: Final = 4
#: Released contents remembered per frame (a verbatim replay of one of them is a replay, not a conflict).
RECENT: Final = 32


@functools.cache
def _attribute_table() -> dict[str, tuple[str, ...]]:
    table = {}
    for name in frame_names():
        attr = (message(name).dbc.attributes or {}).get(AUTHENTICATES)  # type: ignore[union-attr]
        if attr is not None and str(attr.value).strip():
            table[name] = tuple(str(attr.value).split())
    return table


def covered(auth_frame: str) -> tuple[str, ...]:
    """The frames authenticator ``auth_frame`` covers, in MAC order (the DBC's ``Authenticates``)."""
    try:
        return _attribute_table()[auth_frame]
    except KeyError:
        raise KeyError(f"{auth_frame} authenticates no frame (DBC attribute {AUTHENTICATES})") from None


def authenticator_of(frame: str) -> str | None:
    """The authenticator frame that covers ``frame``, or None (a frame no MAC covers)."""
    return next((a for a, names in _attribute_table().items() if frame in names), None)


@functools.cache
def mac_covered_frames() -> frozenset[str]:
    """Every frame some MAC covers: their E2E counters are checked only after authentication."""
    return frozenset(n for names in _attribute_table().values() for n in names)


@functools.cache
def authenticated_frames() -> frozenset[str]:
    """Every frame a MAC decides on: the covered ones and the authenticators themselves. Their E2E
    counters advance only after authentication (:meth:`bus_defs.receive.Receiver.confirm`), never on
    receipt: a forged frame with the expected counter must not make the genuine one a "repeat"."""
    return mac_covered_frames() | frozenset(_attribute_table())


def authenticated_bytes(payload: bytes) -> bytes:
    """What a MAC covers of an E2E-protected frame: bytes 1..7 with the E2E counter nibble zeroed
    (the CRC and the counter are E2E's, re-stamped freely; everything else is covered)."""
    return bytes([payload[1] & 0xF0]) + bytes(payload[2:8])



class CycleSigner:
    """The MAC of one authenticator frame (``auth_frame``) under ``key``; :meth:`mac` of a cycle."""

    def __init__(self, key: bytes | Any, auth_frame: str) -> None:
        self.auth_frame = auth_frame
        self.frames = covered(auth_frame)
        self.optional = OPTIONAL.get(auth_frame, ())
        #: the authenticator's cycle field (CYCLE, or ACT_AUTH's CYCLE_ECHO as ACT_CMD names it)
        self.cycle_signal = next(s.name for s in message(auth_frame).signals if s.name in ("CYCLE", "CYCLE_ECHO"))
        self._source = key  # the key, or a key ring (its current key, read at each MAC: a RESET may rotate it)
        self._key: bytes | None = None
        self._base: Any = None

    def _keyed(self) -> Any:
        """The HMAC keyed with the current key (made again only when the key changed)."""
        key = self._source if isinstance(self._source, bytes | bytearray) else self._source.current
        if self._key is None or key != self._key:
            self._key = key
            self._base = hmac.new(key, b"acldt-cycle/1/" + self.auth_frame.encode() + b"\0", hashlib.sha256)
        return self._base

    def names(self, flags: int = 0) -> tuple[str, ...]:
        """The frames covered with ``flags`` (bit 0: the optional frames present)."""
        if flags & 1 or not self.optional:
            return self.frames
        return tuple(n for n in self.frames if n not in self.optional)

    def mac(self, run_freshness: int, cycle: int, payloads: Sequence[bytes], flags: int = 0) -> int:
        """AUTH_MAC of cycle ``cycle``'s covered frames ``payloads`` (in :meth:`names` order)."""
        h = self._keyed().copy()
        h.update((run_freshness & 0xFFFFFFFF).to_bytes(4, "little") + (cycle & 0xFFFF).to_bytes(2, "little")
                 + bytes([flags & 0xFF]))
        for p in payloads:
            h.update(authenticated_bytes(p))
        return int.from_bytes(h.digest()[: CYCLE_MAC_BITS // 8], "big")


@dataclass(slots=True)
class AuthCounters:
    """What a verifier saw in one run (exact; saturated on the wire).

    :ivar verified: cycles released (their authenticator verified).
    :ivar auth_fail: authenticator frames that verified no candidate set (forged, or its frames lost).
    :ivar conflicts: frames with a second, different payload for the same frame and cycle.
    :ivar dropped: candidates beyond :data:`KEEP` for one frame and cycle, or of a cycle dropped
        unverified (its authenticator never came).
    :ivar ctr_jumps: released frames whose E2E counter skipped values (:meth:`CycleVerifier.jump`).
    :ivar replayed: frames and authenticators of a cycle already released (dropped), and candidates with
        the very content of a frame released in the last :data:`RECENT` cycles (kept: a tagged frame's
        value may repeat; a replay of authenticated traffic, never a conflict: the MAC decides).
    """

    verified: int = 0
    auth_fail: int = 0
    conflicts: int = 0
    dropped: int = 0
    ctr_jumps: int = 0
    replayed: int = 0

    @property
    def attacked(self) -> bool:
        """Whether anything seen can only be an attack (or a fault) on the bus."""
        return bool(self.auth_fail or self.conflicts or self.dropped)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def merged(*counters: AuthCounters) -> AuthCounters:
    """The sum of several verifiers' counters (one receiver checking several authenticators)."""
    return AuthCounters(**{f.name: sum(getattr(c, f.name) for c in counters) for f in fields(AuthCounters)})


class CycleVerifier:
    """The receiver side of one authenticator frame: candidates per cycle, released on a right MAC.

    ``start(run_freshness)`` at each run's START; ``frame(name, cycle, payload)`` for every covered
    frame that passed the CRC and the node's cycle gate; ``auth(cycle, mac, flags)`` for the
    authenticator frame: the released payloads (name → payload) or None (counted).
    """

    def __init__(self, key: bytes | Any, auth_frame: str) -> None:
        self.signer = CycleSigner(key, auth_frame)
        self.auth_frame = auth_frame
        #: the modulus of the covered frames' CYCLE_TAG (the cycle's low bits), if any carries one
        self._tag_mod = next((counter_modulus(n, CYCLE_TAG_SIGNAL) for n in self.signer.frames
                              if any(s.name == CYCLE_TAG_SIGNAL for s in message(n).signals)), None)
        self.start(0)

    def start(self, run_freshness: int) -> None:
        """A new run bound to ``run_freshness``: no candidates, counters from zero."""
        self.run_freshness = run_freshness
        self.counters = AuthCounters()
        self._pending = {}
        self.last_released: int | None = None
        self._recent: dict[str, deque[bytes]] = {}

    def is_new(self, cycle: int) -> bool:
        """Whether ``cycle`` is after the last one released (in the 16-bit cycle's half range)."""
        return self.last_released is None or 0 < ((cycle - self.last_released) & 0xFFFF) < 0x8000

    def frame(self, name: str, cycle: int, payload: bytes) -> None:
        """A covered frame of ``cycle`` (CRC good, gate passed): a candidate until the authenticator."""
        cycle &= 0xFFFF
        content = authenticated_bytes(payload)
        if not self.is_new(cycle):
            self.counters.replayed += 1  # a cycle already released: the MAC would refuse it, no conflict
            return
        recent = self._recent.get(name, ())
        slot = self._pending.get(cycle)
        if slot is None:
            if len(self._pending) >= _PENDING_CYCLES:  # the oldest cycle's authenticator never came
                oldest = next(iter(self._pending))
                self.counters.dropped += sum(len(v) for v in self._pending.pop(oldest).values())
            slot = self._pending[cycle] = {}
        kept = slot.setdefault(name, [])
        if any(authenticated_bytes(p) == content for p in kept):
            return  # the same content (a re-send, or a replay re-stamped): nothing new
        if content in recent:
            self.counters.replayed += 1  # a content released before (a replay, or a value that repeats)
        elif any(authenticated_bytes(p) not in recent for p in kept):
            self.counters.conflicts += 1  # two new contents for one frame and cycle: one is forged
        if len(kept) >= KEEP:
            self.counters.dropped += 1
            return
        kept.append(bytes(payload))

    def offer(self, name: str, values: Mapping[str, Any], payload: bytes) -> None:
        """A covered frame by its signals: one with the whole cycle (``CYCLE``, ``CYCLE_ECHO``) is a
        candidate of that cycle (:meth:`frame`); one with only its low bits (``CYCLE_TAG``: the rest of
        a set whose first frame has the cycle) a candidate of each cycle with candidates held and those
        low bits. A tagged frame of no such cycle (its set's first frame not seen: a forgery sent ahead,
        a lost frame) is not of a cycle being sent, and ignored, as the nodes' cycle gates do."""
        if CYCLE_TAG_SIGNAL not in values:
            self.frame(name, int(values[self.signer.cycle_signal]), payload)
            return
        tag = int(values[CYCLE_TAG_SIGNAL])
        for cycle in [c for c in self._pending if self._tag_mod and c % self._tag_mod == tag]:
            self.frame(name, cycle, payload)

    def auth(self, cycle: int, mac: int, flags: int = 0) -> dict[str, bytes] | None:
        """The payloads of ``cycle`` that ``mac`` vouches for (the cycle then forgotten), or None."""
        cycle &= 0xFFFF
        if not self.is_new(cycle):
            self.counters.replayed += 1  # an authenticator of a cycle already released
            return None
        slot = self._pending.get(cycle, {})
        names = self.signer.names(flags)
        if all(n in slot for n in names):
            sign = self.signer.mac
            for tried, combo in enumerate(itertools.product(*(reversed(slot[n]) for n in names))):
                if tried >= TRY_BUDGET:
                    break
                if 0 <= mac < 1 << CYCLE_MAC_BITS and hmac.compare_digest(
                        sign(self.run_freshness, cycle, combo, flags).to_bytes(4, "big"), mac.to_bytes(4, "big")):
                    for old in [c for c in self._pending if not 0 < ((c - cycle) & 0xFFFF) < 0x8000]:
                        del self._pending[old]  # this cycle and any before it: done
                    self.counters.verified += 1
                    self.last_released = cycle
                    for n, p in zip(names, combo, strict=True):
                        self._recent.setdefault(n, deque(maxlen=RECENT)).append(authenticated_bytes(p))
                    return dict(zip(names, combo, strict=True))
        self.counters.auth_fail += 1
        return None

    def release(self, cycle: int, mac: int, confirm: Callable[[int, bytes], int],
                flags: int = 0) -> dict[str, tuple[bytes, Mapping]] | None:
        """:meth:`auth`, then each released frame's E2E counter checked (``confirm(frame id, payload)``
        → frames lost: :meth:`jump`) and its signals decoded: name → (payload, values); or None."""
        released = self.auth(cycle, mac, flags)
        if released is None:
            return None
        out = {}
        for name, payload in released.items():
            self.jump(confirm(frame_id(name), payload))
            out[name] = (payload, decode(name, payload))
        return out

    def jump(self, lost: int) -> None:
        """A released frame's E2E counter skipped ``lost`` values (frames lost: a fault on the bus)."""
        if lost:
            self.counters.ctr_jumps += 1


def saturated(counters: AuthCounters | Mapping[str, int], top: int = 255) -> dict[str, int]:
    """The counters as 8-bit wire fields (AUTH_FAIL, CONFLICTS, CTR_JUMPS), saturating at ``top``.
    ``dropped`` goes on the wire with the conflicts (both are frames beyond the genuine one)."""
    c = counters.as_dict() if isinstance(counters, AuthCounters) else dict(counters)
    return {"AUTH_FAIL": min(c["auth_fail"], top), "CONFLICTS": min(c["conflicts"] + c["dropped"], top),
            "CTR_JUMPS": min(c["ctr_jumps"], top)}
