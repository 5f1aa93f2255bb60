"""Synthetic phone sessions with ground truth: hand shake, rolling shutter, gyro, noise.

The scene is a plane at infinity (pure rotation), textured by a sharp image placed on a
canvas seen by a virtual camera at the identity orientation. A frame row ``v`` is the
average, over its own exposure window ``[t + v/(H-1)·readout, +exposure]``, of the scene
seen through the camera orientation at each instant (the physical model, not a circular
convolution), integrated in linear intensity with enough sub-steps that consecutive
positions are < :data:`MAX_SUBSTEP_PX` apart. Then sensor noise, the gamma response,
8-bit quantisation and JPEG.

Hand-shake model (:func:`hand_shake`): per camera axis, the orientation angle is the sum
of a slow drift (Gaussian noise low-passed at ``drift_hz``) and a physiological tremor
(Gaussian noise band-passed to ``tremor_band_hz``, 8–12 Hz), each scaled to a given RMS
angular *rate* (default 0.04 and 0.10 rad/s for x/y, half about the optical axis z);
the rate is the angle's time derivative. Peaks are a few tenths of a rad/s at scale 1;
``shake_scale`` multiplies both. Because the angle, not the rate, is the stationary
process, the view does not wander off over long sessions.

Everything is deterministic from ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import signal

from .errors import ValidationError
from .model import Calibration, CameraModel, DeviceInfo, Frame, GroundTruth, GyroSeries, Session
from .motion import orientation_track
from .recording import decode_image, encode_image, jpeg_quality
from .response import GammaResponse

#: Largest scene-pixel displacement between two consecutive rendering sub-steps.
MAX_SUBSTEP_PX = 0.3
#: Rate of the noise-free "true" angular velocity stored as ground truth (Hz).
TRUTH_RATE_HZ = 1000.0
#: A typical phone: camera x = -IMU y, camera y = -IMU x, camera z = -IMU z.
PHONE_R_CAM_IMU = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

SKIMAGE_SCENES = ("astronaut", "coffee", "rocket", "chelsea", "camera", "immunohistochemistry",
                  "retina", "hubble_deep_field", "brick", "grass", "gravel", "text", "coins", "moon",
                  "page", "cat", "horse", "clock")


@dataclass(frozen=True)
class ShakeConfig:
    """Hand-shake model parameters (see the module docstring). Rates in rad/s RMS."""

    drift_rate_rms: float = 0.04
    drift_hz: float = 1.5
    tremor_rate_rms: float = 0.10
    tremor_band_hz: tuple = (8.0, 12.0)
    roll_factor: float = 0.5
    shake_scale: float = 1.0


@dataclass(frozen=True)
class SimConfig:
    """What to simulate. Times in ns unless named otherwise; defaults: a mid-range phone.

    ``focal_px`` is the true focal length; ``nominal_focal_px`` (default: true) is what
    the recording claims, so sync can be tested from a wrong guess. Likewise
    ``nominal_readout_ns`` and ``nominal_td_ns``. ``latent_frames``: how many frames, in
    the middle of the session, get a stored sharp latent image (0: all), to keep long
    sample recordings small.
    """

    width: int = 720
    height: int = 480
    fps: float = 30.0
    n_frames: int = 30
    exposure_ns: int = 30_000_000
    readout_ns: int = 25_000_000
    focal_px: float = 700.0
    td_ns: int = 12_000_000
    gyro_rate_hz: float = 200.0
    gyro_noise_rad_s: float = 0.002
    bias_rad_s: tuple = (0.004, -0.003, 0.002)
    R_cam_imu: np.ndarray = field(default_factory=lambda: PHONE_R_CAM_IMU.copy())
    noise_std: float = 0.01
    gamma: float = 2.2
    jpeg_quality: int = 92
    shake: ShakeConfig = ShakeConfig()
    nominal_focal_px: float | None = None
    nominal_readout_ns: int | None = None
    nominal_td_ns: int = 0
    gyro_margin_ns: int = 300_000_000
    start_ns: int = 1_000_000_000
    latent_frames: int = 0
    #: Grid spacing of the ``"dots"`` scene (pixels); widen it for long blurs.
    dots_spacing_px: int = 48


def hand_shake(duration_s: float, shake: ShakeConfig, rng: np.random.Generator,
               rate_hz: float = TRUTH_RATE_HZ) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame angular rate of a hand-held phone.

    Returns
    -------
    t_s : (N,) float64
        Sample times from 0, seconds, at ``rate_hz``.
    omega : (N, 3) float64
        Angular rate about the camera axes, rad/s.
    """
    n = int(np.ceil(duration_s * rate_hz)) + 1
    pad = int(2 * rate_hz)  # filter transients fall outside the returned span
    t = np.arange(n) / rate_hz
    lp = signal.butter(2, shake.drift_hz, btype="low", fs=rate_hz, output="sos")
    bp = signal.butter(2, shake.tremor_band_hz, btype="band", fs=rate_hz, output="sos")
    omega = np.empty((n, 3))
    for axis in range(3):
        parts = []
        for sos, rms in ((lp, shake.drift_rate_rms), (bp, shake.tremor_rate_rms)):
            angle = signal.sosfiltfilt(sos, rng.standard_normal(n + 2 * pad))
            rate = np.gradient(angle, 1.0 / rate_hz)[pad:pad + n]
            parts.append(rate * (rms / max(np.sqrt(np.mean(rate**2)), 1e-12)))
        scale = shake.shake_scale * (shake.roll_factor if axis == 2 else 1.0)
        omega[:, axis] = scale * (parts[0] + parts[1])
    return t, omega


# --------------------------------------------------------------------------- scenes
def load_scene_image(name: str) -> np.ndarray:
    """A sharp RGB uint8 source image: a scikit-image sample name or a file path."""
    if name in SKIMAGE_SCENES:
        from skimage import data

        img = getattr(data, name)()
    else:
        img = cv2.imread(name, cv2.IMREAD_COLOR)
        if img is None:
            raise ValidationError(f"scene {name!r}: not a scikit-image sample "
                                  f"({', '.join(SKIMAGE_SCENES)}) nor a readable image file")
        img = img[..., ::-1]
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = (255 * (img.astype(np.float64) / max(img.max(), 1))).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., :3])


def dots_scene(width: int, height: int, spacing_px: int = 48, sigma_px: float = 0.6) -> np.ndarray:
    """Dark screen with a grid of small bright dots (seed 001's kernel evaluation), linear."""
    img = np.full((height, width), 0.02, np.float32)
    yy, xx = np.mgrid[-3:4, -3:4]
    blob = np.exp(-(xx**2 + yy**2) / (2 * sigma_px**2)).astype(np.float32)
    for y in range(spacing_px // 2, height - 3, spacing_px):
        for x in range(spacing_px // 2, width - 3, spacing_px):
            if y >= 3 and x >= 3:
                img[y - 3:y + 4, x - 3:x + 4] += 0.95 * blob
    return np.repeat(np.clip(img, 0, 1)[..., None], 3, axis=2)


def checker_scene(width: int, height: int, square_px: int = 40) -> np.ndarray:
    """Black/white checkerboard with straight edges (for rolling-shutter checks), linear."""
    yy, xx = np.mgrid[:height, :width]
    board = (((xx // square_px) + (yy // square_px)) % 2).astype(np.float32) * 0.8 + 0.1
    return np.repeat(board[..., None], 3, axis=2)


def make_canvas(scene: str, width: int, height: int, response: GammaResponse, *,
                dots_spacing_px: int = 48) -> np.ndarray:
    """The linear float32 RGB scene canvas of size ``(height, width)``."""
    if scene == "dots":
        return dots_scene(width, height, spacing_px=dots_spacing_px)
    if scene == "checker":
        return checker_scene(width, height)
    if scene == "flat":
        return np.full((height, width, 3), 0.4, np.float32)
    src = load_scene_image(scene)
    sh, sw = src.shape[:2]
    s = max(width / sw, height / sh)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    big = cv2.resize(src, (max(width, int(np.ceil(sw * s))), max(height, int(np.ceil(sh * s)))),
                     interpolation=interp)
    y0 = (big.shape[0] - height) // 2
    x0 = (big.shape[1] - width) // 2
    crop = big[y0:y0 + height, x0:x0 + width]
    return response.to_linear(crop)


# --------------------------------------------------------------------------- rendering
def render_rows(canvas: np.ndarray, K_canvas: np.ndarray, K: np.ndarray, rotations: np.ndarray,
                width: int) -> np.ndarray:
    """Render the canvas through per-row camera orientations.

    Parameters
    ----------
    canvas : (Hc, Wc, 3) float32
        Linear scene seen by a camera with intrinsics ``K_canvas`` at the identity.
    K : (3, 3)
        Intrinsics of the rendered frame.
    rotations : (H, 3, 3)
        World-from-camera orientation of each output row.

    Returns
    -------
    (H, W, 3) float32 image.
    """
    H = rotations.shape[0]
    M = K_canvas @ rotations @ np.linalg.inv(K)  # (H, 3, 3) frame pixel → canvas pixel
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(H, dtype=np.float64)[:, None]
    X = M[:, 0, 0, None] * u + (M[:, 0, 1, None] * v + M[:, 0, 2, None])
    Y = M[:, 1, 0, None] * u + (M[:, 1, 1, None] * v + M[:, 1, 2, None])
    Z = M[:, 2, 0, None] * u + (M[:, 2, 1, None] * v + M[:, 2, 2, None])
    mapx = (X / Z).astype(np.float32)
    mapy = (Y / Z).astype(np.float32)
    return cv2.remap(canvas, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def render_blurred(canvas, K_canvas, K, track, t_frame_ns: int, exposure_ns: int, readout_ns: int,
                   height: int, width: int) -> np.ndarray:
    """Physically blurred linear frame: every row averaged over its own exposure window."""
    rows = np.arange(height)
    row_start = t_frame_ns + rows * (readout_ns / max(height - 1, 1))
    # sub-step count from the largest angular displacement over any row's exposure
    probe = np.linspace(0, 1, 9)
    t_probe = row_start[::max(height // 8, 1), None] + probe[None, :] * exposure_ns
    q = track.at(t_probe)
    dots = np.abs(np.sum(q[:, 1:] * q[:, :-1], axis=-1))
    angle = 2 * np.arccos(np.clip(dots, -1, 1)).sum(axis=1).max()
    extent = K[0, 0] * angle + 0.5 * np.hypot(width, height) * angle  # rotation about z too
    n_sub = int(np.clip(np.ceil(extent / MAX_SUBSTEP_PX), 4, 400))
    acc = np.zeros((height, width, canvas.shape[2]), np.float32)
    for j in range(n_sub):
        t = row_start + (j + 0.5) / n_sub * exposure_ns
        acc += render_rows(canvas, K_canvas, K, track.matrix_at(t), width)
    return acc / n_sub


def simulate_session(scene: str = "astronaut", config: SimConfig = SimConfig(), *,
                     rng: int | np.random.Generator | None = 0,
                     motion=None) -> tuple[Session, list[bytes]]:
    """Render a synthetic session with ground truth.

    Parameters
    ----------
    scene : str
        A scikit-image sample name, an image path, or ``"dots"``, ``"checker"``, ``"flat"``.
    config : SimConfig
    rng : int or Generator
        Seed or generator; the result is a deterministic function of it.
    motion : callable, optional
        ``motion(t_s) -> (N, 3)`` camera-frame angular rate (rad/s) at times ``t_s`` (s from
        the start of the simulated span), replacing the hand-shake model (e.g. a constant
        rate for convention tests).

    Returns
    -------
    session : Session
        Frames hold the decoded JPEG pixels (what a reader of the file gets).
    encoded : list of bytes
        The JPEG bytes of each frame, to write without re-encoding.
    """
    rng = np.random.default_rng(rng)
    c = config
    response = GammaResponse(c.gamma)
    frame_period_ns = 1e9 / c.fps
    t_frames = c.start_ns + np.round(np.arange(c.n_frames) * frame_period_ns).astype(np.int64)
    t_begin = int(t_frames[0]) - c.gyro_margin_ns
    t_end = int(t_frames[-1]) + c.readout_ns + c.exposure_ns + c.gyro_margin_ns
    t_s, omega_cam = hand_shake((t_end - t_begin) * 1e-9, c.shake, rng)
    if motion is not None:
        omega_cam = np.asarray(motion(t_s), dtype=np.float64).reshape(t_s.size, 3)
    R_cam_imu = np.asarray(c.R_cam_imu, dtype=np.float64)
    t_truth_cam = t_begin + np.round(t_s * 1e9).astype(np.int64)

    # ground-truth gyro: noise-free, IMU frame, gyro clock, with the same bias as the
    # measured one so that it goes with the true calibration
    bias = np.asarray(c.bias_rad_s, dtype=np.float64)
    truth_gyro = GyroSeries(t_truth_cam + c.td_ns, omega_cam @ R_cam_imu + bias)
    truth_cal = Calibration(td_ns=c.td_ns, focal_px=c.focal_px, readout_ns=c.readout_ns,
                            bias_rad_s=bias, source="truth")
    track = orientation_track(truth_gyro, truth_cal, R_cam_imu)

    # measured gyro at its own rate and phase on the gyro clock
    period = 1e9 / c.gyro_rate_hz
    g0 = t_begin + c.td_ns + int(rng.uniform(0, period)) + int(period)
    t_gyro = np.arange(g0, t_end + c.td_ns - int(period), period).astype(np.int64)
    w_imu_true = np.stack([np.interp(t_gyro, truth_gyro.timestamps_ns, truth_gyro.omega_rad_s[:, k])
                           for k in range(3)], axis=1)
    w_meas = w_imu_true + c.gyro_noise_rad_s * rng.standard_normal(w_imu_true.shape)
    gyro = GyroSeries(t_gyro, w_meas)

    # canvas large enough for every view
    K = CameraModel.from_focal(c.focal_px, c.width, c.height).K
    q_all = track.quats
    max_angle = float(np.max(2 * np.arccos(np.clip(np.abs(q_all[:, 0]), 0, 1))))
    margin = int(np.ceil(c.focal_px * np.tan(min(max_angle, 1.0)) * 1.3 + 0.3 * max_angle * c.width)) + 16
    cw, ch = c.width + 2 * margin, c.height + 2 * margin
    canvas = make_canvas(scene, cw, ch, response, dots_spacing_px=c.dots_spacing_px)
    K_canvas = CameraModel.from_focal(c.focal_px, cw, ch).K

    frames, encoded, latent = [], [], {}
    for i, tf in enumerate(t_frames):
        lin = render_blurred(canvas, K_canvas, K, track, int(tf), c.exposure_ns, c.readout_ns,
                             c.height, c.width)
        lin = lin + c.noise_std * rng.standard_normal(lin.shape).astype(np.float32)
        img8 = response.to_display_u8(lin)
        jpg = encode_image(img8, "jpeg", c.jpeg_quality)
        frame = Frame(decode_image(jpg, f"simulated frame {i}"), i, int(tf), c.exposure_ns, c.readout_ns,
                      jpeg_quality(jpg))
        frames.append(frame)
        encoded.append(jpg)
        if c.latent_frames and abs(i - (c.n_frames - 1) / 2) > c.latent_frames / 2:
            continue
        t_ref = frame.mid_exposure_ns(c.readout_ns)
        R_ref = track.matrix_at(float(t_ref))
        sharp = render_rows(canvas, K_canvas, K, np.repeat(R_ref[None], c.height, axis=0), c.width)
        latent[i] = response.to_display_u8(sharp)

    nominal = Calibration(td_ns=c.nominal_td_ns, focal_px=c.nominal_focal_px or c.focal_px,
                          readout_ns=c.readout_ns if c.nominal_readout_ns is None else c.nominal_readout_ns,
                          bias_rad_s=np.zeros(3), source="nominal")
    camera = CameraModel.from_focal(nominal.focal_px, c.width, c.height)
    truth = GroundTruth(calibration=truth_cal, latent=latent, gyro=truth_gyro)
    session = Session(camera=camera, device=DeviceInfo("phonedeblur-simulator", R_cam_imu, "simulated"),
                      calibration=nominal, frames=tuple(frames), gyro=gyro, truth=truth,
                      metadata={"simulator_scene": scene, "simulator_gamma": c.gamma,
                                "simulator_noise_std": c.noise_std})
    return session, encoded


__all__ = [
    "MAX_SUBSTEP_PX", "PHONE_R_CAM_IMU", "SKIMAGE_SCENES", "ShakeConfig", "SimConfig", "TRUTH_RATE_HZ",
    "checker_scene", "dots_scene", "hand_shake", "load_scene_image", "make_canvas", "render_blurred",
    "render_rows", "simulate_session"
]
