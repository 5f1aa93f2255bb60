"""OpenCamera-Sensors recordings (github.com/MobileRoboticsSkoltech/OpenCamera-Sensors).

The app saves ``VID_<date>.mp4`` and, in a folder named after the video (or beside it):

* ``<video_name>gyro.csv``: ``X, Y, Z, timestamp`` per line — rad/s in Android's device
  axes, ns (SensorEvent.timestamp);
* ``<video_name>accel.csv``: the same for the accelerometer (not imported);
* ``<video_name>timestamps.csv`` (``_timestamps.csv`` in some versions): one frame
  timestamp in ns per line (SENSOR_TIMESTAMP, start of exposure of the top row), in
  video frame order.

With SENSOR_INFO_TIMESTAMP_SOURCE_REALTIME both are on one clock (``td_ms`` default 0,
assumed). The app logs neither exposure, readout nor intrinsics: ``exposure_ms`` (default
10), ``readout_ms`` (default 0) and ``focal_px`` (default ``max(W, H)``) are assumed.
Frames are rotated to the sensor orientation (``sensor_orientation_deg``, default 90) as
described in :func:`~phonedeblur.importers._common.android_orientation`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ImportFormatError
from ..model import Calibration, CameraModel, DeviceInfo
from ._common import (
    FrameSpec,
    Imported,
    android_orientation,
    base_metadata,
    field_float,
    field_ns,
    format_axis_map,
    frames_from_specs,
    make_gyro,
    read_rows,
    rotate_camera,
    video_images,
    video_info,
)


def _find(src: Path):
    """``(video, gyro csv, timestamps csv)`` of a recording folder or its video."""
    src = Path(src)
    if src.is_file() and src.suffix.lower() == ".mp4":
        video, dirs = src, [src.parent / src.stem, src.parent]
    elif src.is_dir():
        vids = sorted(p for p in src.iterdir() if p.suffix.lower() == ".mp4")
        if len(vids) != 1:
            raise ImportFormatError(f"{src}: expected one video (*.mp4), found {len(vids)}")
        video, dirs = vids[0], [src, src / vids[0].stem]
    else:
        raise ImportFormatError(f"{src}: not an OpenCamera-Sensors video or folder")
    gyro = ts = None
    for d in dirs:
        if d.is_dir():
            gyro = gyro or next(iter(sorted(d.glob("*gyro.csv"))), None)
            ts = ts or next(iter(sorted(d.glob("*timestamps.csv"))), None)
    if gyro is None or ts is None:
        raise ImportFormatError(f"{src}: OpenCamera-Sensors needs *gyro.csv and *timestamps.csv beside the video "
                                f"(found gyro: {gyro}, timestamps: {ts})")
    return video, gyro, ts


def detect(path: str | Path) -> bool:
    try:
        _find(Path(path))
        return True
    except ImportFormatError:
        return False


def load(src: str | Path, *, sensor_orientation_deg: int = 90, rotate: str = "auto", exposure_ms: float = 10.0,
         readout_ms: float = 0.0, focal_px: float | None = None, td_ms: float = 0.0) -> Imported:
    """Import an OpenCamera-Sensors recording (see the module docstring)."""
    video, g_path, ts_path = _find(Path(src))
    meta = base_metadata("opencamera", Path(src), **{"import.video": video.name, "import.gyro_file": g_path.name,
                                                      "import.timestamps_file": ts_path.name})
    _, rows = read_rows(ts_path, header="auto")
    t_frames = [field_ns(ts_path, r, 0, "ns", "frame timestamp") for r in rows]
    info = video_info(video)
    if info["count"] != len(t_frames):
        raise ImportFormatError(f"{video}: {info['count']} video frames but {ts_path.name} has {len(t_frames)} "
                                f"timestamps")
    exposure_ns, readout_ns = int(round(exposure_ms * 1e6)), int(round(readout_ms * 1e6))
    if exposure_ns <= 0:
        raise ImportFormatError(f"exposure_ms must be > 0, got {exposure_ms}")
    frames = frames_from_specs(FrameSpec(sequence=i, timestamp_ns=t, exposure_ns=exposure_ns,
                                         readout_ns=readout_ns, source_index=i) for i, t in enumerate(t_frames))
    _, grows = read_rows(g_path, header="auto", min_fields=4)
    t = [field_ns(g_path, r, 3, "ns", "timestamp") for r in grows]
    w = np.array([[field_float(g_path, r, c, n) for c, n in ((0, "X"), (1, "Y"), (2, "Z"))] for r in grows])
    gyro = make_gyro(t, w, str(g_path), [r.line for r in grows], meta)
    W, H = info["width"], info["height"]
    rotation, R = android_orientation(W, H, sensor_orientation_deg, rotate)
    f = float(focal_px) if focal_px else float(max(W, H))
    camera = rotate_camera(CameraModel.from_focal(f, W, H), rotation)
    device = DeviceInfo(model="OpenCamera-Sensors (Android)", R_cam_imu=R, clock_source="unknown")
    calibration = Calibration(td_ns=int(round(td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              source="assumed")
    meta.update({
        "provenance.timestamps": f"recorder: {ts_path.name} (SENSOR_TIMESTAMP, start of exposure of the top row)",
        "provenance.frame_mapping": "assumed: one to one, in video order",
        "provenance.exposure": f"assumed: {exposure_ms} ms (not logged by the app)",
        "provenance.readout": f"assumed: {readout_ms} ms (not logged by the app)",
        "provenance.readout_direction": f"assumed: sensor rows, sensor_orientation {sensor_orientation_deg} deg, "
                                        f"video rotated '{rotation}'",
        "provenance.focal_px": f"assumed: {f:g} px" + ("" if focal_px else " (max(W, H))"),
        "provenance.distortion": "assumed: none (not logged by the app)",
        "provenance.td": f"assumed: {td_ms} ms",
        "provenance.bias": "assumed: 0",
        "provenance.R_cam_imu": f"assumed: Android device axes, rear camera: {format_axis_map(R)}",
        "provenance.gyro": f"recorder: {g_path.name} X, Y, Z (rad/s), timestamp (ns)",
    })
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=video_images(video, rotation), metadata=meta)


__all__ = ["detect", "load"]
