"""MARS logger recordings (github.com/OSUPCVLab/mobile-ar-sensor-logger, Android).

A recording folder holds ``movie.mp4``, ``movie_metadata.csv`` (per frame: SENSOR_TIMESTAMP
ns, fx, fy px, frame number, exposure ns, frame duration ns, frame readout ns
(ROLLING_SHUTTER_SKEW), ISO, ...), ``frame_timestamps.txt`` (frame ns, Unix ns),
``gyro_accel.csv`` (ns, gx, gy, gz rad/s, ax, ay, az m/s², ...) and ``edge_epochs.txt``
(the camera timestamp source and the two clocks at start and end). Columns are found by
their header names, so extra or reordered columns are fine.

Without ``movie_metadata.csv`` the frame times come from ``frame_timestamps.txt`` and
exposure, readout and focal length are assumed (options).

Frames: the video is stored upright (portrait); the sensor reads out along its own rows,
so the video is rotated back by ``sensor_orientation_deg`` (default 90, the usual rear
camera, assumed: MARS does not log it) to make the readout run top to bottom. Gyro axes
are Android's device axes; ``R_cam_imu`` is that of an upright rear camera,
``diag(1, -1, -1)``, followed by the same image rotation.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import ImportFormatError
from ..model import Calibration, CameraModel, DeviceInfo
from ._common import (
    FrameSpec,
    Imported,
    base_metadata,
    field_float,
    field_ns,
    format_axis_map,
    frames_from_specs,
    make_gyro,
    read_rows,
    repeated_video_frames,
    android_orientation,
    rotate_camera,
    video_images,
    video_info,
)

log = logging.getLogger(__name__)


def detect(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / "gyro_accel.csv").is_file() and (
        (p / "movie_metadata.csv").is_file() or (p / "frame_timestamps.txt").is_file()) and any(p.glob("*.mp4"))


def _col(header: list[str] | None, path: Path, *prefixes: str, required: bool = True) -> int | None:
    if header is None:
        raise ImportFormatError(f"{path}: no header line (MARS files start with one)")
    for i, h in enumerate(header):
        hl = h.strip().lower()
        if any(hl.startswith(p.lower()) for p in prefixes):
            return i
    if required:
        raise ImportFormatError(f"{path}: no column named {prefixes[0]!r} in the header {header}")
    return None


def _clock_source(path: Path) -> str:
    if not path.is_file():
        return "unknown"
    first = path.read_text(encoding="utf-8", errors="replace").splitlines()[:1]
    if first and "SENSOR_INFO_TIMESTAMP_SOURCE_REALTIME" in first[0]:
        return "REALTIME"
    return "unknown"


def load(src: str | Path, *, video: str | None = None, video_offset: int | None = None,
         rotate: str = "auto", sensor_orientation_deg: int = 90, td_ms: float = 0.0,
         exposure_ms: float | None = None, readout_ms: float | None = None,
         focal_px: float | None = None) -> Imported:
    """Import a MARS logger folder (see the module docstring).

    ``exposure_ms``, ``readout_ms``, ``focal_px`` are used only where ``movie_metadata.csv``
    does not give them (then "assumed").
    """
    root = Path(src)
    if not root.is_dir():
        raise ImportFormatError(f"{root}: not a folder (MARS records into a folder)")
    vids = [root / video] if video else sorted(root.glob("*.mp4"))
    if len(vids) != 1 or not vids[0].is_file():
        raise ImportFormatError(f"{root}: expected one video (*.mp4), found {len(vids)}: pass video=NAME")
    video_path = vids[0]
    meta = base_metadata("mars", root, **{"import.video": video_path.name})

    # --- frames
    md_path = root / "movie_metadata.csv"
    rows_meta = []
    if md_path.is_file():
        head, rows = read_rows(md_path, header="yes", delimiter=",")
        c_t = _col(head, md_path, "Timestamp")
        c_fx, c_fy = _col(head, md_path, "fx", required=False), _col(head, md_path, "fy", required=False)
        c_n = _col(head, md_path, "Frame No", required=False)
        c_e = _col(head, md_path, "Exposure time", required=False)
        c_r = _col(head, md_path, "Frame readout time", required=False)
        for r in rows:
            rows_meta.append({
                "t": field_ns(md_path, r, c_t, "ns", "Timestamp"),
                "n": int(field_float(md_path, r, c_n, "Frame No.")) if c_n is not None else None,
                "exp": int(field_float(md_path, r, c_e, "Exposure time")) if c_e is not None else None,
                "ro": int(field_float(md_path, r, c_r, "Frame readout time")) if c_r is not None else None,
                "fx": field_float(md_path, r, c_fx, "fx") if c_fx is not None else None,
                "fy": field_float(md_path, r, c_fy, "fy") if c_fy is not None else None,
                "line": r.line})
        table = md_path.name
    else:
        ft_path = root / "frame_timestamps.txt"
        head, rows = read_rows(ft_path, header="auto")
        rows_meta = [{"t": field_ns(ft_path, r, 0, "ns", "Frame timestamp"), "n": None, "exp": None, "ro": None,
                      "fx": None, "fy": None, "line": r.line} for r in rows]
        table = ft_path.name
    if not rows_meta:
        raise ImportFormatError(f"{root / table}: no frame rows")
    rows_meta.sort(key=lambda m: m["t"])

    info = video_info(video_path)
    n_v, n_m = info["count"], len(rows_meta)
    if video_offset is not None:
        vidx = [k + video_offset for k in range(n_m)]
        mapping = f"given: video index = row + {video_offset}"
    elif n_v == n_m:
        vidx, mapping = list(range(n_m)), "measured: one to one (equal counts of video frames and rows)"
    elif n_v > n_m:
        rep = set(repeated_video_frames(video_path, n_v - n_m))
        vidx = [v for v in range(n_v) if v not in rep]
        mapping = f"measured: video frames {sorted(rep)} repeat their predecessor and were dropped"
    else:
        raise ImportFormatError(f"{video_path}: {n_v} video frames but {table} has {n_m} rows: pass video_offset")

    def measured(key):
        vals = [m[key] for m in rows_meta if m[key] is not None]
        return vals if len(vals) == n_m else None

    exps, ros = measured("exp"), measured("ro")
    if exps is None and exposure_ms is None:
        raise ImportFormatError(f"{root}: no exposure times ({table}); pass exposure_ms")
    readout_default = int(round((readout_ms or 0.0) * 1e6))
    specs = []
    for k, m in enumerate(rows_meta):
        if not 0 <= vidx[k] < n_v:
            continue
        exp = m["exp"] if exps is not None else int(round(exposure_ms * 1e6))
        if exp <= 0:
            raise ImportFormatError(f"{root / table}:{m['line']}: exposure {exp} ns")
        ro = m["ro"] if ros is not None else readout_default
        specs.append(FrameSpec(sequence=m["n"] if m["n"] is not None else k, timestamp_ns=m["t"], exposure_ns=exp,
                               readout_ns=max(int(ro), 0), source_index=vidx[k]))
    frames = frames_from_specs(specs)
    readout_ns = int(np.median([s.readout_ns for s in frames]))

    # --- gyro
    g_path = root / "gyro_accel.csv"
    head, grows = read_rows(g_path, header="yes", delimiter=",")
    c_t = _col(head, g_path, "Timestamp")
    c_g = [_col(head, g_path, n) for n in ("gx", "gy", "gz")]
    t = [field_ns(g_path, r, c_t, "ns", "Timestamp") for r in grows]
    w = np.array([[field_float(g_path, r, c, n) for c, n in zip(c_g, ("gx", "gy", "gz"))] for r in grows])
    gyro = make_gyro(t, w, str(g_path), [r.line for r in grows], meta)

    # --- camera, orientation
    W, H = info["width"], info["height"]
    so = int(sensor_orientation_deg) % 360
    rotation, R = android_orientation(W, H, so, rotate)
    fxs, fys = measured("fx"), measured("fy")
    if fxs is not None and fys is not None:
        fx, fy = float(np.median(fxs)), float(np.median(fys))
        meta["provenance.focal_px"] = f"recorder: {table} fx, fy (median {fx:g}, {fy:g}); principal point assumed at the centre"
        focal_measured = True
    else:
        fx = fy = float(focal_px) if focal_px else float(max(W, H))
        meta["provenance.focal_px"] = f"given: {fx:g} px" if focal_px else f"assumed: {fx:g} px (max(W, H))"
        focal_measured = False
    # fx/fy from the sensor's intrinsics are along the sensor axes; the stored video is rotated.
    if rotation in ("cw", "ccw"):
        fx, fy = fy, fx
    stored = CameraModel(K=[[fx, 0, (W - 1) / 2], [0, fy, (H - 1) / 2], [0, 0, 1]], width=W, height=H)
    camera = rotate_camera(stored, rotation)
    clock = _clock_source(root / "edge_epochs.txt")
    device = DeviceInfo(model="MARS logger (Android)", R_cam_imu=R, clock_source=clock)
    calibration = Calibration(td_ns=int(round(td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              source="recorder" if (focal_measured and ros is not None) else "assumed")
    meta.update({
        "provenance.timestamps": f"recorder: {table} Timestamp (SENSOR_TIMESTAMP: start of exposure of the top row)",
        "provenance.frame_mapping": mapping,
        "provenance.exposure": f"recorder: {table} Exposure time" if exps is not None else f"assumed: {exposure_ms} ms",
        "provenance.readout": (f"recorder: {table} Frame readout time, median {readout_ns / 1e6:.3f} ms" if ros is not None
                               else f"assumed: {readout_default / 1e6} ms"),
        "provenance.readout_direction": f"assumed: sensor rows, sensor_orientation {so} deg, video rotated '{rotation}'",
        "provenance.td": f"assumed: {td_ms} ms (camera timestamp source {clock} per edge_epochs.txt)",
        "provenance.bias": "assumed: 0 (calibrated gyroscope)",
        "provenance.R_cam_imu": f"assumed: Android device axes, rear camera, then the image rotation: {format_axis_map(R)}",
        "provenance.distortion": "assumed: none (MARS logs no lens distortion)",
        "provenance.gyro": "recorder: gyro_accel.csv gx, gy, gz (rad/s)",
    })
    if (root / "edge_epochs.txt").is_file():
        meta["import.edge_epochs"] = " | ".join(
            ln.strip() for ln in (root / "edge_epochs.txt").read_text(errors="replace").splitlines()
            if ln.strip() and not ln.startswith("#"))
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=video_images(video_path, rotation), metadata=meta)


__all__ = ["detect", "load"]
