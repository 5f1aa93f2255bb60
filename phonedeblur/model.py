"""The data model of a phone session: frames, gyro, camera, device, calibration, truth.

Conventions (shared by every module and file format; see ``DESIGN.md``):

* Time is integer nanoseconds (``int64``). There are two clocks, related by
  ``t_gyro = t_cam + td_ns``.
* A frame's ``timestamp_ns`` is the start of exposure of its first (top) row, camera
  clock. ``readout_ns`` is the time from the start of the first row to the start of the
  last row; row ``v`` of an image ``H`` rows high exposes over
  ``[t + v/(H-1)·readout_ns, that + exposure_ns]``. Global shutter is ``readout_ns = 0``.
* Pixels are ``(u, v)`` = (column, row), origin at the centre of the top-left pixel.
* The camera frame is OpenCV's (x right, y down, z forward);
  ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
* Gyro samples are angular rate in rad/s in the IMU frame, gyro clock;
  ``ω_cam = R_cam_imu · ω_imu``.
* Orientation ``R(t)`` is world-from-camera, ``dR/dt = R·[ω_cam]×``; a pixel ``x0`` seen
  at ``t0`` appears at ``t`` at ``x ~ K R(t)ᵀ R(t0) K⁻¹ x0``.
* Images are display-referred ``uint8`` or ``uint16``, ``(H, W)`` or ``(H, W, 3)`` RGB.

Every type validates itself on construction and raises
:class:`~phonedeblur.errors.ValidationError` naming what is wrong and where.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .errors import ValidationError

CalibrationSource = Literal["nominal", "estimated", "truth", "recorder", "assumed"]


def _as_matrix3(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3, 3):
        raise ValidationError(f"{name} must be 3x3, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{name} has non-finite entries: {arr.tolist()}")
    return arr


def _check_image(image: np.ndarray, where: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValidationError(f"{where}: image must be a numpy array, got {type(image).__name__}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValidationError(f"{where}: image must be (H, W) or (H, W, 3), got {image.shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise ValidationError(f"{where}: image dtype must be uint8 or uint16, got {image.dtype}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValidationError(f"{where}: image too small: {image.shape}")
    return image


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera intrinsics at a given image size.

    Attributes
    ----------
    K : (3, 3) float64
        Intrinsic matrix in pixels (see the module conventions).
    width, height : int
        Image size in pixels the intrinsics refer to.
    distortion : (n,) float64 or None
        OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3...])``, ``None`` if none.
    """

    K: np.ndarray
    width: int
    height: int
    distortion: np.ndarray | None = None

    def __post_init__(self):
        K = _as_matrix3(self.K, "CameraModel.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[2, 0] != 0 or K[2, 1] != 0:
            raise ValidationError(f"CameraModel.K is not an intrinsic matrix: {K.tolist()}")
        object.__setattr__(self, "K", K)
        if int(self.width) < 2 or int(self.height) < 2:
            raise ValidationError(f"CameraModel size {self.width}x{self.height} is too small")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.distortion is not None:
            d = np.asarray(self.distortion, dtype=np.float64).ravel()
            if not np.all(np.isfinite(d)):
                raise ValidationError(f"CameraModel.distortion has non-finite entries: {d}")
            object.__setattr__(self, "distortion", d if np.any(d) else None)

    @classmethod
    def from_focal(cls, focal_px: float, width: int, height: int) -> "CameraModel":
        """Square pixels, principal point at the image centre ``((W-1)/2, (H-1)/2)``."""
        K = np.array([[focal_px, 0, (width - 1) / 2], [0, focal_px, (height - 1) / 2], [0, 0, 1]])
        return cls(K=K, width=width, height=height)

    @property
    def focal_px(self) -> float:
        """Mean focal length ``(fx + fy)/2`` in pixels."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def with_focal(self, focal_px: float) -> "CameraModel":
        """The same camera with ``fx, fy`` scaled so that their mean is ``focal_px``."""
        K = self.K.copy()
        s = focal_px / self.focal_px
        K[0, 0] *= s
        K[1, 1] *= s
        return replace(self, K=K)


@dataclass(frozen=True)
class DeviceInfo:
    """What the recording device says about itself.

    Attributes
    ----------
    model : str
        Device model name (e.g. ``"Pixel 7"`` or ``"phonedeblur-simulator"``).
    R_cam_imu : (3, 3) float64
        Rotation mapping IMU-frame vectors to the camera frame: ``ω_cam = R_cam_imu ω_imu``.
    clock_source : str
        How the device relates camera and gyro clocks (e.g. ``"REALTIME"``, ``"unknown"``).
    """

    model: str = "unknown"
    R_cam_imu: np.ndarray = field(default_factory=lambda: np.eye(3))
    clock_source: str = "unknown"

    def __post_init__(self):
        R = _as_matrix3(self.R_cam_imu, "DeviceInfo.R_cam_imu")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValidationError(f"DeviceInfo.R_cam_imu is not a rotation: {R.tolist()}")
        object.__setattr__(self, "R_cam_imu", R)


@dataclass(frozen=True)
class Calibration:
    """Gyro-camera calibration: clock offset, focal length, readout time, gyro bias.

    Attributes
    ----------
    td_ns : int
        Clock offset, ``t_gyro = t_cam + td_ns``.
    focal_px : float
        Focal length in pixels (mean of fx, fy).
    readout_ns : int
        Rolling-shutter readout time (first row start to last row start).
    bias_rad_s : (3,) float64
        Gyro bias in the IMU frame; the true rate is ``measured - bias``.
    source : str
        ``"nominal"`` (from the device or an assumption), ``"estimated"`` (by sync),
        ``"truth"`` (simulator), ``"recorder"`` (measured by the recording app).
    std : dict[str, float]
        One-sigma uncertainties of estimated fields, same units (``td_ns``: ns...).
    """

    td_ns: int = 0
    focal_px: float = 1.0
    readout_ns: int = 0
    bias_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = "nominal"
    std: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "td_ns", int(self.td_ns))
        object.__setattr__(self, "readout_ns", int(self.readout_ns))
        if not np.isfinite(self.focal_px) or self.focal_px <= 0:
            raise ValidationError(f"Calibration.focal_px must be positive, got {self.focal_px}")
        object.__setattr__(self, "focal_px", float(self.focal_px))
        if self.readout_ns < 0:
            raise ValidationError(f"Calibration.readout_ns must be >= 0, got {self.readout_ns}")
        b = np.asarray(self.bias_rad_s, dtype=np.float64).reshape(-1)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise ValidationError(f"Calibration.bias_rad_s must be 3 finite values, got {b}")
        object.__setattr__(self, "bias_rad_s", b)

    def as_dict(self) -> dict:
        """JSON-ready ``{"source", "td_ms", "focal_px", "readout_ms", "bias_rad_s", "std"}``
        (times in ms; ``std`` as stored, same units as the fields it names)."""
        return {"source": self.source, "td_ms": self.td_ns / 1e6, "focal_px": self.focal_px,
                "readout_ms": self.readout_ns / 1e6, "bias_rad_s": self.bias_rad_s.tolist(),
                "std": {k: float(v) for k, v in self.std.items()}}


@dataclass(frozen=True)
class Frame:
    """One camera frame with its exposure timing (camera clock).

    Attributes
    ----------
    image : (H, W) or (H, W, 3) uint8/uint16
        Display-referred pixels, RGB order for colour.
    sequence : int
        Frame number as given by the device (increasing; gaps mean dropped frames).
    timestamp_ns : int
        Start of exposure of the first row, camera clock.
    exposure_ns : int
        Exposure time of each row.
    readout_ns : int
        Readout time reported by the device for this frame (0: global shutter).
    jpeg_quality : int or None
        IJG-equivalent quality of the JPEG the image was decoded from
        (:func:`phonedeblur.recording.jpeg_quality`); None if not JPEG or unknown. JPEG
        removes much of the noise the deconvolution's noise estimate sees, by an amount
        that depends on the quality (docs/pipeline.md).
    """

    image: np.ndarray
    sequence: int
    timestamp_ns: int
    exposure_ns: int
    readout_ns: int = 0
    jpeg_quality: int | None = None

    def __post_init__(self):
        _check_image(self.image, f"frame {self.sequence}")
        for name in ("sequence", "timestamp_ns", "exposure_ns", "readout_ns"):
            object.__setattr__(self, name, int(getattr(self, name)))
        if self.exposure_ns <= 0:
            raise ValidationError(f"frame {self.sequence}: exposure_ns must be > 0, got {self.exposure_ns}")
        if self.readout_ns < 0:
            raise ValidationError(f"frame {self.sequence}: readout_ns must be >= 0, got {self.readout_ns}")
        if self.jpeg_quality is not None and not 1 <= int(self.jpeg_quality) <= 100:
            raise ValidationError(f"frame {self.sequence}: jpeg_quality must be in 1..100, got {self.jpeg_quality}")

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def row_start_ns(self, v, readout_ns: int | None = None):
        """Start of exposure of row(s) ``v`` (camera clock, ns, float for fractional rows)."""
        r = self.readout_ns if readout_ns is None else readout_ns
        return self.timestamp_ns + np.asarray(v, dtype=np.float64) * (r / max(self.height - 1, 1))

    def mid_exposure_ns(self, readout_ns: int | None = None) -> int:
        """Middle of the exposure of the centre row: the default latent reference time."""
        r = self.readout_ns if readout_ns is None else readout_ns
        return int(round(self.timestamp_ns + 0.5 * r + 0.5 * self.exposure_ns))


@dataclass(frozen=True)
class GyroSeries:
    """Gyroscope samples: angular rate in the IMU frame, gyro clock.

    Attributes
    ----------
    timestamps_ns : (N,) int64
        Strictly increasing sample times, gyro clock.
    omega_rad_s : (N, 3) float64
        Angular rate about the IMU axes, rad/s.
    """

    timestamps_ns: np.ndarray
    omega_rad_s: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.timestamps_ns)
        if t.ndim != 1:
            raise ValidationError(f"GyroSeries.timestamps_ns must be 1-D, got shape {t.shape}")
        if t.size and not np.issubdtype(t.dtype, np.integer):
            raise ValidationError(f"GyroSeries.timestamps_ns must be integer ns, got dtype {t.dtype}")
        t = t.astype(np.int64)
        w = np.asarray(self.omega_rad_s, dtype=np.float64)
        if w.shape != (t.size, 3):
            raise ValidationError(f"GyroSeries.omega_rad_s must be ({t.size}, 3), got {w.shape}")
        bad = np.flatnonzero(~np.all(np.isfinite(w), axis=1))
        if bad.size:
            raise ValidationError(
                f"GyroSeries: {bad.size} non-finite samples, first at index {bad[0]} (t={t[bad[0]]} ns)")
        d = np.diff(t)
        nm = np.flatnonzero(d <= 0)
        if nm.size:
            i = nm[0]
            raise ValidationError(
                f"GyroSeries.timestamps_ns not strictly increasing at index {i + 1}: "
                f"{t[i]} ns then {t[i + 1]} ns")
        object.__setattr__(self, "timestamps_ns", t)
        object.__setattr__(self, "omega_rad_s", w)

    def __len__(self) -> int:
        return int(self.timestamps_ns.size)

    @property
    def rate_hz(self) -> float:
        """Median sample rate (Hz); 0 for fewer than two samples."""
        if len(self) < 2:
            return 0.0
        return float(1e9 / np.median(np.diff(self.timestamps_ns)))

    def slice_ns(self, t0_ns: int, t1_ns: int) -> "GyroSeries":
        """The samples with ``t0_ns <= t <= t1_ns``."""
        i0, i1 = np.searchsorted(self.timestamps_ns, [t0_ns, t1_ns], side="left")
        i1 = np.searchsorted(self.timestamps_ns, t1_ns, side="right")
        return GyroSeries(self.timestamps_ns[i0:i1], self.omega_rad_s[i0:i1])

    @staticmethod
    def concatenate(parts: list["GyroSeries"]) -> "GyroSeries":
        if not parts:
            return GyroSeries(np.zeros(0, np.int64), np.zeros((0, 3)))
        return GyroSeries(np.concatenate([p.timestamps_ns for p in parts]),
                          np.concatenate([p.omega_rad_s for p in parts]))


@dataclass(frozen=True)
class GroundTruth:
    """What the simulator knows and the pipeline must estimate.

    Attributes
    ----------
    calibration : Calibration
        True td, focal, readout and bias (``source="truth"``).
    latent : dict[int, ndarray]
        Sharp latent image per frame sequence, display-referred like the frames, at the
        frame's reference orientation (mid-exposure of the centre row).
    gyro : GyroSeries or None
        Noise-free angular rate in the IMU frame on the gyro clock, with the true bias
        added (so it goes with ``calibration``), sampled densely enough (1 kHz by default)
        that kernels rendered from it are exact.
    depth_m : dict[int, ndarray]
        Depth per frame sequence (float32 ``(H, W)``, metres along the camera's optical axis,
        at the latent's pose); empty where the simulator's scene has none (plane at infinity).
    pivot_m : (3,) float64 or None
        Centre of rotation of the hand (seed 000's ``l_c``): the point, in the main camera's
        frame (metres; fixed on the phone), the phone rotates about; None: the lens centre.
    """

    calibration: Calibration
    latent: dict = field(default_factory=dict)
    gyro: GyroSeries | None = None
    depth_m: dict = field(default_factory=dict)
    pivot_m: np.ndarray | None = None


@dataclass(frozen=True)
class CameraStream:
    """A further camera of the same phone in one session (e.g. the tele beside the wide).

    The session's own ``camera``/``frames``/``calibration`` are its *main* camera; each
    stream adds another with its own intrinsics, frames (own exposure, readout and
    timestamps, camera clock; ``calibration.td_ns`` relates it to the gyro clock like the
    main camera's) and the extrinsics to the main camera.

    Attributes
    ----------
    name : str
        Short unique name (``"tele"``), used in topic names (``/cameras/<name>/...``).
    camera : CameraModel
    calibration : Calibration
        Its td, focal and readout (bias as the main camera's: one gyro).
    frames : tuple of Frame
        Sorted by timestamp; a frame pairs with the main frame of the same ``sequence``.
    R_main_cam : (3, 3) float64
        Rotation from this camera's frame to the main camera's: ``x_main = R_main_cam x_cam
        + t_main_cam_m`` (OpenCV camera frames).
    t_main_cam_m : (3,) float64
        This camera's centre in the main camera's frame (metres): the baseline.
    truth_latent : dict[int, ndarray]
        Simulator truth: sharp image per sequence at the main frame's reference pose.
    truth_depth_m : dict[int, ndarray]
        Simulator truth: depth (m, float32 ``(H, W)``) per sequence, same pose.
    """

    name: str
    camera: CameraModel
    calibration: Calibration
    frames: tuple
    R_main_cam: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_main_cam_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    truth_latent: dict = field(default_factory=dict)
    truth_depth_m: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.name or not all(ch.isalnum() or ch in "_-" for ch in self.name):
            raise ValidationError(f"CameraStream.name must be a non-empty [A-Za-z0-9_-] name, got {self.name!r}")
        R = _as_matrix3(self.R_main_cam, f"camera {self.name}: R_main_cam")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValidationError(f"camera {self.name}: R_main_cam is not a rotation: {R.tolist()}")
        object.__setattr__(self, "R_main_cam", R)
        t = np.asarray(self.t_main_cam_m, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValidationError(f"camera {self.name}: t_main_cam_m must be 3 finite values (m), got {t}")
        object.__setattr__(self, "t_main_cam_m", t)
        frames = tuple(self.frames)
        object.__setattr__(self, "frames", frames)
        for i, f in enumerate(frames):
            if (f.width, f.height) != (self.camera.width, self.camera.height):
                raise ValidationError(f"camera {self.name}: frame {f.sequence} (index {i}) is {f.width}x{f.height}, "
                                      f"camera is {self.camera.width}x{self.camera.height}")
            if i and f.timestamp_ns <= frames[i - 1].timestamp_ns:
                raise ValidationError(f"camera {self.name}: frame {f.sequence} (index {i}) timestamp "
                                      f"{f.timestamp_ns} ns is not after the previous frame's")

    def frame_by_sequence(self, sequence: int) -> Frame:
        """The frame with this sequence number (``KeyError`` naming the camera if none)."""
        for f in self.frames:
            if f.sequence == sequence:
                return f
        raise KeyError(f"camera {self.name}: no frame with sequence {sequence}")

    def camera_for(self, calibration: Calibration | None = None) -> CameraModel:
        """The camera model with the focal length of ``calibration`` (default: its own)."""
        return self.camera.with_focal((calibration or self.calibration).focal_px)


@dataclass(frozen=True)
class Session:
    """One recording: frames and gyro with what is known about the device.

    Frames are sorted by ``timestamp_ns``; frame sizes equal the camera size. ``cameras``
    holds the further cameras of a multi-camera session (:class:`CameraStream`; empty for
    the usual one-camera session, whose camera is then the main one).
    """

    camera: CameraModel
    device: DeviceInfo
    calibration: Calibration
    frames: tuple
    gyro: GyroSeries
    truth: GroundTruth | None = None
    metadata: dict = field(default_factory=dict)
    cameras: tuple = ()

    def __post_init__(self):
        cams = tuple(self.cameras)
        object.__setattr__(self, "cameras", cams)
        names = [c.name for c in cams]
        if len(set(names)) != len(names) or "main" in names:
            raise ValidationError(f"Session.cameras: names must be unique and not 'main', got {names}")
        frames = tuple(self.frames)
        object.__setattr__(self, "frames", frames)
        for i, f in enumerate(frames):
            if (f.width, f.height) != (self.camera.width, self.camera.height):
                raise ValidationError(
                    f"frame {f.sequence} (index {i}) is {f.width}x{f.height}, camera is "
                    f"{self.camera.width}x{self.camera.height}")
            if i and f.timestamp_ns <= frames[i - 1].timestamp_ns:
                raise ValidationError(
                    f"frame {f.sequence} (index {i}) timestamp {f.timestamp_ns} ns is not after "
                    f"the previous frame's {frames[i - 1].timestamp_ns} ns")

    def frame_index(self, sequence: int) -> int:
        """Index in ``frames`` of the frame with this sequence number."""
        for i, f in enumerate(self.frames):
            if f.sequence == sequence:
                return i
        raise KeyError(f"no frame with sequence {sequence}")

    def camera_for(self, calibration: Calibration | None = None) -> CameraModel:
        """The camera model with the focal length of ``calibration`` (default: the session's)."""
        c = calibration or self.calibration
        return self.camera.with_focal(c.focal_px)

    def stream(self, name: str) -> CameraStream:
        """The further camera called ``name`` (``KeyError`` listing the names if none)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in this session (cameras: main"
                       f"{''.join(', ' + c.name for c in self.cameras)})")


__all__ = [
    "Calibration", "CalibrationSource", "CameraModel", "CameraStream", "DeviceInfo", "Frame", "GroundTruth", "GyroSeries",
    "Session"
]
