"""Rolling-shutter rectification: warp a frame from its per-row poses to one reference pose.

Each row ``v`` of a rolling-shutter frame was read at its own time
``t(v) = T + v/(H-1)·readout + exposure/2`` (mid-exposure of that row, camera clock).
:func:`rectify_frame` returns the image a global-shutter camera with the same ``K`` at
orientation ``R(t_ref)`` would have seen: output pixel ``x_out`` takes the value at the
source position ``x_src ~ K R(t(v_src))ᵀ R(t_ref) K⁻¹ x_out`` in the row ``v_src`` it lies in
(pure rotation, DESIGN.md). The default reference is the frame's centre row at
mid-exposure, ``frame.mid_exposure_ns(readout_ns)``, which is also the reference of the
frame's latent image; pass another ``t_ref_ns`` (e.g. the main frame's) to land helper
frames in that geometry.

Two backends compute the same warp:

* ``"gl"`` — :class:`GLRectifier` (:mod:`.gl`): a moderngl mesh on a headless EGL context,
  vertices at their exact warped positions, bilinear texture sampling, float32 readback.
* ``"cpu"`` — :mod:`.cpu`: the inverse map by fixed-point iteration over the row, then
  ``cv2.remap``. The reference for tests and the fallback.

``backend="auto"`` uses a lazily created module-level :class:`GLRectifier` and falls back
to the CPU when no GL context can be made (logged once, as a warning). Setting the
environment variable ``PHONEDEBLUR_NO_GL=1`` makes ``"auto"`` use the CPU.
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import GyroCoverageError, ValidationError
from ..job import Job, as_job
from ..model import Calibration, Frame, GyroSeries, Session
from ..motion import OrientationTrack, orientation_track
from . import cpu
from .geometry import RowWarp, apply_homographies, row_times_ns, row_warp
from .gl import GLRectifier, GLUnavailableError

__all__ = ["rectify_frame", "rectify_session", "RectifyReport", "GLRectifier", "GLUnavailableError",
           "RowWarp", "row_warp", "row_times_ns", "apply_homographies", "default_gl_rectifier",
           "release_default", "gl_available", "BACKENDS"]

log = logging.getLogger(__name__)

BACKENDS = ("auto", "gl", "cpu")

_lock = threading.Lock()
_default: GLRectifier | None = None
_default_error: GLUnavailableError | None = None
_default_thread: int | None = None
_warned_thread = False


def default_gl_rectifier() -> GLRectifier | None:
    """The module-level :class:`GLRectifier`, created on first call; ``None`` without GL.

    The first failure is logged once as a warning and remembered (no retry). Set
    ``PHONEDEBLUR_NO_GL=1`` to skip GL altogether. A GL context is bound to the thread
    that created it: called from any other thread this returns ``None`` (so ``"auto"``
    uses the CPU there; logged once); give such threads their own :class:`GLRectifier`.
    """
    global _default, _default_error, _default_thread, _warned_thread
    with _lock:
        if _default is not None:
            if threading.get_ident() == _default_thread:
                return _default
            if not _warned_thread:
                _warned_thread = True
                log.info("rolling shutter: the default GL context belongs to another thread; "
                         "using the CPU warp in this one")
            return None
        if _default_error is not None:
            return None
        if os.environ.get("PHONEDEBLUR_NO_GL", "") not in ("", "0"):
            _default_error = GLUnavailableError("GL disabled by PHONEDEBLUR_NO_GL")
            log.warning("rolling shutter: GL disabled by PHONEDEBLUR_NO_GL; using the CPU warp")
            return None
        r = GLRectifier()
        try:
            r.ctx
        except GLUnavailableError as e:
            _default_error = e
            log.warning("rolling shutter: no GL context (%s); using the CPU warp", e)
            return None
        _default = r
        _default_thread = threading.get_ident()
        return r


def release_default() -> None:
    """Release the module-level GL rectifier (and forget a remembered failure)."""
    global _default, _default_error, _default_thread
    with _lock:
        if _default is not None and threading.get_ident() == _default_thread:
            _default.release()
        elif _default is not None:
            log.warning("rolling shutter: release_default() from another thread; dropping the context "
                        "without releasing it")
        _default = None
        _default_error = None
        _default_thread = None


atexit.register(release_default)


def gl_available() -> bool:
    """Whether the default GL rectifier can be (or has been) created."""
    return default_gl_rectifier() is not None


def _check_image(image, frame: Frame) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValidationError(f"frame {frame.sequence}: image must be (H, W) or (H, W, 3), got {img.shape}")
    if img.shape[:2] != (frame.height, frame.width):
        raise ValidationError(f"frame {frame.sequence}: image is {img.shape[1]}x{img.shape[0]}, "
                              f"frame is {frame.width}x{frame.height}")
    if not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise ValidationError(f"frame {frame.sequence}: image dtype {img.dtype} is not numeric")
    return img


def rectify_frame(image: np.ndarray, track: OrientationTrack, K: np.ndarray, frame: Frame, *,
                  readout_ns: int, t_ref_ns: int | None = None, backend: str = "auto",
                  rectifier: GLRectifier | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Undo the rolling shutter of one frame: the view of a global-shutter camera at ``R(t_ref)``.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 or float32 (any real dtype is accepted)
        Pixels of ``frame`` (display-referred or linear: the warp is a resampling).
    track : OrientationTrack
        Camera orientation on the camera clock (``orientation_track(gyro, calibration, R_cam_imu)``).
    K : (3, 3)
        Intrinsics of the frame and of the output.
    frame : Frame
        Timing (``timestamp_ns``, ``exposure_ns``) and size of the image.
    readout_ns : int
        Rolling-shutter readout (first-row start to last-row start), usually the
        calibration's. ``0`` gives a pure rotation to ``t_ref``.
    t_ref_ns : int, optional
        Reference time, camera clock. Default ``frame.mid_exposure_ns(readout_ns)``.
    backend : {"auto", "gl", "cpu"}
        ``"auto"``: the default GL rectifier if a context can be made, else the CPU.
    rectifier : GLRectifier, optional
        Use this GL rectifier (and its context) instead of the module default.

    Returns
    -------
    rectified : (H, W[, 3]) float32
        Same units as ``image`` (uint8 in → values in [0, 255]); invalid pixels are 0.
    valid : (H, W) bool
        Output pixels whose source lies inside the image area.

    Raises
    ------
    GyroCoverageError
        The gyro does not cover the frame's rows or ``t_ref_ns``.
    GLUnavailableError
        ``backend="gl"`` and no GL context can be made.

    Notes
    -----
    Output pixel ``x_out`` ← source ``x_src ~ M(v_src) x_out`` with
    ``M(v) = K R(t(v))ᵀ R(t_ref) K⁻¹`` and ``t(v) = T + v/(H-1)·readout + exposure/2``;
    see :mod:`.geometry`. Both backends agree to < 0.5/255 mean absolute difference
    (``tests/test_rolling_shutter.py``).

    Examples
    --------
    >>> from phonedeblur.simulate import simulate_session, SimConfig
    >>> from phonedeblur.motion import orientation_track
    >>> s, _ = simulate_session("checker", SimConfig(width=96, height=64, n_frames=1, focal_px=90.0))
    >>> c = s.truth.calibration
    >>> track = orientation_track(s.truth.gyro, c, s.device.R_cam_imu)
    >>> f = s.frames[0]
    >>> out, valid = rectify_frame(f.image, track, s.camera_for(c).K, f, readout_ns=c.readout_ns,
    ...                            backend="cpu")
    >>> out.shape, out.dtype, valid.shape
    ((64, 96, 3), dtype('float32'), (64, 96))
    """
    if backend not in BACKENDS:
        raise ValidationError(f"rectify_frame: backend must be one of {BACKENDS}, got {backend!r}")
    img = _check_image(image, frame)
    t_ref = frame.mid_exposure_ns(readout_ns) if t_ref_ns is None else int(t_ref_ns)
    gl = None
    if backend == "gl":
        gl = rectifier or default_gl_rectifier()
        if gl is None:
            raise GLUnavailableError(f"frame {frame.sequence}: backend='gl' but {_default_error}")
    elif backend == "auto":
        gl = rectifier or default_gl_rectifier()
    if gl is not None:
        return gl.rectify(img, track, K, frame, readout_ns=readout_ns, t_ref_ns=t_ref)
    warp = row_warp(track, K, frame, cpu.table_rows(frame.height), readout_ns=readout_ns, t_ref_ns=t_ref)
    return cpu.rectify(img, warp)


# --------------------------------------------------------------------------- sessions
@dataclass
class RectifyReport:
    """What :func:`rectify_session` did.

    Attributes
    ----------
    backend : str
        ``"gl"`` or ``"cpu"`` (what actually ran).
    readout_ns : int
        Readout that was undone.
    masks : dict[int, (H, W) bool]
        Valid mask per rectified frame sequence.
    skipped : dict[int, str]
        Frames left out (sequence → reason, e.g. gyro does not cover them).
    """

    backend: str
    readout_ns: int
    masks: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)


def _to_dtype(img: np.ndarray, dtype) -> np.ndarray:
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.rint(img), info.min, info.max).astype(dtype)
    return img.astype(dtype)


def rectify_session(session: Session, *, calibration: Calibration | None = None,
                    gyro: GyroSeries | None = None, backend: str = "auto", frames=None,
                    job: Job | None = None) -> tuple[Session, RectifyReport]:
    """Rectify the frames of a session; the result is a global-shutter session.

    Parameters
    ----------
    session : Session
    calibration : Calibration, optional
        td, bias, focal and readout to use (default ``session.calibration``; pass
        ``session.truth.calibration`` for simulator truth).
    gyro : GyroSeries, optional
        Gyro to integrate (default ``session.gyro``; e.g. ``session.truth.gyro``).
    backend : {"auto", "gl", "cpu"}
        Each frame is rectified to its own reference, the centre row at mid-exposure
        (use :func:`rectify_frame` to bring frames to a common reference).
    frames : iterable of int, optional
        Frame indices to rectify (default all).
    job : Job, optional
        Progress ``("rectify", done, total)`` after each frame; cancellation is checked
        before each frame and raises :class:`~phonedeblur.errors.Cancelled` (nothing is
        returned: a partial session is never mistaken for the whole one).

    Returns
    -------
    session : Session
        Frames with rectified pixels (the input dtype, invalid pixels 0), ``readout_ns = 0``
        and ``timestamp_ns = t_ref - exposure/2`` (so ``mid_exposure_ns()`` is the reference);
        the calibration (and truth calibration) get ``readout_ns = 0``; gyro, camera,
        device and latent truth are kept. Blur stays as it was: each row was still exposed
        around its own time, which a global-shutter blur model approximates.
    report : RectifyReport
    """
    cal = calibration or session.calibration
    g = session.gyro if gyro is None else gyro
    track = orientation_track(g, cal, session.device.R_cam_imu)
    K = session.camera_for(cal).K
    want = range(len(session.frames)) if frames is None else list(frames)
    used = "cpu" if backend == "cpu" or (backend == "auto" and default_gl_rectifier() is None) else "gl"
    report = RectifyReport(backend=used, readout_ns=cal.readout_ns)
    out_frames = []
    total = len(want)
    job = as_job(job)
    for n, i in enumerate(want):
        job.check(f"while rectifying frame {n} of {total}")
        f = session.frames[i]
        t_ref = f.mid_exposure_ns(cal.readout_ns)
        try:
            img, valid = rectify_frame(f.image, track, K, f, readout_ns=cal.readout_ns, t_ref_ns=t_ref,
                                       backend=used)
        except GyroCoverageError as e:
            log.warning("rectify_session: skipping frame %d (index %d): %s", f.sequence, i, e)
            report.skipped[f.sequence] = str(e)
            continue
        out_frames.append(Frame(_to_dtype(img, f.image.dtype), f.sequence,
                                t_ref - f.exposure_ns // 2, f.exposure_ns, 0))
        report.masks[f.sequence] = valid
        job.progress("rectify", n + 1, total)
    out_frames.sort(key=lambda fr: fr.timestamp_ns)
    truth = session.truth
    if truth is not None:
        truth = replace(truth, calibration=replace(truth.calibration, readout_ns=0))
    meta = dict(session.metadata)
    meta["rectified"] = f"rolling shutter undone: readout {cal.readout_ns} ns, {cal.source} calibration, {used}"
    out = replace(session, frames=tuple(out_frames), calibration=replace(cal, readout_ns=0),
                  truth=truth, metadata=meta)
    return out, report
