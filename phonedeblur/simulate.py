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

What real phones add (all off by default; the default sessions are unchanged bit for bit):

* **Translation with scene depth** (``camera_velocity_m_s``, ``sway_speed_rms_m_s``,
  ``background_depth_m``, ``layers``): the camera centre ``c(t)`` (world frame, metres,
  ``c = 0`` at the middle frame) moves at a constant velocity plus a band-limited sway;
  the scene is a stack of textured fronto-parallel planes (:class:`Layer`) at depths
  ``d`` (the background too when ``background_depth_m`` is finite), so the parallax is
  real: a frame pixel ``x`` sees the point of plane ``Z = d`` on the ray
  ``X = c + λ R K⁻¹x``, i.e. the canvas pixel ``K_c (c e_zᵀ + (d − c_z) I) R K⁻¹ x``
  (a homography per row and instant; ``d → ∞`` gives back the rotation-only ``K_c R K⁻¹``).
  Nearer planes occlude farther ones (composited back to front, every sub-step).
* **Moving objects**: a layer with its own ``velocity_m_s`` (world frame) moves relative
  to the world; the camera sees it from ``c(t) − o(t)``, so it is blurred by its own
  motion as well as by the camera's.
* **Lens distortion** (``distortion`` = OpenCV ``(k1, k2[, p1, p2, k3])``): each
  recorded pixel sees the ideal (undistorted) ray of ``cv2.undistortPoints``; the rows
  are the sensor's, read out in their order. ``distortion_in_metadata`` says whether the
  recording's camera model carries the coefficients.
* **Mis-stated metadata**: ``nominal_focal_px`` (the recording's focal, e.g. 2x in
  sensor-array pixels) and ``nominal_exposure_ns`` (the frames' stated exposure, marked
  ``assumed`` in the provenance as an importer would).

Everything is deterministic from ``seed``; the new options draw from a child generator
spawned from it, so they do not change the draws of the existing ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import signal

from .errors import ValidationError
from .model import Calibration, CameraModel, DeviceInfo, Frame, GroundTruth, GyroSeries, Session
from .motion import orientation_track
from .provenance import mark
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
class Layer:
    """A textured fronto-parallel plane of the scene (see the module docstring).

    Attributes
    ----------
    depth_m : float
        Distance along the optical axis of the start camera (metres, > 0).
    rect : (x0, y0, x1, y1)
        The part of the frame it covers as seen from ``c = 0`` at the identity
        orientation, in fractions of the frame width/height (may exceed 0..1).
    scene : str
        Its texture (a :data:`SKIMAGE_SCENES` name, ``"checker"``, ``"dots"``...).
    velocity_m_s : (3,)
        Its own motion (world frame, m/s; zero: static). Position ``o(t) = v·(t − t_mid)``.
    """

    depth_m: float
    rect: tuple = (0.3, 0.3, 0.6, 0.7)
    scene: str = "coffee"
    velocity_m_s: tuple = (0.0, 0.0, 0.0)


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
    #: Camera translation (world frame, m/s) — constant velocity, e.g. walking 0.2–0.5 m/s.
    camera_velocity_m_s: tuple = (0.0, 0.0, 0.0)
    #: RMS speed (m/s, per axis) of a band-limited sway of the camera centre (hand-held: 0.01–0.03).
    sway_speed_rms_m_s: float = 0.0
    sway_band_hz: tuple = (0.3, 2.0)
    #: Depth of the background scene plane (m); ``inf``: at infinity (rotation only).
    background_depth_m: float = float("inf")
    #: Nearer planes and moving objects (:class:`Layer`), any order.
    layers: tuple = ()
    #: True lens distortion, OpenCV coefficients ``(k1, k2[, p1, p2, k3])``; None: none.
    distortion: tuple | None = None
    #: Whether the recording's camera model states the distortion (else it is unknown to it).
    distortion_in_metadata: bool = True
    #: Exposure the frames *state* (ns); None: the true one. Marked assumed in the provenance.
    nominal_exposure_ns: int | None = None

    @property
    def extended(self) -> bool:
        """True if any option beyond the rotation-only model is on (translation, layers, distortion)."""
        return (any(self.camera_velocity_m_s) or self.sway_speed_rms_m_s > 0 or bool(self.layers)
                or np.isfinite(self.background_depth_m) or self.distortion is not None)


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


def _exposure_probe(track, t_frame_ns: int, exposure_ns: int, readout_ns: int, height: int):
    """Rows' exposure starts (ns), probe times (9 per sampled row, ns) and the largest rotation
    angle (rad) any sampled row sweeps over its exposure: what sets the sub-step count."""
    row_start = t_frame_ns + np.arange(height) * (readout_ns / max(height - 1, 1))
    probe = np.linspace(0, 1, 9)
    t_probe = row_start[::max(height // 8, 1), None] + probe[None, :] * exposure_ns
    q = track.at(t_probe)
    dots = np.abs(np.sum(q[:, 1:] * q[:, :-1], axis=-1))
    angle = 2 * np.arccos(np.clip(dots, -1, 1)).sum(axis=1).max()
    return row_start, t_probe, angle


def render_blurred(canvas, K_canvas, K, track, t_frame_ns: int, exposure_ns: int, readout_ns: int,
                   height: int, width: int) -> np.ndarray:
    """Physically blurred linear frame: every row averaged over its own exposure window."""
    row_start, t_probe, angle = _exposure_probe(track, t_frame_ns, exposure_ns, readout_ns, height)
    extent = K[0, 0] * angle + 0.5 * np.hypot(width, height) * angle  # rotation about z too
    n_sub = int(np.clip(np.ceil(extent / MAX_SUBSTEP_PX), 4, 400))
    acc = np.zeros((height, width, canvas.shape[2]), np.float32)
    for j in range(n_sub):
        t = row_start + (j + 0.5) / n_sub * exposure_ns
        acc += render_rows(canvas, K_canvas, K, track.matrix_at(t), width)
    return acc / n_sub


# --------------------------------------------------------------------------- translation, layers, distortion
def camera_translation(config: SimConfig, duration_s: float, t_mid_s: float, rng: np.random.Generator,
                       rate_hz: float = TRUTH_RATE_HZ) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (world frame, m) at ``rate_hz`` from 0: ``c(t) = v·(t − t_mid) + sway(t)``.

    The sway is, per axis, Gaussian noise band-passed to ``sway_band_hz`` as a position,
    scaled so that its time derivative has RMS ``sway_speed_rms_m_s``, and shifted so
    that ``sway(t_mid) = 0`` (the layers' ``rect`` is what the middle frame sees).
    Returns ``(t_s, c)`` with ``c`` of shape (N, 3).
    """
    n = int(np.ceil(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    c = (t - t_mid_s)[:, None] * np.asarray(config.camera_velocity_m_s, np.float64)[None, :]
    if config.sway_speed_rms_m_s > 0:
        pad = int(2 * rate_hz)
        sos = signal.butter(2, config.sway_band_hz, btype="band", fs=rate_hz, output="sos")
        for axis in range(3):
            pos = signal.sosfiltfilt(sos, rng.standard_normal(n + 2 * pad))[pad:pad + n]
            speed = np.gradient(pos, 1.0 / rate_hz)
            pos = pos * (config.sway_speed_rms_m_s / max(np.sqrt(np.mean(speed ** 2)), 1e-12))
            c[:, axis] += pos - np.interp(t_mid_s, t, pos)
    return t, c


@dataclass
class _Plane:
    """One scene plane on the canvas: premultiplied linear RGB, alpha (None: opaque), depth, own velocity."""

    rgb: np.ndarray
    alpha: np.ndarray | None
    depth_m: float
    velocity_m_s: np.ndarray


def _make_planes(scene: str, c: SimConfig, cw: int, ch: int, margin: int, response: GammaResponse) -> list:
    """The background and the layers, back to front."""
    planes = [_Plane(make_canvas(scene, cw, ch, response, dots_spacing_px=c.dots_spacing_px), None,
                     float(c.background_depth_m), np.zeros(3))]
    for layer in sorted(c.layers, key=lambda la: -la.depth_m):
        if not layer.depth_m > 0:
            raise ValidationError(f"Layer depth_m must be > 0, got {layer.depth_m}")
        x0, y0, x1, y1 = layer.rect
        u0, u1 = int(round(margin + x0 * c.width)), int(round(margin + x1 * c.width))
        v0, v1 = int(round(margin + y0 * c.height)), int(round(margin + y1 * c.height))
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, cw), min(v1, ch)
        if u1 - u0 < 2 or v1 - v0 < 2:
            raise ValidationError(f"Layer rect {layer.rect} covers no part of the canvas")
        rgb = np.zeros((ch, cw, 3), np.float32)
        alpha = np.zeros((ch, cw), np.float32)
        rgb[v0:v1, u0:u1] = make_canvas(layer.scene, u1 - u0, v1 - v0, response, dots_spacing_px=c.dots_spacing_px)
        alpha[v0:v1, u0:u1] = 1.0
        planes.append(_Plane(rgb, alpha, float(layer.depth_m), np.asarray(layer.velocity_m_s, np.float64)))
    return planes


def _ideal_pixels(K: np.ndarray, distortion, width: int, height: int):
    """Ideal (undistorted) pixel coordinates ``(u, v)`` (H, W) seen by each recorded pixel, or None."""
    if distortion is None:
        return None
    d = np.asarray(distortion, np.float64).ravel()
    d = np.concatenate([d, np.zeros(max(5 - d.size, 0))]) if d.size < 5 else d
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], -1)[:, None, :]
    und = cv2.undistortPoints(pts, K, d, None, None, K, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9))
    und = und.reshape(height, width, 2)
    return und[..., 0], und[..., 1]


def _maps(M: np.ndarray, width: int, ideal) -> tuple[np.ndarray, np.ndarray]:
    """Canvas coordinates of the frame pixels under per-row homographies ``M`` (H, 3, 3)."""
    H = M.shape[0]
    if ideal is None:
        u = np.arange(width, dtype=np.float64)[None, :]
        v = np.arange(H, dtype=np.float64)[:, None]
    else:
        u, v = ideal
    X = M[:, 0, 0, None] * u + (M[:, 0, 1, None] * v + M[:, 0, 2, None])
    Y = M[:, 1, 0, None] * u + (M[:, 1, 1, None] * v + M[:, 1, 2, None])
    Z = M[:, 2, 0, None] * u + (M[:, 2, 1, None] * v + M[:, 2, 2, None])
    return (X / Z).astype(np.float32), (Y / Z).astype(np.float32)


def render_planes(planes, K_canvas: np.ndarray, K: np.ndarray, rotations: np.ndarray, centres: np.ndarray,
                  t_rel_s: np.ndarray, width: int, ideal=None) -> np.ndarray:
    """Render the scene planes through per-row camera poses, nearer planes over farther ones.

    Parameters
    ----------
    rotations : (H, 3, 3)
        World-from-camera orientation of each output row.
    centres : (H, 3)
        Camera centre of each row (world frame, m).
    t_rel_s : (H,)
        Each row's time from the middle frame (s), for the planes' own motion.
    ideal : (u, v) arrays or None
        Ideal pixel coordinates of each recorded pixel (lens distortion), None: none.

    A plane at depth ``d`` seen from ``c`` (minus the plane's own offset) maps frame pixel
    ``x`` to canvas pixel ``K_c (c e_zᵀ + (d − c_z) I) R K⁻¹ x``; ``d = ∞``: ``K_c R K⁻¹ x``.
    """
    Kinv = np.linalg.inv(K)
    out = None
    for pl in planes:
        if np.isinf(pl.depth_m):
            M = K_canvas @ rotations @ Kinv
        else:
            c = centres - pl.velocity_m_s[None, :] * t_rel_s[:, None]
            A = np.zeros((c.shape[0], 3, 3))
            A[:, :, 2] = c
            A += (pl.depth_m - c[:, 2])[:, None, None] * np.eye(3)[None]
            M = K_canvas @ A @ rotations @ Kinv
        mapx, mapy = _maps(M, width, ideal)
        if pl.alpha is None:
            out = cv2.remap(pl.rgb, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            continue
        rgb = cv2.remap(pl.rgb, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        a = cv2.remap(pl.alpha, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out = rgb + (1.0 - a)[..., None] * out
    return out


def _render_blurred_planes(planes, K_canvas, K, track, centre_at, t_mid_ns: float, t_frame_ns: int,
                           exposure_ns: int, readout_ns: int, height: int, width: int, ideal,
                           d_min: float, v_rel_max: float) -> np.ndarray:
    """:func:`render_blurred` for the plane scene: each row averaged over its own exposure window."""
    row_start, t_probe, angle = _exposure_probe(track, t_frame_ns, exposure_ns, readout_ns, height)
    cp = centre_at(t_probe.ravel()).reshape(t_probe.shape + (3,))
    travel = float(np.linalg.norm(np.diff(cp, axis=1), axis=-1).sum(axis=1).max())
    travel += v_rel_max * exposure_ns * 1e-9
    extent = K[0, 0] * angle + 0.5 * np.hypot(width, height) * angle + K[0, 0] * travel / d_min
    n_sub = int(np.clip(np.ceil(extent / MAX_SUBSTEP_PX), 4, 400))
    acc = np.zeros((height, width, 3), np.float32)
    for j in range(n_sub):
        t = row_start + (j + 0.5) / n_sub * exposure_ns
        acc += render_planes(planes, K_canvas, K, track.matrix_at(t), centre_at(t), (t - t_mid_ns) * 1e-9,
                             width, ideal)
    return acc / n_sub


def simulate_gyro(c: SimConfig, t_begin: int, t_end: int, rng: np.random.Generator, *, motion=None):
    """The hand shake over ``[t_begin, t_end]`` (camera clock, ns) and its gyro.

    Draws, in this order, the shake (:func:`hand_shake`, or ``motion``), the measured
    gyro's phase and its noise from ``rng`` (what :func:`simulate_session` draws first).

    Returns
    -------
    truth_gyro : GyroSeries
        Noise-free rate at :data:`TRUTH_RATE_HZ`, IMU frame, gyro clock, with the measured
        gyro's bias (so that it goes with the true calibration).
    truth_cal : Calibration
        ``td_ns``, ``focal_px``, ``readout_ns`` and bias of ``c`` (source ``"truth"``).
    track : OrientationTrack
        The true camera orientation (camera clock), identity at ``t_begin``.
    gyro : GyroSeries
        The measured gyro at ``c.gyro_rate_hz``, random phase, noise ``c.gyro_noise_rad_s``.
    """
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
    return truth_gyro, truth_cal, track, GyroSeries(t_gyro, w_meas)


def make_planes(scene: str, config: SimConfig, canvas_width: int, canvas_height: int, margin_px: int,
                response: GammaResponse) -> list:
    """The scene planes of ``config`` (background, then ``config.layers``) on a canvas, back to front.

    Each has ``rgb`` (premultiplied linear), ``alpha`` (None: opaque), ``depth_m`` and
    ``velocity_m_s``; a layer's ``rect`` is in fractions of ``config.width``/``height``
    from ``margin_px`` on both axes. The input of :func:`render_planes`.
    """
    return _make_planes(scene, config, canvas_width, canvas_height, margin_px, response)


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
    truth_gyro, truth_cal, track, gyro = simulate_gyro(c, t_begin, t_end, rng, motion=motion)
    R_cam_imu = np.asarray(c.R_cam_imu, dtype=np.float64)

    # canvas large enough for every view
    K = CameraModel.from_focal(c.focal_px, c.width, c.height).K
    q_all = track.quats
    max_angle = float(np.max(2 * np.arccos(np.clip(np.abs(q_all[:, 0]), 0, 1))))
    margin = int(np.ceil(c.focal_px * np.tan(min(max_angle, 1.0)) * 1.3 + 0.3 * max_angle * c.width)) + 16
    extended = c.extended
    if extended:
        # translation: camera centre track from a child generator (the parent's draws stay as they were)
        child = rng.spawn(1)[0]
        t_mid_ns = float(t_frames[len(t_frames) // 2])
        tc_s, centres = camera_translation(c, (t_end - t_begin) * 1e-9, (t_mid_ns - t_begin) * 1e-9, child)
        tc_ns = t_begin + tc_s * 1e9

        def centre_at(t_ns):
            t_ns = np.asarray(t_ns, np.float64)
            return np.stack([np.interp(t_ns, tc_ns, centres[:, k]) for k in range(3)], axis=-1)

        if np.isfinite(c.background_depth_m):
            margin += int(np.ceil(c.focal_px * np.abs(centres[:, :2]).max() / c.background_depth_m * 1.2))
        cw, ch = c.width + 2 * margin, c.height + 2 * margin
        planes = _make_planes(scene, c, cw, ch, margin, response)
        d_min = min(pl.depth_m for pl in planes)
        v_rel_max = max((float(np.linalg.norm(pl.velocity_m_s)) for pl in planes), default=0.0)
        ideal = _ideal_pixels(K, c.distortion, c.width, c.height)
    else:
        cw, ch = c.width + 2 * margin, c.height + 2 * margin
        canvas = make_canvas(scene, cw, ch, response, dots_spacing_px=c.dots_spacing_px)
    K_canvas = CameraModel.from_focal(c.focal_px, cw, ch).K

    frames, encoded, latent = [], [], {}
    stated_exposure = c.exposure_ns if c.nominal_exposure_ns is None else int(c.nominal_exposure_ns)
    for i, tf in enumerate(t_frames):
        if extended:
            lin = _render_blurred_planes(planes, K_canvas, K, track, centre_at, t_mid_ns, int(tf), c.exposure_ns,
                                         c.readout_ns, c.height, c.width, ideal, d_min, v_rel_max)
        else:
            lin = render_blurred(canvas, K_canvas, K, track, int(tf), c.exposure_ns, c.readout_ns,
                                 c.height, c.width)
        lin = lin + c.noise_std * rng.standard_normal(lin.shape).astype(np.float32)
        img8 = response.to_display_u8(lin)
        jpg = encode_image(img8, "jpeg", c.jpeg_quality)
        frame = Frame(decode_image(jpg, f"simulated frame {i}"), i, int(tf), stated_exposure, c.readout_ns,
                      jpeg_quality(jpg))
        frames.append(frame)
        encoded.append(jpg)
        if c.latent_frames and abs(i - (c.n_frames - 1) / 2) > c.latent_frames / 2:
            continue
        t_ref = int(round(tf + 0.5 * c.readout_ns + 0.5 * c.exposure_ns))   # true mid-exposure, centre row
        R_ref = track.matrix_at(float(t_ref))
        R_rows = np.repeat(R_ref[None], c.height, axis=0)
        if extended:
            sharp = render_planes(planes, K_canvas, K, R_rows, np.repeat(centre_at(float(t_ref))[None], c.height, 0),
                                  np.full(c.height, (t_ref - t_mid_ns) * 1e-9), c.width, ideal)
        else:
            sharp = render_rows(canvas, K_canvas, K, R_rows, c.width)
        latent[i] = response.to_display_u8(sharp)

    nominal = Calibration(td_ns=c.nominal_td_ns, focal_px=c.nominal_focal_px or c.focal_px,
                          readout_ns=c.readout_ns if c.nominal_readout_ns is None else c.nominal_readout_ns,
                          bias_rad_s=np.zeros(3), source="nominal")
    camera = CameraModel.from_focal(nominal.focal_px, c.width, c.height)
    meta = {"simulator_scene": scene, "simulator_gamma": c.gamma, "simulator_noise_std": c.noise_std}
    if c.distortion is not None and c.distortion_in_metadata:
        camera = CameraModel(K=camera.K, width=c.width, height=c.height, distortion=np.asarray(c.distortion, float))
    if extended:
        meta["simulator_translation"] = (f"velocity {list(c.camera_velocity_m_s)} m/s, sway {c.sway_speed_rms_m_s} "
                                         f"m/s RMS, background depth {c.background_depth_m} m, "
                                         f"{len(c.layers)} layer(s)")
        meta["simulator_layers"] = "; ".join(f"depth {la.depth_m} m rect {list(la.rect)} scene {la.scene} "
                                             f"velocity {list(la.velocity_m_s)} m/s" for la in c.layers)
        meta["simulator_distortion"] = str(None if c.distortion is None else list(c.distortion))
        if c.distortion is not None and not c.distortion_in_metadata:
            mark(meta, "distortion", "assumed", "none (the simulated recorder states none)")
    if c.nominal_exposure_ns is not None:
        meta["simulator_true_exposure_ns"] = c.exposure_ns
        mark(meta, "exposure", "assumed", f"{c.nominal_exposure_ns / 1e6:g} ms (simulated recorder states none; "
                                          f"the true exposure differs)" if c.nominal_exposure_ns != c.exposure_ns
             else f"{c.nominal_exposure_ns / 1e6:g} ms (simulated)")
    truth = GroundTruth(calibration=truth_cal, latent=latent, gyro=truth_gyro)
    session = Session(camera=camera, device=DeviceInfo("phonedeblur-simulator", R_cam_imu, "simulated"),
                      calibration=nominal, frames=tuple(frames), gyro=gyro, truth=truth, metadata=meta)
    return session, encoded


__all__ = [
    "MAX_SUBSTEP_PX", "PHONE_R_CAM_IMU", "SKIMAGE_SCENES", "ShakeConfig", "SimConfig", "TRUTH_RATE_HZ",
    "checker_scene", "dots_scene", "hand_shake", "load_scene_image", "make_canvas", "make_planes", "render_blurred",
    "render_planes", "render_rows", "simulate_gyro", "simulate_session"
]
