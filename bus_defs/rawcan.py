"""The bus hot path: classic CAN frames through the SocketCAN socket python-can opened.

python-can stays the API that opens a bus, sets its kernel filters and serves loggers and tools;
a node's per-cycle frames go through :class:`FrameIO` instead of ``bus.send``/``bus.recv``. In the
User-Mode Linux guest every system call costs ~30 µs (a clock read included: the guest has no
vDSO) and python-can spends ~220 µs per frame on each side (``select`` before every ``send`` and
``recv``, ``recvmsg`` with the timestamp, a :class:`can.Message`, debug logging); here a send is one
``send`` and a receive one ``recv`` (docs/bus.md, "The fast path").

* On a SocketCAN bus (``bus.socket`` is an ``AF_CAN`` socket) frames are the kernel's
  ``struct can_frame`` (16 bytes); a cycle's frames go out in one ``sendmmsg`` (:meth:`FrameIO.batch`).
  A long wait blocks in the kernel with ``SO_RCVTIMEO`` (set only when the wanted timeout changes):
  one system call, not ``select`` + ``recv``; a short (timed) wait is ``select`` + a non-blocking
  ``recv`` (``SO_RCVTIMEO`` counts in jiffies).
  Receive timestamps are the kernel's (``SO_TIMESTAMPNS``, wall time, as python-can's) for a node
  that asks for them (``timestamps=True``: ``recvmsg``, ~35 µs more a frame in the guest); others
  get ``timestamp`` 0.0.
* On any other python-can bus (``virtual`` in unit tests) it falls back to ``bus.send``/``bus.recv``
  with the same results.

A received frame is a :class:`RawFrame`, which has the attributes :meth:`bus_defs.receive.Receiver.check`
reads from a :class:`can.Message`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import struct
from collections.abc import Iterable, Iterator
from typing import Final

import can

__all__ = ["COARSE_S", "CAN_EFF_FLAG", "CAN_ERR_FLAG", "CAN_FRAME", "CAN_RTR_FLAG", "FrameIO", "MultiRecv",
           "RawFrame", "control_of", "exact_filters", "pack_filters", "raw_socket", "timestamp_of"]

#: linux/can.h: flags in the 32-bit ``can_id`` of ``struct can_frame`` and of a filter
CAN_EFF_FLAG: Final = 0x80000000
CAN_RTR_FLAG: Final = 0x40000000
CAN_ERR_FLAG: Final = 0x20000000
_EFF_MASK: Final = 0x1FFFFFFF
_SFF_MASK: Final = 0x7FF
#: ``struct can_frame``: can_id, len, 3 padding/reserved bytes, 8 data bytes (CAN_MTU = 16)
CAN_FRAME: Final = struct.Struct("=IB3x8s")
_CAN_MTU: Final = 16
_CANFD_MTU: Final = 72
_SOL_CAN_RAW: Final = getattr(socket, "SOL_CAN_RAW", 101)
_CAN_RAW_FILTER: Final = getattr(socket, "CAN_RAW_FILTER", 1)
_TIMEVAL: Final = struct.Struct("@ll")
#: waits at least this long block in one ``recv`` (coarse: jiffies); shorter ones use ``select``
COARSE_S: Final = 0.05
_TIMESPEC: Final = struct.Struct("@ll")
_SO_TIMESTAMPNS: Final = getattr(socket, "SO_TIMESTAMPNS", 35)
_ANC_SIZE: Final = socket.CMSG_SPACE(_TIMESPEC.size)
#: ``struct cmsghdr``: cmsg_len (size_t), cmsg_level, cmsg_type (int)
_CMSG_HEAD: Final = struct.Struct("@Nii")


def exact_filters(ids: Iterable[int]) -> list[dict]:
    """python-can ``can_filters`` matching exactly these 11-bit identifiers, data frames only: the
    29-bit and remote flags are in the mask, so 29-bit and remote frames never match."""
    return [{"can_id": int(i), "can_mask": _SFF_MASK | CAN_RTR_FLAG, "extended": False} for i in ids]


def pack_filters(ids: Iterable[int]) -> bytes:
    """The ``CAN_RAW_FILTER`` option value of :func:`exact_filters` (what python-can packs)."""
    pairs = [(int(i), _SFF_MASK | CAN_RTR_FLAG | CAN_EFF_FLAG) for i in ids]
    return struct.pack(f"={2 * len(pairs)}I", *(x for p in pairs for x in p))


def raw_socket(channel: str, ids: Iterable[int] | None = None, rcvbuf: int = 8 << 20) -> socket.socket:
    """A bare ``AF_CAN``/``CAN_RAW`` socket bound to ``channel``, with kernel filters for ``ids``
    (every frame for ``None``) — for benchmarks that measure the floor (no python-can at all)."""
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), rcvbuf)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    if ids is not None:
        sock.setsockopt(_SOL_CAN_RAW, _CAN_RAW_FILTER, pack_filters(ids))
    sock.bind((channel,))
    return sock


class RawFrame:
    """One received frame, with the attributes of :class:`can.Message` the receiver reads."""

    __slots__ = ("arbitration_id", "data", "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame",
                 "timestamp")

    def __init__(self, can_id: int, data: bytes, timestamp: float, is_fd: bool = False) -> None:
        self.is_extended_id = bool(can_id & CAN_EFF_FLAG)
        self.is_remote_frame = bool(can_id & CAN_RTR_FLAG)
        self.is_error_frame = bool(can_id & CAN_ERR_FLAG)
        self.arbitration_id = can_id & (_EFF_MASK if self.is_extended_id else _SFF_MASK)
        self.data = data
        self.timestamp = timestamp
        self.is_fd = is_fd

    @property
    def dlc(self) -> int:
        """The data length, as :attr:`can.Message.dlc` (a classic frame's bytes)."""
        return len(self.data)


def _mmsg_vector(n: int, control: int = 0):
    """``n`` ``struct mmsghdr`` (ctypes), each with one ``struct can_frame`` buffer (and ``control``
    bytes of ancillary data): (ctypes, the vector, its type, the frames' buffer, the controls' buffer)."""
    import ctypes

    class IoVec(ctypes.Structure):
        _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

    class MsgHdr(ctypes.Structure):
        _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.POINTER(IoVec)),
                    ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                    ("flags", ctypes.c_int)]

    class MMsgHdr(ctypes.Structure):
        _fields_ = [("hdr", MsgHdr), ("len", ctypes.c_uint)]

    buf = ctypes.create_string_buffer(_CAN_MTU * n)
    ctl = ctypes.create_string_buffer(max(control * n, 1))
    iov = (IoVec * n)()
    msgs = (MMsgHdr * n)()
    base, ctl_base = ctypes.addressof(buf), ctypes.addressof(ctl)
    for i in range(n):
        iov[i].base, iov[i].len = base + _CAN_MTU * i, _CAN_MTU
        msgs[i].hdr.iov = ctypes.pointer(iov[i])
        msgs[i].hdr.iovlen = 1
        if control:
            msgs[i].hdr.control, msgs[i].hdr.controllen = ctl_base + control * i, control
    msgs._keep = iov  # the frames' iovecs live as long as the vector
    return ctypes, msgs, MMsgHdr, buf, ctl


class _MultiSend:
    """``sendmmsg(2)`` through ctypes (Python has no binding): up to :data:`MAX_BATCH` frames in one
    system call, in order — what the kernel does for each is exactly a ``send``."""

    MAX_BATCH = 32

    def __init__(self, fd: int) -> None:
        ctypes, self.msgs, mmsghdr, self.buf, _ = _mmsg_vector(self.MAX_BATCH)
        libc = ctypes.CDLL(None, use_errno=True)
        self._sendmmsg = libc.sendmmsg
        self._sendmmsg.argtypes = [ctypes.c_int, ctypes.POINTER(mmsghdr), ctypes.c_uint, ctypes.c_int]
        self._sendmmsg.restype = ctypes.c_int
        self._ctypes = ctypes
        self.fd = fd

    def send(self, frames: bytes, count: int) -> int:
        """Send ``count`` packed ``struct can_frame`` (``frames``, 16 bytes each); frames sent."""
        self._ctypes.memmove(self.buf, frames, len(frames))
        sent = self._sendmmsg(self.fd, self.msgs, count, 0)
        if sent < 0:
            err = self._ctypes.get_errno()
            raise can.CanOperationError(f"Failed to transmit: {os.strerror(err)}", err)
        return sent


class MultiRecv:
    """``recvmmsg(2)`` through ctypes: every frame queued on a raw CAN socket (up to ``max_batch``) with
    its kernel receive time (``SO_TIMESTAMPNS``, turned on here) in one non-blocking system call,
    into buffers allocated once: :attr:`frames` (``struct can_frame``, 16 bytes each) and
    :attr:`controls` (:data:`CONTROL_SIZE` bytes of ancillary data each). Nothing per frame in Python."""

    #: bytes of ancillary data per frame: one ``cmsghdr`` with a ``struct timespec``
    CONTROL_SIZE: Final = _ANC_SIZE

    def __init__(self, sock: socket.socket, max_batch: int = 256) -> None:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        ctypes, self._msgs, mmsghdr, self.frames, self.controls = _mmsg_vector(max_batch, self.CONTROL_SIZE)
        libc = ctypes.CDLL(None, use_errno=True)
        self._recvmmsg = libc.recvmmsg
        self._recvmmsg.argtypes = [ctypes.c_int, ctypes.POINTER(mmsghdr), ctypes.c_uint, ctypes.c_int,
                                   ctypes.c_void_p]
        self._recvmmsg.restype = ctypes.c_int
        self._ctypes = ctypes
        self.fd = sock.fileno()
        self.max_batch = max_batch
        self._used = 0

    def recv(self) -> int:
        """Take what is queued (at most ``max_batch``) into the buffers; how many frames (0: none)."""
        for i in range(self._used):  # the kernel wrote back the lengths of the last call's controls
            self._msgs[i].hdr.controllen = self.CONTROL_SIZE
        n = self._recvmmsg(self.fd, self._msgs, self.max_batch, socket.MSG_DONTWAIT, None)
        if n < 0:
            err = self._ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                n = 0
            else:
                raise can.CanOperationError(f"Failed to receive: {os.strerror(err)}", err)
        self._used = n
        return n


def timestamp_of(control: bytes) -> float:
    """The receive time in one frame's ancillary data from :class:`MultiRecv` (0.0 if it has none)."""
    length, level, kind = _CMSG_HEAD.unpack_from(control)
    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and length >= _CMSG_HEAD.size + _TIMESPEC.size:
        sec, nsec = _TIMESPEC.unpack_from(control, _CMSG_HEAD.size)
        return sec + nsec * 1e-9
    return 0.0


def control_of(stamp: float) -> bytes:
    """The ancillary data a frame received at ``stamp`` has (:class:`MultiRecv`'s layout)."""
    sec = int(stamp)
    head = _CMSG_HEAD.pack(_CMSG_HEAD.size + _TIMESPEC.size, socket.SOL_SOCKET, _SO_TIMESTAMPNS)
    return (head + _TIMESPEC.pack(sec, round((stamp - sec) * 1e9))).ljust(_ANC_SIZE, b"\0")


class FrameIO:
    """Send and receive 8-byte classic frames by identifier on one python-can bus (see module doc).

    :param timestamps: give received frames the kernel's receive time (else 0.0 on SocketCAN).
    """

    def __init__(self, bus: can.BusABC, *, timestamps: bool = False) -> None:
        self.bus = bus
        self.timestamps = timestamps
        sock = getattr(bus, "socket", None)
        self.sock: socket.socket | None = (sock if isinstance(sock, socket.socket) and sock.family == socket.AF_CAN
                                           else None)
        self._timeout: float | None = -1.0  # the SO_RCVTIMEO in force (-1: not set yet)
        self._batch: list[bytes] | None = None  # frames held by batch()
        self._multi: _MultiSend | None = None
        if self.sock is not None:
            self.sock.setblocking(True)
            with contextlib.suppress(OSError, AttributeError):  # no sendmmsg: one send per frame
                self._multi = _MultiSend(self.sock.fileno())

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Frames sent inside go out together when it ends, in order, in one ``sendmmsg`` system
        call (SocketCAN; elsewhere one by one): one system call for a cycle's frames instead of one
        each (~30 µs each in the guest). Frames of a failed body are still sent."""
        if self._batch is not None:  # nested: the outer batch sends
            yield
            return
        self._batch = []
        try:
            yield
        finally:
            frames, self._batch = self._batch, None
            self._flush(frames)

    def _flush(self, frames: list[bytes]) -> None:
        multi = self._multi
        while frames:
            chunk = frames[:_MultiSend.MAX_BATCH]
            if multi is None or len(chunk) == 1:
                self._send_raw(chunk[0])
                sent = 1
            else:
                sent = max(multi.send(b"".join(chunk), len(chunk)), 1)
                if sent < len(chunk):  # the queue took only some: the next one waits its turn
                    self._send_raw(chunk[sent])
                    sent += 1
            frames = frames[sent:]

    def _send_raw(self, frame: bytes) -> None:
        assert self.sock is not None
        try:
            self.sock.send(frame)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc

    @property
    def raw(self) -> bool:
        """Whether frames go through the socket directly (SocketCAN) or through python-can."""
        return self.sock is not None

    def send(self, frame_id: int, payload: bytes) -> None:
        """Send one classic data frame with an 11-bit identifier.

        :raises can.CanOperationError: the kernel refused it (e.g. the transmit queue is full).
        """
        if self.sock is None:
            self.bus.send(can.Message(arbitration_id=frame_id, data=payload, is_extended_id=False))
            return
        frame = CAN_FRAME.pack(frame_id, len(payload), payload)
        if self._batch is not None:
            self._batch.append(frame)
        else:
            self._send_raw(frame)

    def _set_timeout(self, timeout: float | None) -> None:
        assert self.sock is not None
        if timeout != self._timeout:
            t = 0.0 if timeout is None else timeout  # a zero timeval: block for ever
            sec = int(t)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _TIMEVAL.pack(sec, int((t - sec) * 1e6)))
            self._timeout = timeout

    def recv(self, timeout: float | None) -> RawFrame | can.Message | None:
        """The next frame the kernel filters let through, waiting up to ``timeout`` seconds (None:
        for ever; ≤ 0: only a frame already queued); None when none came.

        A wait of :data:`COARSE_S` or more is one blocking ``recv`` under ``SO_RCVTIMEO``, which the
        kernel counts in jiffies (10 ms in the guest: it may end that much later; a signal's handler
        runs within it). A shorter wait is precise: ``select`` with the timeout, then a
        non-blocking ``recv``."""
        if self.sock is None:
            # python-can's recv gives up at the first frame its software filters drop when the
            # timeout is 0: a drain would stop there; 1 ms lets it look further
            return self.bus.recv(timeout=None if timeout is None else max(timeout, 1e-3))
        flags = 0
        if timeout is None or timeout >= COARSE_S:
            self._set_timeout(timeout)
        else:
            if timeout > 0 and not select.select((self.sock,), (), (), timeout)[0]:
                return None
            flags = socket.MSG_DONTWAIT
        stamp = 0.0
        try:
            if self.timestamps:
                cf, anc, _, _ = self.sock.recvmsg(_CANFD_MTU, _ANC_SIZE, flags)
                for level, kind, value in anc:
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(value) >= _TIMESPEC.size:
                        sec, nsec = _TIMESPEC.unpack_from(value)
                        stamp = sec + nsec * 1e-9
            else:
                cf = self.sock.recv(_CANFD_MTU, flags)
        except (BlockingIOError, TimeoutError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"Failed to receive: {exc.strerror}", exc.errno) from exc
        if len(cf) == _CAN_MTU:
            can_id, length, data = CAN_FRAME.unpack(cf)
            return RawFrame(can_id, data[:min(length, 8)], stamp)
        can_id, length = struct.unpack_from("=IB", cf)
        return RawFrame(can_id, cf[8:8 + length], stamp, is_fd=len(cf) == _CANFD_MTU)
