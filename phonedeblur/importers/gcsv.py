"""Gyroflow ``.gcsv`` gyro logs beside their video (docs.gyroflow.xyz, "GCSV format").

A ``.gcsv`` starts with ``GYROFLOW IMU LOG`` (or ``CAMERA IMU LOG``), then ``key,value``
header lines (``version``, ``id``, ``orientation``, optional ``vendor``,
``videofilename``, ``frame_readout_time`` ms, ``frame_readout_direction``, ``tscale``,
``gscale``, ``ascale``...), then the column line ``t,gx,gy,gz[,ax,ay,az...]`` and integer or
decimal samples. Time is ``t · tscale`` seconds; rate is ``g · gscale`` rad/s.

``orientation`` is three letters from ``XYZ`` (lower case: negated): letter ``i`` is the
raw axis that becomes Gyroflow's camera axis ``i`` (``YxZ``: x = raw y, y = -raw x,
z = raw z). Gyroflow's camera axes are taken as x right, y up, z backwards (out of the
lens towards the user), so ``R_cam_imu = diag(1, -1, -1) · M(orientation)`` in OpenCV
axes — an interpretation of the documentation, recorded as assumed; ``axis_map``
overrides it.

Frames are the video's (presentation time = frame time, on the log's clock: ``td_ms``
default 0, assumed). ``frame_readout_time`` gives the readout ("recorder");
``frame_readout_direction`` 0..3 (top→bottom, bottom→top, left→right, right→left)
rotates the frames so that it runs top to bottom. Exposure and intrinsics are not in a
gcsv: ``exposure_ms`` (default 10) and ``focal_px`` (default ``max(W, H)``) are assumed.
"""

from __future__ import annotations

from decimal import Decimal
from pathlib import Path

import numpy as np

from ..errors import ImportFormatError
from ..model import Calibration, CameraModel, DeviceInfo
from ._common import (
    FrameSpec,
    Imported,
    base_metadata,
    check_rotation,
    format_axis_map,
    frames_from_specs,
    make_gyro,
    parse_axis_map,
    readout_rotation,
    rotate_camera,
    rotation_camera_frame,
    to_ns,
    video_images,
    video_info,
)

MAGIC = ("GYROFLOW IMU LOG", "CAMERA IMU LOG")
READOUT_DIRECTIONS = {0: "top-bottom", 1: "bottom-top", 2: "left-right", 3: "right-left"}
#: Gyroflow camera axes (x right, y up, z backwards) → OpenCV camera axes.
R_CV_GYROFLOW = np.diag([1.0, -1.0, -1.0])


def orientation_matrix(s: str, where: str) -> np.ndarray:
    """``M`` with ``ω_gyroflow = M · ω_raw`` from an orientation string such as ``YxZ``."""
    if len(s) != 3 or sorted(s.lower()) != ["x", "y", "z"]:
        raise ImportFormatError(f"{where}: orientation {s!r} must be a permutation of X, Y, Z (lower case negates)")
    M = np.zeros((3, 3))
    for i, c in enumerate(s):
        M[i, "xyz".index(c.lower())] = -1.0 if c.islower() else 1.0
    return M


def parse_gcsv(path: Path) -> tuple[dict, list[str], list[tuple[int, list[str]]]]:
    """``(header dict, column names, [(line number, fields)])`` of a gcsv file."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise ImportFormatError(f"{path}: not a text file (byte {e.start} is not UTF-8)") from None
    if not lines or lines[0].strip() not in MAGIC:
        raise ImportFormatError(f"{path}:1: not a gcsv file (first line must be {MAGIC[0]!r} or {MAGIC[1]!r})")
    header, cols, rows = {}, None, []
    for n, raw in enumerate(lines[1:], 2):
        s = raw.strip()
        if not s:
            continue
        fields = [f.strip() for f in s.split(",")]
        if cols is None:
            if fields[0] == "t":
                cols = fields
                continue
            if len(fields) < 2:
                raise ImportFormatError(f"{path}:{n}: header line is not key,value: {s[:80]!r}")
            header[fields[0]] = (",".join(fields[1:]), n)
            continue
        if len(fields) < len(cols):
            raise ImportFormatError(f"{path}:{n}: {len(fields)} fields, the column line has {len(cols)}")
        rows.append((n, fields))
    if cols is None:
        raise ImportFormatError(f"{path}: no column line starting with 't,' after the header")
    for key in ("tscale", "gscale", "orientation"):
        if key not in header:
            raise ImportFormatError(f"{path}: header has no {key!r} line")
    return header, cols, rows


def _files(src: Path) -> tuple[Path, Path]:
    src = Path(src)
    if src.is_dir():
        logs = sorted(src.glob("*.gcsv"))
        if len(logs) != 1:
            raise ImportFormatError(f"{src}: expected one .gcsv, found {len(logs)}")
        src = logs[0]
    if src.suffix.lower() != ".gcsv":
        g = src.with_suffix(".gcsv")
        if not g.is_file():
            raise ImportFormatError(f"{src}: no sidecar {g.name}")
        return src, g
    return None, src


def _inside(g_path: Path, name: str) -> Path:
    """The file a log's ``videofilename`` names, which must lie in the log's own folder (an
    absolute path, ``..`` or a link leading out would let a shared .gcsv make ``import``
    read any video on the disk); the user can still pass any video explicitly."""
    folder = g_path.parent.resolve()
    cand = (g_path.parent / name).resolve()
    if Path(name).is_absolute() or not cand.is_relative_to(folder) or cand == folder:
        raise ImportFormatError(
            f"{g_path}: videofilename {name!r} points outside the recording's folder {g_path.parent}; "
            f"pass the video explicitly to use it (`phonedeblur import ... --set video=PATH`, video=PATH in Python)")
    return cand


def detect(path: str | Path) -> bool:
    try:
        _, g = _files(Path(path))
    except ImportFormatError:
        return False
    with open(g, "rb") as fh:
        head = fh.read(20).decode("utf-8", "replace")
    return any(head.startswith(m) for m in MAGIC)


def load(src: str | Path, *, video: str | None = None, exposure_ms: float = 10.0, focal_px: float | None = None,
         td_ms: float = 0.0, axis_map: str | None = None, readout_ms: float | None = None) -> Imported:
    """Import a gcsv log and its video (see the module docstring)."""
    vid, g_path = _files(Path(src))
    header, cols, rows = parse_gcsv(g_path)
    meta = base_metadata("gcsv", Path(src), **{"import.gcsv": g_path.name,
                                                "import.gcsv_version": header.get("version", ("?", 0))[0],
                                                "import.gcsv_id": header.get("id", ("?", 0))[0]})
    if video:
        vid = Path(video) if Path(video).is_absolute() else g_path.parent / video  # the user's choice: any path
        if not vid.is_file():
            raise ImportFormatError(f"video {video}: no such file (looked for {vid})")
    elif vid is None:
        name = header.get("videofilename", (None, 0))[0]
        cand = [_inside(g_path, name)] if name else []
        cand += [g_path.with_suffix(e) for e in (".mp4", ".MP4", ".mov", ".MOV")]
        vid = next((c for c in cand if c.is_file()), None)
        if vid is None:
            raise ImportFormatError(f"{g_path}: no video beside it ({', '.join(c.name for c in cand)})")
    meta["import.video"] = vid.name

    def num(key):
        v, n = header[key]
        try:
            return Decimal(v)
        except Exception:
            raise ImportFormatError(f"{g_path}:{n}: {key} is not a number: {v!r}") from None

    tscale, gscale = num("tscale"), float(num("gscale"))
    try:
        ct, cg = cols.index("t"), [cols.index(c) for c in ("gx", "gy", "gz")]
    except ValueError:
        raise ImportFormatError(f"{g_path}: the column line {cols} lacks t, gx, gy or gz") from None
    t, w = [], []
    for n, f in rows:
        t.append(to_ns(Decimal(f[ct]) * tscale if _isnum(f[ct]) else f[ct], "s", f"{g_path}:{n}: t"))
        try:
            w.append([float(f[c]) * gscale for c in cg])
        except ValueError:
            raise ImportFormatError(f"{g_path}:{n}: gx, gy, gz are not numbers: {f[cg[0]:cg[-1] + 1]}") from None
    gyro = make_gyro(t, w, str(g_path), [n for n, _ in rows], meta)

    ori, ori_line = header["orientation"]
    if axis_map:
        R_stored = parse_axis_map(axis_map, "axis_map")
        r_src = f"given: axis_map {axis_map}"
    else:
        R_stored = check_rotation(R_CV_GYROFLOW @ orientation_matrix(ori, f"{g_path}:{ori_line}"),
                                  f"{g_path}:{ori_line}: orientation {ori!r}")
        r_src = f"assumed: orientation {ori!r} read as Gyroflow camera axes x right, y up, z back"
    direction = 0
    if "frame_readout_direction" in header:
        v, n = header["frame_readout_direction"]
        if not v.strip().isdigit() or int(v) not in READOUT_DIRECTIONS:
            raise ImportFormatError(f"{g_path}:{n}: frame_readout_direction {v!r} is not 0..3")
        direction = int(v)
    rotation = readout_rotation(READOUT_DIRECTIONS[direction])
    R = rotation_camera_frame(rotation) @ R_stored
    if "frame_readout_time" in header:
        readout_ns = int(round(float(num("frame_readout_time")) * 1e6))
        ro_src = f"recorder: frame_readout_time {header['frame_readout_time'][0]} ms"
    else:
        readout_ns = int(round((readout_ms or 0.0) * 1e6))
        ro_src = f"assumed: {readout_ms or 0.0} ms"

    info = video_info(vid)
    pts = info["pts_ns"]
    exposure_ns = int(round(exposure_ms * 1e6))
    if exposure_ns <= 0:
        raise ImportFormatError(f"exposure_ms must be > 0, got {exposure_ms}")
    # MCAP times are unsigned: a log that starts before the video moves both clocks forward
    first = min(int(pts[0]) if len(pts) else 0, int(gyro.timestamps_ns[0]))
    shift = 0 if first >= 0 else -(first // 1_000_000_000) * 1_000_000_000
    if shift:
        gyro = type(gyro)(gyro.timestamps_ns + shift, gyro.omega_rad_s)
        meta["import.time_shift_ns"] = f"{shift} (added to video and gcsv times so none is negative)"
    frames = frames_from_specs(FrameSpec(sequence=i, timestamp_ns=int(p) + shift, exposure_ns=exposure_ns,
                                         readout_ns=readout_ns, source_index=i) for i, p in enumerate(pts))
    W, H = info["width"], info["height"]
    f = float(focal_px) if focal_px else float(max(W, H))
    camera = rotate_camera(CameraModel.from_focal(f, W, H), rotation)
    device = DeviceInfo(model=f"gcsv {header.get('vendor', ('unknown', 0))[0]} {header.get('id', ('', 0))[0]}".strip(),
                        R_cam_imu=R, clock_source="gcsv t (video-relative, assumed)")
    calibration = Calibration(td_ns=int(round(td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              source="assumed")
    meta.update({
        "provenance.timestamps": f"assumed: video presentation times ({info['pts_source']}) as start of exposure, "
                                 f"gcsv t on the same clock",
        "provenance.frame_mapping": "recorder: one frame per decoded video frame",
        "provenance.exposure": f"assumed: {exposure_ms} ms (not in a gcsv)",
        "provenance.readout": ro_src,
        "provenance.readout_direction": f"{'recorder' if 'frame_readout_direction' in header else 'assumed'}: "
                                        f"{READOUT_DIRECTIONS[direction]}, frames rotated '{rotation}'",
        "provenance.focal_px": f"given: {f:g} px" if focal_px else f"assumed: {f:g} px (max(W, H))",
        "provenance.distortion": "assumed: none (a gcsv log carries no lens model)",
        "provenance.td": f"assumed: {td_ms} ms",
        "provenance.bias": "assumed: 0",
        "provenance.R_cam_imu": f"{r_src}: {format_axis_map(R)}",
        "provenance.gyro": f"recorder: {g_path.name} gx, gy, gz × gscale {gscale:g} (rad/s), t × tscale {tscale} s",
    })
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=video_images(vid, rotation), metadata=meta)


def _isnum(s: str) -> bool:
    try:
        Decimal(s)
        return True
    except Exception:
        return False


__all__ = [
    "MAGIC", "READOUT_DIRECTIONS", "R_CV_GYROFLOW", "detect", "load", "orientation_matrix", "parse_gcsv"
]
