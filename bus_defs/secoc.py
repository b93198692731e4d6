"""Bus security shared by the nodes, pure: the bench key file, 64-bit MACs, persisted freshness.

The bench key is a per-bench secret in a file outside the repository (:func:`default_key_path`),
made by ``acldt key init`` (:func:`init_key`, mode 0600); :data:`BENCH_KEY` is public and accepted
only on request (:func:`resolve_key`, ``--insecure-bench-key``). :func:`mac64` is the
authenticator of every authenticated message (AUTOSAR SecOC style: HMAC-SHA-256 over a domain,
the freshness value and the data, truncated to 64 bits). :class:`LastFreshness` keeps a receiver's
last accepted freshness value across restarts. docs/security.md.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import os
import secrets
import stat
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Final, Protocol

from .codec import decode
from .cycle_auth import authenticated_bytes, covered
from .database import frame_info
from .errors import BusDefsError
from .freshness import FRESHNESS_MAX, CounterStore, in_window
from .state import state_file

__all__ = ["BENCH_KEY", "CTRL_DOMAIN", "ENV_KEY_FILE", "KEY_BYTES", "MAC_BITS", "RESULT_DOMAIN", "BenchKeyError",
           "AnswerCheck", "CommandGate", "KeySource", "LastFreshness", "PARAM_ACK_DOMAIN",
           "REPORT_DOMAINS", "ReportCheck", "ResultCheck", "authenticated_bytes", "ctrl_mac", "default_key_path",
           "init_key", "key_of", "load_key", "load_keys", "mac64", "mac_equal", "param_ack_mac", "report_mac",
           "resolve_key", "result_mac"]

#: Width of every MAC on the bus.
MAC_BITS: Final = 64

#: Environment variable naming the bench key file (default :func:`default_key_path`).
ENV_KEY_FILE: Final = "ACLDT_BENCH_KEY"
#: The published bench key: not a secret. Accepted only with ``--insecure-bench-key``.
BENCH_KEY: Final = b"acldt-sil bench key (placeholder, not a secret)"
#: Random bytes of a key made by :func:`init_key`.
KEY_BYTES: Final = 32


class BenchKeyError(BusDefsError, ValueError):
    """No usable bench key (missing, unreadable, too open, or the public one)."""


class KeySource(Protocol):
    """Anything with a :attr:`current` key (:class:`bus_defs.keyring.KeyRing`)."""

    @property
    def current(self) -> bytes: ...


def default_key_path(environ: Mapping[str, str] | None = None) -> Path:
    """``$ACLDT_BENCH_KEY`` if set, else ``bench.key`` in the checkout's ``.acldt/`` (or in
    ``$ACLDT_STATE_DIR``), else ``$XDG_CONFIG_HOME/acldt/bench.key`` (:mod:`bus_defs.state`)."""
    return state_file("bench.key", ENV_KEY_FILE, kind="config", environ=environ)


def init_key(path: Path, *, exist_ok: bool = False) -> bool:
    """Write a new random key (hex text) to ``path`` with mode 0600; True if one was written.

    An existing file is never overwritten: :class:`BenchKeyError`, or (``exist_ok``) False after checking
    that it is a usable key."""
    path = Path(path)
    if path.exists():
        if not exist_ok:
            raise BenchKeyError(f"{path} exists; `acldt key rotate` replaces it by a new bench key (the running "
                            "nodes take it at their next RESET)")
        load_key(path)
        return False
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(path, 0o600)
    return True


def load_key(path: Path) -> bytes:
    """The newest key in ``path`` (its first line): refused if missing, readable by group or others,
    short, or public (:func:`load_keys`)."""
    return load_keys(path)[0]


def load_keys(path: Path) -> tuple[bytes, ...]:
    """Every key in ``path``, newest first: one hex key a line (``acldt key rotate`` keeps the
    previous key as the second line, docs/security.md). Refused if missing, readable by group or
    others, or if any line is not hex, is short or is the public key. No message names a key."""
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_bytes()
    except FileNotFoundError:
        raise BenchKeyError(f"no bench key at {path}: create one with `acldt key init` "
                        f"(or name another file with ${ENV_KEY_FILE})") from None
    except OSError as exc:
        raise BenchKeyError(f"bench key {path} cannot be read: {exc.strerror or type(exc).__name__}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise BenchKeyError(f"bench key {path} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): "
                        f"`chmod 600 {path}`")
    lines = [line.strip() for line in text.split(b"\n") if line.strip()]
    if not lines:
        raise BenchKeyError(f"bench key {path} is empty (make one with `acldt key init`)")
    keys = []
    for n, line in enumerate(lines, 1):
        try:
            key = bytes.fromhex(line.decode("ascii"))
        except ValueError:  # UnicodeDecodeError included; neither message is shown (it quotes the text)
            raise BenchKeyError(f"bench key {path}: line {n} is not hex text "
                                "(make one with `acldt key init`)") from None
        if len(key) < 16:
            raise BenchKeyError(f"bench key {path}: line {n} has {len(key)} bytes; at least 16 are needed")
        if hmac.compare_digest(key, BENCH_KEY):
            raise BenchKeyError(f"bench key {path}: line {n} is the published default key")
        keys.append(key)
    return tuple(keys)


def key_of(source: bytes | KeySource) -> bytes:
    """The key to use now of ``source``: the key itself, or a key ring's current key
    (:class:`bus_defs.keyring.KeyRing`), read at each use so that an adopted key is used at once."""
    return source if isinstance(source, bytes | bytearray) else source.current


def resolve_key(path: Path | None, *, insecure: bool) -> bytes:
    """The flight software's key: the public :data:`BENCH_KEY` only when ``insecure``, else the
    key file (``path`` or :func:`default_key_path`)."""
    if insecure:
        return BENCH_KEY
    return load_key(path if path is not None else default_key_path())


def mac64(key: bytes | KeySource, domain: bytes, freshness: int, *data: bytes) -> int:
    """The 64 most significant bits of HMAC-SHA-256(key, domain ‖ 0 ‖ freshness (4 bytes LE) ‖ data…)."""
    message = domain + b"\0" + (freshness & 0xFFFFFFFF).to_bytes(4, "little") + b"".join(data)
    return int.from_bytes(hmac.new(key_of(key), message, hashlib.sha256).digest()[: MAC_BITS // 8], "big")


def mac_equal(a: int, b: int) -> bool:
    """Constant-time comparison of two 64-bit MACs (any out-of-range value is unequal)."""
    if not (0 <= a < 1 << MAC_BITS and 0 <= b < 1 << MAC_BITS):
        return False
    return hmac.compare_digest(a.to_bytes(8, "big"), b.to_bytes(8, "big"))


class LastFreshness:
    """A receiver's last accepted freshness value, in a JSON file (``None``: memory only), written
    atomically before the message it belongs to is acted on (:class:`bus_defs.freshness.CounterStore`)."""

    def __init__(self, path: Path | None) -> None:
        self.store = CounterStore(path, {"freshness": FRESHNESS_MAX}, _freshness_file_damaged)
        self.path = self.store.path
        self.value = self.store.load()["freshness"]

    def accept(self, freshness: int) -> bool:
        """True (and stored) if ``freshness`` is above the last accepted value and at most
        :data:`bus_defs.freshness.FRESHNESS_WINDOW` ahead of it (:func:`bus_defs.freshness.in_window`);
        a value outside the window changes nothing, on disk or here."""
        if not in_window(self.value, freshness):
            return False
        self.store.store({"freshness": freshness})
        self.value = freshness
        return True


def _freshness_file_damaged(path: Path, why: str) -> BenchKeyError:
    return BenchKeyError(f"freshness file {path} {why}; restore it, or remove it together with re-keying the bench")


#: Domains of the control messages' MACs.
CTRL_DOMAIN: Final = b"acldt-sim-ctrl/1"
RESULT_DOMAIN: Final = b"acldt-sim-result/1"


def ctrl_mac(key: bytes, freshness: int, sim_ctrl: bytes) -> int:
    """SIM_CTRL_AUTH.AUTH_MAC of the SIM_CTRL payload ``sim_ctrl`` sent with ``freshness``."""
    return mac64(key, CTRL_DOMAIN, freshness, authenticated_bytes(sim_ctrl))


#: Domains of the 64-bit report authenticators (the frames each covers: the DBC's ``Authenticates``): a
#: run's reports, and the heartbeats (the flight software's bound to its own counter, SEC_STATUS.FRESHNESS;
#: the plant's to the last command it obeyed)
REPORT_DOMAINS: Final = {"SIM_RESULT_AUTH": RESULT_DOMAIN, "FSW_REPORT_AUTH": b"acldt-fsw-report/1",
                         "SEC_STATUS_AUTH": b"acldt-sec-status/2", "STATUS_PLANT_AUTH": b"acldt-plant-status/1"}


def _covered_bytes(name: str, payload: bytes) -> bytes:
    """A frame as a MAC covers it: all 8 bytes without an E2E header (SIM_MAX_ALPHA), else
    :func:`authenticated_bytes`."""
    return bytes(payload) if frame_info(name).data_id is None else authenticated_bytes(payload)


def report_mac(key: bytes, auth_frame: str, start_freshness: int, payloads: Sequence[bytes]) -> int:
    """AUTH_MAC of report authenticator ``auth_frame`` (SIM_RESULT_AUTH, FSW_REPORT_AUTH) over its
    covered frames' ``payloads`` (in DBC order), bound to the run by its START's freshness value."""
    names = covered(auth_frame)
    if len(payloads) != len(names):
        raise ValueError(f"{auth_frame} covers {len(names)} frames ({', '.join(names)}), got {len(payloads)}")
    return mac64(key, REPORT_DOMAINS[auth_frame], start_freshness,
                 *(_covered_bytes(n, p) for n, p in zip(names, payloads, strict=True)))


def result_mac(key: bytes, start_freshness: int, max_alpha: bytes, sim_result: bytes, plant_report: bytes,
               plant_report_2: bytes) -> int:
    """SIM_RESULT_AUTH.AUTH_MAC of a result (SIM_MAX_ALPHA, SIM_RESULT, PLANT_REPORT, PLANT_REPORT_2),
    bound to the run by its START's freshness value."""
    return report_mac(key, "SIM_RESULT_AUTH", start_freshness, (max_alpha, sim_result, plant_report, plant_report_2))


class CommandGate:
    """Holds SIM_CTRL payloads and SIM_CTRL_FV values until a SIM_CTRL_AUTH vouches for one pair;
    releases that command only when the MAC is right and ``consume(freshness)`` accepts the
    freshness value (above the last one and within the window, stored).

    It keeps the last :data:`KEEP` of each, so that a forged SIM_CTRL or SIM_CTRL_FV slipped in
    between the genuine frames cannot hide them: on SIM_CTRL_AUTH the pairs (a SIM_CTRL and an
    FV received after it) are tried newest first. A SIM_CTRL_AUTH that vouches for no pair is
    counted in :attr:`refused` and clears nothing (a forged one does not cancel the genuine command
    whose AUTH follows); an authentic pair whose freshness value is refused (a replay) is counted and
    dropped. When a command is released every other frame held is counted in :attr:`refused` (it was
    not chosen) and forgotten; so is one pushed out of the last :data:`KEEP`. Nothing unauthenticated
    is ever acted on.

    ``keys``: the key, or a callable giving the keys to try for a command's signals (a node's key
    ring: :func:`bus_defs.keyring.command_keys`); :attr:`last_key` is the one the last released
    command was authenticated with.
    """

    #: SIM_CTRL payloads and SIM_CTRL_FV values kept (each)
    KEEP: Final = 4

    def __init__(self, keys: bytes | Callable[[Mapping], Iterable[bytes]], consume: Callable[[int], bool]) -> None:
        self.keys = (lambda _values, key=bytes(keys): (key,)) if isinstance(keys, bytes | bytearray) else keys
        self.consume = consume
        self.last_key: bytes | None = None
        self.refused = 0
        #: the freshness value of the last command released (a run's START binds its result to it)
        self.last_released = 0
        self._seq = 0  # arrival order: an FV pairs only with a SIM_CTRL received before it
        self._ctrls: list[tuple[int, bytes, Mapping]] = []
        self._fvs: list[tuple[int, int]] = []
        #: the MAC of each pair held, computed once: a flood of forged AUTHs costs no HMAC after the first
        self._macs: dict[tuple[int, int, bytes], int] = {}

    def _keep(self, held: list) -> None:
        if len(held) > self.KEEP:
            self.refused += len(held) - self.KEEP  # pushed out: never authenticated
            del held[: -self.KEEP]

    def ctrl(self, payload: bytes, values: Mapping) -> None:
        self._seq += 1
        self._ctrls.append((self._seq, bytes(payload), values))
        self._keep(self._ctrls)

    def freshness(self, value: int) -> None:
        self._seq += 1
        self._fvs.append((self._seq, int(value)))
        self._keep(self._fvs)

    def auth(self, mac: int) -> Mapping | None:
        """The command's signals when authentic and fresh, else None (counted)."""
        for c in reversed(self._ctrls):
            for f in reversed(self._fvs):
                if f[0] < c[0]:
                    break  # the FVs are in arrival order: none further back follows this SIM_CTRL
                key = None
                for k in self.keys(c[2]):  # the current key (a RESET: also a rotated one)
                    pair = (c[0], f[0], k)
                    if pair not in self._macs:
                        self._macs[pair] = ctrl_mac(k, f[1], c[1])
                    if mac_equal(mac, self._macs[pair]):
                        key = k
                        break
                if key is None:
                    continue
                self._ctrls.remove(c)
                self._fvs.remove(f)
                if not self.consume(f[1]):
                    self.refused += 1  # authentic but replayed (or beyond the window): dropped
                    return None
                self.refused += len(self._ctrls) + len(self._fvs)  # held, not chosen
                self._ctrls, self._fvs, self._macs = [], [], {}
                self.last_released, self.last_key = f[1], key
                return c[2]
        self.refused += 1  # vouches for nothing held: forged, or no command pending; what is held stays
        if len(self._macs) > 4 * self.KEEP * self.KEEP:  # forget the pairs no longer held
            held_c, held_f = {c[0] for c in self._ctrls}, {f[0] for f in self._fvs}
            self._macs = {k: m for k, m in self._macs.items() if k[0] in held_c and k[1] in held_f}
        return None


class ReportCheck:
    """Collects the last few payloads of each frame report authenticator ``auth_frame`` covers
    (SIM_RESULT_AUTH: SIM_MAX_ALPHA, SIM_RESULT, PLANT_REPORT, PLANT_REPORT_2; FSW_REPORT_AUTH: the three
    FSW_REPORT frames; the heartbeats' SEC_STATUS_AUTH and STATUS_PLANT_AUTH); :meth:`auth` finds
    the set its MAC vouches for, so that a forged frame slipped in between cannot hide the genuine
    report, bound to the run by ``start_freshness``. The MAC of each set held is computed once: a
    flood of forged authenticators costs compares, not HMACs."""

    KEEP: Final = 4
    key = property(lambda self: key_of(self._key), doc="the key now (a key ring's current one)")

    def __init__(self, key: bytes | KeySource, auth_frame: str = "SIM_RESULT_AUTH") -> None:
        self._key = key
        self.auth_frame = auth_frame
        self.frames = covered(auth_frame)
        #: the covered frame whose FRESHNESS is the freshness value (SEC_STATUS), if any
        self._fresh = next((n for n in self.frames if "FRESHNESS" in frame_info(n).signals), None)
        self.refused = 0
        self.unmatched = 0
        self._kept: dict[str, list[bytes]] = {n: [] for n in self.frames}
        self._macs: dict[tuple, int] = {}

    def add(self, name: str, payload: bytes) -> None:
        store = self._kept[name]
        store.append(bytes(payload))
        del store[: -self.KEEP]

    def _freshness(self, combo: tuple[bytes, ...], given: int | None) -> int:
        if given is not None or self._fresh is None:
            return int(given or 0)
        return int(decode(self._fresh, combo[self.frames.index(self._fresh)])["FRESHNESS"])

    def auth(self, mac: int, start_freshness: int | None = None) -> dict[str, bytes] | None:
        """The payloads (frame name → bytes) authenticated by ``mac``, or None. Counted in :attr:`refused`
        when it vouches for none of a complete set of candidates (a forged report or authenticator);
        an authenticator with no report to check (junk on its identifier, no E2E header to tell) is
        counted in :attr:`unmatched` only. ``start_freshness`` None: the freshness value is the
        covered frame's own FRESHNESS (SEC_STATUS)."""
        if not all(self._kept[n] for n in self.frames):
            self.unmatched += 1
            return None
        key = self.key
        for combo in itertools.product(*(reversed(self._kept[n]) for n in self.frames)):
            fresh = self._freshness(combo, start_freshness)
            memo = (key, fresh, combo)
            if memo not in self._macs:
                self._macs[memo] = report_mac(key, self.auth_frame, fresh, combo)
            if mac_equal(mac, self._macs[memo]):
                self._kept, self._macs = {n: [] for n in self.frames}, {}
                return dict(zip(self.frames, combo, strict=True))
        self.refused += 1
        if len(self._macs) > 4 * self.KEEP ** len(self.frames):  # forget the sets no longer held
            self._macs = {}
        return None


#: Domain of the flight software's answer to a commit (docs/security.md).
PARAM_ACK_DOMAIN: Final = b"acldt-param-ack/1"


def param_ack_mac(key: bytes, commit_freshness: int, param_ack: bytes) -> int:
    """PARAM_ACK_AUTH.AUTH_MAC of the PARAM_ACK answering the commit sent with ``commit_freshness``
    (its reason and table CRC, bound to that commit)."""
    return mac64(key, PARAM_ACK_DOMAIN, commit_freshness, authenticated_bytes(param_ack))


class AnswerCheck:
    """The last few payloads of one frame (PARAM_ACK); :meth:`auth` finds the one a MAC
    vouches for (``mac_of(payload)``), so that a forged frame before the genuine one hides nothing."""

    KEEP: Final = 4

    def __init__(self) -> None:
        self.kept: list[bytes] = []
        self.refused = 0

    def add(self, payload: bytes) -> None:
        self.kept.append(bytes(payload))
        del self.kept[: -self.KEEP]

    def auth(self, mac: int, mac_of: Callable[[bytes], int]) -> bytes | None:
        for payload in reversed(self.kept):
            if mac_equal(mac, mac_of(payload)):
                self.kept.remove(payload)
                return payload
        self.refused += 1
        return None


#: The plant's result check (SIM_RESULT_AUTH).
ResultCheck = ReportCheck
