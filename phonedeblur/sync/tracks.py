"""Feature tracks between consecutive frames, robust to moderate blur.

Corners (Shi–Tomasi, bucketed over a grid so that every band of rows is represented:
rolling-shutter readout is only observable through features on different rows) are
tracked from one frame to the next with pyramidal Lucas–Kanade, checked
forward–backward, and filtered by a RANSAC homography. For speed, detection and
tracking run on a level of the image pyramid (``TrackConfig.track_level``: 1 is half
size, ``cv2.pyrDown``; the default ``"auto"`` picks it from the image width), and positions are scaled back to full-resolution pixels:
``pyrDown`` centres level pixel ``x`` on full-resolution pixel ``2x``, so with the pixel-centre
origin of DESIGN.md ``u_full = 2^level · u_level`` exactly. The pyramid's blur makes LK a little
less precise per feature (measured: the transfer residual after sync grows by well
under the 0.5 px noise the EKF assumes) and costs a quarter of the work. Each observation keeps its pixel
position, hence its row ``v``, so its time is

``t = t_frame + v/(H-1)·readout + exposure/2``   (camera clock, ns),

the middle of that row's exposure: the centroid of a blurred feature is where the
feature was at mid-exposure (to first order in the motion), so this is the instant the
tracked position refers to (the EKF goes further and averages the orientation over the
exposure, see :mod:`phonedeblur.sync.transfer`). ``readout`` is a parameter of :meth:`PairTracks.times_ns`
because the synchroniser estimates it.

References
----------
J. Shi, C. Tomasi, "Good features to track", CVPR 1994.
J.-Y. Bouguet, "Pyramidal implementation of the Lucas Kanade feature tracker", 2000.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from ..model import Frame
from .config import TrackConfig

log = logging.getLogger(__name__)




@dataclass(frozen=True)
class PairTracks:
    """Features seen in two frames: ``pts0[k]`` in frame ``index0``, ``pts1[k]`` in ``index1``.

    Attributes
    ----------
    index0, index1 : int
        Frame indices (in the session or in the order frames were given).
    t0_ns, t1_ns : int
        Frame timestamps (start of exposure of the top row, camera clock).
    exposure0_ns, exposure1_ns : int
        Exposure times of the two frames.
    height : int
        Image height ``H`` (rows), for the row-time model.
    pts0, pts1 : (N, 2) float64
        Pixel positions ``(u, v)``, origin at the centre of the top-left pixel.
    """

    index0: int
    index1: int
    t0_ns: int
    t1_ns: int
    exposure0_ns: int
    exposure1_ns: int
    height: int
    pts0: np.ndarray
    pts1: np.ndarray

    def __len__(self) -> int:
        return int(self.pts0.shape[0])

    def row_start_ns(self, readout_ns: float) -> tuple[np.ndarray, np.ndarray]:
        """Start of exposure (camera clock, float ns) of each observation's row in both frames."""
        k = float(readout_ns) / max(self.height - 1, 1)
        return self.t0_ns + self.pts0[:, 1] * k, self.t1_ns + self.pts1[:, 1] * k

    def times_ns(self, readout_ns: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera-clock times (float ns) of each observation in both frames.

        ``t = t_frame + v/(H-1)·readout_ns + exposure/2`` with ``v`` the observed row.
        """
        k = float(readout_ns) / max(self.height - 1, 1)
        t0 = self.t0_ns + 0.5 * self.exposure0_ns + self.pts0[:, 1] * k
        t1 = self.t1_ns + 0.5 * self.exposure1_ns + self.pts1[:, 1] * k
        return t0, t1


def to_grey(image: np.ndarray) -> np.ndarray:
    """uint8 grey image from an RGB/grey uint8/uint16 frame."""
    img = image
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def tracking_image(image: np.ndarray, level: int) -> np.ndarray:
    """The uint8 grey image at pyramid ``level`` (``cv2.pyrDown`` applied ``level`` times).

    Level pixel ``(u, v)`` is centred on full-resolution pixel ``(2^level·u, 2^level·v)``.
    """
    g = to_grey(image)
    for _ in range(int(level)):
        g = cv2.pyrDown(g)
    return g


def detect_corners(grey: np.ndarray, config: TrackConfig = TrackConfig(),
                   existing: np.ndarray | None = None, scale: float = 1.0) -> np.ndarray:
    """Shi–Tomasi corners spread over a grid: (N, 2) float32 ``(u, v)`` in ``grey``'s pixels.

    Parameters
    ----------
    grey : (H, W) uint8
    existing : (M, 2) or None
        Points already tracked (``grey``'s pixels); new corners are not placed within
        ``min_distance_px`` of them and the total stays at most ``max_features``.
    scale : float
        Full-resolution pixels per pixel of ``grey`` (distances in ``config`` are divided by it).
    """
    H, W = grey.shape
    gx, gy = config.grid
    per_cell = max(1, int(np.ceil(config.max_features / (gx * gy))))
    min_d = max(config.min_distance_px / scale, 1.0)
    mask = None
    n_exist = 0 if existing is None else len(existing)
    if n_exist:
        mask = np.full((H, W), 255, np.uint8)
        r = max(int(round(min_d)), 1)
        for (u, v) in np.asarray(existing):
            cv2.circle(mask, (int(round(u)), int(round(v))), r, 0, -1)
    want = config.max_features - n_exist
    if want <= 0:
        return np.zeros((0, 2), np.float32)
    c = cv2.goodFeaturesToTrack(grey, maxCorners=4 * config.max_features, qualityLevel=config.quality_level,
                                minDistance=min_d, mask=mask, blockSize=7 if scale <= 1 else 5)
    if c is None:
        return np.zeros((0, 2), np.float32)
    c = c.reshape(-1, 2)
    # bucket: corners come sorted by quality; keep the first few of every cell
    cell = (np.minimum((c[:, 0] * gx / W).astype(int), gx - 1)
            + gx * np.minimum((c[:, 1] * gy / H).astype(int), gy - 1))
    if n_exist:
        e = np.asarray(existing)
        ecell = (np.clip((e[:, 0] * gx / W).astype(int), 0, gx - 1)
                 + gx * np.clip((e[:, 1] * gy / H).astype(int), 0, gy - 1))
        count = np.bincount(ecell, minlength=gx * gy)
    else:
        count = np.zeros(gx * gy, int)
    keep = []
    for i, ci in enumerate(cell):
        if count[ci] < per_cell:
            count[ci] += 1
            keep.append(i)
            if len(keep) >= want:
                break
    return c[keep].astype(np.float32)


def track_points(grey0: np.ndarray, grey1: np.ndarray, pts0: np.ndarray,
                 config: TrackConfig = TrackConfig(), scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts0`` from ``grey0`` to ``grey1``; returns the inlier pairs (N, 2) float64 each.

    Points are in the images' pixels; ``scale`` (full-resolution pixels per image pixel)
    converts the thresholds of ``config``, which are in full-resolution pixels.
    Outliers removed: LK failures, forward–backward error above ``fb_max_px``, points
    near the border, and RANSAC-homography outliers (threshold ``ransac_px``, or
    ``ransac_flow_frac`` of the median flow if larger).
    """
    if len(pts0) < 4:
        return np.zeros((0, 2)), np.zeros((0, 2))
    H, W = grey0.shape
    lk = dict(winSize=(config.win_px, config.win_px), maxLevel=config.levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(config.lk_iterations),
                        float(config.lk_epsilon)))
    p0 = np.ascontiguousarray(pts0, np.float32).reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(grey0, grey1, p0, None, **lk)
    p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(grey1, grey0, p1, None, **lk)
    p0, p1, p0b = p0.reshape(-1, 2), p1.reshape(-1, 2), p0b.reshape(-1, 2)
    b = config.border_px / scale
    ok = ((st.ravel() == 1) & (st_b.ravel() == 1)
          & (np.linalg.norm(p0b - p0, axis=1) < config.fb_max_px / scale)
          & (p1[:, 0] >= b) & (p1[:, 0] <= W - 1 - b) & (p1[:, 1] >= b) & (p1[:, 1] <= H - 1 - b))
    p0, p1 = p0[ok], p1[ok]
    if len(p0) >= 8:
        thr = max(config.ransac_px / scale,
                  config.ransac_flow_frac * float(np.median(np.linalg.norm(p1 - p0, axis=1))))
        Hm, inl = cv2.findHomography(p0, p1, cv2.RANSAC, thr)
        if inl is not None:
            inl = inl.ravel().astype(bool)
            p0, p1 = p0[inl], p1[inl]
    return p0.astype(np.float64), p1.astype(np.float64)


class FrameTracker:
    """Tracks features frame to frame: ``push(frame, index)`` returns the pair with the previous frame.

    The same object serves offline sync (over a session's frames) and the live link.
    """

    def __init__(self, config: TrackConfig = TrackConfig()):
        self.config = config
        self._prev: tuple | None = None  # (level image, frame, index, points to track in level pixels)

    def reset(self) -> None:
        self._prev = None

    def push(self, frame: Frame, index: int) -> PairTracks | None:
        """Add the next frame; returns the tracks from the previous frame (None for the first).

        A ``track_level="auto"`` config is resolved for the frame's width
        (:meth:`TrackConfig.for_width`)."""
        cfg = self.config.for_width(frame.width)
        scale = cfg.scale
        grey = tracking_image(frame.image, cfg.track_level)
        out = None
        carry = None
        if self._prev is not None:
            g0, f0, i0, pts = self._prev
            if g0.shape != grey.shape:
                log.warning("frame %d: size changed from %s to %s; tracking restarts", frame.sequence,
                            g0.shape, grey.shape)
            else:
                p0, p1 = track_points(g0, grey, pts, cfg, scale)
                out = PairTracks(i0, index, f0.timestamp_ns, frame.timestamp_ns, f0.exposure_ns,
                                 frame.exposure_ns, frame.height, p0 * scale, p1 * scale)
                carry = p1
        if cfg.reuse and carry is not None and len(carry) >= cfg.max_features * 0.8:
            pts_next = carry.astype(np.float32)
        else:
            new = detect_corners(grey, cfg, carry if cfg.reuse else None, scale)
            pts_next = new if carry is None or not cfg.reuse else np.vstack(
                [carry.astype(np.float32), new])
        self._prev = (grey, frame, index, pts_next)
        return out


def track_frames(frames, config: TrackConfig = TrackConfig(), *, job=None) -> list[PairTracks]:
    """Tracks between each pair of consecutive frames of a sequence.

    Parameters
    ----------
    frames : sequence of Frame
    job : phonedeblur.job.Job, optional
        Progress ``("tracking", done, total)`` after each frame; cancellation is checked
        once per frame and raises :class:`~phonedeblur.errors.Cancelled`.
    """
    from ..job import as_job

    job = as_job(job)
    tracker = FrameTracker(config)
    pairs = []
    n = len(frames)
    for i, f in enumerate(frames):
        job.check(f"while tracking frame {i} of {n}")
        p = tracker.push(f, i)
        if p is not None:
            pairs.append(p)
        job.progress("tracking", i + 1, n)
    return pairs


__all__ = [
    "FrameTracker", "PairTracks", "TrackConfig", "detect_corners", "to_grey", "track_frames", "track_points",
    "tracking_image"
]
