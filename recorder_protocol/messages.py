"""Protobuf message classes and their self-describing schemas (for MCAP Schema records)."""

from __future__ import annotations

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import Descriptor

from .phonedeblur_pb2 import Chunk, DeviceInfo, FrameInfo, Goodbye, GyroBatch, Heartbeat, Hello, Shutter, SyncCalibration

#: Full protobuf type name → message class, for every message we read or write.
MESSAGE_TYPES = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (CompressedImage, CameraCalibration, GyroBatch, FrameInfo, SyncCalibration, DeviceInfo)
}

#: Full protobuf type name → class of the messages that exist only on the live link
#: (``docs/protocol.md``); recordings never hold them.
LINK_MESSAGE_TYPES = {cls.DESCRIPTOR.full_name: cls for cls in (Hello, Chunk, Heartbeat, Shutter, Goodbye)}


def file_descriptor_set(descriptor: Descriptor) -> bytes:
    """Serialized ``FileDescriptorSet`` holding ``descriptor``'s file and its dependencies.

    This is the ``data`` of an MCAP Schema record with encoding ``protobuf``: any reader
    (Foxglove, mcap-protobuf-support) can decode the messages without our code.
    """
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd):
        if fd.name in seen:
            return
        for dep in fd.dependencies:
            add(dep)
        seen.add(fd.name)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(descriptor.file)
    return fds.SerializeToString()


__all__ = ["LINK_MESSAGE_TYPES", "MESSAGE_TYPES", "file_descriptor_set"]
