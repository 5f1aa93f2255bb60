"""Message layer of the live link: typed messages, chunking, sequence checks, hello.

Above :mod:`recorder_protocol.framing` (bytes ↔ verified frames) this module turns whole
messages into frames (:class:`MessageEncoder`: per-type sequence numbers, large messages
split into ``Chunk`` messages) and frames back into whole messages
(:class:`MessageDecoder`: reassembly by message id and offset, loss detection from the
sequence numbers, protocol-version check of the hello). It does no I/O.

The payload of every message is the serialized protobuf message, byte for byte what a
recording stores on the matching topic (:data:`TOPIC_FOR_TYPE`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from google.protobuf.message import DecodeError

from .framing import (
    MAX_PAYLOAD,
    PROTOCOL_MAJOR,
    PROTOCOL_MINOR,
    DecoderStats,
    FrameDecoder,
    MsgType,
    SequenceTracker,
    encode_frame,
)
from .phonedeblur_pb2 import Chunk, Goodbye, Heartbeat, Hello, Shutter

log = logging.getLogger(__name__)

#: Message type → recording topic of its payload (the same topic names as
#: ``phonedeblur.recording``; a test checks they agree).
TOPIC_FOR_TYPE = {
    MsgType.GYRO: "/imu/gyro",
    MsgType.FRAME_INFO: "/camera/frame_info",
    MsgType.IMAGE: "/camera/image",
    MsgType.CAMERA_CALIBRATION: "/camera/calibration",
    MsgType.SYNC_CALIBRATION: "/calibration/sync",
    MsgType.TRUTH_GYRO: "/truth/gyro",
    MsgType.TRUTH_LATENT: "/truth/latent",
    MsgType.TRUTH_CALIBRATION: "/truth/calibration",
}
TYPE_FOR_TOPIC = {topic: t for t, topic in TOPIC_FOR_TYPE.items()}
#: Types that carry a frame's pixels or metadata: what a full queue may drop.
FRAME_TYPES = frozenset({MsgType.IMAGE, MsgType.FRAME_INFO, MsgType.TRUTH_LATENT})

#: Default bytes of data per Chunk (a chunk frame is then ~16.4 KiB on the wire).
DEFAULT_CHUNK_BYTES = 16384
#: Largest message the decoder reassembles from chunks, and the most bytes of partial
#: chunked messages it holds in all (the oldest partial is dropped to stay below).
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Types a Chunk may carry: the protocol's message types (a chunk of a reserved or
#: unknown type is malformed, never buffered).
CHUNKABLE_TYPES = frozenset(t for t in MsgType if t not in (MsgType.CHUNK, MsgType.HOST_READY))
# Chunk framing overhead inside the payload: five protobuf fields, generously.
_CHUNK_OVERHEAD = 40


@dataclass(frozen=True)
class WireMessage:
    """A whole message as it arrived: type, time (ns, the frame header's), payload.

    ``sequence`` is the frame sequence number, or the ``message_id`` for a message
    reassembled from chunks.
    """

    type: int
    time_ns: int
    payload: bytes
    sequence: int = 0


class MessageEncoder:
    """Turns messages into frames; keeps the per-type sequence counters of a session.

    Parameters
    ----------
    chunk_bytes : int
        Largest ``Chunk.data``; messages whose payload exceeds ``MAX_PAYLOAD`` (or
        ``chunk_bytes`` for images) are sent as chunks.
    """

    def __init__(self, chunk_bytes: int = DEFAULT_CHUNK_BYTES):
        if not 1 <= chunk_bytes <= MAX_PAYLOAD - _CHUNK_OVERHEAD:
            raise ValueError(f"chunk_bytes must be within 1..{MAX_PAYLOAD - _CHUNK_OVERHEAD}, got {chunk_bytes}")
        self.chunk_bytes = int(chunk_bytes)
        self._seq: dict[int, int] = {}
        self._chunk_id: dict[int, int] = {}

    def _frame(self, msg_type: int, payload: bytes, time_ns: int) -> bytes:
        seq = self._seq.get(msg_type, 0)
        self._seq[msg_type] = seq + 1
        return encode_frame(msg_type, payload, sequence=seq, time_ns=time_ns)

    def encode(self, msg_type: int, payload: bytes, time_ns: int = 0) -> list[bytes]:
        """Frames for one message: one frame, or one ``Chunk`` frame per piece."""
        msg_type = int(msg_type)
        if len(payload) <= min(self.chunk_bytes, MAX_PAYLOAD):
            return [self._frame(msg_type, payload, time_ns)]
        mid = self._chunk_id.get(msg_type, 0)
        self._chunk_id[msg_type] = mid + 1
        total = len(payload)
        return [self._frame(MsgType.CHUNK, Chunk(message_type=msg_type, message_id=mid, total_size=total,
                                                 offset=off, data=payload[off:off + self.chunk_bytes]
                                                 ).SerializeToString(), time_ns)
                for off in range(0, total, self.chunk_bytes)]

    def next_sequences(self) -> dict[int, int]:
        """Per frame type, the sequence number of its next frame (for Heartbeat/Goodbye)."""
        return {t: n % (1 << 32) for t, n in self._seq.items()}

    def hello(self, hello: Hello, time_ns: int = 0) -> list[bytes]:
        hello.protocol_major = PROTOCOL_MAJOR
        hello.protocol_minor = PROTOCOL_MINOR
        hello.max_chunk_bytes = self.chunk_bytes
        return self.encode(MsgType.HELLO, hello.SerializeToString(), time_ns)


@dataclass
class MessageStats:
    """Message-level counters of a :class:`MessageDecoder` (monotonic).

    ``lost_frames`` (by type) and ``gap_events`` come from sequence gaps: a frame
    damaged beyond recognition is counted there. ``incomplete_messages``: chunked
    messages dropped because a piece was missing. ``malformed``: frames whose payload
    is not the message its type says (a Chunk or Hello that does not parse).
    """

    messages: dict = field(default_factory=dict)
    lost_frames: dict = field(default_factory=dict)
    gap_events: int = 0
    incomplete_messages: int = 0
    malformed: int = 0
    unknown_types: int = 0
    hellos: int = 0
    sequence_restarts: int = 0

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    @property
    def total_lost_frames(self) -> int:
        return sum(self.lost_frames.values())


@dataclass
class _Partial:
    message_id: int
    total: int
    time_ns: int
    data: bytearray


class ProtocolVersionError(ValueError):
    """The device's hello names a protocol major version this host does not speak."""


class MessageDecoder:
    """Bytes in, whole messages out (see the module docstring).

    Parameters
    ----------
    max_message_bytes : int
        Largest message reassembled from chunks; a chunk announcing more is dropped.
    session_start : bool
        The bytes start at the device's session start (after ``HOST_READY``): every type's
        sequence is expected from 0 even if the hello is lost.

    Notes
    -----
    Memory bound: the frame decoder's (:attr:`FrameDecoder.bound`) plus at most
    ``max_message_bytes`` of partly reassembled messages in all (one per protocol type at
    most, the oldest dropped to stay within the bound), grown only by verified chunk data
    (nothing is allocated from an announced ``total_size``). Heartbeat/Goodbye counters
    are taken for protocol types only, so the sequence state holds at most 256 entries.
    """

    def __init__(self, max_message_bytes: int = MAX_MESSAGE_BYTES, *, session_start: bool = True):
        self.frames = FrameDecoder()
        self.max_message_bytes = int(max_message_bytes)
        self.stats = MessageStats()
        # The device starts its session (counters at 0) once the host says HOST_READY, so
        # the first bytes are the session's start even when its hello is lost: every type
        # is expected from 0 (else a lost hello hid every frame lost before the first one
        # received of its type: 18 counted of 41 damaged). ``session_start=False`` for a
        # host that joins a stream in the middle.
        self._seq = SequenceTracker(from_zero=session_start)
        self._partial: dict[int, _Partial] = {}
        self._dropped_id: dict[int, int] = {}  # per type: id of the message last counted incomplete
        self.session_id: int | None = None
        self.hello: Hello | None = None

    @property
    def frame_stats(self) -> DecoderStats:
        return self.frames.stats

    @property
    def bound(self) -> int:
        """Most bytes the decoder may hold between calls (all partial messages at their limit)."""
        return self.frames.bound + self.max_message_bytes + MAX_PAYLOAD

    @property
    def buffered(self) -> int:
        return self.frames.buffered + sum(len(p.data) for p in self._partial.values())

    def reset_link(self) -> None:
        """After a reconnect: forget partial frames (messages and counters stay)."""
        self.frames.reset()

    def feed(self, data: bytes) -> list[WireMessage]:
        """Add bytes, return the whole messages they complete, in arrival order.

        Raises
        ------
        ProtocolVersionError
            A verified hello names another protocol major version.
        """
        return self.feed_packets(self.frames.feed(data))

    def _accept(self, msg: WireMessage) -> bool:
        if msg.type == MsgType.HELLO:
            try:
                hello = Hello.FromString(msg.payload)
            except DecodeError:
                self.stats.malformed += 1
                return False
            if hello.protocol_major != PROTOCOL_MAJOR:
                raise ProtocolVersionError(
                    f"device {hello.device.model or '?'} speaks link protocol {hello.protocol_major}."
                    f"{hello.protocol_minor}; this host speaks {PROTOCOL_MAJOR}.{PROTOCOL_MINOR}")
            self.stats.hellos += 1
            if self.session_id is None or hello.session_id != self.session_id:
                # a new session: every type's sequence numbers start again at 0; the
                # frames of this session seen before its hello (if any) are kept as seen
                seen = {t: e for t, e in self._seq.expected.items() if self.session_id is None}
                self._seq.reset(from_zero=True)
                self._seq.expected.update(seen)
                self._seq.expected[MsgType.HELLO] = (msg.sequence + 1) % (1 << 32)
                self._partial.clear()
                self._dropped_id.clear()
            self.session_id = hello.session_id
            self.hello = hello
            return True
        if msg.type not in MsgType._value2member_map_:
            self.stats.unknown_types += 1
            return False
        if msg.type == MsgType.SHUTTER:
            try:
                Shutter.FromString(msg.payload)
            except DecodeError:
                self.stats.malformed += 1
                return False
        if msg.type in (MsgType.HEARTBEAT, MsgType.GOODBYE):
            try:
                counts = (Heartbeat if msg.type == MsgType.HEARTBEAT else Goodbye).FromString(msg.payload)
            except DecodeError:
                self.stats.malformed += 1
                return False
            self._close_books(msg.type, counts.next_sequence)
        return True

    def _close_books(self, own_type: int, next_sequence) -> None:
        """Count frames that the device sent (by its counters) and that never arrived."""
        for t, nxt in next_sequence.items():
            if t == own_type or t not in MsgType._value2member_map_:
                continue  # a device's counter of a type it cannot send: ignored (bounded state)
            exp = self._seq.expected.get(t, 0 if self._seq.from_zero else None)
            if exp is None:
                continue
            gap = (nxt - exp) % (1 << 32)
            if 0 < gap < (1 << 31):
                self.stats.lost_frames[t] = self.stats.lost_frames.get(t, 0) + gap
                self.stats.gap_events += 1
                self._seq.expected[t] = nxt

    def _chunk(self, pkt) -> WireMessage | None:
        try:
            c = Chunk.FromString(pkt.payload)
        except DecodeError:
            self.stats.malformed += 1
            return None
        t = c.message_type
        if (t not in CHUNKABLE_TYPES or c.total_size > self.max_message_bytes
                or c.offset + len(c.data) > c.total_size or not c.data):
            self.stats.malformed += 1
            return None
        p = self._partial.get(t)
        if p is not None and (p.message_id != c.message_id or c.offset != len(p.data)):
            # a piece went missing: the partial message can never complete
            self._drop_partial(t, p.message_id)
            p = None
        if p is None:
            if c.offset != 0:  # its first piece was lost
                if self._dropped_id.get(t) != c.message_id:
                    self._drop_partial(t, c.message_id)
                return None
            p = self._partial[t] = _Partial(c.message_id, c.total_size, pkt.time_ns, bytearray())
        # all partial messages together stay within max_message_bytes: drop the others, oldest first
        while sum(len(q.data) for q in self._partial.values()) + len(c.data) > self.max_message_bytes:
            other = next((k for k in self._partial if k != t), None)
            if other is None:
                break
            self._drop_partial(other, self._partial[other].message_id)
        p.data += c.data
        if len(p.data) < p.total:
            return None
        del self._partial[t]
        return WireMessage(t, p.time_ns, bytes(p.data), p.message_id)

    def _drop_partial(self, msg_type: int, message_id: int) -> None:
        self.stats.incomplete_messages += 1
        self._dropped_id[msg_type] = message_id
        self._partial.pop(msg_type, None)

    def feed_packets(self, packets) -> list[WireMessage]:
        out: list[WireMessage] = []
        for pkt in packets:
            gap = self._seq.observe(pkt.type, pkt.sequence)
            if gap:
                self.stats.lost_frames[pkt.type] = self.stats.lost_frames.get(pkt.type, 0) + gap
                self.stats.gap_events += 1
                log.debug("link: %d frame(s) of type %d lost before sequence %d", gap, pkt.type, pkt.sequence)
            self.stats.sequence_restarts = self._seq.restarts
            if pkt.type == MsgType.CHUNK:
                msg = self._chunk(pkt)
                if msg is None:
                    continue
            else:
                msg = WireMessage(pkt.type, pkt.time_ns, pkt.payload, pkt.sequence)
            if not self._accept(msg):
                continue
            self.stats.messages[msg.type] = self.stats.messages.get(msg.type, 0) + 1
            out.append(msg)
        return out

    def finish(self) -> list[WireMessage]:
        """End of stream: the messages still recoverable from buffered bytes (see
        :meth:`FrameDecoder.finish`); partial chunked messages are counted incomplete."""
        out = self.feed_packets(self.frames.finish())
        self.stats.incomplete_messages += len(self._partial)
        self._partial.clear()
        return out


__all__ = [
    "DEFAULT_CHUNK_BYTES", "FRAME_TYPES", "MAX_MESSAGE_BYTES", "MessageDecoder", "MessageEncoder",
    "MessageStats", "ProtocolVersionError", "TOPIC_FOR_TYPE", "TYPE_FOR_TOPIC", "WireMessage"
]
