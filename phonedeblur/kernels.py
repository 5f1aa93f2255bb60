"""Blur kernels from gyro motion: point-light rendering, tile grids and blurriness.

Seed 001 ("estimating blur from motion"): place a point light on the image plane, shake a
virtual camera by replaying the gyro motion, super-resolve time by spherical linear
interpolation, blend the rendered dots; under rotation the blur varies across the image,
so the image is split into overlapping tiles with one kernel each. Seed 000 (eq. 1): under
a rolling shutter, ``r`` contiguous rows share the pose fraction
``Γ(r) = max((t_e − (r−1)·t_row)/t_e, 0)``, so tile rows are kept short enough that
``Γ`` stays above a threshold (80 % by default).

Kernel convention
-----------------
A kernel is a float32 array of odd shape ``(2r+1, 2c+1)`` that sums to 1, where
``k[r+dy, c+dx]`` is the fraction of the exposure during which a latent point ``p`` is
seen at ``p + (dx, dy)`` (observed minus latent, pixels). Then
``B(x) = Σ_s k(s) L(x − s)``: for a uniform blur ``B = scipy.signal.convolve(L, k,
mode="same")``.

Geometry (DESIGN.md): the latent image is referred to ``R_ref = R(t_ref)``, by default the
frame's :meth:`~phonedeblur.model.Frame.mid_exposure_ns` (centre row, mid-exposure). A
latent point ``p`` is observed at time ``t`` at ``x(t) ~ K R(t)ᵀ R_ref K⁻¹ p``. Row ``v``
of the sensor integrates over ``[t_frame + v·t_row, +t_e]`` with
``t_row = readout_ns/(H−1)``.

Which row's window? A moving point crosses rows during the exposure. Two choices
(:attr:`KernelConfig.row_window`):

* ``"latent"`` (first order): the whole exposure window of the latent row ``v = p_v``.
  The error is the point's vertical excursion times ``t_row`` at each end.
* ``"observed"`` (default, exact for the pure-rotation model): each bilinear splat weight
  at sensor row ``w`` is multiplied by the fraction of its time sub-step that falls inside
  row ``w``'s own window, so the kernel is exactly what the sensor integrates. The time
  span sampled is widened to cover every row the point visits.

Rendering samples time uniformly (midpoint rule) with enough sub-steps that consecutive
projected positions are less than :attr:`KernelConfig.substep_px` apart, orientations by
slerp between gyro knots (:meth:`~phonedeblur.motion.OrientationTrack.at`), and splats
bilinearly. Everything is vectorised over points and sub-steps; the kernels are rendered
at integer pixel positions (a non-integer ``point_uv`` is rounded), so that kernel offsets
and sensor rows line up.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .errors import ValidationError
from .model import Calibration, Frame, Session
from .motion import OrientationTrack, orientation_track
from .tiles import TileGrid

log = logging.getLogger(__name__)

ROW_WINDOWS = ("observed", "latent")
WEIGHTINGS = ("time", "area")


@dataclass(frozen=True)
class KernelConfig:
    """How kernels and tile grids are made. Lengths in pixels.

    Attributes
    ----------
    substep_px : float
        Largest distance between consecutive projected positions of the point (0.25).
    overlap_px : int
        Overlap of each tile beyond its core (16), see :class:`~phonedeblur.tiles.TileGrid`.
    max_tiles : (int, int)
        Most tile rows and columns the blur variation may ask for (16, 16). The Γ rule may
        exceed the row count (with a warning): it bounds the model error, not the cost.
    min_tile_px : int
        Smallest tile core side the blur variation may ask for (32).
    gamma_threshold : float
        Γ (seed 000, eq. 1) that every tile row's height must keep (0.8). The pipeline
        applies it to kernels that carry the rolling shutter (``rectify="none"``) only.
    tolerance_px : float
        Largest deviation, over the exposure, of a trajectory inside a tile core from the
        trajectory at its centre, that the grid aims for (1.0 px, the pipeline's: over 8
        simulated sessions 0.5 px gains 0.18 dB at twice the deconvolution time,
        ``benchmarks/bench_pipeline.py tune``).
    probe_grid : (int, int)
        Probe points (rows, columns) over the image used to measure the blur variation
        (9, 13).
    probe_samples : int
        Time samples per probe trajectory (32); also the first, coarse rendering pass.
    row_window : {"observed", "latent"}
        Exposure window of a moving point, see the module docstring ("observed").
    weighting : {"time", "area"}
        ``"time"`` (default, the kernel convention): each instant of the exposure weighs
        the same. ``"area"``: each instant is weighted by the area magnification
        ``|det ∂x/∂p|`` of the rotation homography at ``p``, which makes the kernel the
        exact (normalised) column of the radiance-warp model
        ``B(x) = (1/t_e) ∫ L(W_t⁻¹ x) dt`` that the simulator renders; the difference is
        a few percent of weight along the trail at wide angles and large rotations.
    max_kernel_px : int
        A kernel side beyond this is refused (401): such blur means a wrong calibration.
    max_substeps : int
        Upper bound on time sub-steps per point (20000).
    """

    substep_px: float = 0.25
    overlap_px: int = 16
    max_tiles: tuple = (16, 16)
    min_tile_px: int = 32
    gamma_threshold: float = 0.8
    tolerance_px: float = 1.0
    probe_grid: tuple = (9, 13)
    probe_samples: int = 32
    row_window: str = "observed"
    weighting: str = "area"
    max_kernel_px: int = 401
    max_substeps: int = 20000

    def __post_init__(self):
        if not self.substep_px > 0:
            raise ValidationError(f"KernelConfig.substep_px must be > 0, got {self.substep_px}")
        if not 0.0 <= self.gamma_threshold < 1.0:
            raise ValidationError(f"KernelConfig.gamma_threshold must be in [0, 1), got {self.gamma_threshold}")
        if not self.tolerance_px > 0:
            raise ValidationError(f"KernelConfig.tolerance_px must be > 0, got {self.tolerance_px}")
        if self.row_window not in ROW_WINDOWS:
            raise ValidationError(f"KernelConfig.row_window must be one of {ROW_WINDOWS}, got {self.row_window!r}")
        if self.weighting not in WEIGHTINGS:
            raise ValidationError(f"KernelConfig.weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        if min(self.probe_grid) < 2 or self.probe_samples < 2:
            raise ValidationError(f"KernelConfig.probe_grid {self.probe_grid} and probe_samples "
                                  f"{self.probe_samples} must be >= 2")
        if min(self.max_tiles) < 1 or self.min_tile_px < 1 or self.overlap_px < 0:
            raise ValidationError(f"KernelConfig: max_tiles {self.max_tiles}, min_tile_px {self.min_tile_px}, "
                                  f"overlap_px {self.overlap_px} out of range")


@dataclass(frozen=True)
class TileKernels:
    """One blur kernel per tile of a frame.

    Attributes
    ----------
    grid : TileGrid
        The tiles (cores partition the image; overlaps for blending).
    kernels : list of list of ndarray
        ``kernels[i][j]`` is tile ``(i, j)``'s kernel (module convention: float32, odd
        shape, sum 1), rendered at ``centres_uv[i, j]``.
    blurriness : (ny, nx) float64
        ``1 / Σ k²``: the kernel's effective support in pixels (1 for a sharp image, about
        ``L`` for a straight blur of length ``L`` px). Helper frames are weighted by its
        inverse (seed 001).
    t_ref_ns : int
        Camera-clock time of the latent orientation ``R_ref``.
    centres_uv : (ny, nx, 2) int64
        Integer pixel ``(u, v)`` each kernel was rendered at.
    spread_px : (ny, nx) float64
        RMS radius of each kernel about its centroid, pixels.
    """

    grid: TileGrid
    kernels: list
    blurriness: np.ndarray
    t_ref_ns: int
    centres_uv: np.ndarray
    spread_px: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    def kernel(self, i: int, j: int) -> np.ndarray:
        """Kernel of tile ``(i, j)``."""
        return self.kernels[i][j]


# --------------------------------------------------------------------------- Γ rule
def pose_overlap(rows, exposure_ns: float, readout_ns: float, height: int) -> np.ndarray:
    """Pose overlap ``Γ(r)`` of ``r`` contiguous rows (seed 000, eq. 1), as a fraction.

    ``Γ(r) = max((t_e − (r−1)·t_row)/t_e, 0)`` with ``t_row = readout_ns/(H−1)``: the
    fraction of the exposure that all ``r`` rows share. 1 for a global shutter.
    """
    t_row = readout_ns / max(height - 1, 1)
    r = np.asarray(rows, dtype=np.float64)
    return np.maximum((exposure_ns - (r - 1.0) * t_row) / exposure_ns, 0.0)


def max_block_rows(exposure_ns: float, readout_ns: float, height: int, threshold: float = 0.8) -> int:
    """Largest ``r`` with ``Γ(r) ≥ threshold``: ``floor(1 + (1 − threshold)·t_e/t_row)``.

    Returns ``height`` for a global shutter (or when every block qualifies).
    """
    if readout_ns <= 0:
        return int(height)
    t_row = readout_ns / max(height - 1, 1)
    r = int(np.floor(1.0 + (1.0 - threshold) * exposure_ns / t_row + 1e-9))
    return int(min(max(r, 1), height))


# --------------------------------------------------------------------------- rendering
def _as_points(points_uv) -> np.ndarray:
    p = np.asarray(points_uv, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise ValidationError(f"points_uv must be (P, 2) finite (u, v) pixels, got shape {p.shape}")
    return np.round(p)


def _project_offsets(track: OrientationTrack, K: np.ndarray, rays: np.ndarray, pts: np.ndarray,
                     t_rel: np.ndarray, base_ns: int, frame: Frame, *, with_depth: bool = False,
                     chunk_samples: int = 1_000_000, shift: np.ndarray | None = None):
    """Offsets ``x(t) − p`` (P, n, 2) of points whose world rays are ``rays`` (P, 3).

    Points are projected in batches of about ``chunk_samples`` points × sub-steps, which
    bounds the temporaries to ~100 MB at the default; the result does not depend on it.

    With ``with_depth`` also ``w`` (P, n): the third homogeneous coordinate of
    ``H_t p̃ = K R(t)ᵀ R_ref K⁻¹ p̃``, whose ``w⁻³`` is the area magnification
    ``|det ∂x/∂p|`` of the map (``det H_t = 1``).

    ``shift`` (P, 3), optional: a constant subtracted from each point's camera-frame
    direction after the rotation (the lever-arm parallax of :func:`render_kernels`).
    """
    c = np.empty(t_rel.shape + (3,))
    step = max(1, chunk_samples // max(t_rel.shape[1], 1))        # bound the (P, n, 3, 3) temporaries
    for a in range(0, t_rel.shape[0], step):
        R = track.matrix_at(t_rel[a:a + step], base_ns=base_ns)     # (p, n, 3, 3)
        c[a:a + step] = np.einsum("pnji,pj->pni", R, rays[a:a + step])   # R(t)ᵀ · ray
    if shift is not None:
        c -= shift[:, None, :]
    z = c[..., 2]
    if np.any(z <= 1e-6):
        raise ValidationError(f"frame {frame.sequence}: a point turns behind the camera during the "
                              f"exposure (rotation > 90°?)")
    x = (K[0, 0] * c[..., 0] + K[0, 1] * c[..., 1]) / z + K[0, 2]
    y = K[1, 1] * c[..., 1] / z + K[1, 2]
    off = np.stack([x - pts[:, None, 0], y - pts[:, None, 1]], axis=-1)
    return (off, z) if with_depth else off


def _reference(track, K, frame, pts, readout_ns, t_ref_ns, lever_m=None, depth_m=None):
    """Clock base, reference time, world rays ``R_ref K⁻¹ p`` and the parallax ``shift``.

    With a lever arm ``a = lever_m`` (camera frame, m) and point depths ``Z = depth_m``
    (along the reference camera's axis, m), the camera centre is ``c(t) = P + R(t)·a``
    (a rotation about the pivot ``P``): a latent point ``X = c_ref + Z·R_ref K⁻¹p`` is seen
    at ``t`` along ``R(t)ᵀ(X − c(t)) ∝ R(t)ᵀ(R_ref K⁻¹p + R_ref a/Z) − a/Z`` (seed 000,
    eq. 12: ``x' ~ K R K⁻¹ x + K (I − R) l / Z``). So the rays gain ``R_ref a/Z`` and the
    rotated directions lose ``a/Z`` (the ``shift``)."""
    base = int(frame.timestamp_ns)
    if t_ref_ns is None:
        t_ref_ns = frame.mid_exposure_ns(readout_ns)
    R_ref = track.matrix_at(float(int(t_ref_ns) - base), base_ns=base)
    h = np.column_stack([pts, np.ones(len(pts))])
    rays = h @ np.linalg.inv(K).T @ R_ref.T                         # R_ref K⁻¹ p, (P, 3)
    shift = None
    if lever_m is not None:
        a = np.asarray(lever_m, dtype=np.float64).reshape(3)
        Z = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (len(pts),))
        if not np.all(np.isfinite(a)) or not np.all(Z > 0):
            raise ValidationError(f"frame {frame.sequence}: lever arm {a.tolist()} m must be finite and "
                                  f"depths > 0 (inf: no parallax), got min {Z.min() if Z.size else None}")
        shift = a[None, :] / Z[:, None]                                 # a/Z, (P, 3); 0 at Z = inf
        rays = rays + shift @ R_ref.T
    return base, int(t_ref_ns), rays, shift


def kernel_trajectories(track: OrientationTrack, K: np.ndarray, frame: Frame, points_uv, *,
                        readout_ns: int, t_ref_ns: int | None = None, n_samples: int = 32) -> np.ndarray:
    """Offsets of latent points over their latent row's exposure, at fixed exposure fractions.

    Parameters
    ----------
    track : OrientationTrack
        Camera orientation, camera clock.
    K : (3, 3)
        Intrinsics (pixels).
    frame : Frame
        Gives ``timestamp_ns``, ``exposure_ns``, ``height``.
    points_uv : (P, 2)
        Latent points ``(u, v)`` (rounded to integer pixels).
    readout_ns : int
        Rolling-shutter readout (first to last row start).
    t_ref_ns : int, optional
        Latent reference time (default: the frame's mid-exposure).
    n_samples : int
        Samples at exposure fractions ``(j + ½)/n``.

    Returns
    -------
    (P, n_samples, 2) float64
        ``x(t) − p`` in pixels, ``t = t_frame + v·t_row + (j + ½)/n · t_e``.
    """
    K = np.asarray(K, dtype=np.float64)
    pts = _as_points(points_uv)
    base, _, rays, _ = _reference(track, K, frame, pts, readout_ns, t_ref_ns)
    t_row = readout_ns / max(frame.height - 1, 1)
    tau = (np.arange(n_samples) + 0.5) / n_samples
    t_rel = pts[:, 1, None] * t_row + tau[None, :] * frame.exposure_ns
    return _project_offsets(track, K, rays, pts, t_rel, base, frame)


def _coverage(t, dt, row, t_row, exposure_ns):
    """Fraction of each sub-step ``[t − dt/2, t + dt/2]`` inside sensor row ``row``'s window."""
    a = row * t_row
    lo = np.maximum(t - 0.5 * dt, a)
    hi = np.minimum(t + 0.5 * dt, a + exposure_ns)
    return np.clip(hi - lo, 0.0, None) / dt


def render_kernels(track: OrientationTrack, K: np.ndarray, frame: Frame, points_uv, *,
                   readout_ns: int, t_ref_ns: int | None = None,
                   config: KernelConfig = KernelConfig(), chunk_samples: int = 1_000_000,
                   lever_m=None, depth_m=None) -> list[np.ndarray]:
    """Blur kernels of several latent points of one frame, vectorised.

    Parameters
    ----------
    track : OrientationTrack
        Camera orientation (camera clock), e.g. :func:`~phonedeblur.motion.orientation_track`.
    K : (3, 3)
        Intrinsics in pixels.
    frame : Frame
        The blurred frame (timing and height).
    points_uv : (P, 2) or (2,)
        Latent points ``(u, v)``, rounded to integer pixels.
    readout_ns : int
        Rolling-shutter readout (0: global shutter).
    t_ref_ns : int, optional
        Time of the latent orientation (default ``frame.mid_exposure_ns(readout_ns)``).
    config : KernelConfig
    chunk_samples : int
        Points × sub-steps projected per batch (bounds temporary memory to ~100 MB at the
        default 1 000 000); the kernels do not depend on it.
    lever_m : (3,), optional
        Rotation about a pivot off the lens: the camera centre is ``c(t) = P + R(t)·lever_m``
        (camera frame, metres; e.g. ``(0, 0, 0.1)`` for a pivot 10 cm behind the lens, plus
        a lens's baseline). None (default): pure rotation, depth-invariant kernels.
    depth_m : float or (P,), optional
        With ``lever_m``: each point's depth along the reference camera's axis (m, > 0;
        ``inf`` gives back the pure rotation). The blur is then depth-variant (seed 000,
        eq. 12; see ``_reference``).

    Returns
    -------
    list of P float32 arrays
        Kernels in the module convention, each cropped symmetrically to its own support.

    Raises
    ------
    GyroCoverageError
        The gyro does not cover the exposure (span or gap).
    ValidationError
        A kernel would exceed ``config.max_kernel_px``.

    Notes
    -----
    ``k(s) ∝ ∫ a(t) · δ(s − (x(t) − p)) · 1[t ∈ W(row(x(t)))] dt`` with
    ``x(t) = π(K R(t)ᵀ R_ref K⁻¹ p)``, ``W(w) = [t_frame + w·t_row, +t_e]`` (or the
    latent row's window for ``row_window="latent"``) and ``a(t) = |det ∂x/∂p|`` for
    ``weighting="area"`` (1 for ``"time"``), discretised by the midpoint rule and
    bilinear splatting, then normalised to sum 1.
    """
    K = np.asarray(K, dtype=np.float64)
    pts = _as_points(points_uv)
    if lever_m is not None and depth_m is None:
        raise ValidationError("render_kernels: lever_m needs depth_m (the points' depths, m)")
    base, t_ref, rays, shift = _reference(track, K, frame, pts, readout_ns, t_ref_ns, lever_m, depth_m)
    te = float(frame.exposure_ns)
    t_row = readout_ns / max(frame.height - 1, 1)
    observed = config.row_window == "observed" and t_row > 0
    v = pts[:, 1]

    # pass 1: coarse trajectory over the latent row's window → speed and rows visited
    n1 = config.probe_samples
    t1 = v[:, None] * t_row + (np.arange(n1) + 0.5)[None, :] / n1 * te
    s1 = _project_offsets(track, K, rays, pts, t1, base, frame, chunk_samples=chunk_samples, shift=shift)
    step1 = float(np.max(np.linalg.norm(np.diff(s1, axis=1), axis=-1))) if n1 > 1 else 0.0
    speed = step1 / (te / n1)                                        # px / ns, upper estimate
    if observed:
        lo_row = v + np.floor(s1[..., 1].min(axis=1)) - 1.0
        hi_row = v + np.ceil(s1[..., 1].max(axis=1)) + 1.0
    else:
        lo_row = hi_row = v

    for attempt in range(6):
        w0 = lo_row * t_row
        w1 = hi_row * t_row + te
        span = w1 - w0
        n = int(np.clip(np.ceil(1.25 * float(span.max()) * speed / config.substep_px), 8, config.max_substeps))
        dt = span / n
        t = w0[:, None] + (np.arange(n) + 0.5)[None, :] * dt[:, None]
        s, depth = _project_offsets(track, K, rays, pts, t, base, frame, with_depth=True,
                                    chunk_samples=chunk_samples, shift=shift)
        max_step = float(np.max(np.linalg.norm(np.diff(s, axis=1), axis=-1)))
        iy = np.floor(s[..., 1])
        if observed:
            rows = v[:, None] + iy
            c0 = _coverage(t, dt[:, None], rows, t_row, te)
            c1 = _coverage(t, dt[:, None], rows + 1.0, t_row, te)
            # widen the window if the point is seen in rows whose windows were not fully sampled
            y_seen_lo = np.minimum(np.where(c0 > 0, rows, np.inf).min(axis=1),
                                   np.where(c1 > 0, rows + 1.0, np.inf).min(axis=1))
            y_seen_hi = np.maximum(np.where(c0 > 0, rows, -np.inf).max(axis=1),
                                   np.where(c1 > 0, rows + 1.0, -np.inf).max(axis=1))
            low, high = y_seen_lo < lo_row, y_seen_hi > hi_row
            if (np.any(low) or np.any(high)) and attempt < 5:
                lo_row = np.where(low, np.minimum(lo_row, y_seen_lo) - 2.0, lo_row)
                hi_row = np.where(high, np.maximum(hi_row, y_seen_hi) + 2.0, hi_row)
                speed = max(speed, max_step / float(dt.min()))
                continue
        else:
            c0 = c1 = np.ones_like(iy)
        if max_step > config.substep_px and n < config.max_substeps and attempt < 5:
            speed = max_step / float(dt.min()) * 1.05
            continue
        break
    log.debug("frame %d: %d points x %d sub-steps, max step %.3f px", frame.sequence, len(pts), n, max_step)

    # bilinear splat, each point into its own (2R+1, 2C+1) block of one flat buffer
    ix = np.floor(s[..., 0])
    fx = s[..., 0] - ix
    fy = s[..., 1] - iy
    if config.weighting == "area":
        area = depth ** -3.0
        c0, c1 = c0 * area, c1 * area
    wr0 = (1.0 - fy) * c0
    wr1 = fy * c1
    live = (wr0 > 0) | (wr1 > 0)
    if not np.all(live.any(axis=1)):
        bad = int(np.flatnonzero(~live.any(axis=1))[0])
        raise ValidationError(f"frame {frame.sequence}: no exposure time falls on the kernel at (u, v) = "
                              f"({pts[bad, 0]:.0f}, {pts[bad, 1]:.0f}) (readout {readout_ns} ns, exposure "
                              f"{frame.exposure_ns} ns)")
    ix = np.where(live, ix, 0.0).astype(np.int64)
    iy = np.where(live, iy, 0.0).astype(np.int64)
    Rm = np.maximum(np.abs(iy), np.abs(iy + 1)).max(axis=1)
    Cm = np.maximum(np.abs(ix), np.abs(ix + 1)).max(axis=1)
    side = 2 * np.maximum(Rm, Cm) + 1
    if side.max() > config.max_kernel_px:
        worst = int(np.argmax(side))
        raise ValidationError(
            f"frame {frame.sequence}: kernel at (u, v) = ({pts[worst, 0]:.0f}, {pts[worst, 1]:.0f}) would be "
            f"{2 * Rm[worst] + 1}x{2 * Cm[worst] + 1} px, over max_kernel_px={config.max_kernel_px} "
            f"(wrong calibration?)")
    hh, ww = 2 * Rm + 1, 2 * Cm + 1
    start = np.concatenate([[0], np.cumsum(hh * ww)])
    b = start[:-1, None] + (iy + Rm[:, None]) * ww[:, None] + (ix + Cm[:, None])
    wts = (wr0 * (1.0 - fx), wr0 * fx, wr1 * (1.0 - fx), wr1 * fx)
    idx = np.concatenate([b, b + 1, b + ww[:, None], b + ww[:, None] + 1], axis=None)
    flat = np.bincount(idx, weights=np.concatenate(wts, axis=None), minlength=int(start[-1]))

    kernels = []
    for i in range(len(pts)):
        R, C = int(Rm[i]), int(Cm[i])
        k = flat[start[i]:start[i + 1]].reshape(2 * R + 1, 2 * C + 1)
        rows_nz = np.flatnonzero(k.any(axis=1))
        cols_nz = np.flatnonzero(k.any(axis=0))
        r = int(max(R - rows_nz[0], rows_nz[-1] - R))
        c = int(max(C - cols_nz[0], cols_nz[-1] - C))
        k = k[R - r:R + r + 1, C - c:C + c + 1]
        kernels.append((k / k.sum()).astype(np.float32))
    return kernels


def render_kernel(track: OrientationTrack, K: np.ndarray, frame: Frame, point_uv, *, readout_ns: int,
                  t_ref_ns: int | None = None, config: KernelConfig = KernelConfig()) -> np.ndarray:
    """Blur kernel of one latent point ``point_uv = (u, v)``; see :func:`render_kernels`.

    Examples
    --------
    >>> import numpy as np
    >>> from phonedeblur.model import Frame
    >>> from phonedeblur.motion import OrientationTrack, quat_from_rotvec
    >>> t = np.arange(0, 200_000_001, 5_000_000)               # 5 ms knots
    >>> q = quat_from_rotvec(np.outer(t * 1e-9, [0.0, 0.5, 0.0]))  # 0.5 rad/s about y
    >>> track = OrientationTrack(t, q, 20_000_000)
    >>> f = Frame(np.zeros((101, 101), np.uint8), 0, 50_000_000, 20_000_000)
    >>> K = np.array([[500.0, 0, 50], [0, 500.0, 50], [0, 0, 1]])
    >>> k = render_kernel(track, K, f, (50, 50), readout_ns=0)
    >>> k.shape, round(float(k.sum()), 5)                    # 5 px horizontal streak
    ((1, 7), 1.0)
    """
    return render_kernels(track, K, frame, point_uv, readout_ns=readout_ns, t_ref_ns=t_ref_ns,
                          config=config)[0]


# --------------------------------------------------------------------------- tiles
def _axis_edges(size: int, probe_pos: np.ndarray, density: np.ndarray, n_min: int, n_max: int) -> np.ndarray:
    """Edges 0..size splitting an axis into equal shares of ``∫ density``.

    ``density`` (per px) is given on the intervals between ``probe_pos``; the tile count is
    ``max(ceil(∫ density), n_min)`` clipped to ``n_max``.
    """
    pos = probe_pos.astype(np.float64).copy()
    pos[0], pos[-1] = 0.0, float(size)
    D = np.concatenate([[0.0], np.cumsum(density * np.diff(pos))])
    n = int(np.clip(max(int(np.ceil(D[-1] - 1e-9)), n_min), 1, max(n_max, 1)))
    if n == 1 or D[-1] <= 0:
        return np.round(np.linspace(0, size, n + 1)).astype(np.int64)
    # strictly increasing D for interpolation (flat parts would be ambiguous)
    Dn = D + np.linspace(0.0, 1e-9 * D[-1], D.size)
    edges = np.round(np.interp(np.linspace(0.0, Dn[-1], n + 1), Dn, pos)).astype(np.int64)
    edges[0], edges[-1] = 0, size
    for k in range(1, n + 1):                 # keep strictly increasing after rounding
        edges[k] = max(edges[k], edges[k - 1] + 1)
    for k in range(n - 1, -1, -1):
        edges[k] = min(edges[k], edges[k + 1] - 1)
    return edges


def _split_tall(edges: np.ndarray, max_len: int) -> np.ndarray:
    out = [int(edges[0])]
    for a, b in zip(edges[:-1], edges[1:]):
        m = int(np.ceil((b - a) / max_len))
        out.extend(int(x) for x in np.round(np.linspace(a, b, m + 1))[1:])
    return np.asarray(out, dtype=np.int64)


def choose_tile_grid(track: OrientationTrack, K: np.ndarray, frame: Frame, *, readout_ns: int,
                     t_ref_ns: int | None = None, config: KernelConfig = KernelConfig()) -> TileGrid:
    """Tile grid of a frame from its blur variation and the rolling-shutter Γ rule.

    The trajectories ``s(τ)`` of a probe grid of points (:func:`kernel_trajectories`,
    each over its own row's window, parametrised by the exposure fraction ``τ``) give the
    variation densities ``g_u = max |∂s/∂u|`` per column interval and ``g_v = max |∂s/∂v|``
    per row interval (maximum over the other axis and ``τ``; px of trajectory per px of
    image). A tile of width ``w`` then deviates from its centre's trajectory by about
    ``g·w/2``; cutting each axis into equal shares of ``∫ g/(2·tolerance_px)`` puts more,
    smaller tiles where the kernels differ more (seed 001's quality/speed trade-off),
    with at most ``max_tiles`` and at least ``min_tile_px`` per tile.

    Rolling shutter: tile rows are then split until none is taller than
    :func:`max_block_rows` (``Γ ≥ gamma_threshold``, seed 000 eq. 1).
    """
    H, W = frame.height, frame.width
    ny_p, nx_p = (min(config.probe_grid[0], H), min(config.probe_grid[1], W))
    us = np.round(np.linspace(0, W - 1, nx_p))
    vs = np.round(np.linspace(0, H - 1, ny_p))
    uu, vv = np.meshgrid(us, vs)
    S = kernel_trajectories(track, K, frame, np.column_stack([uu.ravel(), vv.ravel()]),
                            readout_ns=readout_ns, t_ref_ns=t_ref_ns, n_samples=config.probe_samples)
    S = S.reshape(ny_p, nx_p, -1, 2)
    g_u = np.linalg.norm(np.diff(S, axis=1), axis=-1).max(axis=(0, 2)) / np.diff(us)
    g_v = np.linalg.norm(np.diff(S, axis=0), axis=-1).max(axis=(1, 2)) / np.diff(vs)
    tol2 = 2.0 * config.tolerance_px
    col_edges = _axis_edges(W, us, g_u / tol2, 1, min(config.max_tiles[1], max(W // config.min_tile_px, 1)))
    row_edges = _axis_edges(H, vs, g_v / tol2, 1, min(config.max_tiles[0], max(H // config.min_tile_px, 1)))
    h_max = max_block_rows(frame.exposure_ns, readout_ns, H, config.gamma_threshold)
    row_edges = _split_tall(row_edges, h_max)
    if row_edges.size - 1 > config.max_tiles[0]:
        log.warning("frame %d: the Γ ≥ %.2f rule needs %d tile rows (blocks of ≤ %d rows), more than "
                    "max_tiles %d", frame.sequence, config.gamma_threshold, row_edges.size - 1, h_max,
                    config.max_tiles[0])
    log.debug("frame %d: tile grid %dx%d (g_u max %.4f, g_v max %.4f, Γ rows ≤ %d)", frame.sequence,
              row_edges.size - 1, col_edges.size - 1, g_u.max(), g_v.max(), h_max)
    return TileGrid(H, W, row_edges, col_edges, config.overlap_px)


def kernel_spread_px(k: np.ndarray) -> float:
    """RMS radius of kernel ``k`` about its centroid, pixels: ``sqrt(Var dx + Var dy)``."""
    k = np.asarray(k, dtype=np.float64)
    m = k.sum()
    out = 0.0
    for marginal in (k.sum(axis=1), k.sum(axis=0)):           # rows (dy), then columns (dx)
        d = np.arange(marginal.size) - (marginal.size - 1) / 2
        mu = (marginal * d).sum() / m
        out += (marginal * (d - mu) ** 2).sum() / m
    return float(np.sqrt(out))


def blurriness(k: np.ndarray) -> float:
    """``1 / Σ k²`` of a sum-1 kernel: its effective support in pixels (1 = sharp)."""
    k = np.asarray(k, dtype=np.float64)
    return float(k.sum() ** 2 / np.sum(k * k))


def frame_kernels(source, frame, calibration: Calibration | None = None, K: np.ndarray | None = None, *,
                  t_ref_ns: int | None = None, config: KernelConfig = KernelConfig(),
                  grid: TileGrid | None = None) -> TileKernels:
    """Per-tile blur kernels of one frame.

    Parameters
    ----------
    source : Session or OrientationTrack
        A session (its gyro, ``device.R_cam_imu`` and ``calibration`` make the track), or a
        ready track on the camera clock (e.g. the oracle
        ``orientation_track(truth.gyro, truth.calibration, device.R_cam_imu)``).
    frame : Frame or int
        The frame, or its index in ``source.frames`` (session only).
    calibration : Calibration, optional
        Calibration to use (td, bias, focal, readout); default the session's. With a track,
        only ``readout_ns`` is used (default: ``frame.readout_ns``).
    K : (3, 3), optional
        Intrinsics; default ``session.camera_for(calibration).K``. Required with a track.
    t_ref_ns : int, optional
        Latent reference time (default the frame's mid-exposure with this readout).
    config : KernelConfig
    grid : TileGrid, optional
        Use this grid instead of choosing one (:func:`choose_tile_grid`).

    Returns
    -------
    TileKernels
    """
    if isinstance(source, Session):
        cal = calibration or source.calibration
        if not isinstance(frame, Frame):
            frame = source.frames[int(frame)]
        track = orientation_track(source.gyro, cal, source.device.R_cam_imu)
        if K is None:
            K = source.camera_for(cal).K
        readout_ns = cal.readout_ns
    elif isinstance(source, OrientationTrack):
        if not isinstance(frame, Frame):
            raise ValidationError("frame_kernels: with an OrientationTrack, frame must be a Frame")
        if K is None:
            raise ValidationError("frame_kernels: with an OrientationTrack, K is required")
        track = source
        readout_ns = calibration.readout_ns if calibration is not None else frame.readout_ns
    else:
        raise ValidationError(f"frame_kernels: source must be a Session or OrientationTrack, "
                              f"got {type(source).__name__}")
    K = np.asarray(K, dtype=np.float64)
    if t_ref_ns is None:
        t_ref_ns = frame.mid_exposure_ns(readout_ns)
    if grid is None:
        grid = choose_tile_grid(track, K, frame, readout_ns=readout_ns, t_ref_ns=t_ref_ns, config=config)
    elif (grid.height, grid.width) != (frame.height, frame.width):
        raise ValidationError(f"frame {frame.sequence}: grid is {grid.width}x{grid.height}, frame is "
                              f"{frame.width}x{frame.height}")
    ny, nx = grid.shape
    centres = np.array([[np.round(grid.centre(i, j)) for j in range(nx)] for i in range(ny)], dtype=np.int64)
    flat = render_kernels(track, K, frame, centres.reshape(-1, 2), readout_ns=readout_ns,
                          t_ref_ns=t_ref_ns, config=config)
    kernels = [flat[i * nx:(i + 1) * nx] for i in range(ny)]
    blur = np.array([[blurriness(k) for k in row] for row in kernels])
    spread = np.array([[kernel_spread_px(k) for k in row] for row in kernels])
    return TileKernels(grid=grid, kernels=kernels, blurriness=blur, t_ref_ns=int(t_ref_ns),
                       centres_uv=centres, spread_px=spread)


__all__ = [
    "KernelConfig", "ROW_WINDOWS", "TileKernels", "WEIGHTINGS", "blurriness", "choose_tile_grid",
    "frame_kernels", "kernel_spread_px", "kernel_trajectories", "max_block_rows", "pose_overlap",
    "render_kernel", "render_kernels"
]
