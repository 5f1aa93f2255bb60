"""A plain-data summary of a recording: topics, counts, rates, durations, calibration."""

from __future__ import annotations

import numpy as np

from .model import Session
from .recording import ReadReport


def _rate(times_ns: np.ndarray) -> float:
    return float(1e9 / np.median(np.diff(times_ns))) if len(times_ns) > 1 else 0.0


def _frames(frames) -> dict:
    """Count, rate, span, drops, exposures, readouts and JPEG qualities of frames (or their records)."""
    ft = np.array([f.timestamp_ns for f in frames], dtype=np.int64)
    seqs = np.array([f.sequence for f in frames])
    return {
        "count": len(frames),
        "rate_hz": _rate(ft),
        "duration_s": float((ft[-1] - ft[0]) * 1e-9) if ft.size > 1 else 0.0,
        "first_s": float(ft[0] * 1e-9) if ft.size else None,
        "dropped": int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0,
        "exposure_ms": sorted({round(f.exposure_ns * 1e-6, 3) for f in frames})[:8],
        "readout_ms": sorted({round(f.readout_ns * 1e-6, 3) for f in frames})[:8],
        "jpeg_quality": sorted({f.jpeg_quality for f in frames if f.jpeg_quality is not None})[:8],
    }


def _cameras(session: Session, report: ReadReport) -> list:
    """The further cameras (format 1.1): name, intrinsics, extrinsics, calibration, frames."""
    out = []
    for c in session.cameras:
        frames = report.camera_frames.get(c.name) or c.frames
        out.append({"name": c.name, "width": c.camera.width, "height": c.camera.height, "K": c.camera.K.tolist(),
                    "R_main_cam": c.R_main_cam.tolist(), "t_main_cam_m": c.t_main_cam_m.tolist(),
                    "calibration": c.calibration.as_dict(), "frames": _frames(frames),
                    "truth_latent_images": len(c.truth_latent), "truth_depth_maps": len(c.truth_depth_m)})
    return out


def summarize(session: Session, report: ReadReport) -> dict:
    """Everything ``phonedeblur info`` shows, as JSON-ready plain data (times in s, rates Hz).

    Frames are described from ``report.frames`` (their metadata and image headers), so a
    session read with ``read_session(..., decode=False)`` (no image decoded) suffices."""
    frames = report.frames if report.frames or not session.frames else session.frames
    gt = session.gyro.timestamps_ns
    gyro_gaps = []
    if len(gt) > 1:
        d = np.diff(gt)
        big = np.flatnonzero(d > 4 * np.median(d))
        gyro_gaps = [{"start_s": float(gt[i] * 1e-9), "length_ms": float(d[i] * 1e-6)} for i in big[:20]]
    c = session.calibration
    out = {
        "path": report.path,
        "format_version": session.metadata.get("format_version", "?"),
        "writer": session.metadata.get("writer", report.library),
        "truncated": report.truncated,
        "problems": list(report.problems),
        "problem_counts": dict(report.problem_counts),
        "topics": dict(sorted(report.counts.items())),
        "ignored_topics": dict(report.ignored_topics),
        "device": {"model": session.device.model, "clock_source": session.device.clock_source,
                   "R_cam_imu": session.device.R_cam_imu.tolist()},
        "camera": {"width": session.camera.width, "height": session.camera.height,
                   "K": session.camera.K.tolist(),
                   "distortion": None if session.camera.distortion is None else session.camera.distortion.tolist()},
        "frames": _frames(frames),
        "gyro": {
            "count": len(session.gyro),
            "rate_hz": _rate(gt),
            "duration_s": float((gt[-1] - gt[0]) * 1e-9) if len(gt) > 1 else 0.0,
            "first_s": float(gt[0] * 1e-9) if len(gt) else None,
            "gaps": gyro_gaps,
            "rms_rad_s": np.sqrt(np.mean(session.gyro.omega_rad_s**2, axis=0)).tolist() if len(gt) else None,
        },
        "calibration": c.as_dict(),
        "ground_truth": None,
        "cameras": _cameras(session, report),
    }
    if session.truth is not None:
        t = session.truth.calibration
        truth = {k: v for k, v in t.as_dict().items() if k not in ("source", "std")}
        out["ground_truth"] = {**truth, "latent_images": max(len(session.truth.latent), report.latent_images),
                               "truth_gyro_samples": 0 if session.truth.gyro is None else len(session.truth.gyro)}
    return out


__all__ = ["summarize"]
