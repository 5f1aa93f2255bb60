"""Byte framing of the live link: sync word, verified header, payload, CRC32.

Layout of one frame (all integers little-endian; ``docs/protocol.md`` is the normative
description)::

    offset size  field
    0      4     sync word  A5 5A 3C C3
    4      1     protocol major version (1)
    5      1     message type (see :class:`MsgType`)
    6      2     flags (senders write 0; receivers ignore them)
    8      4     sequence: counts the frames of this message type, from 0, wraps at 2^32
    12     4     payload length N (0 <= N <= MAX_PAYLOAD)
    16     8     time_ns (int64): the message's time, the MCAP log time of what it carries
    24     4     header CRC32 of bytes 0..23
    28     N     payload (a serialized protobuf message)
    28+N   4     payload CRC32 of bytes 28..28+N-1

CRC32 is the zlib/IEEE 802.3 CRC (polynomial 0x04C11DB7 reflected, init and final XOR
0xFFFFFFFF; ``zlib.crc32``).

Robustness (what the decoder guarantees):

* A length field is trusted only after the header CRC verified it, and never beyond
  :data:`MAX_PAYLOAD`; the decoder never holds more than :data:`MAX_FRAME_BYTES` - 1
  bytes between calls to :meth:`FrameDecoder.feed` (a call also holds the bytes it is
  given and the payloads it returns).
* Any damage (flipped, dropped or inserted bytes) costs at most the frames it touches:
  after a bad header or a bad payload CRC the decoder searches for the next sync word
  from the byte after the rejected one, so an undamaged frame that follows is found.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass, field

SYNC = b"\xa5\x5a\x3c\xc3"
PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0

_HEAD = struct.Struct("<4sBBHIIq")  # sync, version, type, flags, sequence, length, time_ns
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEAD.size + _CRC.size  # 28
TRAILER_BYTES = _CRC.size  # 4
OVERHEAD_BYTES = HEADER_BYTES + TRAILER_BYTES  # 32
#: Largest payload of one frame. Larger messages travel as ``Chunk`` messages.
MAX_PAYLOAD = 65536
#: Largest frame on the wire; the decoder's retained buffer stays below this.
MAX_FRAME_BYTES = OVERHEAD_BYTES + MAX_PAYLOAD
_SEQ_MOD = 1 << 32


class MsgType(enum.IntEnum):
    """Message type byte of a frame and the protobuf message its payload holds.

    Types 1-31 are the protocol's; 32-63 are the simulator's ground truth (a phone never
    sends them); 64-255 are reserved (a receiver counts and skips them).
    """

    HELLO = 1               # phonedeblur.v1.Hello
    GYRO = 2                # phonedeblur.v1.GyroBatch          → /imu/gyro
    FRAME_INFO = 3          # phonedeblur.v1.FrameInfo          → /camera/frame_info
    IMAGE = 4               # foxglove.CompressedImage          → /camera/image
    CAMERA_CALIBRATION = 5  # foxglove.CameraCalibration        → /camera/calibration
    SYNC_CALIBRATION = 6    # phonedeblur.v1.SyncCalibration    → /calibration/sync
    HEARTBEAT = 7           # phonedeblur.v1.Heartbeat
    SHUTTER = 8             # phonedeblur.v1.Shutter
    GOODBYE = 9             # phonedeblur.v1.Goodbye
    CHUNK = 10              # phonedeblur.v1.Chunk (a piece of a larger message)
    HOST_READY = 11         # empty; host → device: "port open, start sending"
    TRUTH_GYRO = 32         # phonedeblur.v1.GyroBatch          → /truth/gyro
    TRUTH_LATENT = 33       # foxglove.CompressedImage          → /truth/latent
    TRUTH_CALIBRATION = 34  # phonedeblur.v1.SyncCalibration    → /truth/calibration


@dataclass(frozen=True)
class Packet:
    """One verified frame: its header fields and payload bytes."""

    type: int
    sequence: int
    time_ns: int
    payload: bytes
    flags: int = 0


def encode_frame(msg_type: int, payload: bytes, *, sequence: int, time_ns: int = 0, flags: int = 0) -> bytes:
    """The bytes of one frame (see the module docstring for the layout).

    Raises
    ------
    ValueError
        ``payload`` is longer than :data:`MAX_PAYLOAD` or a field is out of range.
    """
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"payload of {n} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}; send it as chunks")
    if not 0 <= msg_type <= 255:
        raise ValueError(f"message type {msg_type} is not a byte")
    head = _HEAD.pack(SYNC, PROTOCOL_MAJOR, msg_type, flags, sequence % _SEQ_MOD, n, int(time_ns))
    return b"".join((head, _CRC.pack(zlib.crc32(head)), payload, _CRC.pack(zlib.crc32(payload))))


@dataclass
class DecoderStats:
    """Counters of a :class:`FrameDecoder` (monotonic).

    Attributes
    ----------
    bytes_in : bytes given to ``feed``.
    frames : frames that passed both CRCs.
    header_crc_errors : candidate headers (a sync word) whose CRC did not match.
    payload_crc_errors : verified headers whose payload CRC did not match.
    bad_length : verified headers with a length above the decoder's bound.
    bad_version : verified headers of another protocol major version.
    resyncs : times the decoder lost the frame boundary and had to skip bytes.
    skipped_bytes : bytes discarded while searching for a sync word.
    """

    bytes_in: int = 0
    frames: int = 0
    header_crc_errors: int = 0
    payload_crc_errors: int = 0
    bad_length: int = 0
    bad_version: int = 0
    resyncs: int = 0
    skipped_bytes: int = 0


class FrameDecoder:
    """Incremental frame decoder: feed it bytes as they come, get verified packets.

    Parameters
    ----------
    max_payload : int
        Payloads longer than this are rejected even with a valid header
        (at most :data:`MAX_PAYLOAD`).

    Notes
    -----
    Memory bound: between calls the decoder retains at most ``bound - 1`` bytes, with
    ``bound = OVERHEAD_BYTES + max_payload`` (:attr:`bound`). It waits for a payload
    only after the header CRC has verified the length.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD):
        if not 0 <= max_payload <= MAX_PAYLOAD:
            raise ValueError(f"max_payload must be within 0..{MAX_PAYLOAD}, got {max_payload}")
        self.max_payload = int(max_payload)
        self.bound = OVERHEAD_BYTES + self.max_payload
        self.stats = DecoderStats()
        self._buf = bytearray()
        self._lost = False  # skipping bytes since the last good frame

    @property
    def buffered(self) -> int:
        """Bytes held for the next call (an incomplete frame or a partial sync word)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect); counters are kept."""
        self._buf.clear()
        self._lost = False

    def _skip(self, n: int) -> None:
        if n <= 0:
            return
        self.stats.skipped_bytes += n
        if not self._lost:
            self._lost = True
            self.stats.resyncs += 1

    def finish(self) -> list[Packet]:
        """End of stream: give up on a frame still waiting for its payload (its header was
        verified but the bytes never came: a cut or forged frame; counted as a payload
        CRC error) and return the frames found in the bytes buffered after it."""
        out: list[Packet] = []
        while len(self._buf) >= HEADER_BYTES:  # feed() left a verified header waiting at 0
            self.stats.payload_crc_errors += 1
            self._skip(1)
            del self._buf[:1]
            out += self.feed(b"")
        self._buf.clear()
        return out

    def feed(self, data: bytes) -> list[Packet]:
        """Add ``data`` and return every frame completed by it, in order."""
        st = self.stats
        st.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Packet] = []
        pos, n = 0, len(buf)
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                keep = max(pos, n - (len(SYNC) - 1))  # a sync word may straddle the next call
                self._skip(keep - pos)
                pos = keep
                break
            self._skip(i - pos)
            pos = i
            if n - i < HEADER_BYTES:
                break
            _, version, mtype, flags, seq, length, time_ns = _HEAD.unpack_from(buf, i)
            if zlib.crc32(memoryview(buf)[i:i + _HEAD.size]) != _CRC.unpack_from(buf, i + _HEAD.size)[0]:
                st.header_crc_errors += 1
                self._skip(1)
                pos = i + 1
                continue
            if version != PROTOCOL_MAJOR:
                st.bad_version += 1
                self._skip(1)
                pos = i + 1
                continue
            if length > self.max_payload:
                st.bad_length += 1
                self._skip(1)
                pos = i + 1
                continue
            p0 = i + HEADER_BYTES
            end = p0 + length + TRAILER_BYTES
            if n < end:
                break  # wait for the rest of a frame whose header is verified
            payload = bytes(buf[p0:p0 + length])
            if zlib.crc32(payload) != _CRC.unpack_from(buf, p0 + length)[0]:
                st.payload_crc_errors += 1
                self._skip(1)
                pos = i + 1
                continue
            out.append(Packet(mtype, seq, time_ns, payload, flags))
            st.frames += 1
            self._lost = False
            pos = end
        del buf[:pos]
        return out


@dataclass
class SequenceTracker:
    """Detects lost frames from the per-type sequence numbers.

    ``observe(type, seq)`` returns how many frames of that type were skipped since the
    last one seen (0 if none); after the session's hello (:attr:`from_zero`) a type's
    first frame is expected to be 0. A sequence that goes backwards (a device restart) is
    counted in ``restarts`` and starts a new count.
    """

    expected: dict = field(default_factory=dict)
    lost: dict = field(default_factory=dict)
    gap_events: int = 0
    restarts: int = 0
    #: set once the start of a session was seen (its hello): every type then counts from 0
    from_zero: bool = False

    def observe(self, msg_type: int, seq: int) -> int:
        exp = self.expected.get(msg_type, 0 if self.from_zero else None)
        self.expected[msg_type] = (seq + 1) % _SEQ_MOD
        if exp is None:
            return 0
        gap = (seq - exp) % _SEQ_MOD
        if gap == 0:
            return 0
        if gap >= _SEQ_MOD // 2:
            self.restarts += 1
            return 0
        self.lost[msg_type] = self.lost.get(msg_type, 0) + gap
        self.gap_events += 1
        return gap

    def reset(self, *, from_zero: bool = False) -> None:
        self.expected.clear()
        self.from_zero = from_zero

    @property
    def total_lost(self) -> int:
        return sum(self.lost.values())


__all__ = [
    "DecoderStats", "FrameDecoder", "HEADER_BYTES", "MAX_FRAME_BYTES", "MAX_PAYLOAD", "MsgType",
    "OVERHEAD_BYTES", "PROTOCOL_MAJOR", "PROTOCOL_MINOR", "Packet", "SYNC", "SequenceTracker",
    "TRAILER_BYTES", "encode_frame"
]
