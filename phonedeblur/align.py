"""Frame alignment: feature homographies, with the gyro homography as guess, check and fallback.

Stage 6 of the pipeline (seed 001: "align the deblurred images: extract SURF features,
calculate homography map"; its stated limitation: "the homography-based image alignment
may fail → blurry image alignment"). A helper frame is registered to the main frame by a
homography ``H`` that maps **helper pixels to main pixels**, ``x_main ~ H · x_helper``,
pixels ``(u, v)`` with the origin at the centre of the top-left pixel (OpenCV's
convention, so ``cv2.warpPerspective(helper, H, ...)`` renders the helper in the main
frame's geometry).

Two estimates of ``H`` are combined:

* **Features** (:func:`match_features`, :func:`fit_homography`): keypoints and
  descriptors (ORB by default; SIFT; SURF where the installed OpenCV has the non-free
  module; AKAZE), nearest-neighbour matching with Lowe's ratio test, a RANSAC homography
  (Hartley & Zisserman 2004, alg. 4.6) refined on its inliers, then optionally a
  Lucas–Kanade sub-pixel refinement of the inlier positions and a final least-squares fit.
* **Gyro** (:func:`gyro_homography`): under a pure rotation, a pixel seen by the helper
  at orientation ``R_helper`` appears in the main frame at
  ``x_main ~ K · R_mainᵀ · R_helper · K⁻¹ · x_helper`` (``R`` world-from-camera, DESIGN.md),
  with each frame's orientation taken at its reference time (middle of the exposure of
  the centre row, :meth:`phonedeblur.model.Frame.mid_exposure_ns`).

The gyro homography is the initial guess (guided matching: a helper keypoint may only
match main keypoints within ``gyro_search_radius_px`` of where the gyro predicts it),
the sanity check (a feature homography whose :func:`corner_error_px` from the gyro one
exceeds ``max_gyro_disagreement_px`` is rejected) and the fallback (too few matches or
inliers, a poor fit, inliers covering too little of the image, a degenerate matrix, or
frames known to be too blurred). :func:`decide` makes that choice and records why in
:class:`Alignment`.

Images may be ``uint8``, ``uint16`` or float (taken as values in ``[0, 1]``), grey
``(H, W)`` or RGB ``(H, W, 3)``; features are computed on an 8-bit grey version.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from .errors import AlignmentError, ValidationError

log = logging.getLogger(__name__)

METHOD_FEATURES = "features"
METHOD_GYRO = "gyro"

#: Detectors this module knows; :func:`available_detectors` says which work here.
KNOWN_DETECTORS = ("orb", "sift", "surf", "akaze")


# --------------------------------------------------------------------------- detectors
@lru_cache(maxsize=1)
def _surf_available() -> bool:
    try:
        cv2.xfeatures2d.SURF_create(400)
    except (AttributeError, cv2.error) as exc:
        log.info("SURF unavailable in this OpenCV %s (%s); 'surf' falls back to SIFT",
                 cv2.__version__, str(exc).strip().splitlines()[-1][:120])
        return False
    return True


@lru_cache(maxsize=1)
def _akaze_factory():
    """``cv2.AKAZE_create`` (OpenCV 4) or ``cv2.xfeatures2d.AKAZE_create`` (OpenCV 5), or None."""
    for mod in (cv2, getattr(cv2, "xfeatures2d", None)):
        fn = getattr(mod, "AKAZE_create", None) if mod is not None else None
        if fn is not None:
            try:
                fn()
            except cv2.error:
                continue
            return fn
    return None


@lru_cache(maxsize=1)
def _sift_available() -> bool:
    try:
        cv2.SIFT_create()
    except (AttributeError, cv2.error):
        return False
    return True


def available_detectors() -> list[str]:
    """Names of the feature detectors that work with the installed OpenCV.

    ``"orb"`` always; ``"sift"`` with OpenCV ≥ 4.4; ``"akaze"`` where found (main module
    in OpenCV 4, ``xfeatures2d`` in OpenCV 5); ``"surf"`` only where
    ``cv2.xfeatures2d.SURF_create`` works at run time (the PyPI wheels are built without
    the non-free module: asking for SURF there falls back to SIFT, logged once).

    Examples
    --------
    >>> "orb" in available_detectors()
    True
    """
    names = ["orb"]
    if _sift_available():
        names.append("sift")
    if _surf_available():
        names.append("surf")
    if _akaze_factory() is not None:
        names.append("akaze")
    return names


_warned_fallback: set = set()


def resolve_detector(name: str) -> str:
    """The detector actually used for a requested ``name`` (SURF → SIFT; others → ORB)."""
    key = str(name).lower()
    if key not in KNOWN_DETECTORS:
        raise ValidationError(f"AlignConfig.detector {name!r} is not one of {', '.join(KNOWN_DETECTORS)}")
    avail = available_detectors()
    if key in avail:
        return key
    used = "sift" if ("sift" in avail and key == "surf") else "orb"
    if key not in _warned_fallback:
        _warned_fallback.add(key)
        log.warning("detector %r is not available in OpenCV %s; using %r instead", key, cv2.__version__, used)
    return used


def _create_detector(name: str, n_features: int):
    if name == "orb":
        # a low FAST threshold keeps keypoints on soft (deblurred or slightly blurred) frames
        return cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, edgeThreshold=19,
                              patchSize=19, fastThreshold=7), cv2.NORM_HAMMING
    if name == "sift":
        return cv2.SIFT_create(nfeatures=n_features), cv2.NORM_L2
    if name == "surf":
        return cv2.xfeatures2d.SURF_create(hessianThreshold=300), cv2.NORM_L2
    if name == "akaze":
        return _akaze_factory()(threshold=5e-4), cv2.NORM_HAMMING
    raise ValidationError(f"unknown detector {name!r}")


# --------------------------------------------------------------------------- config / result
@dataclass(frozen=True)
class AlignConfig:
    """How to align a helper frame to the main frame. Lengths in pixels of the main frame.

    Attributes
    ----------
    detector : str
        ``"orb"`` (default, everywhere), ``"sift"``, ``"surf"`` (non-free OpenCV only; falls
        back to SIFT), ``"akaze"``.
    ratio : float
        Lowe's ratio test: keep a match if its descriptor distance is below ``ratio`` times
        the second-best candidate's (0.75).
    n_features : int
        Keypoints per image (ORB/SIFT cap), 1000 (the pipeline's: on the samples the same
        PSNR and alignment to within 0.1 px of the gyro as 3000, at a quarter of the time).
    ransac_reproj_px : float
        RANSAC inlier threshold on the main-frame reprojection error, 2.0 px.
    ransac_max_iters : int
        RANSAC iterations, 5000.
    ransac_confidence : float
        RANSAC confidence, 0.999.
    min_matches : int
        Fewer ratio-test matches than this → gyro (15).
    min_inliers : int
        Fewer RANSAC inliers than this → gyro (25).
    min_inlier_fraction : float
        Inliers / matches below this → gyro (0.2).
    max_inlier_rms_px : float or None
        RMS main-frame residual of the fitted inliers above this → gyro ("poor fit").
        ``None`` (default) means 0.6 px for LK-refined fits and ``0.6 · ransac_reproj_px``
        for raw keypoint positions (``refine="none"``, or points given to
        :func:`align_points` without images), which are only good to about a pixel. After the LK
        refinement, sharp simulated pairs fit to 0.05–0.35 px and sharp real CC9 pairs
        (parallax, moving cars) to 0.2–0.5 px; heavily blurred simulated pairs fit to
        0.45–1.4 px. The two overlap, so blur is judged by ``max_blur_px`` instead
        (measurements in ``docs/alignment.md``).
    min_coverage : float
        The convex hull of the inliers (in the main frame) must cover at least this
        fraction of the image (0.15), else the fit extrapolates to the corners → gyro.
    max_gyro_disagreement_px : float
        Reject a feature homography whose :func:`corner_error_px` from the gyro homography
        exceeds this (8.0 px). Must exceed the gyro homography's own error (clock offset,
        focal, bias and noise errors over the frame gap); far below the period of a
        repetitive texture.
    gyro_guided : bool
        With a gyro homography, restrict candidate matches to main keypoints within
        ``gyro_search_radius_px`` of the gyro-predicted position (True).
    gyro_search_radius_px : float
        Search radius of guided matching (24 px).
    refine : str
        ``"lk"`` (default): move the main-frame position of each inlier by pyramidal
        Lucas–Kanade tracking from the helper (sub-pixel), then refit; ``"none"``.
    max_blur_px : float
        When the caller passes the frames' blur extents (``blur_extent_px`` of
        :func:`align_pair`, e.g. :func:`frame_blur_extent_px` or the gyro kernels' size),
        a frame blurred more than this skips features and takes the gyro homography
        (4 px). Features on blurred frames register the blurred content, whose position
        is shifted from the latent (mid-exposure) one by each frame's own kernel
        centroid: on simulated frames blurred by 6–15 px their homographies were off by
        0.4–8 px, with 4 px of blur by 0.15–0.35 px. Pass blur extents only for frames
        that have not been deblurred (deblurred frames are referred to their latent
        orientation already).
    max_deblurred_blur_px : float
        The same gate for frames that *were* deblurred (``deblurred_blur_extent_px`` of
        :func:`align_pair`: their blur extents before deblurring): features are skipped
        above it (15 px). Deconvolving 30–70 px of blur leaves ringing and
        kernel-error artefacts that features lock on to: on simulated strong-blur sessions
        with the true calibration, feature homographies of deblurred 30–45 px frames
        passed every check 0.5–5.4 px off while the gyro's were 0.1–0.5 px off
        (``benchmarks/bench_multi.py align``).
    """

    detector: str = "orb"
    ratio: float = 0.75
    n_features: int = 1000
    ransac_reproj_px: float = 2.0
    ransac_max_iters: int = 5000
    ransac_confidence: float = 0.999
    min_matches: int = 15
    min_inliers: int = 25
    min_inlier_fraction: float = 0.2
    max_inlier_rms_px: float | None = None
    min_coverage: float = 0.15
    max_gyro_disagreement_px: float = 8.0
    gyro_guided: bool = True
    gyro_search_radius_px: float = 24.0
    refine: str = "lk"
    max_blur_px: float = 4.0
    max_deblurred_blur_px: float = 15.0

    def __post_init__(self):
        if str(self.detector).lower() not in KNOWN_DETECTORS:
            raise ValidationError(f"AlignConfig.detector {self.detector!r} is not one of "
                                  f"{', '.join(KNOWN_DETECTORS)}")
        if not 0 < self.ratio <= 1:
            raise ValidationError(f"AlignConfig.ratio must be in (0, 1], got {self.ratio}")
        if self.refine not in ("lk", "none"):
            raise ValidationError(f"AlignConfig.refine must be 'lk' or 'none', got {self.refine!r}")
        if self.max_inlier_rms_px is not None and not self.max_inlier_rms_px > 0:
            raise ValidationError("AlignConfig.max_inlier_rms_px must be > 0 or None, "
                                  f"got {self.max_inlier_rms_px}")
        for name in ("ransac_reproj_px", "max_gyro_disagreement_px",
                     "gyro_search_radius_px", "max_blur_px", "max_deblurred_blur_px"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"AlignConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.min_inliers < 4 or self.min_matches < 4:
            raise ValidationError("AlignConfig.min_inliers and min_matches must be >= 4 "
                                  f"(a homography needs 4 points), got {self.min_inliers}, {self.min_matches}")


    def inlier_rms_limit_px(self, refined: bool = True) -> float:
        """The effective ``max_inlier_rms_px`` for a fit that was (or was not) LK-refined."""
        if self.max_inlier_rms_px is not None:
            return float(self.max_inlier_rms_px)
        return 0.6 if refined else 0.6 * float(self.ransac_reproj_px)


@dataclass(frozen=True)
class Alignment:
    """The registration of one helper frame to the main frame.

    Attributes
    ----------
    H : (3, 3) float64
        Maps helper pixels to main pixels, ``x_main ~ H · x_helper``, ``H[2, 2] = 1``.
    method : str
        ``"features"`` or ``"gyro"``: which estimate ``H`` is.
    n_matches : int
        Matches that passed the ratio test (and the gyro search window).
    n_inliers : int
        RANSAC inliers of the feature homography (0 if none was fitted).
    inlier_rms_px : float
        RMS main-frame residual of those inliers (nan if none).
    gyro_disagreement_px : float
        :func:`corner_error_px` between the feature and gyro homographies (nan if either
        is missing).
    reason : str
        Why the gyro homography was used ("" when features were).
    H_features, H_gyro : (3, 3) float64 or None
        Both candidates, for diagnostics (``H_features`` even when rejected).
    detector : str
        Detector actually used (after any SURF fallback); "" if none ran.
    coverage : float
        Fraction of the main image inside the convex hull of the inliers.
    """

    H: np.ndarray
    method: str
    n_matches: int = 0
    n_inliers: int = 0
    inlier_rms_px: float = float("nan")
    gyro_disagreement_px: float = float("nan")
    reason: str = ""
    H_features: np.ndarray | None = None
    H_gyro: np.ndarray | None = None
    detector: str = ""
    coverage: float = 0.0

    @property
    def used_gyro(self) -> bool:
        return self.method == METHOD_GYRO


# --------------------------------------------------------------------------- geometry
def normalize_homography(H: np.ndarray, where: str = "homography") -> np.ndarray:
    """``H / H[2, 2]`` as float64 (3, 3); raises :class:`ValidationError` if not usable."""
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise ValidationError(f"{where} must be a finite 3x3 matrix, got shape {H.shape}")
    if abs(H[2, 2]) < 1e-12:
        raise ValidationError(f"{where} has H[2,2] = 0: {H.tolist()}")
    return H / H[2, 2]


def gyro_homography(K: np.ndarray, R_main: np.ndarray, R_helper: np.ndarray) -> np.ndarray:
    """The pure-rotation homography from helper pixels to main pixels.

    Parameters
    ----------
    K : (3, 3)
        Intrinsics of both frames (pixels).
    R_main, R_helper : (3, 3)
        World-from-camera orientations of the main and helper frames at their reference
        times (after gyro-camera synchronisation).

    Returns
    -------
    (3, 3) float64
        ``K · R_mainᵀ · R_helper · K⁻¹``, normalised so that ``H[2, 2] = 1``.

    Notes
    -----
    A world direction ``d`` is seen by a camera at orientation ``R`` along the ray
    ``Rᵀ d``, i.e. at pixel ``x ~ K Rᵀ d`` (DESIGN.md). The helper's pixel ``x_h`` is the
    direction ``d = R_helper K⁻¹ x_h``; the main camera sees it at
    ``K R_mainᵀ R_helper K⁻¹ x_h`` (Hartley & Zisserman 2004, eq. 8.12, ``H = K R K⁻¹``).

    Examples
    --------
    >>> K = np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> np.allclose(gyro_homography(K, np.eye(3), np.eye(3)), np.eye(3))
    True
    """
    K = np.asarray(K, dtype=np.float64)
    R_main = np.asarray(R_main, dtype=np.float64)
    R_helper = np.asarray(R_helper, dtype=np.float64)
    if K.shape != (3, 3) or R_main.shape != (3, 3) or R_helper.shape != (3, 3):
        raise ValidationError(f"gyro_homography needs 3x3 K, R_main, R_helper; got {K.shape}, "
                              f"{R_main.shape}, {R_helper.shape}")
    return normalize_homography(K @ R_main.T @ R_helper @ np.linalg.inv(K), "gyro homography")


def frame_gyro_homography(track, K: np.ndarray, main, helper, readout_ns: int | None = None) -> np.ndarray:
    """:func:`gyro_homography` for two :class:`~phonedeblur.model.Frame` s.

    Each orientation is ``track`` (a :class:`~phonedeblur.motion.OrientationTrack`, camera
    clock) at the frame's reference time :meth:`Frame.mid_exposure_ns` (middle of the
    exposure of the centre row, with ``readout_ns`` if given, else the frame's own).
    """
    t_main = float(main.mid_exposure_ns(readout_ns))
    t_helper = float(helper.mid_exposure_ns(readout_ns))
    return gyro_homography(K, track.matrix_at(t_main), track.matrix_at(t_helper))


def frame_blur_extent_px(track, K: np.ndarray, frame, readout_ns: int | None = None,
                         n_steps: int = 16) -> float:
    """How far the image of a scene point travels during a frame's exposure (pixels).

    Five probe pixels (the four corners and the centre) are followed over their own row's
    exposure window ``[t + v/(H-1)·readout, +exposure]`` under the pure-rotation model:
    the probe seen at the reference orientation ``R_ref`` (the frame's mid-exposure, centre
    row) is at ``x(t) ~ K R(t)ᵀ R_ref K⁻¹ x_ref``. The extent is the largest, over the
    probes, of the diameter of that path (maximum distance between two of its
    ``n_steps`` samples): the support size of the blur kernel there. Pass it as
    ``blur_extent_px`` to :func:`align_pair`.
    """
    r = frame.readout_ns if readout_ns is None else int(readout_ns)
    h, w = frame.height, frame.width
    K = np.asarray(K, dtype=np.float64)
    Kinv = np.linalg.inv(K)
    R_ref = track.matrix_at(float(frame.mid_exposure_ns(r)))
    probes = np.vstack([image_corners(w, h), [[(w - 1) / 2.0, (h - 1) / 2.0]]])
    s = np.linspace(0.0, 1.0, max(int(n_steps), 2))
    extent = 0.0
    for u, v in probes:
        t = frame.timestamp_ns + v * (r / max(h - 1, 1)) + s * frame.exposure_ns
        Rt = track.matrix_at(t)  # (n, 3, 3)
        ray = R_ref @ Kinv @ np.array([u, v, 1.0])
        q = np.einsum("ij,njk,k->ni", K, np.transpose(Rt, (0, 2, 1)), ray)
        p = q[:, :2] / q[:, 2:]
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
        extent = max(extent, float(d.max()))
    return extent


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) pixel points ``(u, v)`` by ``H``; returns (N, 2) float64."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    q = p @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:3]


def image_corners(width: int, height: int) -> np.ndarray:
    """The centres of the four corner pixels, (4, 2): ``(0,0), (W-1,0), (W-1,H-1), (0,H-1)``."""
    return np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])


def corner_error_px(H_a: np.ndarray, H_b: np.ndarray, width: int, height: int,
                    reduce: str = "mean") -> float:
    """How far apart two homographies put the corners of the image they map.

    The four corner pixel centres of a ``width × height`` image (the helper, i.e. the
    homographies' source) are mapped by ``H_a`` and by ``H_b``; the result is the mean
    (``reduce="mean"``, default) or the maximum (``"max"``) of the four Euclidean
    distances between the two images of each corner, in pixels of the destination frame:

    ``e = 1/4 · Σ_c ‖π(H_a c) − π(H_b c)‖``, ``π(x, y, w) = (x/w, y/w)``.

    The corners are where homography errors are largest for points spread over the image,
    so this bounds the misalignment of the image content. Returns ``inf`` if either maps a
    corner to infinity or behind the camera (``w ≤ 0``).

    Examples
    --------
    >>> T = np.array([[1., 0, 3], [0, 1, 4], [0, 0, 1]])
    >>> corner_error_px(T, np.eye(3), 640, 480)
    5.0
    """
    Ha = np.asarray(H_a, dtype=np.float64)
    Hb = np.asarray(H_b, dtype=np.float64)
    c = np.hstack([image_corners(width, height), np.ones((4, 1))])
    qa = c @ Ha.T
    qb = c @ Hb.T
    if np.any(qa[:, 2] * np.sign(Ha[2, 2] or 1) <= 1e-12) or np.any(qb[:, 2] * np.sign(Hb[2, 2] or 1) <= 1e-12):
        return float("inf")
    d = np.linalg.norm(qa[:, :2] / qa[:, 2:] - qb[:, :2] / qb[:, 2:], axis=1)
    if reduce == "mean":
        return float(d.mean())
    if reduce == "max":
        return float(d.max())
    raise ValidationError(f"corner_error_px: reduce must be 'mean' or 'max', got {reduce!r}")


def _is_degenerate(H: np.ndarray, width: int, height: int) -> str:
    """Why ``H`` is not a plausible frame-to-frame homography ("" if it is)."""
    if H is None or not np.all(np.isfinite(H)):
        return "feature homography is not finite"
    det = np.linalg.det(H[:2, :2])
    if not 0.25 < det < 4.0:
        return f"feature homography scales area by {det:.3g}"
    c = np.hstack([image_corners(width, height), np.ones((4, 1))]) @ H.T
    if np.any(c[:, 2] <= 0):
        return "feature homography maps an image corner behind the camera"
    quad = (c[:, :2] / c[:, 2:]).astype(np.float32)
    if not cv2.isContourConvex(quad.reshape(-1, 1, 2)):
        return "feature homography folds the image (corners not convex)"
    return ""


# --------------------------------------------------------------------------- images
def to_gray_u8(image: np.ndarray, where: str = "image") -> np.ndarray:
    """An 8-bit grey version of a uint8/uint16/float ``(H, W[, 3])`` image for features.

    Float images are taken as values in ``[0, 1]`` (clipped); RGB is averaged with the
    Rec. 601 weights.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
        raise ValidationError(f"{where}: must be (H, W) or (H, W, 3), got shape {img.shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise ValidationError(f"{where}: too small to align: {img.shape}")
    if img.dtype == np.uint8:
        g = img
    elif img.dtype == np.uint16:
        g = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        if not np.all(np.isfinite(img)):
            raise ValidationError(f"{where}: has non-finite pixels")
        g = (np.clip(img.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    else:
        raise ValidationError(f"{where}: dtype must be uint8, uint16 or float, got {img.dtype}")
    if g.ndim == 3:
        g = g[..., 0] if g.shape[2] == 1 else cv2.cvtColor(np.ascontiguousarray(g), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(g)


# --------------------------------------------------------------------------- features
@dataclass(frozen=True)
class Matches:
    """Putative correspondences between a helper and the main frame.

    Attributes
    ----------
    pts_helper, pts_main : (N, 2) float64
        Matched keypoint positions ``(u, v)`` in each frame.
    n_keypoints_helper, n_keypoints_main : int
    detector : str
    """

    pts_helper: np.ndarray
    pts_main: np.ndarray
    n_keypoints_helper: int
    n_keypoints_main: int
    detector: str

    def __len__(self) -> int:
        return int(self.pts_helper.shape[0])


def _mask_u8(mask, shape, where):
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValidationError(f"{where}: mask shape {m.shape} does not match image {tuple(shape)}")
    return (m != 0).astype(np.uint8) * 255


def detect(gray: np.ndarray, detector: str, n_features: int, mask=None):
    """Keypoint positions (N, 2) float64 and descriptors of an 8-bit grey image."""
    det, norm = _create_detector(detector, n_features)
    kps, desc = det.detectAndCompute(gray, mask)
    if desc is None or not kps:
        return np.zeros((0, 2)), None, norm
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    return pts, desc, norm


def match_features(main_gray: np.ndarray, helper_gray: np.ndarray, config: AlignConfig = AlignConfig(),
                   H_guess: np.ndarray | None = None, *, mask=None, helper_mask=None) -> Matches:
    """Detect, describe and match keypoints of the helper against the main frame.

    For each helper descriptor the two nearest main descriptors are found (brute force,
    Hamming for binary descriptors, L2 otherwise) and the match kept if
    ``d1 < ratio · d2`` (Lowe 2004, §7.1). With ``H_guess`` (and ``config.gyro_guided``),
    candidates are restricted to main keypoints within ``gyro_search_radius_px`` of
    ``H_guess · x_helper`` *before* the ratio test, so a repetitive texture's other
    periods do not compete; a helper keypoint with a single candidate in its window is
    kept. Images may be anything :func:`to_gray_u8` takes.
    """
    name = resolve_detector(config.detector)
    main_gray = to_gray_u8(main_gray, "main image")
    helper_gray = to_gray_u8(helper_gray, "helper image")
    m_main = _mask_u8(mask, main_gray.shape, "main")
    m_help = _mask_u8(helper_mask, helper_gray.shape, "helper")
    p_m, d_m, norm = detect(main_gray, name, config.n_features, m_main)
    p_h, d_h, _ = detect(helper_gray, name, config.n_features, m_help)
    empty = Matches(np.zeros((0, 2)), np.zeros((0, 2)), len(p_h), len(p_m), name)
    if d_m is None or d_h is None or len(p_m) < 2 or len(p_h) < 1:
        return empty
    matcher = cv2.BFMatcher(norm, crossCheck=False)
    if H_guess is not None and config.gyro_guided:
        pred = apply_homography(H_guess, p_h).astype(np.float32)
        r2 = np.float32(config.gyro_search_radius_px ** 2)
        allowed = np.empty((len(p_h), len(p_m)), np.uint8)
        pm = p_m.astype(np.float32)
        step = 512
        for i in range(0, len(p_h), step):
            d = pred[i:i + step, None, :] - pm[None, :, :]
            allowed[i:i + step] = (np.einsum("ijk,ijk->ij", d, d) <= r2)
        knn = matcher.knnMatch(d_h, d_m, k=2, mask=allowed)
    else:
        knn = matcher.knnMatch(d_h, d_m, k=2)
    ih, im = [], []
    for cand in knn:
        if len(cand) == 0:
            continue
        if len(cand) == 1 or cand[0].distance < config.ratio * cand[1].distance:
            ih.append(cand[0].queryIdx)
            im.append(cand[0].trainIdx)
    if not ih:
        return empty
    # one main keypoint may attract several helper keypoints: keep the best only
    ih = np.asarray(ih)
    im = np.asarray(im)
    _, first = np.unique(im, return_index=True)
    ih, im = ih[first], im[first]
    return Matches(p_h[ih], p_m[im], len(p_h), len(p_m), name)


@dataclass(frozen=True)
class HomographyFit:
    """A RANSAC homography and its inlier statistics (main-frame pixels)."""

    H: np.ndarray | None
    inliers: np.ndarray  # (N,) bool over the matches
    inlier_rms_px: float
    coverage: float
    refined: bool = False  # True when H was refitted to LK sub-pixel positions

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def _coverage(pts: np.ndarray, width: int, height: int) -> float:
    if len(pts) < 3:
        return 0.0
    hull = cv2.convexHull(pts.astype(np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull) / (width * height))


def _lk_refine(main_gray, helper_gray, pts_h, H):
    """Sub-pixel main-frame positions of helper points by pyramidal Lucas–Kanade.

    Tracks each helper point into the main frame starting from ``H · x_helper``
    (Bouguet 2000); keeps points tracked both ways to within 0.5 px. Returns
    ``(pts_h, pts_m)`` of the kept points.
    """
    if len(pts_h) == 0:
        return pts_h, pts_h
    p0 = pts_h.astype(np.float32).reshape(-1, 1, 2)
    p1 = apply_homography(H, pts_h).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, _ = cv2.calcOpticalFlowPyrLK(helper_gray, main_gray, p0, p1.copy(), winSize=(15, 15),
                                         maxLevel=1, criteria=crit, flags=flags)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(main_gray, helper_gray, p1, p0.copy(), winSize=(15, 15),
                                            maxLevel=1, criteria=crit, flags=flags)
    fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 0.5)
    return pts_h[ok], p1.reshape(-1, 2)[ok].astype(np.float64)


def fit_homography(pts_helper: np.ndarray, pts_main: np.ndarray, width: int, height: int,
                   config: AlignConfig = AlignConfig(), *, main_gray=None, helper_gray=None) -> HomographyFit:
    """RANSAC homography from matched points, refined on its inliers.

    ``cv2.findHomography`` with RANSAC (threshold ``ransac_reproj_px`` on the main-frame
    reprojection error ``‖π(H x_h) − x_m‖``), which refits on the inliers by
    Levenberg–Marquardt. With ``config.refine == "lk"`` and both grey images given, the
    inliers' main-frame positions are re-measured to sub-pixel precision by Lucas–Kanade
    from the helper (starting at the RANSAC prediction), and ``H`` is refitted (RANSAC at
    half the threshold, then least squares on its inliers). ``width, height`` are the
    main frame's size (for the inlier coverage).
    """
    ph = np.asarray(pts_helper, dtype=np.float64).reshape(-1, 2)
    pm = np.asarray(pts_main, dtype=np.float64).reshape(-1, 2)
    if main_gray is not None and helper_gray is not None:
        main_gray = to_gray_u8(main_gray, "main image")
        helper_gray = to_gray_u8(helper_gray, "helper image")
    none = HomographyFit(None, np.zeros(len(ph), bool), float("nan"), 0.0)
    if len(ph) < 4:
        return none
    H, inl = cv2.findHomography(ph, pm, cv2.RANSAC, config.ransac_reproj_px,
                                maxIters=config.ransac_max_iters, confidence=config.ransac_confidence)
    if H is None or inl is None:
        return none
    inl = inl.ravel().astype(bool)
    H = H / H[2, 2]
    fit_h, fit_m = ph[inl], pm[inl]
    refined = False
    if config.refine == "lk" and main_gray is not None and helper_gray is not None and inl.sum() >= 4:
        rh, rm = _lk_refine(main_gray, helper_gray, fit_h, H)
        if len(rh) >= max(4, int(0.5 * inl.sum())):
            H2, inl2 = cv2.findHomography(rh, rm, cv2.RANSAC, 0.5 * config.ransac_reproj_px,
                                          maxIters=config.ransac_max_iters, confidence=config.ransac_confidence)
            if H2 is not None and inl2 is not None and inl2.sum() >= 4:
                inl2 = inl2.ravel().astype(bool)
                H3, _ = cv2.findHomography(rh[inl2], rm[inl2], 0)
                if H3 is not None and np.all(np.isfinite(H3)):
                    H = H3 / H3[2, 2]
                    fit_h, fit_m = rh[inl2], rm[inl2]
                    refined = True
                    # report inliers over the original matches: those still consistent with H
                    res_all = np.linalg.norm(apply_homography(H, ph) - pm, axis=1)
                    inl = res_all <= config.ransac_reproj_px
    res = np.linalg.norm(apply_homography(H, fit_h) - fit_m, axis=1)
    rms = float(np.sqrt(np.mean(res ** 2))) if len(res) else float("nan")
    return HomographyFit(H, inl, rms, _coverage(fit_m, width, height), refined)


# --------------------------------------------------------------------------- decision
def decide(fit: HomographyFit | None, n_matches: int, H_gyro: np.ndarray | None, width: int, height: int,
           config: AlignConfig = AlignConfig(), *, detector: str = "", skip_reason: str = "") -> Alignment:
    """Choose between a feature homography and the gyro homography, and say why.

    The feature homography is used unless one of these holds (checked in this order; the
    first that holds is the ``reason``): ``skip_reason`` is given (features not tried);
    fewer than ``min_matches`` matches; no homography; a degenerate one (area scale
    outside (1/4, 4), a corner behind the camera, corners not convex); fewer than
    ``min_inliers`` inliers or an inlier fraction below ``min_inlier_fraction``; an
    inlier RMS above ``config.inlier_rms_limit_px(fit.refined)``; inlier coverage below
    ``min_coverage``; a :func:`corner_error_px` from ``H_gyro`` above
    ``max_gyro_disagreement_px``.

    ``width, height`` are the helper's size (the homographies' source).

    Raises
    ------
    AlignmentError
        If the features are rejected and there is no ``H_gyro`` to fall back on.
    """
    Hg = None if H_gyro is None else normalize_homography(H_gyro, "H_gyro")
    Hf = None if fit is None or fit.H is None else fit.H
    n_inl = 0 if fit is None else fit.n_inliers
    rms = float("nan") if fit is None else fit.inlier_rms_px
    cov = 0.0 if fit is None else fit.coverage
    dis = corner_error_px(Hf, Hg, width, height) if (Hf is not None and Hg is not None) else float("nan")

    reason = skip_reason
    if not reason and n_matches < config.min_matches:
        reason = f"too few matches ({n_matches} < {config.min_matches})"
    if not reason and Hf is None:
        reason = "no feature homography found (RANSAC failed)"
    if not reason:
        reason = _is_degenerate(Hf, width, height)
    if not reason and n_inl < config.min_inliers:
        reason = f"too few inliers ({n_inl} < {config.min_inliers})"
    if not reason and n_inl < config.min_inlier_fraction * n_matches:
        reason = (f"inlier fraction {n_inl}/{n_matches} = {n_inl / max(n_matches, 1):.2f} "
                  f"< {config.min_inlier_fraction}")
    rms_limit = config.inlier_rms_limit_px(fit is not None and fit.refined)
    if not reason and not rms <= rms_limit:
        reason = f"poor fit (inlier RMS {rms:.2f} px > {rms_limit:.2f} px)"
    if not reason and cov < config.min_coverage:
        reason = f"inliers cover {cov:.1%} of the image (< {config.min_coverage:.0%})"
    if not reason and Hg is not None and not dis <= config.max_gyro_disagreement_px:
        reason = (f"feature homography disagrees with the gyro by {dis:.1f} px "
                  f"(> {config.max_gyro_disagreement_px} px)")
    common = dict(n_matches=int(n_matches), n_inliers=n_inl, inlier_rms_px=rms, gyro_disagreement_px=dis,
                  H_features=Hf, H_gyro=Hg, detector=detector, coverage=cov)
    if not reason:
        return Alignment(H=Hf, method=METHOD_FEATURES, reason="", **common)
    if Hg is None:
        raise AlignmentError(f"feature alignment failed ({reason}) and no gyro homography was given")
    log.debug("alignment falls back to the gyro: %s", reason)
    return Alignment(H=Hg, method=METHOD_GYRO, reason=reason, **common)


def align_points(pts_helper: np.ndarray, pts_main: np.ndarray, width: int, height: int,
                 H_gyro: np.ndarray | None = None, config: AlignConfig = AlignConfig(), *,
                 main_gray=None, helper_gray=None, detector: str = "") -> Alignment:
    """:func:`fit_homography` then :func:`decide`, for given putative matches.

    The entry point for correspondences that come from elsewhere (tracks of the sync
    stage, or a test's deliberately corrupted match set).
    """
    ph = np.asarray(pts_helper, dtype=np.float64).reshape(-1, 2)
    pm = np.asarray(pts_main, dtype=np.float64).reshape(-1, 2)
    if ph.shape != pm.shape:
        raise ValidationError(f"align_points: {len(ph)} helper points but {len(pm)} main points")
    fit = fit_homography(ph, pm, width, height, config, main_gray=main_gray, helper_gray=helper_gray)
    return decide(fit, len(ph), H_gyro, width, height, config, detector=detector)


def align_pair(main: np.ndarray, helper: np.ndarray, H_gyro: np.ndarray | None = None,
               config: AlignConfig = AlignConfig(), *, mask=None, helper_mask=None,
               blur_extent_px=None, deblurred_blur_extent_px=None) -> Alignment:
    """Register a helper frame to the main frame.

    Parameters
    ----------
    main, helper : (H, W[, 3]) uint8, uint16 or float in [0, 1]
        The two images (deblurred and rolling-shutter corrected, in the pipeline). They may
        differ in size; ``H`` maps helper pixels to main pixels.
    H_gyro : (3, 3), optional
        The gyro-predicted homography (helper → main), e.g. :func:`gyro_homography`: guess,
        check and fallback. Without it a failed feature alignment raises.
    config : AlignConfig
    mask, helper_mask : (H, W) bool, optional
        Where keypoints may be detected in the main / helper image (e.g. valid pixels).
    blur_extent_px : float or (float, float), optional
        Blur extent of the main and helper frames (e.g. the length of their gyro kernels);
        above ``config.max_blur_px`` features are not tried.
    deblurred_blur_extent_px : float or (float, float), optional
        The same for images that were deblurred (their blur before deblurring), against
        ``config.max_deblurred_blur_px``.

    Returns
    -------
    Alignment

    Raises
    ------
    AlignmentError
        Features failed and ``H_gyro`` is None.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 1.5)
    >>> T = np.array([[1., 0, 4.0], [0, 1, -3.0], [0, 0, 1]])
    >>> helper = cv2.warpPerspective(img, np.linalg.inv(T), (320, 240))
    >>> a = align_pair(img, helper, H_gyro=np.eye(3))
    >>> a.method, corner_error_px(a.H, T, 320, 240) < 0.5
    ('features', True)
    """
    g_main = to_gray_u8(main, "main image")
    g_help = to_gray_u8(helper, "helper image")
    hh, hw = g_help.shape
    Hg = None if H_gyro is None else normalize_homography(H_gyro, "H_gyro")
    if blur_extent_px is not None:
        b = np.atleast_1d(np.asarray(blur_extent_px, dtype=np.float64))
        if np.any(b > config.max_blur_px):
            return decide(None, 0, Hg, hw, hh, config,
                          skip_reason=f"frames too blurred for features (blur {b.max():.1f} px > "
                                      f"{config.max_blur_px} px)")
    if deblurred_blur_extent_px is not None:
        b = np.atleast_1d(np.asarray(deblurred_blur_extent_px, dtype=np.float64))
        if np.any(b > config.max_deblurred_blur_px):
            return decide(None, 0, Hg, hw, hh, config,
                          skip_reason=f"frames too blurred for features after deblurring (blur {b.max():.1f} px > "
                                      f"{config.max_deblurred_blur_px} px)")
    m = match_features(g_main, g_help, config, Hg, mask=mask, helper_mask=helper_mask)
    mh, mw = g_main.shape
    fit = fit_homography(m.pts_helper, m.pts_main, mw, mh, config, main_gray=g_main, helper_gray=g_help)
    return decide(fit, len(m), Hg, hw, hh, config, detector=m.detector)


def align_frames(main, helper, track, K: np.ndarray, config: AlignConfig = AlignConfig(), *,
                 main_image: np.ndarray | None = None, helper_image: np.ndarray | None = None,
                 deblurred: bool = False, readout_ns: int | None = None, mask=None,
                 helper_mask=None) -> Alignment:
    """Align two :class:`~phonedeblur.model.Frame` s with their gyro prediction.

    Computes the gyro homography (:func:`frame_gyro_homography`, orientations from the
    synchronised ``track`` at each frame's reference time) and, unless the images are
    ``deblurred``, both frames' blur extents (:func:`frame_blur_extent_px`), then calls
    :func:`align_pair`. ``main_image`` / ``helper_image`` replace the frames' own pixels
    (e.g. their deblurred, rolling-shutter-corrected versions, same geometry).
    """
    Hg = frame_gyro_homography(track, K, main, helper, readout_ns)
    blur = None
    if not deblurred:
        blur = (frame_blur_extent_px(track, K, main, readout_ns), frame_blur_extent_px(track, K, helper, readout_ns))
    return align_pair(main.image if main_image is None else main_image,
                      helper.image if helper_image is None else helper_image, Hg, config,
                      mask=mask, helper_mask=helper_mask, blur_extent_px=blur)


# --------------------------------------------------------------------------- warping
def warp_to_main(helper: np.ndarray, H: np.ndarray, shape, *, interpolation: str = "linear",
                 helper_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render the helper image in the main frame's geometry.

    Parameters
    ----------
    helper : (h, w[, C]) uint8, uint16 or float
        Helper image (or a deblurred helper tile). Integer images are converted to float32
        without rescaling (uint8 stays in 0–255).
    H : (3, 3)
        Helper → main homography.
    shape : (H, W) or (H, W, C)
        Output size (the main frame's).
    interpolation : ``"linear"`` (default) or ``"cubic"``.
    helper_mask : (h, w) bool, optional
        Helper pixels that are themselves valid; the output mask is False wherever the
        interpolation touched an invalid one.

    Returns
    -------
    warped : (H, W[, C]) float32
        ``warped(x) = helper(π(H⁻¹ x))``, 0 where invalid.
    valid : (H, W) bool
        True where ``π(H⁻¹ x)`` falls inside the helper, between pixel centres
        ``[0, w-1] × [0, h-1]`` (``[1, w-2] × [1, h-2]`` for cubic), so that every
        interpolation neighbour exists (a half-pixel border of the helper counts as
        outside), and in front of the camera.

    The output does not depend on OpenCV's thread count (``cv2.setNumThreads``): the source
    positions are computed here in float64 and read by ``cv2.remap``, whose per-pixel work
    does not depend on how rows are split between threads (``tests/test_robust.py``). The
    batch runner's bit-exact check relies on it.
    """
    img = np.asarray(helper)
    if img.ndim not in (2, 3):
        raise ValidationError(f"warp_to_main: helper must be (h, w[, C]), got {img.shape}")
    Hm = normalize_homography(H, "warp_to_main H")
    out_h, out_w = int(shape[0]), int(shape[1])
    flags = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}.get(interpolation)
    if flags is None:
        raise ValidationError(f"warp_to_main: interpolation must be 'linear' or 'cubic', got {interpolation!r}")
    src = np.ascontiguousarray(img.astype(np.float32, copy=False))
    h, w = img.shape[:2]
    # the source position of every output pixel, π(H⁻¹ x), in float64; cv2.remap then reads it
    # pixel by pixel. cv2.warpPerspective computes the same map itself in blocks whose split
    # depends on OpenCV's thread count: its output differed by 1–2 float32 ulps between
    # cv2.setNumThreads(1), (2) and (4) (benchmarks/bench_robust.py warp); remap with explicit
    # float maps does not (each output pixel reads only its own map entry).
    Hinv = np.linalg.inv(Hm)
    u = np.arange(out_w, dtype=np.float64)[None, :]
    v = np.arange(out_h, dtype=np.float64)[:, None]
    # (row term) + (column term): one full-size float64 array each, divided in place
    Z = (Hinv[2, 0] * u + Hinv[2, 2]) + Hinv[2, 1] * v
    front = Z > 1e-12
    Z[~front] = 1.0
    xs = (Hinv[0, 0] * u + Hinv[0, 2]) + Hinv[0, 1] * v
    xs /= Z
    ys = (Hinv[1, 0] * u + Hinv[1, 2]) + Hinv[1, 1] * v
    ys /= Z
    # positions behind the camera are masked below; far-away ones saturate to "outside" in remap
    map_x, map_y = xs.astype(np.float32), ys.astype(np.float32)
    warped = cv2.remap(src, map_x, map_y, flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if warped.ndim == 2 and img.ndim == 3:
        warped = warped[..., None]
    eps = 1e-6
    b = 0.0 if flags == cv2.INTER_LINEAR else 1.0  # bicubic needs one more neighbour each side
    valid = front & (xs >= b - eps) & (xs <= w - 1 - b + eps) & (ys >= b - eps) & (ys <= h - 1 - b + eps)
    if helper_mask is not None:
        hm = np.asarray(helper_mask)
        if hm.shape != (h, w):
            raise ValidationError(f"warp_to_main: helper_mask shape {hm.shape} is not the helper's {(h, w)}")
        bad = (hm == 0).astype(np.uint8)
        # dilate by one pixel so that any bilinear neighbour that is invalid invalidates
        bad = cv2.dilate(bad, np.ones((3, 3), np.uint8)) if flags == cv2.INTER_LINEAR else \
            cv2.dilate(bad, np.ones((5, 5), np.uint8))
        bad_w = cv2.remap(bad, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=1)
        valid &= bad_w == 0
    warped *= valid[..., None] if warped.ndim == 3 else valid
    return warped, valid


def agreement_mask(main: np.ndarray, helper: np.ndarray, valid: np.ndarray, *, factor: float = 3.0,
                   sigma_px: float = 2.0) -> np.ndarray:
    """Where an aligned helper agrees with the main image, as a weight in [0, 1].

    Parameters
    ----------
    main, helper : (H, W[, C]) float
        The main frame and the helper warped onto it (:func:`warp_to_main`), in the same
        display-referred units (e.g. both deblurred, γ applied: noise is then about even
        across intensities).
    valid : (H, W) bool
        The helper's valid pixels.
    factor : float
        Tolerance in units of the typical local difference: the weight is 1 where the
        local mean absolute difference ``d`` (Gaussian window ``sigma_px``) is at most
        ``τ = factor · median(d)`` over the valid pixels, falls linearly to 0 at ``2τ``.
        Regions that moved between the frames (an object, parallax the homography cannot
        follow) differ far more than the noise and ringing of two deblurred frames.

    Returns
    -------
    (H, W) float32, 0 outside ``valid``.
    """
    m, h = np.asarray(main, np.float32), np.asarray(helper, np.float32)
    if m.shape != h.shape or m.shape[:2] != np.shape(valid):
        raise ValidationError(f"agreement_mask: shapes differ: main {m.shape}, helper {h.shape}, "
                              f"valid {np.shape(valid)}")
    valid = np.asarray(valid, bool)
    if not np.any(valid):
        return np.zeros(valid.shape, np.float32)
    diff = cv2.absdiff(m, h)
    if diff.ndim == 3:
        diff = diff.mean(axis=2, dtype=np.float32) if diff.shape[2] != 3 else \
            cv2.transform(diff, np.full((1, 3), 1 / 3, np.float32))
    v = valid.astype(np.float32)
    d = cv2.GaussianBlur(diff * v, (0, 0), sigma_px)
    if not valid.all():                    # the window's mean over valid pixels only
        d /= np.maximum(cv2.GaussianBlur(v, (0, 0), sigma_px), 1e-3)
    typical = float(np.median(d[valid][::7]))   # every 7th valid pixel is plenty
    tau = float(factor) * max(typical, 1e-6)
    w = np.clip(2.0 - d * np.float32(1 / tau), 0.0, 1.0)
    w *= v
    return w


# --------------------------------------------------------------------------- photometric refinement
METHOD_PHOTOMETRIC = "photometric"


@dataclass(frozen=True)
class PhotometricConfig:
    """Photometric (direct, intensity-based) refinement of a homography. Lengths in pixels
    of the full-resolution target image.

    Attributes
    ----------
    levels : int
        Pyramid levels (3: factors 4, 2, 1), coarse to fine.
    iterations : int
        Gauss–Newton iterations per level at most (12).
    max_points : int
        Target pixels sampled per level at most (a regular sub-grid; 30000).
    prior_sigma_px : float
        Assumed standard deviation of the prior's corner positions (the gyro or feature
        homography), 1.0 px: the Gaussian prior ``Σ_c ‖c − c_prior‖² / (2σ²)`` on the four
        mapped corners. An assumed value (with the true calibration the gyro homography was
        measured 0.1–0.5 px off over 66–120 ms frame gaps, ``benchmarks/bench_multi.py
        align``); settable.
    huber : float
        Huber threshold of the residual weights, in robust residual standard deviations
        (1.345, 95 % efficiency for Gaussian noise); regions that moved are down-weighted.
    max_shift_px : float
        A refinement that moves a corner further than this from the prior is refused (the
        prior is kept): 4 px, four prior σ.
    max_sigma_px : float
        A refinement whose measured uncertainty exceeds this is refused (1.0 px).
    min_texture : float
        Refused when the sampled points' mean squared gradient (intensity per pixel, of the
        finest level's source) is below this fraction of the residual variance: nothing to
        register on (texture-less). 0.05.
    """

    levels: int = 3
    iterations: int = 12
    max_points: int = 30000
    prior_sigma_px: float = 1.0
    huber: float = 1.345
    max_shift_px: float = 4.0
    max_sigma_px: float = 1.0
    min_texture: float = 0.05

    def __post_init__(self):
        if self.levels < 1 or self.iterations < 1 or self.max_points < 100:
            raise ValidationError(f"PhotometricConfig: levels {self.levels}, iterations {self.iterations} must be "
                                  f">= 1 and max_points {self.max_points} >= 100")
        for name in ("prior_sigma_px", "huber", "max_shift_px", "max_sigma_px"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"PhotometricConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.min_texture >= 0:
            raise ValidationError(f"PhotometricConfig.min_texture must be >= 0, got {self.min_texture}")


@dataclass(frozen=True)
class PhotometricFit:
    """Result of :func:`refine_photometric`.

    Attributes
    ----------
    H : (3, 3) float64
        Source → target homography (the refined one, or the prior when ``accepted`` is False).
    accepted : bool
        Whether the refinement was kept.
    sigma_px : float
        Measured uncertainty of the corners (RMS over the four corners of the standard
        deviation of their position, target pixels): half the distance between the fits on
        two disjoint halves of the pixels, combined with the Gauss–Newton posterior
        (the larger of the two); the prior's σ when refused.
    shift_px : float
        :func:`corner_error_px` (mean) between the refined and the prior homography.
    residual_rms : float
        Robust RMS of the final intensity residual (target units).
    n_points : int
        Pixels used at the finest level.
    gain, bias : float
        Photometric nuisance parameters: ``target ≈ gain · source∘H⁻¹ + bias``.
    reason : str
        Why the refinement was refused ("" if accepted).
    """

    H: np.ndarray
    accepted: bool
    sigma_px: float
    shift_px: float = float("nan")
    residual_rms: float = float("nan")
    n_points: int = 0
    gain: float = 1.0
    bias: float = 0.0
    reason: str = ""


def _grey_f32(img, where):
    a = np.asarray(img)
    if a.ndim == 3:
        if a.shape[2] == 3:
            a = a.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        else:
            a = a[..., 0]
    a = np.asarray(a, np.float32)
    if a.ndim != 2 or min(a.shape) < 16:
        raise ValidationError(f"{where}: must be a (H, W[, 3]) image of at least 16x16, got {np.shape(img)}")
    if not np.all(np.isfinite(a)):
        raise ValidationError(f"{where}: has non-finite pixels")
    return np.ascontiguousarray(a)


def _homography_from_corners(src_corners: np.ndarray, dst_corners: np.ndarray) -> np.ndarray:
    H = cv2.getPerspectiveTransform(src_corners.astype(np.float32), dst_corners.astype(np.float32))
    # getPerspectiveTransform works in float32 input but solves in double; refine in float64
    A_ = []
    for (x, y), (u, v) in zip(src_corners, dst_corners):
        A_.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        A_.append([0, 0, 0, x, y, 1, -v * x, -v * y])
    try:
        h = np.linalg.solve(np.asarray(A_, np.float64), dst_corners.reshape(-1).astype(np.float64))
        H = np.append(h, 1.0).reshape(3, 3)
    except np.linalg.LinAlgError:
        H = H / H[2, 2]
    return H


def _pyramid(img, mask, levels):
    imgs, masks = [img], [mask]
    for _ in range(levels - 1):
        imgs.append(cv2.pyrDown(imgs[-1]))
        m = masks[-1]
        # a coarse pixel is valid only if its whole 5x5 support was
        m = cv2.erode(m, np.ones((5, 5), np.uint8))
        masks.append(np.ascontiguousarray(m[::2, ::2][:imgs[-1].shape[0], :imgs[-1].shape[1]]))
    return imgs, masks


def _gn_fit(T_pts, x_pts, S, Sx, Sy, S_mask, scale, src_corners, c_prior, delta, gain, bias, config,
            iterations, P, basis=None):
    """Gauss–Newton with Huber weights on one level; returns (delta, gain, bias, A, r_rms, n).

    ``basis`` (8, p): the corner offsets ``δ`` move only along its columns (``δ += basis·Δθ``;
    a rotation-only correction, :func:`rotation_basis`); ``A`` is then the normal matrix of
    ``(θ, gain, bias)``. None: all eight corner coordinates are free."""
    n_p = 8 if basis is None else basis.shape[1]
    hs, ws = S.shape
    D = np.diag([1.0 / scale, 1.0 / scale, 1.0])
    Dinv = np.diag([scale, scale, 1.0])
    eps = 0.25  # full-resolution px, numerical derivative of the source position
    A_mat, rms, n_ok = None, float("nan"), 0
    for _ in range(iterations):
        c = c_prior + delta.reshape(4, 2)
        G = D @ np.linalg.inv(_homography_from_corners(src_corners, c)) @ Dinv
        y = apply_homography(G, x_pts)
        dy = np.empty((8,) + y.shape)
        for k in range(8):
            d2 = delta.copy()
            d2[k] += eps
            Gk = D @ np.linalg.inv(_homography_from_corners(src_corners, c_prior + d2.reshape(4, 2))) @ Dinv
            dy[k] = (apply_homography(Gk, x_pts) - y) / eps
        mx = y[:, 0].astype(np.float32).reshape(-1, 1)
        my = y[:, 1].astype(np.float32).reshape(-1, 1)
        inside = (y[:, 0] >= 0) & (y[:, 0] <= ws - 1) & (y[:, 1] >= 0) & (y[:, 1] <= hs - 1)
        sv = cv2.remap(S, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        gx = cv2.remap(Sx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        gy = cv2.remap(Sy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        mv = cv2.remap(S_mask, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel()
        ok = inside & (mv > 0)
        n_ok = int(ok.sum())
        if n_ok < 64:
            return delta, gain, bias, None, rms, n_ok
        t, sv, gx, gy = T_pts[ok], sv[ok], gx[ok], gy[ok]
        r = t - (gain * sv + bias)
        sigma = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-6)
        rms = sigma
        w = np.minimum(1.0, config.huber * sigma / np.maximum(np.abs(r), 1e-12))
        J = np.empty((n_ok, n_p + 2))
        J8 = gain * (gx[:, None] * dy[:, ok, 0].T + gy[:, None] * dy[:, ok, 1].T)
        J[:, :n_p] = J8 if basis is None else J8 @ basis
        J[:, n_p] = sv
        J[:, n_p + 1] = 1.0
        Jw = J * (w / sigma ** 2)[:, None]
        A_mat = J.T @ Jw
        g = Jw.T @ r
        if basis is None:
            A_mat[:8, :8] += P
            g[:8] -= P @ delta
        else:
            A_mat[:n_p, :n_p] += basis.T @ P @ basis
            g[:n_p] -= basis.T @ (P @ delta)
        try:
            step = np.linalg.solve(A_mat + 1e-9 * np.eye(n_p + 2), g)
        except np.linalg.LinAlgError:
            return delta, gain, bias, None, rms, n_ok
        step[:n_p] = np.clip(step[:n_p], -2.0 * scale, 2.0 * scale)   # a few px per iteration at most
        d_step = step[:8] if basis is None else basis @ step[:n_p]
        delta = delta + d_step
        gain, bias = gain + float(step[n_p]), bias + float(step[n_p + 1])
        if np.max(np.abs(d_step)) < 0.003:
            break
    return delta, gain, bias, A_mat, rms, n_ok


def rotation_basis(H_prior: np.ndarray, K: np.ndarray, width: int, height: int, eps_rad: float = 1e-4) -> np.ndarray:
    """(8, 3) corner offsets of ``H_prior · K R(θ) K⁻¹`` per unit of each rotation angle, at θ = 0.

    ``R(θ) = exp([θ]×)`` a small rotation of the source camera about its centre (pixel
    frame of ``K``: x right, y down, z forward, OpenCV's). Between two views of a camera
    that only rotates (the pipeline's model, DESIGN.md) the true homography is
    ``K R K⁻¹``, so the error of a gyro homography with the right ``K`` is such a rotation:
    three parameters instead of the eight corner coordinates. Columns are scaled to unit RMS
    corner displacement (so the parameters are in pixels, as the prior and step limits);
    linearised (central differences of ``eps_rad``), for corrections of a few pixels.
    """
    Hp = normalize_homography(H_prior, "rotation_basis H_prior")
    Kf = np.asarray(K, np.float64)
    corners = image_corners(width, height)
    cols = []
    for k in range(3):
        w = np.zeros(3)
        w[k] = eps_rad
        pts = [apply_homography(Hp @ Kf @ cv2.Rodrigues(sgn * w)[0] @ np.linalg.inv(Kf), corners) for sgn in (1, -1)]
        col = ((pts[0] - pts[1]) / (2 * eps_rad)).ravel()
        cols.append(col / max(float(np.sqrt(np.mean(col.reshape(4, 2) ** 2) * 2)), 1e-12))
    return np.stack(cols, axis=1)


def refine_photometric(target: np.ndarray, source: np.ndarray, H_init: np.ndarray,
                       config: PhotometricConfig = PhotometricConfig(), *, H_prior: np.ndarray | None = None,
                       target_mask: np.ndarray | None = None, source_mask: np.ndarray | None = None,
                       K: np.ndarray | None = None) -> PhotometricFit:
    """Refine a source → target homography on image intensities, with a Gaussian prior.

    Minimises, over the homography ``H`` (parametrised by where it puts the source image's
    four corners, ``c = c_prior + δ``) and a gain and bias,

    ``E = Σ_x ρ( T(x) − a · S(π(H⁻¹ x)) − b ) / σ_r² + ‖δ‖² / σ_p²``

    with ``ρ`` Huber's loss (scale ``σ_r``, the robust residual std, re-estimated each
    iteration), by Gauss–Newton (forward-additive Lucas–Kanade, Baker & Matthews 2004,
    with the prior of a MAP estimate) from ``H_init`` on a Gaussian pyramid, coarse to fine.
    ``σ_p = config.prior_sigma_px`` is the prior on the corners of ``H_prior`` (default
    ``H_init``). The gain and bias make it insensitive to exposure differences (as ECC is,
    Evangelidis & Psarakis 2008).

    The uncertainty is **measured**: at the finest level the fit is repeated on two
    disjoint halves of the pixels (a checkerboard of 32-px blocks); for two independent
    halves the difference of their corners has twice the variance of each, i.e. four times
    that of the full fit, so ``σ ≈ ‖c_A − c_B‖ / 2`` (RMS over corners). It is combined with
    the Gauss–Newton posterior (which ignores the correlation of neighbouring residuals,
    so it is a lower bound) by taking the larger.

    Parameters
    ----------
    target, source : (H, W[, 3]) float
        Images in the same photometric units (e.g. both linear). Colour is reduced to grey.
    H_init : (3, 3)
        Source → target homography to start from (and prior centre unless ``H_prior``).
    config : PhotometricConfig
    target_mask, source_mask : (H, W) bool, optional
        Pixels that may be used (e.g. observed, inside the rectified frame).
    K : (3, 3), optional
        Camera matrix: restrict the correction of the prior to a rotation of the source
        camera, ``H = H_prior · K R K⁻¹`` (:func:`rotation_basis`, three parameters; the
        prior ``Σ_c ‖c − c_prior‖²/(2σ²)`` and the split-half σ are still on the corners).
        For two frames of a camera that only rotates with a known ``K`` (the pipeline's
        model) this is the exact family; on heavily blurred pairs the eight free corner
        coordinates are poorly constrained (their fit extrapolates to the corners from the
        centre a kernel radius in from the borders). None: all eight free.

    Returns
    -------
    PhotometricFit
        With ``accepted=False`` and ``H = H_prior`` when the refinement failed or is not
        trustworthy (see :class:`PhotometricConfig`), and ``reason`` saying why.
    """
    T = _grey_f32(target, "refine_photometric target")
    S = _grey_f32(source, "refine_photometric source")
    H0 = normalize_homography(H_init, "refine_photometric H_init")
    Hp = H0 if H_prior is None else normalize_homography(H_prior, "refine_photometric H_prior")
    hs, ws = S.shape
    src_corners = image_corners(ws, hs)
    c_prior = apply_homography(Hp, src_corners)
    delta = (apply_homography(H0, src_corners) - c_prior).ravel()
    tm = np.ones(T.shape, np.uint8) if target_mask is None else (np.asarray(target_mask) > 0).astype(np.uint8)
    sm = np.ones(S.shape, np.uint8) if source_mask is None else (np.asarray(source_mask) > 0).astype(np.uint8)
    if tm.shape != T.shape or sm.shape != S.shape:
        raise ValidationError(f"refine_photometric: masks {tm.shape}, {sm.shape} do not match images "
                              f"{T.shape}, {S.shape}")
    levels = max(1, min(config.levels, int(np.log2(min(T.shape + S.shape) / 16)) + 1))
    Tp, Tm = _pyramid(T, tm, levels)
    Sp, Sm = _pyramid(S, sm, levels)
    P = np.eye(8) / config.prior_sigma_px ** 2
    basis = None if K is None else rotation_basis(Hp, K, ws, hs)
    gain, bias = 1.0, 0.0
    refused = PhotometricFit(H=Hp, accepted=False, sigma_px=float(config.prior_sigma_px))
    A_mat, rms, n_ok, fine = None, float("nan"), 0, None
    for lev in reversed(range(levels)):
        scale = 2.0 ** lev
        Tl, Sl = Tp[lev], Sp[lev]
        Sx = cv2.Sobel(Sl, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        Sy = cv2.Sobel(Sl, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        ys, xs = np.nonzero(Tm[lev])
        step = max(1, int(np.ceil(np.sqrt(ys.size / config.max_points))))
        keep = ((ys % step) == 0) & ((xs % step) == 0)
        ys, xs = ys[keep], xs[keep]
        if ys.size < 100:
            continue
        x_pts = np.stack([xs, ys], axis=1).astype(np.float64)
        T_pts = Tl[ys, xs]
        # prior at this level's resolution: δ is in full-resolution px, so P is unchanged
        delta, gain, bias, A_mat, rms, n_ok = _gn_fit(T_pts, x_pts, Sl, Sx, Sy, Sm[lev], scale, src_corners,
                                                      c_prior, delta, gain, bias, config, config.iterations, P,
                                                      basis)
        fine = (T_pts, x_pts, Sl, Sx, Sy, Sm[lev], scale, xs, ys)
    if A_mat is None or fine is None:
        return replace(refused, reason="too few overlapping pixels to register")
    T_pts, x_pts, Sl, Sx, Sy, Sml, scale, xs, ys = fine
    texture = float(np.mean(Sx[ys, xs] ** 2 + Sy[ys, xs] ** 2))
    if texture < config.min_texture * rms ** 2:
        return replace(refused, reason=f"texture-less (mean squared gradient {texture:.3g} < "
                                       f"{config.min_texture} x residual variance {rms ** 2:.3g})")
    # Gauss–Newton posterior of the corners (lower bound: residuals are correlated)
    try:
        n_p = 8 if basis is None else basis.shape[1]
        cov = np.linalg.inv(A_mat)[:n_p, :n_p]
        if basis is not None:
            cov = basis @ cov @ basis.T
        sigma_gn = float(np.sqrt(max(np.trace(cov), 0.0) / 4.0))
    except np.linalg.LinAlgError:
        sigma_gn = float("inf")
    # split halves: 32-px blocks of the finest level, checkerboard
    block = ((xs * scale // 32).astype(np.int64) + (ys * scale // 32).astype(np.int64)) % 2 == 0
    halves = []
    for sel in (block, ~block):
        if sel.sum() < 64:
            halves.append(None)
            continue
        d_h = _gn_fit(T_pts[sel], x_pts[sel], Sl, Sx, Sy, Sml, scale, src_corners, c_prior, delta.copy(),
                      gain, bias, config, max(4, config.iterations // 2), P, basis)[0]
        halves.append(d_h)
    if halves[0] is None or halves[1] is None:
        sigma_split = float("inf")
    else:
        diff = (halves[0] - halves[1]).reshape(4, 2)
        sigma_split = float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1)))) / 2.0
    sigma = max(sigma_gn, sigma_split)
    H = _homography_from_corners(src_corners, c_prior + delta.reshape(4, 2))
    shift = corner_error_px(H, Hp, ws, hs)
    shift_max = corner_error_px(H, Hp, ws, hs, reduce="max")
    common = dict(shift_px=shift, residual_rms=rms, n_points=n_ok, gain=gain, bias=bias)
    reason = ""
    if not np.all(np.isfinite(H)) or _is_degenerate(H, ws, hs):
        reason = "refined homography is degenerate"
    elif not shift_max <= config.max_shift_px:
        reason = f"refinement moved a corner {shift_max:.1f} px from the prior (> {config.max_shift_px} px)"
    elif not sigma <= config.max_sigma_px:
        reason = f"refinement uncertain (sigma {sigma:.2f} px > {config.max_sigma_px} px)"
    elif not (0.5 < gain < 2.0):
        reason = f"photometric gain {gain:.2f} outside (0.5, 2)"
    if reason:
        return replace(refused, reason=reason, **common)
    return PhotometricFit(H=H, accepted=True, sigma_px=sigma, **common)


def alignment_confidence(sigma_px, scale_px: float = 0.5) -> float:
    """Weight factor of a helper for its alignment uncertainty: ``1 / (1 + (σ / s)²)``.

    ``σ`` the measured corner uncertainty (:attr:`PhotometricFit.sigma_px`), ``s`` the
    uncertainty at which the helper's weight halves (0.5 px: beyond about half a pixel of
    misregistration a helper adds more error than detail at the finest scales). ``nan`` or
    ``None`` (not measured) gives 1.
    """
    if sigma_px is None or not np.isfinite(sigma_px):
        return 1.0
    return float(1.0 / (1.0 + (float(sigma_px) / float(scale_px)) ** 2))


def gyro_noise_std(omega_rad_s, order: int = 6) -> float:
    """White-noise std of gyro rate samples (rad/s, per sample and axis), measured from them.

    The ``order``-th difference of white noise of std σ has the variance
    ``σ² Σ_i C(n, i)²``, while a motion band-limited well below the sample rate shrinks as
    ``(2π f dt)ⁿ`` (hand shake: 8–12 Hz sampled at 200 Hz, 0.38ⁿ). The robust std (1.4826 ×
    MAD) of the 6th differences, scaled so, is the estimate (median over the three axes).
    On the strong-blur sessions (``benchmarks/bench_multi.py``; simulated noise 0.002 rad/s)
    it read 0.0016–0.0025 rad/s. ``nan`` for fewer than ``order + 8`` samples.
    """
    w = np.asarray(omega_rad_s, np.float64)
    if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < order + 8:
        return float("nan")
    d = np.diff(w, n=order, axis=0)
    c = float(sum(math.comb(order, i) ** 2 for i in range(order + 1)))
    mad = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0) / np.sqrt(c)
    return float(np.median(mad))


def gyro_homography_sigma_px(H: np.ndarray, K: np.ndarray, width: int, height: int, noise_rad_s: float,
                             period_s: float, gap_s: float) -> float:
    """Corner uncertainty of a gyro homography from the gyro's white noise, pixels.

    Integrating rates with noise of std ``σ_ω`` (rad/s per sample, :func:`gyro_noise_std`)
    sampled every ``dt`` (``period_s``) over the gap ``T`` (``gap_s``) between the two
    frames' reference times is a random walk: an angle error of std ``σ_ω √(dt T)`` per
    axis, independent axes. It moves the corners of ``H · K R(δθ) K⁻¹`` by ``J δθ`` (``J``
    the 8×3 corner Jacobian, central differences), so
    ``σ_px = √(σ_ω² dt T · tr(J Jᵀ) / 4)``: the RMS over the four corners of their 2-D
    std, as :attr:`PhotometricFit.sigma_px`. Errors of the calibration (bias, ``td``,
    focal) are not in it: it is the gyro's share for a calibration taken as given. On the
    strong-blur sessions with the true calibration and cubic rates (k0–9, 40 helpers) the
    corner error was 0.78× σ (median; max 1.84×), ≤ 2σ on all 40 (σ 0.03–0.07 px).
    ``nan`` when the noise is not known.
    """
    if not np.isfinite(noise_rad_s):
        return float("nan")
    Hp = normalize_homography(H, "gyro_homography_sigma_px H")
    Kf = np.asarray(K, np.float64)
    corners = image_corners(width, height)
    eps = 1e-5
    J = np.empty((8, 3))
    for k in range(3):
        w = np.zeros(3)
        w[k] = eps
        pts = [apply_homography(Hp @ Kf @ cv2.Rodrigues(sg * w)[0] @ np.linalg.inv(Kf), corners) for sg in (1, -1)]
        J[:, k] = ((pts[0] - pts[1]) / (2 * eps)).ravel()
    var_theta = float(noise_rad_s) ** 2 * float(period_s) * abs(float(gap_s))
    return float(np.sqrt(np.trace(J @ J.T) * var_theta / 4.0))


def refine_helper(main_latent: np.ndarray, helper_observed: np.ndarray, helper_kernels, H_init: np.ndarray,
                  config: PhotometricConfig = PhotometricConfig(), *, H_prior: np.ndarray | None = None,
                  helper_mask=None, rounds: int = 2, K: np.ndarray | None = None) -> PhotometricFit:
    """Register a blurred helper by comparing like with like: the main estimate re-blurred.

    The helper's observation ``B_h`` (linear, rolling-shutter rectified) is
    ``k_h ⊛ L_h + n`` with ``L_h`` its latent image (at its reference orientation) and
    ``k_h`` its gyro kernels (tile-wise, in the helper's geometry), and
    ``L_h(y) = L_main(π(H y))`` for the true helper → main homography ``H``. So the main
    frame's single-frame latent estimate carried into the helper's geometry by the current
    ``H₀`` and re-blurred with the helper's kernels,
    ``T(y) = [k_h ⊛ (Î_main ∘ H₀)](y)`` (:func:`phonedeblur.reblur.reblur`), is what the
    helper saw, blurred the same way, up to the small correction ``C = H₀⁻¹ H``:
    ``B_h(y) ≈ T(π(C y))``. :func:`refine_photometric` fits ``C`` (target ``T``, source
    ``B_h``, prior at ``H₀⁻¹ H_prior``), and ``H = H₀ C``; this is repeated ``rounds``
    times with the template re-rendered at the new ``H₀``. The blur shifts both images
    alike, so the fit finds the latent-to-latent homography even where the helper is
    blurred by tens of pixels and features register the blurred content (shifted by each
    frame's kernel centroid) or fail. The helper's kernels vary over the image, which is
    why the template is rendered in the helper's geometry (rendering it in the main
    frame's would put each kernel where the inter-frame motion moved its tile).

    Parameters
    ----------
    main_latent : (H, W[, 3]) float32
        Single-frame deconvolution of the main frame, linear.
    helper_observed : (h, w[, 3]) float32
        The helper's linear (rectified) observation.
    helper_kernels : TileKernels
        The helper's kernels on a tile grid of the helper's size.
    H_init : (3, 3)
        Helper → main homography to start from (features or gyro); the prior's centre unless
        ``H_prior`` (e.g. the gyro homography) is given.
    config : PhotometricConfig
    helper_mask : (h, w) bool, optional
        Observed pixels of the helper.
    rounds : int
        Template re-renderings (2).
    K : (3, 3), optional
        Camera matrix: the correction is a rotation (:func:`refine_photometric`'s ``K``).

    Returns
    -------
    PhotometricFit
        ``H`` helper → main; ``shift_px`` against ``H_prior`` (or ``H_init``).
    """
    from .reblur import reblur

    B = np.asarray(helper_observed, np.float32)
    grid = helper_kernels.grid
    if (grid.height, grid.width) != B.shape[:2]:
        raise ValidationError(f"refine_helper: kernels' grid {grid.height}x{grid.width} does not match the "
                              f"helper image {B.shape[:2]}")
    H0 = normalize_homography(H_init, "refine_helper H_init")
    Hp = H0 if H_prior is None else normalize_homography(H_prior, "refine_helper H_prior")
    radius = _kernel_radius(helper_kernels.kernels)
    h, w = B.shape[:2]
    def template(H0):
        # the main latent in the helper's geometry (x_main = H0 · y), re-blurred; it is wrong
        # within a kernel radius of where the latent had no data
        lat, valid = warp_to_main(main_latent, np.linalg.inv(H0), B.shape[:2])
        return reblur(lat, grid, helper_kernels.kernels), _erode_by(valid, radius)

    return _refine_rounds(template, B, helper_mask, H0, Hp, config, rounds, K, (w, h),
                          "no helper pixel is a kernel radius inside the main frame")


def mapped_kernels(tk, H) -> list:
    """The kernels of ``tk`` (a :class:`~phonedeblur.kernels.TileKernels`) at the tiles of another
    frame with the same tile grid: for each tile centre ``x`` of the other frame, the kernel of
    ``tk``'s tile whose centre is nearest ``π(H⁻¹ x)`` (``H`` maps ``tk``'s frame → the other).
    The inter-frame motion moves content by up to tens of pixels and a frame's kernels vary
    over its image (rotation about the optical axis, rolling shutter), so the same tile index
    would pair content with another place's blur. Kernels are not re-oriented by ``H`` (its
    rotation between neighbouring frames is a fraction of a degree).
    """
    ny, nx = tk.grid.shape
    c = np.array([[tk.grid.centre(i, j) for j in range(nx)] for i in range(ny)], np.float64)   # (ny, nx, 2) u, v
    y = apply_homography(np.linalg.inv(np.asarray(H, np.float64)), c.reshape(-1, 2)).reshape(ny, nx, 2)
    flat = c.reshape(-1, 2)
    out = []
    for i in range(ny):
        row = []
        for j in range(nx):
            n = int(np.argmin(np.sum((flat - y[i, j]) ** 2, axis=1)))
            row.append(tk.kernels[n // nx][n % nx])
        out.append(row)
    return out


def _kernel_radius(kernels) -> tuple[int, int]:
    return (max(k.shape[0] for row in kernels for k in row) // 2, max(k.shape[1] for row in kernels for k in row) // 2)


def _erode_by(mask, radius) -> np.ndarray:
    ry, rx = radius
    return cv2.erode(np.asarray(mask).astype(np.uint8), np.ones((2 * ry + 1, 2 * rx + 1), np.uint8),
                     borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def _refine_rounds(template, source, source_mask, H0, Hp, config, rounds, K, size, empty_reason) -> PhotometricFit:
    """The rounds of :func:`refine_helper` and :func:`refine_cross`: ``template(H0)`` gives the
    target image and its mask in the source's geometry at the current ``H0``; the correction
    fitted by :func:`refine_photometric` (prior at ``H0⁻¹ Hp``) updates ``H0`` while accepted.
    Returns the fit with ``H`` (the last accepted ``H0``, else ``Hp``) and its shift from ``Hp``."""
    fit = None
    for _ in range(max(1, int(rounds))):
        T, tm = template(H0)
        if not tm.any():
            return PhotometricFit(H=Hp, accepted=False, sigma_px=float(config.prior_sigma_px), reason=empty_reason)
        fit = refine_photometric(T, source, np.eye(3), config, H_prior=np.linalg.inv(H0) @ Hp, target_mask=tm,
                                 source_mask=source_mask, K=K)
        if not fit.accepted:
            break
        H0 = normalize_homography(H0 @ fit.H)
    H = H0 if fit.accepted else Hp
    return replace(fit, H=H, shift_px=corner_error_px(H, Hp, *size))


def refine_cross(main_observed: np.ndarray, main_kernels, helper_observed: np.ndarray, helper_kernels,
                 H_init: np.ndarray, config: PhotometricConfig = PhotometricConfig(), *,
                 H_prior: np.ndarray | None = None, main_mask=None, helper_mask=None,
                 rounds: int = 2, K: np.ndarray | None = None) -> PhotometricFit:
    """Register a blurred helper on the two *observations*, each blurred with the other's kernels.

    With ``B_m = k_m ⊛ L_m + n_m`` (main) and ``B_h = k_h ⊛ L_h + n_h`` (helper), both linear
    and rolling-shutter rectified, and ``L_h(y) = L_m(π(H y))`` for the true helper → main
    homography ``H``: in the helper's geometry

    ``T(y) = [k_h ⊛ (B_m ∘ H₀)](y) ≈ (k_h ⊛ k_m' ⊛ L_h)(y)`` and
    ``S(y) = [k_m' ⊛ B_h](y) = (k_m' ⊛ k_h ⊛ L_h)(y)``,

    ``k_m'`` the main frame's kernels at ``π(H₀ y)`` (:func:`mapped_kernels`, not re-oriented).
    Convolution commutes, so both carry the same blur ``k_h ⊛ k_m'`` and agree up to the
    small correction ``C = H₀⁻¹ H``: ``S(y) ≈ T(π(C y))`` — the like-with-like comparison of
    the sync's re-tracking (``phonedeblur/sync/reblur.py``) applied to a homography.
    Unlike :func:`refine_helper` no deconvolved estimate enters (its ringing and kernel
    errors are what biased that fit by 1–2 px on 40–70 px blur); the price is an image
    blurred twice, whose remaining texture is all the fit sees. :func:`refine_photometric`
    fits ``C`` (target ``T``, source ``S``, prior at ``H₀⁻¹ H_prior``) and ``H = H₀ C``,
    ``rounds`` times with ``T`` re-rendered at the new ``H₀``. The uncertainty is the fit's
    measured one (split halves and Gauss–Newton posterior).

    Parameters
    ----------
    main_observed : (H, W[, 3]) float32
        The main frame's linear (rectified) observation.
    main_kernels, helper_kernels : TileKernels
        Each frame's kernels, on tile grids of the same size and layout.
    helper_observed : (H, W[, 3]) float32
        The helper's linear (rectified) observation.
    H_init : (3, 3)
        Helper → main homography to start from (the gyro's); the prior's centre unless
        ``H_prior`` is given.
    config : PhotometricConfig
    main_mask, helper_mask : (H, W) bool, optional
        Observed pixels of each frame.
    rounds : int
        Template re-renderings (2).
    K : (3, 3), optional
        Camera matrix: the correction is a rotation (:func:`refine_photometric`'s ``K``).

    Returns
    -------
    PhotometricFit
        ``H`` helper → main; ``shift_px`` against ``H_prior`` (or ``H_init``).
    """
    from .reblur import reblur

    Bm = np.asarray(main_observed, np.float32)
    Bh = np.asarray(helper_observed, np.float32)
    gm, gh = main_kernels.grid, helper_kernels.grid
    if Bm.shape != Bh.shape or (gh.height, gh.width) != Bh.shape[:2] or (gm.height, gm.width) != Bm.shape[:2] \
            or gm.shape != gh.shape:
        raise ValidationError(f"refine_cross: images {Bm.shape}, {Bh.shape} and tile grids "
                              f"{gm.height}x{gm.width} {gm.shape}, {gh.height}x{gh.width} {gh.shape} must match")
    H0 = normalize_homography(H_init, "refine_cross H_init")
    Hp = H0 if H_prior is None else normalize_homography(H_prior, "refine_cross H_prior")
    rh, rm = _kernel_radius(helper_kernels.kernels), _kernel_radius(main_kernels.kernels)
    h, w = Bh.shape[:2]
    mm = np.ones(Bm.shape[:2], bool) if main_mask is None else np.asarray(main_mask) > 0
    hm = np.ones(Bh.shape[:2], bool) if helper_mask is None else np.asarray(helper_mask) > 0
    # the main kernels at the helper's tiles: tile centre y ↦ the main tile nearest π(H₀ y)
    km = mapped_kernels(main_kernels, np.linalg.inv(H0))
    S = reblur(Bh, gh, km)
    sm = _erode_by(hm, rm)
    def template(H0):
        warped, valid = warp_to_main(Bm, np.linalg.inv(H0), Bh.shape[:2])
        wm, _ = warp_to_main(mm.astype(np.float32), np.linalg.inv(H0), Bh.shape[:2])
        tm = _erode_by(valid & (wm > 0.999), rh)
        return reblur(warped, gh, helper_kernels.kernels), (tm if sm.any() else np.zeros_like(tm))

    return _refine_rounds(template, S, sm, H0, Hp, config, rounds, K, (w, h),
                          "no pixel is a kernel radius inside both frames")


__all__ = [
    "AlignConfig", "Alignment", "HomographyFit", "KNOWN_DETECTORS", "METHOD_FEATURES", "METHOD_GYRO",
    "METHOD_PHOTOMETRIC", "Matches", "PhotometricConfig", "PhotometricFit", "agreement_mask", "align_frames",
    "align_pair", "align_points", "alignment_confidence", "apply_homography",
    "available_detectors", "corner_error_px", "decide", "detect", "fit_homography", "frame_blur_extent_px",
    "frame_gyro_homography", "gyro_homography", "gyro_homography_sigma_px", "gyro_noise_std", "image_corners", "match_features", "normalize_homography",
    "mapped_kernels", "refine_cross", "refine_helper", "refine_photometric", "resolve_detector", "rotation_basis",
    "to_gray_u8", "warp_to_main"
]
