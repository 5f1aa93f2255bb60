from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Iterable as _Iterable, Mapping as _Mapping, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GyroBatch(_message.Message):
    __slots__ = ("timestamp_ns", "omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s", "first_sample_index")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    OMEGA_X_RAD_S_FIELD_NUMBER: _ClassVar[int]
    OMEGA_Y_RAD_S_FIELD_NUMBER: _ClassVar[int]
    OMEGA_Z_RAD_S_FIELD_NUMBER: _ClassVar[int]
    FIRST_SAMPLE_INDEX_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: _containers.RepeatedScalarFieldContainer[int]
    omega_x_rad_s: _containers.RepeatedScalarFieldContainer[float]
    omega_y_rad_s: _containers.RepeatedScalarFieldContainer[float]
    omega_z_rad_s: _containers.RepeatedScalarFieldContainer[float]
    first_sample_index: int
    def __init__(self, timestamp_ns: _Optional[_Iterable[int]] = ..., omega_x_rad_s: _Optional[_Iterable[float]] = ..., omega_y_rad_s: _Optional[_Iterable[float]] = ..., omega_z_rad_s: _Optional[_Iterable[float]] = ..., first_sample_index: _Optional[int] = ...) -> None: ...

class FrameInfo(_message.Message):
    __slots__ = ("sequence", "timestamp_ns", "exposure_ns", "readout_ns", "width", "height", "iso")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    EXPOSURE_NS_FIELD_NUMBER: _ClassVar[int]
    READOUT_NS_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ISO_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    timestamp_ns: int
    exposure_ns: int
    readout_ns: int
    width: int
    height: int
    iso: float
    def __init__(self, sequence: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., exposure_ns: _Optional[int] = ..., readout_ns: _Optional[int] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., iso: _Optional[float] = ...) -> None: ...

class SyncCalibration(_message.Message):
    __slots__ = ("td_ns", "focal_px", "readout_ns", "bias_x_rad_s", "bias_y_rad_s", "bias_z_rad_s", "source", "std")
    class StdEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    TD_NS_FIELD_NUMBER: _ClassVar[int]
    FOCAL_PX_FIELD_NUMBER: _ClassVar[int]
    READOUT_NS_FIELD_NUMBER: _ClassVar[int]
    BIAS_X_RAD_S_FIELD_NUMBER: _ClassVar[int]
    BIAS_Y_RAD_S_FIELD_NUMBER: _ClassVar[int]
    BIAS_Z_RAD_S_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    STD_FIELD_NUMBER: _ClassVar[int]
    td_ns: int
    focal_px: float
    readout_ns: int
    bias_x_rad_s: float
    bias_y_rad_s: float
    bias_z_rad_s: float
    source: str
    std: _containers.ScalarMap[str, float]
    def __init__(self, td_ns: _Optional[int] = ..., focal_px: _Optional[float] = ..., readout_ns: _Optional[int] = ..., bias_x_rad_s: _Optional[float] = ..., bias_y_rad_s: _Optional[float] = ..., bias_z_rad_s: _Optional[float] = ..., source: _Optional[str] = ..., std: _Optional[_Mapping[str, float]] = ...) -> None: ...

class DeviceInfo(_message.Message):
    __slots__ = ("model", "r_cam_imu", "clock_source", "width", "height", "k", "distortion", "software")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    R_CAM_IMU_FIELD_NUMBER: _ClassVar[int]
    CLOCK_SOURCE_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_FIELD_NUMBER: _ClassVar[int]
    SOFTWARE_FIELD_NUMBER: _ClassVar[int]
    model: str
    r_cam_imu: _containers.RepeatedScalarFieldContainer[float]
    clock_source: str
    width: int
    height: int
    k: _containers.RepeatedScalarFieldContainer[float]
    distortion: _containers.RepeatedScalarFieldContainer[float]
    software: str
    def __init__(self, model: _Optional[str] = ..., r_cam_imu: _Optional[_Iterable[float]] = ..., clock_source: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., k: _Optional[_Iterable[float]] = ..., distortion: _Optional[_Iterable[float]] = ..., software: _Optional[str] = ...) -> None: ...

class Hello(_message.Message):
    __slots__ = ("protocol_major", "protocol_minor", "device", "metadata", "session_id", "max_chunk_bytes", "device_time_ns")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    PROTOCOL_MAJOR_FIELD_NUMBER: _ClassVar[int]
    PROTOCOL_MINOR_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    MAX_CHUNK_BYTES_FIELD_NUMBER: _ClassVar[int]
    DEVICE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    protocol_major: int
    protocol_minor: int
    device: DeviceInfo
    metadata: _containers.ScalarMap[str, str]
    session_id: int
    max_chunk_bytes: int
    device_time_ns: int
    def __init__(self, protocol_major: _Optional[int] = ..., protocol_minor: _Optional[int] = ..., device: _Optional[_Union[DeviceInfo, _Mapping]] = ..., metadata: _Optional[_Mapping[str, str]] = ..., session_id: _Optional[int] = ..., max_chunk_bytes: _Optional[int] = ..., device_time_ns: _Optional[int] = ...) -> None: ...

class Chunk(_message.Message):
    __slots__ = ("message_type", "message_id", "total_size", "offset", "data")
    MESSAGE_TYPE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_ID_FIELD_NUMBER: _ClassVar[int]
    TOTAL_SIZE_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    message_type: int
    message_id: int
    total_size: int
    offset: int
    data: bytes
    def __init__(self, message_type: _Optional[int] = ..., message_id: _Optional[int] = ..., total_size: _Optional[int] = ..., offset: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Heartbeat(_message.Message):
    __slots__ = ("device_time_ns", "frames_sent", "frames_dropped", "bytes_sent", "next_sequence")
    class NextSequenceEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: int
        def __init__(self, key: _Optional[int] = ..., value: _Optional[int] = ...) -> None: ...
    DEVICE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SENT_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    BYTES_SENT_FIELD_NUMBER: _ClassVar[int]
    NEXT_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    device_time_ns: int
    frames_sent: int
    frames_dropped: int
    bytes_sent: int
    next_sequence: _containers.ScalarMap[int, int]
    def __init__(self, device_time_ns: _Optional[int] = ..., frames_sent: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., bytes_sent: _Optional[int] = ..., next_sequence: _Optional[_Mapping[int, int]] = ...) -> None: ...

class Shutter(_message.Message):
    __slots__ = ("timestamp_ns", "frame_sequence")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    frame_sequence: int
    def __init__(self, timestamp_ns: _Optional[int] = ..., frame_sequence: _Optional[int] = ...) -> None: ...

class Goodbye(_message.Message):
    __slots__ = ("reason", "frames_sent", "messages_sent", "next_sequence")
    class NextSequenceEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: int
        def __init__(self, key: _Optional[int] = ..., value: _Optional[int] = ...) -> None: ...
    REASON_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SENT_FIELD_NUMBER: _ClassVar[int]
    MESSAGES_SENT_FIELD_NUMBER: _ClassVar[int]
    NEXT_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    reason: str
    frames_sent: int
    messages_sent: int
    next_sequence: _containers.ScalarMap[int, int]
    def __init__(self, reason: _Optional[str] = ..., frames_sent: _Optional[int] = ..., messages_sent: _Optional[int] = ..., next_sequence: _Optional[_Mapping[int, int]] = ...) -> None: ...
