"""Blind dual-lens deblurring (no gyro): each lens's MDF estimated blind, the dual-lens prior on their poses.

Seed 000 ("Unconstrained Dual-lens Cameras", Mohan, Girish, Rajagopalan, ICCV 2019),
Claim 1: each view deblurred on its own admits an apparent solution rotated against the
other (``R_n``, eq. 13) — a blind MDF and its latent are fixed only up to a common
rotation (the latent's reference pose, the MDF's shift) — and two latents at different
poses give disparities that are not the scene's. Its dual-lens prior curbs the relative
shift of the two MDFs. Here each lens's MDF is estimated by the one-camera blind machinery
(:func:`phonedeblur.blind.deblur_image_blind`, seed 000's rolling-shutter method) and the
prior acts on what the two estimates leave free, the relative rotation of their latents'
reference poses (equivalently of the MDFs, :func:`~phonedeblur.blind.tile_kernels`'s
``shift_rad``):

* across the baseline, scene-consistent views have no disparity at all, so that component
  of the relative rotation is measured (phase correlation of the two latents on the finer
  view's grid, through the plane at infinity) and removed;
* along the baseline, the relative rotation and the scene's depth trade off (the
  ill-posedness itself); the prior pins it by the farthest scene surface: the lowest
  well-populated disparity (:func:`farthest_disparity`) is set to that of the assumed far
  depth (:attr:`BlindDualConfig.far_m`, named as assumed in the result).

The finer view's latent is then re-referred to the corrected pose (a rotation
homography ``K R K⁻¹``, exact for a rotation) and depth estimated from the pair
(:func:`~phonedeblur.dual.deblur.stereo_depth`). ``prior=False`` is the ablation: each
lens at its own blind pose. Not done: seed 000's *joint* MDF estimation with the prior
inside the alternation (the MDFs here are estimated apart, the prior applied after).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..blind import BlindConfig, deblur_image_blind
from ..blind.compare import register_translation
from ..errors import ValidationError
from ..model import Session
from ..response import GammaResponse
from .deblur import DualConfig, DualResult, _gray, _main_inverse_depth, frame_pair, stereo_depth


@dataclass(frozen=True)
class BlindDualConfig:
    """Settings of :func:`blind_pair`.

    Attributes
    ----------
    prior : bool
        The dual-lens prior on the latents' poses (module docstring); False: the ablation.
    far_m : float or None
        Assumed depth of the farthest scene point (m), pinning the along-baseline rotation;
        None: the far end of :attr:`DualConfig.depth_range_m`.
    far_mass : float
        The farthest scene point is the lowest peak of the matched disparities' histogram
        (0.25 px bins, 3-bin smoothed) holding at least this share of them (0.03): the
        farthest *surface*, not a stray match. Tried on sessions 0–6 of
        ``benchmarks/bench_dual.py --blind`` (so those are not held out for this choice):
        the 2nd, 5th, 10th percentile and peaks of 3 % and 6 %; 3 % had the best mean and
        worst depth. Without such a peak, the 10th percentile.
    search_margin_px : float
        Extra disparity searched on both sides of the depth range for the pin (12 px).
    blind : BlindConfig
        The one-camera blind estimation of each lens.
    dual : DualConfig
        Depth range, matcher, camera response.
    """

    prior: bool = True
    far_m: float | None = None
    far_mass: float = 0.03
    search_margin_px: float = 12.0
    blind: BlindConfig = BlindConfig()
    dual: DualConfig = DualConfig()

    def __post_init__(self):
        if self.far_m is not None and not (self.far_m > 0 and np.isfinite(self.far_m)):
            raise ValidationError(f"BlindDualConfig.far_m must be finite and > 0 (m), got {self.far_m}")
        if not 0 < self.far_mass < 1 or not self.search_margin_px >= 0:
            raise ValidationError(f"BlindDualConfig: far_mass {self.far_mass} in (0, 1) and "
                                  f"search_margin_px {self.search_margin_px} >= 0 needed")


@dataclass(frozen=True)
class _View:
    name: str
    frame: object
    K: np.ndarray
    position_m: np.ndarray
    readout_ns: int


def _views(session: Session, sequence: int | None, tele: str | None) -> tuple[_View, _View]:
    """Main and further view of one frame pair (no gyro needed)."""
    stream, fm, fo = frame_pair(session, sequence, tele=tele)
    rm = fm.readout_ns if fm.readout_ns > 0 else session.calibration.readout_ns
    ro = fo.readout_ns if fo.readout_ns > 0 else stream.calibration.readout_ns
    return (_View("main", fm, session.camera_for().K, np.zeros(3), rm),
            _View(stream.name, fo, stream.camera_for().K, stream.t_main_cam_m.copy(), ro))


def rotate_view(image: np.ndarray, K: np.ndarray, shift_px) -> np.ndarray:
    """The view re-referred to a pose rotated so that its centre pixel moves by ``shift_px``.

    ``x' ~ K R K⁻¹ x`` with ``R`` the rotation taking the ray of the principal point to the ray
    of the principal point + ``shift_px`` (exact for a rotation; a translation only near the
    centre). ``image(x)`` moves to ``x + shift`` near the centre.
    """
    K = np.asarray(K, np.float64)
    c = np.array([K[0, 2], K[1, 2], 1.0])
    a = np.linalg.solve(K, c)
    b = np.linalg.solve(K, c + np.array([float(shift_px[0]), float(shift_px[1]), 0.0]))
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, cth = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-15:
        return np.asarray(image).copy()
    R, _ = cv2.Rodrigues(axis / s * np.arctan2(s, cth))
    H = K @ R @ np.linalg.inv(K)
    img = np.asarray(image, np.float32)
    return cv2.warpPerspective(img, H, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def _on_other_grid(main_img, other_img, K_main, K_other):
    """The main view resampled onto the other view's grid through the plane at infinity, low-passed
    to the coarser resolution, and the other view low-passed alike (grey)."""
    a, o = _gray(main_img), _gray(other_img)
    ratio = float(K_other[0, 0] / K_main[0, 0])
    if ratio < 1.0:
        a = cv2.GaussianBlur(a, (0, 0), 0.5 / ratio)
    H_inf = np.asarray(K_main, np.float64) @ np.linalg.inv(np.asarray(K_other, np.float64))
    h, w = o.shape
    a = cv2.warpPerspective(a, H_inf, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    if ratio > 1.0:
        o = cv2.GaussianBlur(o, (0, 0), 0.5 * ratio)
    return a, o


def _disparities(a: np.ndarray, o: np.ndarray, axis: int, sign: float, lo: float, hi: float, block: int) -> np.ndarray:
    """SGBM disparities (px, left–right checked) of the other view ``o`` against ``a`` over
    ``[lo, hi]`` (may be negative), along the baseline ``axis`` with direction ``sign``;
    finite values only."""
    def u8(x):
        m, sd = float(np.mean(x)), float(np.std(x)) + 1e-6
        return np.clip(128 + 40 * (x - m) / sd, 0, 255).astype(np.uint8)

    A, O = u8(a), u8(o)
    if axis == 1:
        A, O = A.T.copy(), O.T.copy()
    if sign > 0:
        A, O = A[:, ::-1].copy(), O[:, ::-1].copy()
    lo_i = int(np.floor(lo))
    num = int(np.ceil((hi - lo_i + 1) / 16.0)) * 16
    s = int(block)
    sgbm = cv2.StereoSGBM_create(minDisparity=lo_i, numDisparities=num, blockSize=s, P1=8 * 3 * s * s,
                                 P2=32 * 3 * s * s, uniquenessRatio=5, speckleWindowSize=0, disp12MaxDiff=1,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    pad = num + abs(lo_i) + 2
    Op, Ap = (cv2.copyMakeBorder(x, 0, 0, pad, pad, cv2.BORDER_REPLICATE) for x in (O, A))
    d = sgbm.compute(Op, Ap).astype(np.float32)[:, pad:-pad] / 16.0
    edge = int(np.ceil(max(abs(lo_i), abs(hi)))) + s
    d = d[:, edge:-edge] if d.shape[1] > 2 * edge + 8 else d
    return d[d >= lo_i]


def farthest_disparity(disp: np.ndarray, mass: float) -> float:
    """The lowest histogram peak of the disparities holding ≥ ``mass`` of them, px.

    0.25 px bins, 3-bin smoothed; from the lowest smoothed bin with that share, up the raw
    histogram to its peak; the mean of the disparities within ±1 bin of it. The 10th
    percentile when no bin has that share."""
    d = np.asarray(disp, np.float64).ravel()
    edges = np.arange(np.floor(d.min()), d.max() + 0.5, 0.25)
    h, edges = np.histogram(d, bins=edges)
    hs = np.convolve(h, np.ones(3) / 3.0, mode="same")
    big = np.flatnonzero(hs >= mass * d.size)
    if not big.size:
        return float(np.percentile(d, 10))
    i = int(big[0])
    while i + 1 < h.size and h[i + 1] >= h[i]:          # climb to the peak the smoothing reached early
        i += 1
    near = d[(d >= edges[i] - 0.25) & (d < edges[i + 1] + 0.25)]
    return float(near.mean())


def pose_correction(main_img: np.ndarray, other_img: np.ndarray, K_main, K_other, baseline_m,
                    config: BlindDualConfig) -> dict:
    """The dual-lens prior's correction of the other view's pose (module docstring), pixels of the
    other view: ``{"across_px", "along_px", "shift_px", "far_m (assumed)", ...}``; apply with
    :func:`rotate_view` (``shift_px``)."""
    b = np.asarray(baseline_m, np.float64).reshape(3)
    axis = int(np.argmax(np.abs(b[:2])))
    if np.linalg.norm(b) == 0 or np.hypot(b[1 - axis], b[2]) > 0.1 * abs(b[axis]):
        raise ValidationError(f"the baseline {b.tolist()} m must lie along the camera's x or y axis")
    sign = float(np.sign(b[axis]))
    a, o = _on_other_grid(main_img, other_img, K_main, K_other)
    dx, dy = register_translation(o, a)               # other(x) ≈ main(x − d)
    d = np.array([dx, dy])
    shift = np.zeros(2)
    shift[1 - axis] = -d[1 - axis]                    # no disparity across the baseline
    o1 = rotate_view(other_img, K_other, shift)
    a, o = _on_other_grid(main_img, o1, K_main, K_other)
    f = float(np.asarray(K_other)[axis, axis])
    near, far = config.dual.depth_range_m
    far_m = far if config.far_m is None else float(config.far_m)
    d_far = f * abs(b[axis]) / far_m
    m = float(config.search_margin_px)
    disp = _disparities(a, o, axis, sign, f * abs(b[axis]) / far - m, f * abs(b[axis]) / near + m,
                        config.dual.block_px)
    if disp.size < 100:
        raise ValidationError(f"blind dual prior: only {disp.size} matched pixels between the two views; "
                              f"cannot pin the relative pose")
    low = farthest_disparity(disp, config.far_mass)
    # a disparity d means the main view's point sits d px along +b (sign) of the other's;
    # moving the other view by +t along that direction lowers every disparity by t
    along = low - d_far
    shift[axis] += sign * along
    return {"across_px": float(shift[1 - axis]), "along_px": float(sign * along), "shift_px": shift.tolist(),
            "far_m (assumed)": far_m, "far_disparity_px": low, "matched_px": int(disp.size),
            "phase_correlation_px": [float(dx), float(dy)]}


def blind_pair(session: Session, sequence: int | None = None, config: BlindDualConfig = BlindDualConfig(), *,
               tele: str | None = None, estimates: dict | None = None) -> DualResult:
    """Deblur the main and the paired further view without the gyro, with depth (module docstring).

    ``estimates``: the two lenses' :class:`~phonedeblur.blind.BlindResult` by view name, to
    reuse (the prior and the ablation share them); filled in when given empty. The result's
    ``info`` has each view's assumed values, the pose correction and ``prior``;
    ``stages``: ``"blind"`` (each lens at its own pose) and, with the prior, ``"prior"``.
    """
    main, other = _views(session, sequence, tele)
    dual = config.dual
    resp = GammaResponse(dual.gamma)
    est = {} if estimates is None else estimates
    for v in (main, other):
        if v.name not in est:
            est[v.name] = deblur_image_blind(v.frame.image, v.K, v.frame.exposure_ns, v.readout_ns, config.blind,
                                             jpeg_quality=v.frame.jpeg_quality)
    lat = {n: est[n].latent for n in (main.name, other.name)}
    info = {"prior": config.prior, "depth_range_m (assumed)": list(dual.depth_range_m),
            "readout_ms": {v.name: v.readout_ns / 1e6 for v in (main, other)},
            "gamma (assumed)": dual.gamma, "blind_seconds": {n: est[n].timings_s.get("total") for n in est}}

    class _L:                                        # what _main_inverse_depth reads
        def __init__(self, v):
            self.K, self.position_m, self.frame = v.K, v.position_m, v.frame

    def depth(Iw, It):
        rho_t = stereo_depth(Iw, It, main.K, other.K, other.position_m, depth_range_m=dual.depth_range_m,
                             block_px=dual.block_px)
        return {other.name: rho_t, main.name: _main_inverse_depth(rho_t, _L(main), _L(other), dual)}

    stages = {}
    rho = depth(lat[main.name], lat[other.name])
    stages["blind"] = ({n: resp.to_display_u8(np.clip(i, 0, None)) for n, i in lat.items()}, rho)
    if config.prior:
        corr = pose_correction(lat[main.name], lat[other.name], main.K, other.K, other.position_m, config)
        info["pose_correction"] = corr
        lat = dict(lat)
        lat[other.name] = rotate_view(lat[other.name], other.K, corr["shift_px"])
        rho = depth(lat[main.name], lat[other.name])
        stages["prior"] = ({n: resp.to_display_u8(np.clip(i, 0, None)) for n, i in lat.items()}, rho)
    images, rho = stages[next(reversed(stages))]
    return DualResult(images=images, inverse_depth=rho, t_ref_ns={}, info=info, stages=stages)


__all__ = ["BlindDualConfig", "blind_pair", "farthest_disparity", "pose_correction", "rotate_view"]
