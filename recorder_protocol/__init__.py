"""recorder_protocol: the messages a phone sends and a recording holds.

The same protobuf messages travel on the live link and sit in MCAP recordings:
``phonedeblur.v1.*`` (``phonedeblur.proto`` beside this file) and the Foxglove schemas
``foxglove.CompressedImage`` and ``foxglove.CameraCalibration``.
"""

from .messages import (  # noqa: F401
    CameraCalibration,
    CompressedImage,
    DeviceInfo,
    FrameInfo,
    GyroBatch,
    MESSAGE_TYPES,
    SyncCalibration,
    file_descriptor_set,
)
