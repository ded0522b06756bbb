"""The operator link: frame messages to the operator, the operator's selections back.

Both directions share one TCP connection and one framing: each packet is a 4-byte little-endian
length followed by that many bytes; a zero length ends the stream. The robot's side
(`FrameSender`) writes packed frame messages (`stream.message.pack_message`) and NBV episode
snapshots (`stream.viewer.pack_snapshot`, told apart by their magic); the operator's
side (`stream.viewer`) writes back packed `Selection` messages, which a background thread of the
sender collects (`FrameSender.selections`).

A selection message (``29 + 4`` bytes, little-endian): magic ``b"APJS"``, version (u8, 1), the
frame's sequence number (u32), the box's index in that frame's annotations (u16), its class id
(u16) and score (f32), its centre in the world frame (3 x f32), the time of the click (u64, ns
since the Unix epoch), and a CRC-32 (zlib) of everything before it. `unpack_selection` refuses
anything else with a `ValueError` naming the problem.
"""

from __future__ import annotations

import dataclasses
import socket
import struct
import threading
import time
import zlib

import numpy as np

from stream.message import FrameMessage, pack_message

__all__ = [
    "MAX_PACKET",
    "FrameSender",
    "Selection",
    "pack_selection",
    "recv_exact",
    "recv_packet",
    "send_packet",
    "unpack_selection",
]

_LENGTH = struct.Struct("<I")
MAX_PACKET = 64 << 20
_SEL = struct.Struct("<4sBIHHf3fQ")
_SEL_MAGIC = b"APJS"
_SEL_VERSION = 1
_CRC = struct.Struct("<I")


@dataclasses.dataclass(frozen=True)
class Selection:
    """The operator selected a box: `seq` of the frame whose annotations held it, `box` (its
    index there), `class_id`, `score`, `centre` (world frame, metres), `time_ns` (the click)."""

    seq: int
    box: int
    class_id: int
    score: float
    centre: tuple[float, float, float]
    time_ns: int


def pack_selection(sel: Selection) -> bytes:
    """The bytes of `sel` (layout in the module notes)."""
    centre = np.asarray(sel.centre, np.float64).reshape(3)
    if not np.all(np.isfinite(centre)):
        raise ValueError(f"a selection's centre must be finite, got {centre}")
    if not np.isfinite(sel.score):
        raise ValueError(f"a selection's score must be finite, got {sel.score}")
    for name, value, bits in (("seq", sel.seq, 32), ("box", sel.box, 16),
                              ("class_id", sel.class_id, 16), ("time_ns", sel.time_ns, 64)):
        if not 0 <= int(value) < 1 << bits:
            raise ValueError(f"{name} must fit an unsigned {bits}-bit integer, got {value}")
    body = _SEL.pack(_SEL_MAGIC, _SEL_VERSION, int(sel.seq), int(sel.box), int(sel.class_id),
                     float(sel.score), *centre.tolist(), int(sel.time_ns))
    return body + _CRC.pack(zlib.crc32(body))


def unpack_selection(data: bytes) -> Selection:
    """Parse `pack_selection` bytes. **Raises:** `ValueError` for a wrong length, magic,
    version or CRC."""
    data = bytes(data)
    if len(data) != _SEL.size + _CRC.size:
        raise ValueError(f"a selection message has {_SEL.size + _CRC.size} bytes, got {len(data)}")
    if zlib.crc32(data[: _SEL.size]) != _CRC.unpack_from(data, _SEL.size)[0]:
        raise ValueError("selection message corrupt: CRC-32 mismatch")
    magic, version, seq, box, class_id, score, x, y, z, t = _SEL.unpack_from(data)
    if magic != _SEL_MAGIC or version != _SEL_VERSION:
        raise ValueError(f"not a selection message (magic {magic!r}, version {version})")
    return Selection(seq, box, class_id, score, (x, y, z), t)


def send_packet(sock: socket.socket, data: bytes) -> None:
    """Write one length-prefixed packet (empty `data`: the end of the stream)."""
    if len(data) > MAX_PACKET:
        raise ValueError(f"packet of {len(data)} bytes exceeds {MAX_PACKET}")
    sock.sendall(_LENGTH.pack(len(data)) + data)


def recv_exact(sock: socket.socket, size: int, deadline: float | None) -> bytes | None:
    """`size` bytes, or None if the peer closed before the first of them; `ConnectionError`
    if it closed after; `TimeoutError` at `deadline` (a `time.perf_counter` time; None: the
    socket's own timeout)."""
    chunks, got = [], 0
    while got < size:
        if deadline is not None:
            left = deadline - time.perf_counter()
            if left <= 0:
                raise TimeoutError("reached the deadline")
            sock.settimeout(left)
        chunk = sock.recv(min(size - got, 1 << 20))
        if not chunk:
            if got:
                raise ConnectionError(f"peer closed after {got} of {size} bytes")
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def recv_packet(sock: socket.socket, deadline: float | None = None) -> bytes | None:
    """One packet's bytes; None when the stream ended (a zero length, or the peer closed
    between packets). **Raises:** `ConnectionError` when it closed mid-packet, `ValueError`
    for a declared length over `MAX_PACKET`, `TimeoutError` at `deadline`."""
    head = recv_exact(sock, _LENGTH.size, deadline)
    if head is None:
        return None
    (size,) = _LENGTH.unpack(head)
    if size == 0:
        return None
    if size > MAX_PACKET:
        raise ValueError(f"packet of {size} bytes exceeds {MAX_PACKET}")
    data = recv_exact(sock, size, deadline)
    if data is None:
        raise ConnectionError(f"peer closed before a packet of {size} bytes")
    return data


class FrameSender:
    """The robot's end of the operator link: connects to the viewer's stream port, sends frame
    messages (stamped with their send time) and collects the operator's selections.

    **Arguments:** `host`, `port` (the viewer's `stream_port`); `timeout` (s, for connecting
    and for each send).
    """

    def __init__(self, host: str, port: int, *, timeout: float = 5.0):
        self._sock = socket.create_connection((host, int(port)), timeout=timeout)
        self._sock.settimeout(timeout)
        self._lock = threading.Lock()
        self._selections: list[Selection] = []
        self._errors: list[str] = []
        self._closed = False
        self._reader = threading.Thread(target=self._read, name="frame-sender-reader",
                                        daemon=True)
        self._reader.start()

    def _read(self) -> None:
        reader = self._sock.dup()  # its own timeout: the writer's must not apply here
        reader.settimeout(None)
        try:
            while True:
                data = recv_packet(reader)
                if data is None:
                    return
                try:
                    sel = unpack_selection(data)
                except ValueError as err:
                    with self._lock:
                        self._errors.append(str(err))
                    continue
                with self._lock:
                    self._selections.append(sel)
        except OSError as err:
            if not self._closed:
                with self._lock:
                    self._errors.append(f"{type(err).__name__}: {err}")
        finally:
            reader.close()

    def send(self, message: FrameMessage, *, raw: bytes | None = None) -> int:
        """Send `message`, its send time stamped now; returns the bytes written (with the
        length prefix). `raw` sends those bytes as the packet instead (a test's corrupt or
        truncated message)."""
        data = pack_message(message.with_send_time(time.time_ns())) if raw is None else raw
        send_packet(self._sock, data)
        return len(data) + _LENGTH.size

    def send_snapshot(self, snapshot) -> int:
        """Send an NBV episode snapshot (`stream.viewer.EpisodeSnapshot`, packed by
        `stream.viewer.pack_snapshot`); returns the bytes written."""
        from stream.viewer._episode import pack_snapshot

        data = pack_snapshot(snapshot)
        send_packet(self._sock, data)
        return len(data) + _LENGTH.size

    def selections(self) -> list[Selection]:
        """The selections received since the last call."""
        with self._lock:
            out, self._selections = self._selections, []
        return out

    @property
    def errors(self) -> list[str]:
        """Undecodable packets and connection errors seen by the reader."""
        with self._lock:
            return list(self._errors)

    def close(self) -> None:
        """End the stream (a zero length) and close the connection."""
        if self._closed:
            return
        self._closed = True
        try:
            send_packet(self._sock, b"")
            self._sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        self._reader.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> FrameSender:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
