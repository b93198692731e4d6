"""The bus tap: every frame on a SocketCAN channel, appended in batches to a file that a recorder
elsewhere follows as it grows (:class:`FrameTail`).

How a bench in a User-Mode Linux guest (which has no network; its root is the host's ``/``) is
recorded and watched live by the command on the host that started it (docs/rerun.md REC-14):
``python -m bus_defs.tap --channel vcan0 --out FILE`` runs beside the nodes at idle priority
(``SCHED_IDLE``, else nice 19: it takes only CPU the nodes leave), wakes every ``--every`` seconds
(0.1), takes what its socket queued with one ``recvmmsg`` per up to 256 frames
(:class:`bus_defs.rawcan.MultiRecv`: the frames and their kernel receive times straight into
buffers, nothing per frame in Python) and writes them with one ``writev``. The bench's own clients
keep their kernel filters (a lean tuner stays lean), so watching costs the guest a socket more, ten
wake-ups and ten writes a second: about what ``candump`` would cost in system calls divided by the
batch.

The file is a sequence of batches: a header (:data:`HEADER`: the frame count n and the control size
c), n ``struct can_frame`` (16 bytes each), n controls (c bytes each: the ``SO_TIMESTAMPNS`` ancillary
data). :func:`pack_batch` writes the same from python-can messages (tests, other buses).
"""

from __future__ import annotations

import argparse
import os
import signal
import struct
import sys
import time
from collections.abc import Callable, Iterable
from typing import Final

import can

from bus_defs.rawcan import CAN_FRAME, MultiRecv, RawFrame, control_of, raw_socket, timestamp_of

__all__ = ["FrameTail", "HEADER", "count_frames", "idle_priority", "pack_batch", "tap", "unpack_batches"]

#: a batch's header: frames n, control bytes per frame c
HEADER: Final = struct.Struct("<II")
_FRAME: Final = CAN_FRAME.size
#: the tap's socket buffer: ~10 s of the bench's frames while the tap waits for idle CPU
RCVBUF: Final = 16 << 20


def idle_priority() -> str:
    """Lower this process (and the threads it starts) to the idle class (``SCHED_IDLE``, else nice 19):
    what only watches a real-time bench must never take the CPU the nodes need. Which one it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        os.nice(19)
        return "nice 19"


def tap(channel: str, path: str | os.PathLike[str], *, every_s: float = 0.1,
        stop: Callable[[], bool] = lambda: False, on_batch: Callable[[memoryview, int], bool] | None = None) -> int:
    """Append every frame on ``channel`` to ``path`` (which must exist) until ``stop()``; ``on_batch(frames,
    n)`` sees each batch's ``struct can_frame`` buffer and may end the tap by returning True. Once ended,
    what reaches the socket within ``every_s`` more is still taken (a frame the interface has counted may
    be queued a moment later). The frames written."""
    sock = raw_socket(channel, None, rcvbuf=RCVBUF)
    rx = MultiRecv(sock)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    c = rx.CONTROL_SIZE
    frames, controls = memoryview(rx.frames), memoryview(rx.controls)
    total, ending = 0, False

    def drain() -> bool:
        nonlocal total
        ended = False
        while (n := rx.recv()) > 0:
            os.writev(fd, [HEADER.pack(n, c), frames[:n * _FRAME], controls[:n * c]])
            total += n
            ended = bool(on_batch is not None and on_batch(frames, n)) or ended
            if n < rx.max_batch:
                break
        return ended

    try:
        while True:
            ending = stop() or drain() or ending
            time.sleep(every_s)
            if ending:
                drain()
                return total
    finally:
        os.close(fd)
        sock.close()


def pack_batch(messages: Iterable[can.Message]) -> bytes:
    """One batch of the tap's file from python-can messages (receive time: their ``timestamp``)."""
    msgs = list(messages)
    frames = b"".join(CAN_FRAME.pack(m.arbitration_id | (0x80000000 if m.is_extended_id else 0), m.dlc,
                                     bytes(m.data).ljust(8, b"\0")) for m in msgs)
    controls = b"".join(control_of(m.timestamp) for m in msgs)
    return HEADER.pack(len(msgs), len(controls) // max(len(msgs), 1)) + frames + controls


def unpack_batches(data: bytes) -> tuple[list[RawFrame], int]:
    """The frames of the whole batches at the start of ``data``, and the bytes they took (a batch
    still being written waits)."""
    out: list[RawFrame] = []
    at = 0
    while len(data) - at >= HEADER.size:
        n, c = HEADER.unpack_from(data, at)
        end = at + HEADER.size + n * (_FRAME + c)
        if end > len(data):
            break
        base, ctl = at + HEADER.size, at + HEADER.size + n * _FRAME
        for i in range(n):
            can_id, dlc, payload = CAN_FRAME.unpack_from(data, base + i * _FRAME)
            out.append(RawFrame(can_id, payload[:dlc], timestamp_of(data[ctl + i * c:ctl + (i + 1) * c])))
        at = end
    return out, at


def count_frames(path: str | os.PathLike[str]) -> int:
    """The frames in a tap's file (its batch headers)."""
    with open(path, "rb") as f:
        data = f.read()
    total = at = 0
    while len(data) - at >= HEADER.size:
        n, c = HEADER.unpack_from(data, at)
        total, at = total + n, at + HEADER.size + n * (_FRAME + c)
    return total


class FrameTail:
    """Read the frames a tap appends to ``path``, as the file grows (the host's side)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._file = open(path, "rb")  # noqa: SIM115 - closed in close()
        self._rest = b""
        self.frames = 0

    def read(self) -> list[RawFrame]:
        """The frames of the batches written since the last call (a partial batch waits)."""
        data = self._rest + self._file.read()
        out, used = unpack_batches(data)
        self._rest = data[used:]
        self.frames += len(out)
        return out

    def close(self) -> None:
        """Close the file."""
        self._file.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bus_defs.tap", description=__doc__.split("\n\n")[0])
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to append to (it must exist)")
    p.add_argument("--every", type=float, default=0.1, metavar="S", help="seconds between two batches (0.1)")
    args = p.parse_args(argv)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    idle_priority()
    tap(args.channel, args.out, every_s=args.every, stop=lambda: bool(stopping))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
