"""Joint deblurring of a wide + tele pair with scene-consistent depth (seed 000, ICCV 2019, with the gyro).

Seed 000's dual-lens model (eq. 11–12): lens ``n`` sees a scene point at depth ``Z``
move as ``x' ~ K^n R K^n⁻¹ x + K^n (I − R) l / Z`` with ``l`` the lens's lever arm about
the centre of rotation (COR) — blur is depth-variant, most for the narrow tele view.
With the gyro the rotation is measured; what is left is depth, the COR and each lens's
timing (from its calibration). The pieces here, each a plain function:

* :func:`lens_kernels` — per-tile kernels of one lens (the one-camera
  :func:`~phonedeblur.kernels.render_kernels` with a lever arm and a depth), at a
  chosen latent reference time;
* :func:`stereo_depth` — inverse depth in the tele view from a (deblurred) pair: the
  wide resampled onto the tele's grid through the plane at infinity, so that a point at
  depth ``Z`` sits ``f_t·|b|/Z`` pixels along the baseline ``b`` (``x_w ~ K_w (K_t⁻¹ x_t +
  b/Z)``), matched by semi-global matching (OpenCV StereoSGBM);
* :func:`warp_between` — the depth-aware warp of one view into the other;
* :func:`deblur_pair` — the alternation: deblur both views, estimate depth, re-deblur with
  depth-variant kernels (one deconvolution per occupied depth bin, composited by the depth
  map) and with the other view as helper (seed 001's multi-frame penalty, gain-matched),
  estimate depth again.

The dual-lens prior, with the gyro. Seed 000's Claim 1: each view alone admits an
apparent solution rotated against the other (``R_n`` in eq. 13), which breaks the
disparities; its prior curbs the relative shift of the two MDFs. With one gyro the two
MDFs come from one measured rotation, and the remaining freedom is exactly the pose each
latent is referred to: a one-camera pipeline refers each frame to its own mid-exposure,
so two lenses with different exposure windows give latents at two different poses, a
relative rotation that the stereo geometry reads as disparity. ``prior=True`` refers both
latents to one pose (the main frame's mid-exposure, centre row), which fixes the relative
MDF shift to the measured one (zero relative rotation between the latents); ``False``
is the ablation: each lens its own reference.

Conventions: images linear float32 inside, display-referred uint8 at the edges (gamma
response of :class:`DualConfig`); depths in metres along the camera axis; inverse depths
in 1/m. Everything not read from the recording is in :class:`DualConfig` and named as
assumed where shown (the COR, the depth range).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from . import DEFAULT_PIVOT_M
from ..deconv import DeconvConfig, deconvolve_tiles, estimate_noise_std
from ..errors import PhonedeblurError, ValidationError
from ..kernels import KernelConfig, TileKernels, blurriness, choose_tile_grid, kernel_spread_px, render_kernels
from ..model import Calibration, Frame, Session
from ..motion import OrientationTrack, orientation_track
from ..pipeline import lambda_per_noise_for
from ..response import GammaResponse
from ..tiles import TileGrid

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DualConfig:
    """Settings of :func:`deblur_pair`. Lengths in metres.

    Attributes
    ----------
    prior : bool
        The dual-lens prior (module docstring): both latents at the main frame's
        reference pose. False: each lens at its own mid-exposure (the ablation).
    cor : bool
        Depth-variant kernels from the centre of rotation and the estimated depth (seed
        000, eq. 12). False: pure-rotation kernels (the one-camera model).
    helpers : bool
        Each view also a helper of the other in the last multi-frame pass (depth-aware
        warp, occlusion and agreement masks, gain-matched, the wide only below its own
        resolution in the tele). Off by default: it lost on every tuning session (seeds
        100–102 of :func:`~phonedeblur.dual.simulate.varied_config`: −0.02 to −0.40 dB per
        view at ``cross_weight`` 1, −0.01 to −0.16 dB at 0.25, against the own neighbours
        alone) and on the benchmark (``benchmarks/bench_dual.py``, ``+help`` column): the
        wide holds nothing finer than its pixels (2.5 tele pixels), and below that the
        tele's own estimate is already as good as the true wide warped onto it.
    neighbours : int
        Frames of the same lens, nearest in time, also used as helpers (seed 001's
        multi-frame penalty; 0: none). Default 2 (the one-camera pipeline uses 4).
    cross_weight : float
        Factor on the other view's helper weight (``1/`` its blur in this view's pixels).
    pivot_m : (3,)
        Centre of rotation in the main camera's frame (m). Assumed (a recording carries
        none): 10 cm behind the main lens, the middle of the 5–15 cm of a hand-held phone.
    depth_range_m : (near, far)
        Depths searched by :func:`stereo_depth` (assumed: 0.5 m to 50 m).
    block_px : int
        Matching block side of :func:`stereo_depth`, pixels of the tele (5).
    depth_bins : int
        Most depth bins (uniform in inverse depth over the swept range) that get their own
        kernels with ``cor`` (8); only occupied bins are deconvolved.
    mu : float
        Strength of the other view's penalty (:attr:`~phonedeblur.deconv.DeconvConfig.mu`).
    joint : bool
        The coarser view's *blurred observation* as a joint data term of the finer view
        (:func:`wide_observation`; Cai–Ji–Liu–Shen's multi-image data term in the finer
        view's frame, with the coarser lens's own kernels rendered in the finer view's
        pixels): where the finer view's longer or differently directed blur lost a
        frequency the coarser view's shorter one kept, it comes back. Off by default (see
        docs/dual.md for the measurement).
    joint_weight : float
        ``λ_w/λ``, the joint term's weight against the finer view's own data term (1.0).
        Chosen on development sessions 100–105 of :func:`~phonedeblur.dual.simulate.
        varied_config` (0.3 / 1 / 3 tried; 1 lost least where it lost).
    joint_noise_weight : bool
        Scale ``joint_weight`` by ``(σ_f / (σ_c r))²`` (``σ`` the two views' *estimated*
        noise, ``r`` the focal ratio: white noise of the coarser view spread over its
        ``1/r²`` share of the finer view's band). Off: the estimates swung 0.03–7 over the
        same six sessions (JPEG and texture fool the noise estimate).
    joint_band_px : float
        Gaussian σ (finer-view pixels) applied to both sides of the joint term (the warped
        observation and its kernels), so that it speaks only in the band where the coarser
        view's model holds (its aliasing and the warp's errors sit near its Nyquist): 2.0
        (0 and 2 tried on the development sessions: at weight 1 the worst session went from
        −0.30 to −0.07 dB).
    wide_lowpass_px : float or None
        Gaussian σ (finer-view pixels) of the coarser view's pixel footprint and the
        bilinear upsampling in the joint term's kernels; None: ``√((0.5 r)² + r²/6)``
        (assumed: a half-pixel optical/area σ plus linear interpolation's variance).
    gamma : float
        Camera response (gamma) undone before and re-applied after.
    kernels, deconv : stage configs.
    """

    prior: bool = True
    cor: bool = True
    helpers: bool = False
    neighbours: int = 2
    cross_weight: float = 1.0
    pivot_m: tuple = DEFAULT_PIVOT_M
    depth_range_m: tuple = (0.5, 50.0)
    block_px: int = 5
    depth_bins: int = 8
    mu: float = 0.3
    joint: bool = False
    joint_weight: float = 1.0
    joint_noise_weight: bool = False
    joint_band_px: float = 2.0
    wide_lowpass_px: float | None = None
    gamma: float = 2.2
    kernels: KernelConfig = KernelConfig()
    deconv: DeconvConfig = DeconvConfig()

    def __post_init__(self):
        near, far = self.depth_range_m
        if not 0 < near < far:
            raise ValidationError(f"DualConfig.depth_range_m must be 0 < near < far, got {self.depth_range_m}")
        p = np.asarray(self.pivot_m, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValidationError(f"DualConfig.pivot_m must be 3 finite values (m), got {self.pivot_m}")
        lp = self.wide_lowpass_px
        if not self.joint_weight >= 0 or not self.joint_band_px >= 0 or (lp is not None and not lp >= 0):
            raise ValidationError(f"DualConfig: joint_weight {self.joint_weight} >= 0, joint_band_px "
                                  f"{self.joint_band_px} >= 0 and wide_lowpass_px "
                                  f"{self.wide_lowpass_px} >= 0 (or None) needed")
        if self.block_px < 1 or self.block_px % 2 == 0 or self.depth_bins < 1 or self.mu < 0 or self.neighbours < 0:
            raise ValidationError(f"DualConfig: block_px {self.block_px} odd >= 1, "
                                  f"depth_bins {self.depth_bins} >= 1, mu {self.mu} >= 0, neighbours {self.neighbours} >= 0 needed")


@dataclass(frozen=True)
class Lens:
    """One lens of a pair as the pipeline sees it: frame, intrinsics, track, place on the phone.

    ``position_m`` is the lens centre in the main camera's frame (0 for the main lens).
    """

    name: str
    frame: Frame
    K: np.ndarray
    calibration: Calibration
    track: OrientationTrack
    position_m: np.ndarray
    frames: tuple = ()


@dataclass
class DualResult:
    """What :func:`deblur_pair` returns.

    Attributes
    ----------
    images : dict[str, (H, W, 3) uint8]
        Deblurred views by lens name (display-referred).
    inverse_depth : dict[str, (H, W) float32]
        Estimated inverse depth (1/m) per view; the main view's outside the overlap with
        the tele is ``nan``.
    t_ref_ns : dict[str, int]
        Camera-clock time of each latent's reference pose.
    info : dict
        What was assumed and measured (pivot, depth range, bins used, helper gains...).
    stages : dict[str, (images, inverse_depth)]
        The result after each pass of :func:`deblur_pair`, in order: ``"rotation"``
        (pure-rotation kernels), ``"cor"`` (depth-variant kernels), ``"neighbours"`` (each
        view helped by its own lens's neighbouring frames), ``"joint"`` (the finer view also
        with the coarser view's blurred observation as a joint data term, the coarser view
        as in the stage before), ``"helpers"`` (by the neighbours and the other view's
        estimate); the last is ``images``/``inverse_depth``.
    """

    images: dict
    inverse_depth: dict
    t_ref_ns: dict
    info: dict = field(default_factory=dict)
    stages: dict = field(default_factory=dict)

    def depth_m(self, name: str) -> np.ndarray:
        """Depth (m) of view ``name``: ``1 / inverse_depth`` (``inf`` where 0, ``nan`` unknown)."""
        with np.errstate(divide="ignore"):
            return 1.0 / self.inverse_depth[name]


# --------------------------------------------------------------------------- kernels
def lens_kernels(lens: Lens, *, t_ref_ns: int, lever_m=None, depth_m: float = float("inf"),
                 grid: TileGrid | None = None, config: KernelConfig = KernelConfig()) -> TileKernels:
    """Per-tile kernels of one lens at one depth (rolling shutter carried by the kernels).

    ``lever_m`` is the lens's lever arm about the COR (``position − pivot``, camera frame,
    m); None or ``depth_m = inf``: pure rotation. The grid follows the rotational blur
    variation (:func:`~phonedeblur.kernels.choose_tile_grid`) unless given.
    """
    f = lens.frame
    readout = lens.calibration.readout_ns
    if grid is None:
        grid = choose_tile_grid(lens.track, lens.K, f, readout_ns=readout, t_ref_ns=t_ref_ns, config=config)
    ny, nx = grid.shape
    centres = np.array([[np.round(grid.centre(i, j)) for j in range(nx)] for i in range(ny)], dtype=np.int64)
    use_lever = lever_m is not None and np.isfinite(depth_m)
    flat = render_kernels(lens.track, lens.K, f, centres.reshape(-1, 2), readout_ns=readout, t_ref_ns=t_ref_ns,
                          config=config, lever_m=lever_m if use_lever else None,
                          depth_m=depth_m if use_lever else None)
    kernels = [flat[i * nx:(i + 1) * nx] for i in range(ny)]
    return TileKernels(grid=grid, kernels=kernels,
                       blurriness=np.array([[blurriness(k) for k in row] for row in kernels]),
                       t_ref_ns=int(t_ref_ns), centres_uv=centres,
                       spread_px=np.array([[kernel_spread_px(k) for k in row] for row in kernels]))


# --------------------------------------------------------------------------- geometry
def plane_homography(K_src: np.ndarray, K_dst: np.ndarray, baseline_m, inverse_depth: float) -> np.ndarray:
    """``x_src ~ K_src (I + ρ b e_zᵀ) K_dst⁻¹ x_dst``: where a pixel of the destination view, on the
    fronto-parallel plane at inverse depth ``ρ`` (its own frame), falls in the source view,
    whose frame is the destination's shifted by ``−b`` (``X_src = X_dst + b``; parallel axes)."""
    A = np.eye(3)
    A[:, 2] += float(inverse_depth) * np.asarray(baseline_m, dtype=np.float64)
    return np.asarray(K_src, np.float64) @ A @ np.linalg.inv(K_dst)


def _pixel_maps(K_src, K_dst, baseline_m, inverse_depth: np.ndarray):
    """Source-view coordinates of every destination pixel for a per-pixel inverse depth map."""
    h, w = inverse_depth.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    Kd = np.linalg.inv(K_dst)
    rx = Kd[0, 0] * uu + Kd[0, 1] * vv + Kd[0, 2]
    ry = Kd[1, 1] * vv + Kd[1, 2]
    b = np.asarray(baseline_m, np.float64)
    rho = np.nan_to_num(inverse_depth.astype(np.float64), nan=0.0)
    X, Y, Z = rx + rho * b[0], ry + rho * b[1], 1.0 + rho * b[2]
    Ks = np.asarray(K_src, np.float64)
    mx = (Ks[0, 0] * X + Ks[0, 1] * Y) / Z + Ks[0, 2]
    my = Ks[1, 1] * Y / Z + Ks[1, 2]
    return mx.astype(np.float32), my.astype(np.float32)


def warp_between(image: np.ndarray, K_src, K_dst, baseline_m, inverse_depth: np.ndarray, *,
                 prefilter_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth-aware warp of the source view into the destination view.

    Parameters
    ----------
    image : (Hs, Ws[, 3]) float32, the source view
    K_src, K_dst : (3, 3) intrinsics
    baseline_m : (3,)
        ``X_src = X_dst + b`` (see :func:`plane_homography`).
    inverse_depth : (H, W) float32, 1/m, in the destination view (``nan``: treated as 0)
    prefilter_sigma : float
        Gaussian σ (source pixels) applied first when the source is the finer view.

    Returns
    -------
    warped : (H, W[, 3]) float32
    valid : (H, W) float32, 1 where the source covers the pixel (eroded by 2 px)
    """
    src = np.asarray(image, np.float32)
    if prefilter_sigma > 0.3:
        src = cv2.GaussianBlur(src, (0, 0), prefilter_sigma)
    mx, my = _pixel_maps(K_src, K_dst, baseline_m, inverse_depth)
    out = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    hs, ws = src.shape[:2]
    valid = ((mx >= 2) & (mx <= ws - 3) & (my >= 2) & (my <= hs - 3)).astype(np.float32)
    return out, valid


def _gray(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img, np.float32)
    return a if a.ndim == 2 else a @ np.array([0.299, 0.587, 0.114], np.float32)


def _zncc_cost(a: np.ndarray, b: np.ndarray, win: int, eps: float = 1e-6) -> np.ndarray:
    """``1 − ZNCC`` of two images over a ``win``-square box window at every pixel."""
    box = (lambda x: cv2.boxFilter(x, cv2.CV_32F, (win, win), borderType=cv2.BORDER_REFLECT))
    ma, mb = box(a), box(b)
    va = np.maximum(box(a * a) - ma * ma, 0.0)
    vb = np.maximum(box(b * b) - mb * mb, 0.0)
    cov = box(a * b) - ma * mb
    return 1.0 - cov / np.sqrt(va * vb + eps * eps)


def stereo_depth(main: np.ndarray, other: np.ndarray, K_main, K_other, baseline_m, *,
                 depth_range_m=(0.5, 50.0), block_px: int = 5, wls_lambda: float = 8000.0,
                 wls_sigma: float = 1.0) -> np.ndarray:
    """Inverse depth (1/m) in the ``other`` view by semi-global matching against ``main``.

    The main view is resampled onto the other's pixel grid through the plane at infinity
    (``K_main K_other⁻¹``, parallel axes), so that a point at inverse depth ``ρ`` lies
    ``d = f_other · |b| · ρ`` pixels from its place in the other view along the baseline
    ``b`` (the other camera's centre in the main camera's frame, along x or y). Both are
    low-passed to the coarser view's resolution, matched in mean and spread, and matched
    by OpenCV's StereoSGBM (Hirschmüller 2008: Birchfield–Tomasi costs, smoothness
    penalties ``P1 = 8·3·s²``, ``P2 = 32·3·s²`` for a block side ``s``, uniqueness 5 %) over
    the disparities of ``depth_range_m``, with a left–right check and OpenCV's weighted
    least-squares disparity filter guided by the other view at full resolution
    (``cv2.ximgproc``, Min et al. 2014; λ = ``wls_lambda``, σ = ``wls_sigma``; 0 turns it
    off). On the simulator's sharp truth pairs it raised the depth PSNR from 14–16 to
    19–21 dB (2 sessions of the default ``DualSimConfig``, seeds 0 and 1 — not the
    benchmark's ``varied_config`` scenes); λ 8000 is OpenCV's suggested value, σ 1.0
    between the 0.8 and 1.5 tried. Pixels left invalid take the nearest valid value along their row; then a
    5×5 median.

    Returns
    -------
    (H, W) float32 inverse depth of the ``other`` view; ``nan`` where the main view does
    not cover the pixel.
    """
    b = np.asarray(baseline_m, dtype=np.float64).reshape(3)
    axis = int(np.argmax(np.abs(b[:2])))
    if np.linalg.norm(b) == 0 or np.hypot(b[1 - axis], b[2]) > 0.1 * abs(b[axis]):
        raise ValidationError(f"stereo_depth: the baseline {b.tolist()} m must lie along the camera's x or y axis "
                              f"(other directions need a rectification, not implemented)")
    a, o = _gray(main), _gray(other)
    h, w = o.shape
    ratio = float(np.asarray(K_other)[0, 0] / np.asarray(K_main)[0, 0])
    if ratio < 1.0:
        a = cv2.GaussianBlur(a, (0, 0), 0.5 / ratio)
    H_inf = np.asarray(K_main, np.float64) @ np.linalg.inv(np.asarray(K_other, np.float64))
    a = cv2.warpPerspective(a, H_inf, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    covered = cv2.warpPerspective(np.ones(main.shape[:2], np.float32), H_inf, (w, h),
                                  flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0) > 0
    if ratio > 1.0:
        o = cv2.GaussianBlur(o, (0, 0), 0.5 * ratio)
    f_other = float(np.asarray(K_other)[axis, axis])
    near, far = depth_range_m
    d_min, d_max = f_other * abs(b[axis]) / far, f_other * abs(b[axis]) / near

    def u8(x):
        m, sd = float(np.mean(x[covered])), float(np.std(x[covered])) + 1e-6
        return np.clip(128 + 40 * (x - m) / sd, 0, 255).astype(np.uint8)

    A, O, G = u8(a), u8(o), u8(_gray(other))
    # the main view's point sits at (x + d) along +b in the other's grid: flip so that the
    # other view is SGBM's left image (disparity measured on its pixels)
    if axis == 1:
        A, O, G = A.T.copy(), O.T.copy(), G.T.copy()
    if b[axis] > 0:
        A, O, G = A[:, ::-1].copy(), O[:, ::-1].copy(), G[:, ::-1].copy()
    lo = int(np.floor(d_min))
    num = int(np.ceil((d_max - lo + 1) / 16.0)) * 16
    s = int(block_px)
    sgbm = cv2.StereoSGBM_create(minDisparity=lo, numDisparities=num, blockSize=s, P1=8 * 3 * s * s,
                                 P2=32 * 3 * s * s, uniquenessRatio=5, speckleWindowSize=0,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    pad = num + lo + 2
    Op, Ap, Gp = (cv2.copyMakeBorder(x, 0, 0, pad, 0, cv2.BORDER_REPLICATE) for x in (O, A, G))
    if wls_lambda > 0:
        right = cv2.ximgproc.createRightMatcher(sgbm)
        dl, dr = sgbm.compute(Op, Ap), right.compute(Ap, Op)
        wls = cv2.ximgproc.createDisparityWLSFilter(sgbm)
        wls.setLambda(float(wls_lambda))
        wls.setSigmaColor(float(wls_sigma))
        d = wls.filter(dl, Gp, disparity_map_right=dr).astype(np.float32)[:, pad:] / 16.0
    else:
        d = sgbm.compute(Op, Ap).astype(np.float32)[:, pad:] / 16.0
    if b[axis] > 0:
        d = d[:, ::-1]
    if axis == 1:
        d = d.T
    valid = d >= lo
    d = _fill_rows(np.where(valid, d, np.nan))
    rho = np.clip(d / (f_other * abs(b[axis])), 1.0 / far, 1.0 / near).astype(np.float32)
    rho = cv2.medianBlur(rho, 5)
    rho[~covered] = np.nan
    return rho


def _fill_rows(d: np.ndarray) -> np.ndarray:
    """Each ``nan`` takes the nearest finite value along its row (the median of all where a row has none)."""
    out = d.copy()
    fallback = float(np.nanmedian(d)) if np.isfinite(d).any() else 0.0
    cols = np.arange(d.shape[1])
    for r in range(d.shape[0]):
        ok = np.isfinite(d[r])
        if not ok.any():
            out[r] = fallback
        elif not ok.all():
            idx = np.flatnonzero(ok)
            pos = np.clip(np.searchsorted(idx, cols), 1, idx.size - 1) if idx.size > 1 else np.zeros_like(cols)
            left, right = idx[np.maximum(pos - 1, 0)], idx[pos]
            near = np.where(np.abs(cols - left) <= np.abs(right - cols), left, right)
            out[r, ~ok] = d[r, near[~ok]]
    return out


def _bins(config: DualConfig) -> np.ndarray:
    """Inverse-depth bin centres (1/m), uniform over the swept range."""
    near, far = config.depth_range_m
    edges = np.linspace(1.0 / far, 1.0 / near, config.depth_bins + 1)
    return 0.5 * (edges[:-1] + edges[1:])


def _soft_masks(inverse_depth: np.ndarray, centres: np.ndarray, sigma_px: float = 1.5) -> np.ndarray:
    """Per-bin weights (n, H, W) summing to 1: nearest bin of each pixel, feathered."""
    rho = np.nan_to_num(inverse_depth, nan=float(np.nanmedian(inverse_depth)) if np.isfinite(inverse_depth).any()
                        else float(centres[0]))
    label = np.argmin(np.abs(rho[None] - centres[:, None, None]), axis=0)
    m = np.stack([cv2.GaussianBlur((label == j).astype(np.float32), (0, 0), sigma_px) for j in range(len(centres))])
    return m / np.maximum(m.sum(axis=0, keepdims=True), 1e-6)


# --------------------------------------------------------------------------- pipeline
def frame_pair(session: Session, sequence: int | None = None, *, tele: str | None = None):
    """``(stream, main frame, its frame)`` of the further camera ``tele`` (default the first
    stream) for the frame pair of ``sequence`` (default: the middle main frame); refuses a
    one-camera session and non-parallel lenses."""
    if not session.cameras:
        raise ValidationError("this session has one camera: a dual-lens deblur needs a second one "
                              "(a recording with /cameras/<name>/ topics)")
    stream = session.cameras[0] if tele is None else session.stream(tele)
    if not np.allclose(stream.R_main_cam, np.eye(3), atol=1e-3):
        raise ValidationError(f"camera {stream.name}: R_main_cam is not the identity; only parallel lenses are "
                              f"supported so far")
    if sequence is None:
        sequence = session.frames[len(session.frames) // 2].sequence
    return stream, session.frames[session.frame_index(sequence)], stream.frame_by_sequence(sequence)


def session_lenses(session: Session, sequence: int | None = None, *, tele: str | None = None) -> tuple[Lens, Lens]:
    """The main lens and one further lens (``tele``, default the first stream) of a multi-camera session,
    for the frame pair of ``sequence`` (default: the middle main frame)."""
    stream, main_frame, other_frame = frame_pair(session, sequence, tele=tele)
    R = session.device.R_cam_imu
    main = Lens("main", main_frame, session.camera_for().K, session.calibration,
                orientation_track(session.gyro, session.calibration, R), np.zeros(3), session.frames)
    other = Lens(stream.name, other_frame, stream.camera_for().K, stream.calibration,
                 orientation_track(session.gyro, stream.calibration, R), stream.t_main_cam_m.copy(), stream.frames)
    return main, other


def _deconv_config(config: DualConfig, frame: Frame, noise_std: float, base: DeconvConfig | None = None
                   ) -> DeconvConfig:
    """The one-camera pipeline's λ rule (``lambda_per_noise`` "auto" by JPEG quality)."""
    base = config.deconv if base is None else base
    if base.lam is not None:
        return base
    return replace(base, lam=lambda_per_noise_for(frame.jpeg_quality) / max(noise_std, 1e-4))


def _gain_matched(helper: np.ndarray, target: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, list]:
    """Per-channel gain fitting ``helper`` to ``target`` (least squares over ``valid``)."""
    m = valid > 0.5
    if m.sum() < 100:
        return helper, [1.0] * (helper.shape[2] if helper.ndim == 3 else 1)
    h = helper.reshape(-1, helper.shape[2] if helper.ndim == 3 else 1)
    t = target.reshape(h.shape)
    mm = m.ravel()
    gains = [float(np.dot(h[mm, c], t[mm, c]) / max(np.dot(h[mm, c], h[mm, c]), 1e-12)) for c in range(h.shape[1])]
    return (h * np.asarray(gains, np.float32)).reshape(helper.shape), gains


def _deblur_view(lens: Lens, B: np.ndarray, t_ref: int, lever, inverse_depth, config: DualConfig, noise_std,
                 *, helpers=None, main_estimate=None, info=None, deconv: DeconvConfig | None = None,
                 observation: "CoarseObservation | None" = None) -> np.ndarray:
    """One view: pure rotation, or one deconvolution per occupied depth bin composited by depth.

    ``helpers``: ``(images, masks, weights)`` of the multi-frame penalty (weights are
    scalars ``μ_i``; the view's own estimate gets the share they leave,
    :func:`~phonedeblur.guard.helper_weights`, as in the one-camera pipeline)."""
    dc = _deconv_config(config, lens.frame, noise_std, deconv)
    grid = choose_tile_grid(lens.track, lens.K, lens.frame, readout_ns=lens.calibration.readout_ns,
                            t_ref_ns=t_ref, config=config.kernels)
    kw = {}
    if helpers:
        from ..guard import helper_weights

        images, masks, mus = (list(x) for x in zip(*helpers))
        b0 = lens_kernels(lens, t_ref_ns=t_ref, grid=grid, config=config.kernels).blurriness
        weights, mu_main = helper_weights([np.full(grid.shape, m) for m in mus], b0)
        if mu_main is not None:
            images, weights = images + [main_estimate], weights + [mu_main]
            masks = masks + [np.ones(B.shape[:2], np.float32)]
        kw = dict(helpers=images, helper_masks=masks, helper_weights=weights, main_estimate=main_estimate)
        dc = replace(dc, mu=config.mu)
    if observation is not None:
        kw["main_estimate"] = main_estimate

    def obs(depth_m):
        if observation is None:
            return {}
        return {"observations": [observation.terms(grid, t_ref, depth_m, config.kernels)]}

    if lever is None or inverse_depth is None:
        tk = lens_kernels(lens, t_ref_ns=t_ref, grid=grid, config=config.kernels)
        return deconvolve_tiles(B, tk.grid, tk.kernels, dc, noise_std=noise_std, **kw, **obs(float("inf")))
    centres = _bins(config)
    masks = _soft_masks(inverse_depth, centres)
    used = [j for j in range(len(centres)) if masks[j].max() > 1e-3]
    out = np.zeros_like(B)
    for j in used:
        tk = lens_kernels(lens, t_ref_ns=t_ref, lever_m=lever, depth_m=1.0 / centres[j], grid=grid,
                          config=config.kernels)
        out += masks[j][..., None] * deconvolve_tiles(B, tk.grid, tk.kernels, dc, noise_std=noise_std, **kw,
                                                      **obs(1.0 / centres[j]))
    if info is not None:
        info.setdefault("depth_bins_used_m", {})[lens.name] = [round(1.0 / centres[j], 2) for j in used]
    return out


def coarse_in_fine_lens(coarse: Lens, fine: Lens) -> Lens:
    """The coarser lens as it would be seen on the finer lens's pixel grid (a virtual lens).

    A finer-view pixel ``v`` looks along ``K_f⁻¹ p̃``, which the coarser view (parallel
    axes, at infinity) images on its row ``v_c = f_c (v − c_y,f) / f_f + c_y,c``, exposed
    from ``t_0 + v_c · r/(H_c − 1)`` (``r`` its readout). The virtual lens has the finer
    view's intrinsics and grid, the coarser view's exposure, place on the phone and track,
    and the row timing ``t_0' = t_0 + (c_y,c − c_y,f f_c/f_f) · r/(H_c − 1)``, readout
    ``r' = r (f_c/f_f)(H_f − 1)/(H_c − 1)``: its kernels (:func:`lens_kernels`) are the
    coarser lens's motion blur in finer-view pixels (before its pixel footprint).
    """
    fc, ff = float(coarse.K[1, 1]), float(fine.K[1, 1])
    hc, hf = coarse.frame.height, fine.frame.height
    per_row = coarse.calibration.readout_ns / max(hc - 1, 1)
    t0 = coarse.frame.timestamp_ns + (float(coarse.K[1, 2]) - float(fine.K[1, 2]) * fc / ff) * per_row
    readout = int(round(coarse.calibration.readout_ns * (fc / ff) * (hf - 1) / max(hc - 1, 1)))
    frame = Frame(np.zeros((hf, fine.frame.width), np.uint8), coarse.frame.sequence, int(round(t0)),
                  coarse.frame.exposure_ns, readout, coarse.frame.jpeg_quality)
    return Lens(f"{coarse.name}-in-{fine.name}", frame, np.asarray(fine.K, np.float64),
                replace(coarse.calibration, readout_ns=readout), coarse.track, coarse.position_m)


def _lowpassed(kernel: np.ndarray, sigma: float) -> np.ndarray:
    """``kernel ⊛ G_σ`` on a support grown by 3σ each side, sum 1."""
    if sigma <= 0.2:
        return kernel
    r = int(np.ceil(3 * sigma))
    k = cv2.copyMakeBorder(np.asarray(kernel, np.float32), r, r, r, r, cv2.BORDER_CONSTANT, value=0)
    k = cv2.GaussianBlur(k, (2 * r + 1, 2 * r + 1), sigma, borderType=cv2.BORDER_CONSTANT)
    k = np.clip(k, 0, None)
    return (k / k.sum()).astype(np.float32)


@dataclass(frozen=True)
class CoarseObservation:
    """The coarser view's blurred observation in the finer view's frame, for :func:`_deblur_view`.

    ``image`` (linear, gain-matched) and ``mask`` on the finer grid; ``lens`` the virtual
    lens of :func:`coarse_in_fine_lens`; ``lever_m`` its lever arm (None: pure rotation);
    ``weight`` ``λ_w/λ``; ``lowpass_px`` the pixel-footprint σ added to its kernels.
    """

    image: np.ndarray
    mask: np.ndarray
    lens: Lens
    lever_m: object
    weight: float
    lowpass_px: float

    def terms(self, grid: TileGrid, t_ref: int, depth_m: float, config: KernelConfig):
        from ..deconv.tiled import HelperObservation

        use_lever = self.lever_m is not None and np.isfinite(depth_m)
        tk = lens_kernels(self.lens, t_ref_ns=t_ref, lever_m=self.lever_m if use_lever else None,
                          depth_m=depth_m, grid=grid, config=config)
        ks = [[_lowpassed(k, self.lowpass_px) for k in row] for row in tk.kernels]
        return HelperObservation(self.image, self.mask, ks, np.full(grid.shape, float(self.weight)))


def wide_observation(coarse: Lens, fine: Lens, B_coarse: np.ndarray, estimate_fine: np.ndarray,
                     rho: dict, lever, config: DualConfig, noise: dict) -> tuple[CoarseObservation, list]:
    """The coarser (wide) view's blurred observation as a joint data term of the finer (tele) view.

    Model (the finer view's frame, both latents at one reference pose by the prior):
    ``W(B_c) ≈ g · (G_s ⊛ k_c' ⊛ I_f)`` with ``W`` the depth-aware warp of the coarser
    view into the finer one (:func:`warp_between`, through the finer view's inverse depth),
    ``k_c'`` the coarser lens's motion blur in finer pixels (:func:`coarse_in_fine_lens`),
    ``G_s`` its pixel footprint and the upsampling (:attr:`DualConfig.wide_lowpass_px`),
    ``g`` a per-channel gain (least squares against the finer view's own estimate). The
    mask: covered, not occluded (:func:`_visible`), where the warped observation agrees
    with the estimate at the coarse resolution (:func:`_agreement`), eroded by 2 px. With
    :attr:`DualConfig.joint_band_px` both sides are low-passed once more (``G_s`` grows). Weight ``joint_weight``, times ``(σ_f / (σ_c r))²`` (``r = f_f/f_c``: white
    noise of the coarser view spread over its ``1/r²`` share of the finer view's band) with
    :attr:`DualConfig.joint_noise_weight`. Returns the observation and the per-channel gains.
    """
    ratio = float(fine.K[0, 0] / coarse.K[0, 0])
    baseline = fine.position_m - coarse.position_m
    warped, valid = warp_between(B_coarse, coarse.K, fine.K, baseline, rho[fine.name])
    valid = valid * _visible(rho[fine.name], rho[coarse.name], fine.K, coarse.K, baseline, config)
    valid = valid * _agreement(estimate_fine, warped, valid, GammaResponse(config.gamma), 0.5 * ratio)
    valid = cv2.erode(valid, np.ones((5, 5), np.uint8))
    warped, gains = _gain_matched(warped, estimate_fine, valid)
    lp = config.wide_lowpass_px
    if lp is None:
        lp = float(np.sqrt((0.5 * ratio) ** 2 + ratio ** 2 / 6.0))
    if config.joint_band_px > 0.2:
        # both sides of the data term low-passed: only the band the coarse view's model holds
        warped = cv2.GaussianBlur(warped, (0, 0), config.joint_band_px)
        lp = float(np.hypot(lp, config.joint_band_px))
    weight = config.joint_weight
    if config.joint_noise_weight:
        weight *= (max(noise[fine.name], 1e-5) / (max(noise[coarse.name], 1e-5) * ratio)) ** 2
    return CoarseObservation(warped.astype(np.float32), valid.astype(np.float32), coarse_in_fine_lens(coarse, fine),
                             lever, float(weight), float(lp)), gains


def warp_pose(image: np.ndarray, K: np.ndarray, R_src: np.ndarray, R_dst: np.ndarray, lever_m,
              inverse_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Warp a latent of one lens at pose ``R_src`` to the same lens's pose ``R_dst`` (depth-aware).

    The lens centre is ``c = P + R·a`` (``a = lever_m``, its lever arm about the pivot;
    None: pure rotation), so ``c_dst − c_src = (R_dst − R_src) a`` and a destination pixel
    ``p`` at inverse depth ``ρ`` is seen in the source along
    ``R_srcᵀ R_dst K⁻¹ p̃ + ρ R_srcᵀ (R_dst − R_src) a``. Unknown depths (``nan``) take the
    median. Returns the warped image and its valid mask (float32, eroded by 2 px).
    """
    h, w = inverse_depth.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T
    M = R_src.T @ R_dst
    X = rays @ M.T
    if lever_m is not None:
        fill = float(np.nanmedian(inverse_depth)) if np.isfinite(inverse_depth).any() else 0.0
        rho = np.nan_to_num(inverse_depth.astype(np.float64), nan=fill)
        X = X + rho[..., None] * (R_src.T @ (R_dst - R_src) @ np.asarray(lever_m, np.float64))[None, None, :]
    mx = (K[0, 0] * X[..., 0] + K[0, 1] * X[..., 1]) / X[..., 2] + K[0, 2]
    my = K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]
    mx, my = mx.astype(np.float32), my.astype(np.float32)
    out = cv2.remap(np.asarray(image, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    hs, ws = image.shape[:2]
    valid = ((mx >= 2) & (mx <= ws - 3) & (my >= 2) & (my <= hs - 3)).astype(np.float32)
    return out, valid


def _neighbour_helpers(lens: Lens, estimate: np.ndarray, t_ref: int, lever, inverse_depth, config: DualConfig,
                       resp: GammaResponse, noise_std: float) -> list:
    """Up to ``config.neighbours`` frames of the same lens nearest in time, each deblurred alone
    (pure-rotation kernels at its own mid-exposure, :data:`~phonedeblur.pipeline.HELPER_DECONV`'s
    fast β schedule), warped to the view's pose through its depth (:func:`warp_pose`), masked
    where it disagrees (:func:`_agreement`); weight ``1/blurriness`` (seed 001)."""
    from ..pipeline import HELPER_DECONV

    if not config.neighbours:
        return []
    frames = [f for f in lens.frames if f.sequence != lens.frame.sequence]
    frames.sort(key=lambda f: abs(f.timestamp_ns - lens.frame.timestamp_ns))
    out = []
    R_dst = lens.track.matrix_at(float(t_ref))
    for f in frames[:config.neighbours]:
        ln = replace(lens, frame=f)
        t_j = f.mid_exposure_ns(lens.calibration.readout_ns)
        try:
            tk = lens_kernels(ln, t_ref_ns=t_j, config=config.kernels)
        except PhonedeblurError as e:           # gyro does not cover it, kernel too large...
            log.info("%s frame %d: not a helper: %s", lens.name, f.sequence, e)
            continue
        Bj = resp.to_linear(f.image)
        dc = _deconv_config(config, f, noise_std, replace(HELPER_DECONV, **{
            k: getattr(config.deconv, k) for k in ("alpha", "lam", "boundary", "workers", "tile_threads")}))
        Ij = deconvolve_tiles(Bj, tk.grid, tk.kernels, dc, noise_std=noise_std)
        warped, valid = warp_pose(Ij, lens.K, lens.track.matrix_at(float(t_j)), R_dst, lever, inverse_depth)
        mask = valid * _agreement(estimate, warped, valid, resp, 0.0)
        out.append((warped, mask, 1.0 / max(float(tk.blurriness.mean()), 1e-6)))
    return out


def _cross_helpers(main: Lens, other: Lens, I: dict, rho: dict, config: DualConfig, resp: GammaResponse,
                   info: dict) -> dict:
    """Each view's helper from the other view: warped through the depth (:func:`warp_between`),
    masked where occluded (:func:`_visible`) or disagreeing (:func:`_agreement`), gain-matched;
    for the finer view (the tele) only below the coarser view's resolution (its own estimate
    above). Weight: ``1/`` the other view's blur in this view's pixels (its mean kernel
    blurriness scaled by the focal ratio, at least 1 such pixel)."""
    ratio = other.K[0, 0] / main.K[0, 0]
    h_t, v_t = warp_between(I[main.name], main.K, other.K, other.position_m, rho[other.name])
    h_m, v_m = warp_between(I[other.name], other.K, main.K, -other.position_m, rho[main.name],
                            prefilter_sigma=0.5 * ratio)
    v_m = v_m * np.isfinite(rho[main.name])
    v_t = v_t * _visible(rho[other.name], rho[main.name], other.K, main.K, other.position_m, config)
    v_m = v_m * _visible(rho[main.name], rho[other.name], main.K, other.K, -other.position_m, config)
    v_t = v_t * _agreement(I[other.name], h_t, v_t, resp, 0.5 * ratio)
    v_m = v_m * _agreement(I[main.name], h_m, v_m, resp, 0.0)
    h_t, g_t = _gain_matched(h_t, I[other.name], v_t)
    h_m, g_m = _gain_matched(h_m, I[main.name], v_m)
    # the wide has no detail finer than its own pixels: in the tele's target its band
    # below that, the tele's own single-view estimate above it
    h_t = h_t + (I[other.name] - cv2.GaussianBlur(I[other.name], (0, 0), 0.5 * ratio))
    info["helper_gains"] = {other.name: g_t, main.name: g_m}
    blur = {}
    for ln in (main, other):
        t = main.frame.mid_exposure_ns(main.calibration.readout_ns) if config.prior else \
            ln.frame.mid_exposure_ns(ln.calibration.readout_ns)
        blur[ln.name] = float(lens_kernels(ln, t_ref_ns=t, config=config.kernels).blurriness.mean())
    mu_t = 1.0 / max(blur[main.name] * ratio, ratio)        # the wide's blur, in tele pixels
    mu_m = 1.0 / max(blur[other.name] / ratio, 1.0)        # the tele's blur, in wide pixels
    c = float(config.cross_weight)
    return {other.name: (h_t, v_t, c * mu_t), main.name: (h_m, v_m, c * mu_m)}


def _visible(rho_dst: np.ndarray, rho_src: np.ndarray, K_dst, K_src, baseline_m, config: DualConfig,
             tol_px: float = 0.75) -> np.ndarray:
    """1 where a destination pixel's scene point is the one the source view sees (not occluded).

    The point at inverse depth ``ρ_d`` maps into the source at ``x_s``; if the source's
    own inverse depth there is larger by more than ``tol_px`` of source disparity
    (something nearer covers it), it is occluded. Unknown depths count as visible."""
    mx, my = _pixel_maps(K_src, K_dst, baseline_m, rho_dst)
    src = np.nan_to_num(rho_src, nan=-1.0).astype(np.float32)
    seen = cv2.remap(src, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    tol = tol_px / (float(np.asarray(K_src)[0, 0]) * max(float(np.linalg.norm(baseline_m)), 1e-9))
    occluded = (seen >= 0) & np.isfinite(rho_dst) & (seen > np.nan_to_num(rho_dst, nan=0.0) + tol)
    occluded = cv2.dilate(occluded.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return (~occluded).astype(np.float32)


def _agreement(estimate: np.ndarray, helper: np.ndarray, valid: np.ndarray, resp: GammaResponse,
               sigma_px: float) -> np.ndarray:
    """:func:`~phonedeblur.align.agreement_mask` of the helper against the view's own estimate,
    display-referred, both low-passed to the coarser view's resolution (``sigma_px``)."""
    from ..align import agreement_mask

    lp = (lambda x: cv2.GaussianBlur(x, (0, 0), sigma_px)) if sigma_px > 0.3 else (lambda x: x)
    a = resp.to_display(np.clip(lp(estimate), 0, None)).astype(np.float32)
    b = resp.to_display(np.clip(lp(helper), 0, None)).astype(np.float32)
    return agreement_mask(a, b, valid > 0.5)


def _main_inverse_depth(rho_other: np.ndarray, main: Lens, other: Lens, config: DualConfig) -> np.ndarray:
    """The main view's inverse depth: the other view's, forward-warped bin by bin (nearer bins over
    farther); ``nan`` outside the overlap."""
    h, w = main.frame.height, main.frame.width
    out = np.full((h, w), np.nan, np.float32)
    centres = _bins(config)
    rho = np.nan_to_num(rho_other, nan=-1.0)
    label = np.argmin(np.abs(rho[None] - centres[:, None, None]), axis=0)
    label[rho < 0] = -1
    for j in range(len(centres)):                       # far (small ρ) first, near over it
        m = (label == j).astype(np.float32)
        if not m.any():
            continue
        Hm = plane_homography(main.K, other.K, other.position_m, centres[j])   # other pixel -> main pixel
        mw = cv2.warpPerspective(m, Hm, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        rw = cv2.warpPerspective(np.where(label == j, rho, 0).astype(np.float32), Hm, (w, h),
                                 flags=cv2.INTER_LINEAR, borderValue=0)
        sel = mw > 0.5
        out[sel] = rw[sel] / mw[sel]
    return out


def deblur_pair(session: Session, sequence: int | None = None, config: DualConfig = DualConfig(), *,
                tele: str | None = None) -> DualResult:
    """Deblur the main (wide) frame and the paired tele frame together, with depth.

    Steps (seed 000's alternation, with the gyro's rotation fixed):

    1. both views deblurred with pure-rotation kernels, at the reference poses of
       :attr:`DualConfig.prior`;
    2. inverse depth of the tele view by :func:`stereo_depth`, carried to the main
       view by :func:`_main_inverse_depth`;
    3. with ``cor``: both views deblurred again with depth-variant kernels (each lens's
       lever arm about :attr:`DualConfig.pivot_m`), one deconvolution per occupied depth
       bin, and the depth estimated again from them (the result's depth);
    4. with ``neighbours``: each view deblurred once more with its own lens's nearest frames
       as helpers of the multi-frame penalty (:func:`warp_pose` through the depth);
    5. with ``joint``: the finer (tele) view once more, with its neighbours (if any) and the
       coarser (wide) view's blurred observation as a joint data term
       (:func:`wide_observation`);
    6. with ``helpers``: with the other view as a further helper (:func:`warp_between`,
       occlusion and agreement masks, gain-matched). Images after 4–6 are not used for
       depth again: they share content.

    Returns
    -------
    DualResult
    """
    main, other = session_lenses(session, sequence, tele=tele)
    resp = GammaResponse(config.gamma)
    B = {ln.name: resp.to_linear(ln.frame.image) for ln in (main, other)}
    noise = {n: estimate_noise_std(b) for n, b in B.items()}
    t_main = main.frame.mid_exposure_ns(main.calibration.readout_ns)
    t_ref = {main.name: t_main,
             other.name: t_main if config.prior else other.frame.mid_exposure_ns(other.calibration.readout_ns)}
    pivot = np.asarray(config.pivot_m, np.float64)
    lever = {ln.name: (ln.position_m - pivot) if config.cor else None for ln in (main, other)}
    info = {"pivot_m (assumed)": pivot.tolist(), "depth_range_m (assumed)": list(config.depth_range_m),
            "prior": config.prior, "cor": config.cor, "helpers": config.helpers}

    def depth(Iw, It):
        rho_t = stereo_depth(Iw, It, main.K, other.K, other.position_m, depth_range_m=config.depth_range_m,
                             block_px=config.block_px)
        return {other.name: rho_t, main.name: _main_inverse_depth(rho_t, main, other, config)}

    lenses = (main, other)
    stages = {}

    def record(name):
        stages[name] = ({n: resp.to_display_u8(np.clip(i, 0, None)) for n, i in I.items()}, dict(rho))

    I = {ln.name: _deblur_view(ln, B[ln.name], t_ref[ln.name], None, None, config, noise[ln.name]) for ln in lenses}
    rho = depth(I[main.name], I[other.name])
    record("rotation")
    if config.cor:
        I = {ln.name: _deblur_view(ln, B[ln.name], t_ref[ln.name], lever[ln.name], rho[ln.name], config,
                                   noise[ln.name], info=info) for ln in lenses}
        rho = depth(I[main.name], I[other.name])
        record("cor")
    if config.neighbours or config.helpers or config.joint:
        own = {ln.name: _neighbour_helpers(ln, I[ln.name], t_ref[ln.name], lever[ln.name] if config.cor else None,
                                           rho[ln.name], config, resp, noise[ln.name]) for ln in lenses}
        info["neighbours"] = {n: len(h) for n, h in own.items()}
    if config.neighbours:
        J = {ln.name: _deblur_view(ln, B[ln.name], t_ref[ln.name], lever[ln.name],
                                   rho[ln.name] if config.cor else None, config, noise[ln.name],
                                   helpers=own[ln.name], main_estimate=I[ln.name]) if own[ln.name] else I[ln.name]
             for ln in lenses}
        stages["neighbours"] = ({n: resp.to_display_u8(np.clip(i, 0, None)) for n, i in J.items()}, dict(rho))
    if config.joint:
        # the finer view with the coarser view's blurred observation as a joint data term
        coarse, fine = (main, other) if other.K[0, 0] > main.K[0, 0] else (other, main)
        ob, gains = wide_observation(coarse, fine, B[coarse.name], I[fine.name], rho, lever[coarse.name], config,
                                     noise)
        info["joint"] = {"view": fine.name, "weight": ob.weight, "lowpass_px (assumed)": ob.lowpass_px,
                         "gains": gains, "coverage": float(ob.mask.mean())}
        prev = stages["neighbours"][0] if config.neighbours else None
        Jf = _deblur_view(fine, B[fine.name], t_ref[fine.name], lever[fine.name],
                          rho[fine.name] if config.cor else None, config, noise[fine.name],
                          helpers=own[fine.name] if config.neighbours else None, main_estimate=I[fine.name],
                          observation=ob)
        imgs = dict(prev) if prev is not None else {n: resp.to_display_u8(np.clip(i, 0, None)) for n, i in I.items()}
        imgs[fine.name] = resp.to_display_u8(np.clip(Jf, 0, None))
        stages["joint"] = (imgs, dict(rho))
    if config.helpers:
        cross = _cross_helpers(main, other, I, rho, config, resp, info)
        helped = {}
        for ln in lenses:
            helped[ln.name] = _deblur_view(ln, B[ln.name], t_ref[ln.name], lever[ln.name],
                                           rho[ln.name] if config.cor else None, config, noise[ln.name],
                                           helpers=own[ln.name] + [cross[ln.name]], main_estimate=I[ln.name])
        I = helped      # the depth stays that of the views deblurred apart: fused views share content
        record("helpers")
    images, rho = stages[next(reversed(stages))]
    return DualResult(images=images, inverse_depth=rho, t_ref_ns=t_ref, info=info, stages=stages)


def blurred_pair(session: Session, sequence: int | None = None, config: DualConfig = DualConfig(), *,
                 tele: str | None = None) -> DualResult:
    """The baseline: the observed pair as it is, and the depth the same matcher reads off it."""
    main, other = session_lenses(session, sequence, tele=tele)
    resp = GammaResponse(config.gamma)
    lin = {ln.name: resp.to_linear(ln.frame.image) for ln in (main, other)}
    rho_t = stereo_depth(lin[main.name], lin[other.name], main.K, other.K, other.position_m,
                         depth_range_m=config.depth_range_m, block_px=config.block_px)
    rho = {other.name: rho_t, main.name: _main_inverse_depth(rho_t, main, other, config)}
    return DualResult(images={ln.name: ln.frame.image for ln in (main, other)}, inverse_depth=rho,
                      t_ref_ns={ln.name: ln.frame.mid_exposure_ns(ln.calibration.readout_ns) for ln in (main, other)},
                      info={"depth_range_m (assumed)": list(config.depth_range_m)})


def depth_psnr(inverse_depth: np.ndarray, true_depth_m: np.ndarray, *, border_px: int = 0) -> float:
    """PSNR (dB) of an inverse-depth map against the true depth, both scaled by the true nearest depth.

    ``10 log10(1 / mean((Z_min ρ − Z_min / Z)²))`` with ``Z_min`` the smallest true depth:
    inverse depth (disparity up to the baseline × focal) normalised to peak 1 at the
    nearest point. Unknown (``nan``) estimates count as 0 (infinitely far).
    """
    z = np.asarray(true_depth_m, np.float64)
    b = int(border_px)
    if b:
        z = z[b:-b, b:-b]
        inverse_depth = inverse_depth[b:-b, b:-b]
    zmin = float(z.min())
    est = np.nan_to_num(np.asarray(inverse_depth, np.float64), nan=0.0) * zmin
    mse = float(np.mean((np.clip(est, 0, 1.5) - zmin / z) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


__all__ = ["CoarseObservation", "DualConfig", "DualResult", "Lens", "blurred_pair", "coarse_in_fine_lens",
           "deblur_pair", "depth_psnr", "frame_pair", "lens_kernels", "plane_homography", "session_lenses", "stereo_depth",
           "warp_between", "warp_pose", "wide_observation"]
