from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional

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
