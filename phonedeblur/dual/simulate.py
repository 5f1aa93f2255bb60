"""A simulated dual-lens phone (wide + tele) over a scene with depth, with ground truth.

Seed 000, "Unconstrained Dual-lens Cameras" (Mohan, Girish, Rajagopalan, ICCV 2019),
eq. 11: lens ``n`` records ``I_B^n = Σ_p w^n(p) · P^n(R_p (X − l_c) + l_c + l_b)``: one
rotation of the phone, about a centre of rotation ``l_c`` in the hand, seen through each
lens's intrinsics, exposure window and rolling-shutter readout, from its own place on the
phone (the baseline ``l_b``). Both lenses look the same way (parallel optical axes,
``R_main_cam = I``).

Geometry (metres, OpenCV camera frames). The world frame is the main (wide) camera's at
the identity orientation of the simulated hand-shake track (:func:`~phonedeblur.simulate.
simulate_gyro`). The phone turns about the pivot ``P = pivot_m`` (fixed in the world);
lens ``n``, at ``b_n`` on the phone (``b = 0`` for the wide, the baseline for the tele),
is at ``c_n(t) = P + R(t)(b_n − P)`` with orientation ``R(t)``. The scene is a stack of
textured fronto-parallel planes (:class:`~phonedeblur.simulate.Layer`) in front of a
background plane at ``background_depth_m``, rendered by
:func:`~phonedeblur.simulate.render_planes` (each row over its own exposure, nearer planes
over farther, every sub-step). A layer's ``rect`` is in fractions of the **tele** view
(the part both lenses see) at the identity.

The scene canvas is sampled at the tele's focal length (the finest of the two), so the
wide view is an area-reduction of it: the wide renders from a Gaussian-prefiltered copy
(σ = 0.5·f_tele/f_wide canvas pixels) so that it does not alias.

Truth (per frame sequence, both lenses at the **main frame's** reference pose: the
orientation and lens centres at the wide frame's mid-exposure, centre row, so the two
sharp views are scene-consistent): the sharp images and the depth maps (metres along each
camera's axis). The session's main camera is the wide; the tele is a
:class:`~phonedeblur.model.CameraStream` called ``"tele"``.

Defaults are a 26 mm-equivalent wide and a 77 mm-equivalent tele (35 mm-equivalent focal
lengths over a 36 mm frame width), 1.6 cm apart, different sizes, exposures (the tele's
smaller aperture needs a longer one) and readouts, and a pivot 10 cm behind the wide
lens (wrist/elbow rotation puts it 5–15 cm behind). The default shake is 2.5× the
one-camera simulator's (a hard shake: peaks of 1–2 rad/s), so that the blurred pair scores
near seed 000's blurred figure (22.4 dB: 22–24 dB over the first sessions of
``benchmarks/bench_dual.py``); every value is settable. :func:`varied_config` draws the
benchmark's sessions (scene layout, depths, baseline, pivot).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..errors import ValidationError
from ..model import Calibration, CameraModel, CameraStream, DeviceInfo, Frame, GroundTruth, Session
from ..recording import decode_image, encode_image, jpeg_quality
from ..response import GammaResponse
from ..simulate import Layer, ShakeConfig, SimConfig, make_planes, render_planes, simulate_gyro

#: Frame width of the 35 mm format that "equivalent focal length" refers to (mm).
FULL_FRAME_WIDTH_MM = 36.0
#: Largest scene displacement (tele pixels) between rendering sub-steps.
MAX_SUBSTEP_PX = 0.4


@dataclass(frozen=True)
class LensConfig:
    """One lens of the phone. Times in ns; lengths in metres.

    Attributes
    ----------
    name : str
    equivalent_focal_mm : float
        35 mm-equivalent focal length: ``focal_px = f_eq / 36 mm · width``.
    width, height : int
        Image size (pixels).
    exposure_ns, readout_ns : int
        Exposure of each row; rolling-shutter readout (first to last row start).
    start_offset_ns : int
        Start of this lens's frame relative to the rig's frame time (camera clock).
    position_m : (3,)
        Lens centre on the phone, in the main camera's frame (the wide is at 0).
    noise_std : float
        Sensor noise (linear intensity, std).
    jpeg_quality : int
    """

    name: str
    equivalent_focal_mm: float
    width: int
    height: int
    exposure_ns: int
    readout_ns: int
    start_offset_ns: int = 0
    position_m: tuple = (0.0, 0.0, 0.0)
    noise_std: float = 0.01
    jpeg_quality: int = 92

    @property
    def focal_px(self) -> float:
        return float(self.equivalent_focal_mm / FULL_FRAME_WIDTH_MM * self.width)

    def camera(self) -> CameraModel:
        return CameraModel.from_focal(self.focal_px, self.width, self.height)


WIDE = LensConfig("wide", 26.0, 384, 288, exposure_ns=20_000_000, readout_ns=20_000_000, noise_std=0.008)
TELE = LensConfig("tele", 77.0, 320, 240, exposure_ns=50_000_000, readout_ns=14_000_000,
                  position_m=(0.016, 0.0, 0.0), noise_std=0.012)

DEFAULT_LAYERS = (Layer(1.2, (0.05, 0.10, 0.45, 0.60), "coffee"),
                  Layer(2.5, (0.50, 0.35, 0.95, 0.90), "rocket"),
                  Layer(5.0, (0.25, 0.55, 0.70, 1.05), "chelsea"))


@dataclass(frozen=True)
class DualSimConfig:
    """What to simulate (see the module docstring). Times in ns, lengths in metres.

    ``pivot_m`` is the centre of rotation in the main camera's frame (``(0, 0, −0.1)``:
    10 cm behind the wide lens). ``shake`` is the one-camera simulator's hand-shake model;
    the gyro (rate, noise, bias, td, ``R_cam_imu``) is that of :class:`~phonedeblur.
    simulate.SimConfig` ``gyro``.
    """

    wide: LensConfig = WIDE
    tele: LensConfig = TELE
    pivot_m: tuple = (0.0, 0.0, -0.10)
    layers: tuple = DEFAULT_LAYERS
    background_depth_m: float = 10.0
    fps: float = 15.0
    n_frames: int = 3
    shake: ShakeConfig = ShakeConfig(shake_scale=4.0)
    gyro: SimConfig = field(default_factory=lambda: SimConfig(gyro_margin_ns=200_000_000))
    gamma: float = 2.2

    def __post_init__(self):
        if self.wide.name == self.tele.name or "main" in (self.tele.name,):
            raise ValidationError(f"DualSimConfig: lens names must differ and the tele must not be 'main', "
                                  f"got {self.wide.name!r}, {self.tele.name!r}")
        if any(self.wide.position_m):
            raise ValidationError(f"DualSimConfig: the wide is the main camera, at the origin; got position "
                                  f"{self.wide.position_m}")
        if not self.background_depth_m > 0 or not np.isfinite(self.background_depth_m):
            raise ValidationError(f"DualSimConfig.background_depth_m must be finite and > 0, "
                                  f"got {self.background_depth_m}")
        if self.n_frames < 1 or not self.fps > 0:
            raise ValidationError(f"DualSimConfig: n_frames {self.n_frames} >= 1 and fps {self.fps} > 0 needed")


SCENES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "brick", "gravel", "horse")


def varied_config(seed: int, base: DualSimConfig = DualSimConfig()) -> tuple[str, DualSimConfig]:
    """A scene and a phone drawn from ``seed`` (the benchmark's sessions).

    Background texture from :data:`SCENES`; 2–3 layers with textures from the other
    scenes, depths uniform in 1–8 m, rectangles of 30–55 % of the tele view anywhere in it;
    background at 8–15 m; the tele 1–2 cm to the right of the wide; the pivot 5–15 cm
    behind the wide lens and up to 3 cm off its axis (x, y). Lenses, shake and gyro are
    ``base``'s.
    """
    rng = np.random.default_rng([20, int(seed)])
    scene = SCENES[int(seed) % len(SCENES)]
    others = [n for n in SCENES if n != scene]
    layers = []
    for _ in range(int(rng.integers(2, 4))):
        w, h = rng.uniform(0.30, 0.55, 2)
        x0, y0 = rng.uniform(-0.05, 1.05 - w), rng.uniform(-0.05, 1.05 - h)
        layers.append(Layer(float(rng.uniform(1.0, 8.0)), (float(x0), float(y0), float(x0 + w), float(y0 + h)),
                            str(others[int(rng.integers(len(others)))])))
    tele = replace(base.tele, position_m=(float(rng.uniform(0.010, 0.020)), 0.0, 0.0))
    pivot = (float(rng.uniform(-0.03, 0.03)), float(rng.uniform(-0.03, 0.03)), float(-rng.uniform(0.05, 0.15)))
    return scene, replace(base, tele=tele, pivot_m=pivot, layers=tuple(layers),
                          background_depth_m=float(rng.uniform(8.0, 15.0)))


def lens_centres(track, pivot_m: np.ndarray, position_m: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Lens centre ``c(t) = P + R(t)(b − P)`` (world, m), shape ``t.shape + (3,)``."""
    R = track.matrix_at(np.asarray(t_ns, dtype=np.float64))
    return pivot_m + np.einsum("...ij,j->...i", R, position_m - pivot_m)


def _with_depth_texture(planes: list) -> list:
    """The planes with their texture replaced by their depth (metres), premultiplied."""
    out = []
    for pl in planes:
        a = np.ones(pl.rgb.shape[:2], np.float32) if pl.alpha is None else pl.alpha
        out.append(replace(pl, rgb=np.repeat((pl.depth_m * a)[..., None], 3, axis=2).astype(np.float32)))
    return out


def _prefiltered(planes: list, sigma: float) -> list:
    if sigma <= 0.3:
        return planes
    blur = (lambda a: cv2.GaussianBlur(a, (0, 0), sigma))
    return [replace(pl, rgb=blur(pl.rgb), alpha=None if pl.alpha is None else blur(pl.alpha)) for pl in planes]


def _render_lens(planes, K_canvas, lens: LensConfig, track, pivot, t_frame_ns: int, t_mid_ns: float,
                 n_sub: int) -> np.ndarray:
    """Linear blurred frame of one lens: each row averaged over its own exposure window."""
    K = lens.camera().K
    b = np.asarray(lens.position_m, np.float64)
    row_start = t_frame_ns + np.arange(lens.height) * (lens.readout_ns / max(lens.height - 1, 1))
    acc = np.zeros((lens.height, lens.width, 3), np.float32)
    for j in range(n_sub):
        t = row_start + (j + 0.5) / n_sub * lens.exposure_ns
        acc += render_planes(planes, K_canvas, K, track.matrix_at(t), lens_centres(track, pivot, b, t),
                             (t - t_mid_ns) * 1e-9, lens.width)
    return acc / n_sub


def _render_sharp(planes, K_canvas, lens: LensConfig, track, pivot, t_ref_ns: float, t_mid_ns: float):
    K = lens.camera().K
    b = np.asarray(lens.position_m, np.float64)
    R = np.repeat(track.matrix_at(float(t_ref_ns))[None], lens.height, 0)
    c = np.repeat(lens_centres(track, pivot, b, float(t_ref_ns))[None], lens.height, 0)
    return render_planes(planes, K_canvas, K, R, c, np.full(lens.height, (t_ref_ns - t_mid_ns) * 1e-9), lens.width)


def _substeps(track, lens: LensConfig, t_frame_ns: int, pivot: np.ndarray, d_min: float) -> int:
    """Sub-steps so that consecutive positions are < MAX_SUBSTEP_PX apart (rotation + lever parallax)."""
    t = t_frame_ns + np.linspace(0, lens.readout_ns + lens.exposure_ns, 64)
    q = track.at(t)
    dots = np.abs(np.sum(q[1:] * q[:-1], axis=-1))
    angle = float(2 * np.arccos(np.clip(dots, -1, 1)).max() * 63 * lens.exposure_ns
                  / (lens.readout_ns + lens.exposure_ns))
    lever = float(np.linalg.norm(np.asarray(lens.position_m) - pivot))
    extent = lens.focal_px * angle * (1.0 + lever / d_min) + 0.5 * np.hypot(lens.width, lens.height) * angle
    return int(np.clip(np.ceil(extent / MAX_SUBSTEP_PX), 4, 600))


def simulate_dual_session(scene: str = "astronaut", config: DualSimConfig = DualSimConfig(), *,
                          rng: int | np.random.Generator | None = 0) -> tuple[Session, dict]:
    """Render a dual-lens session with ground truth (module docstring).

    Parameters
    ----------
    scene : str
        Background texture (a :data:`~phonedeblur.simulate.SKIMAGE_SCENES` name, ``"dots"``...).
    config : DualSimConfig
    rng : int or Generator
        The result is a deterministic function of it.

    Returns
    -------
    session : Session
        Main camera = the wide; ``session.cameras == (CameraStream("tele"),)``; truth has
        the wide's latents and depth maps and ``pivot_m``; the tele's are in its stream.
    encoded : dict[str, list of bytes]
        JPEG bytes of each lens's frames, by lens name.
    """
    rng = np.random.default_rng(rng)
    c = config
    wide, tele = c.wide, c.tele
    response = GammaResponse(c.gamma)
    t_frames = c.gyro.start_ns + np.round(np.arange(c.n_frames) * 1e9 / c.fps).astype(np.int64)
    span = max(lens.start_offset_ns + lens.readout_ns + lens.exposure_ns for lens in (wide, tele))
    t_begin = int(t_frames[0]) + min(0, wide.start_offset_ns, tele.start_offset_ns) - c.gyro.gyro_margin_ns
    t_end = int(t_frames[-1]) + span + c.gyro.gyro_margin_ns
    gcfg = replace(c.gyro, shake=c.shake, focal_px=wide.focal_px, readout_ns=wide.readout_ns)
    truth_gyro, truth_cal, track, gyro = simulate_gyro(gcfg, t_begin, t_end, rng)
    pivot = np.asarray(c.pivot_m, np.float64)

    # canvas at the tele's focal, covering the wide's view at every orientation and position
    f_c = max(wide.focal_px, tele.focal_px)
    q = track.quats
    max_angle = float(np.max(2 * np.arccos(np.clip(np.abs(q[:, 0]), 0, 1))))
    d_min = min([c.background_depth_m] + [la.depth_m for la in c.layers])
    reach = max(np.linalg.norm(np.asarray(lens.position_m) - pivot) for lens in (wide, tele))
    half_w = 0.5 * wide.width * f_c / wide.focal_px
    half_h = 0.5 * wide.height * f_c / wide.focal_px
    motion_px = f_c * np.tan(min(max_angle, 1.0)) * 1.3 + f_c * (max_angle * reach + abs(tele.position_m[0])) / d_min
    margin = int(np.ceil(max(half_w - 0.5 * tele.width, half_h - 0.5 * tele.height) + motion_px)) + 16
    cw, ch = tele.width + 2 * margin, tele.height + 2 * margin
    layout = SimConfig(width=tele.width, height=tele.height, layers=tuple(c.layers),
                       background_depth_m=float(c.background_depth_m))
    planes = make_planes(scene, layout, cw, ch, margin, response)
    depth_planes = _with_depth_texture(planes)
    K_canvas = CameraModel.from_focal(f_c, cw, ch).K
    sigma = {wide.name: 0.5 * f_c / wide.focal_px, tele.name: 0.5 * f_c / tele.focal_px}
    filtered = {n: (_prefiltered(planes, s), _prefiltered(depth_planes, s)) for n, s in sigma.items()}

    t_mid_ns = float(t_frames[len(t_frames) // 2])
    out = {wide.name: ([], [], {}, {}), tele.name: ([], [], {}, {})}   # frames, encoded, latent, depth
    for i, tf in enumerate(t_frames):
        t_ref = float(int(tf) + wide.start_offset_ns + 0.5 * wide.readout_ns + 0.5 * wide.exposure_ns)
        for lens in (wide, tele):
            pl, dpl = filtered[lens.name]
            t0 = int(tf) + lens.start_offset_ns
            n_sub = _substeps(track, lens, t0, pivot, d_min)
            lin = _render_lens(pl, K_canvas, lens, track, pivot, t0, t_mid_ns, n_sub)
            lin = lin + lens.noise_std * rng.standard_normal(lin.shape).astype(np.float32)
            jpg = encode_image(response.to_display_u8(lin), "jpeg", lens.jpeg_quality)
            frames, encoded, latent, depth = out[lens.name]
            frames.append(Frame(decode_image(jpg, f"simulated {lens.name} frame {i}"), i, t0, lens.exposure_ns,
                                lens.readout_ns, jpeg_quality(jpg)))
            encoded.append(jpg)
            latent[i] = response.to_display_u8(_render_sharp(pl, K_canvas, lens, track, pivot, t_ref, t_mid_ns))
            depth[i] = _render_sharp(dpl, K_canvas, lens, track, pivot, t_ref, t_mid_ns)[..., 0].astype(np.float32)

    def cal(lens):
        return Calibration(td_ns=gcfg.td_ns, focal_px=lens.focal_px, readout_ns=lens.readout_ns,
                           bias_rad_s=truth_cal.bias_rad_s, source="truth")

    tele_stream = CameraStream(tele.name, tele.camera(), cal(tele), tuple(out[tele.name][0]),
                               np.eye(3), np.asarray(tele.position_m, np.float64),
                               truth_latent=out[tele.name][2], truth_depth_m=out[tele.name][3])
    truth = GroundTruth(calibration=cal(wide), latent=out[wide.name][2], gyro=truth_gyro,
                        depth_m=out[wide.name][3], pivot_m=pivot.copy())
    meta = {"simulator_scene": scene, "simulator_gamma": c.gamma, "simulator_dual": (
        f"{wide.name} {wide.equivalent_focal_mm:g} mm-eq {wide.width}x{wide.height}, {tele.name} "
        f"{tele.equivalent_focal_mm:g} mm-eq {tele.width}x{tele.height} at {list(tele.position_m)} m, pivot "
        f"{list(c.pivot_m)} m, background {c.background_depth_m} m, {len(c.layers)} layer(s)")}
    session = Session(camera=wide.camera(), device=DeviceInfo("phonedeblur-dual-simulator", gcfg.R_cam_imu,
                                                              "simulated"),
                      calibration=cal(wide), frames=tuple(out[wide.name][0]), gyro=gyro, truth=truth,
                      metadata=meta, cameras=(tele_stream,))
    return session, {n: v[1] for n, v in out.items()}


__all__ = ["DEFAULT_LAYERS", "DualSimConfig", "FULL_FRAME_WIDTH_MM", "LensConfig", "MAX_SUBSTEP_PX", "SCENES",
           "TELE", "WIDE", "lens_centres", "simulate_dual_session", "varied_config"]
