"""recorder_protocol: the messages a phone sends and a recording holds.

The same protobuf messages travel on the live link and sit in MCAP recordings:
``phonedeblur.v1.*`` (``phonedeblur.proto`` beside this file) and the Foxglove schemas
``foxglove.CompressedImage`` and ``foxglove.CameraCalibration``.

The live link (``docs/protocol.md``): :mod:`.framing` (bytes ↔ verified frames),
:mod:`.protocol` (messages, chunks, sequence checks), :mod:`.link` (pyserial port,
reader thread, queue, reconnect) and :mod:`.device_sim` (a device that plays a recording
out of a port, with faults).
"""

from .messages import (  # noqa: F401
    LINK_MESSAGE_TYPES,
    CameraCalibration,
    Chunk,
    Goodbye,
    Heartbeat,
    Hello,
    Shutter,
    CompressedImage,
    DeviceInfo,
    FrameInfo,
    GyroBatch,
    MESSAGE_TYPES,
    SyncCalibration,
    file_descriptor_set,
)

__all__ = ["LINK_MESSAGE_TYPES", "MESSAGE_TYPES", "CameraCalibration", "Chunk", "CompressedImage", "DeviceInfo",
           "FrameInfo", "Goodbye", "GyroBatch", "Heartbeat", "Hello", "Shutter", "SyncCalibration",
           "file_descriptor_set"]
