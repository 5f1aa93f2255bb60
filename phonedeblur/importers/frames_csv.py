"""A folder of frame images + a frame-timestamp table + a gyro table ("frames + CSV").

The generic importer takes options for the file names, columns, units, the meaning of
the frame timestamps, the frame-number ↔ timestamp-row mapping and the IMU → camera axis
map. The preset ``cc9`` fills them in for the dump of
github.com/lhaippp/gyro-video-stabilization (folder ``20200109_145447/``):

* ``framestamp.txt``: one frame time per line, seconds (``%.18e``), camera clock;
* ``gyro.txt``: ``wx,wy,wz,t`` per line, rad/s and seconds on the frame clock (~412 Hz);
* ``gyro_dump.txt`` (optional): the logger's raw dump; its ``SOF <µs>, frameNum :<n> exp
  time <s>`` lines give each frame's exposure (measured by the recorder);
* ``frames/RE_frame-<n>.jpg``: frame ``n``.

Frame ``n`` belongs to line ``n`` of ``framestamp.txt`` (1-based), which is frameNum
``n`` of the dump. Upstream does not say whether it is ``n`` or ``n-1``; we established
it from the data: the global image shift between consecutive frames (phase correlation)
regressed on the gyro rotation integrated between their timestamps fits best with this
mapping (r = 0.94 on both image axes, against 0.84/0.79 for ``n+1`` and 0.59/0.30 for
``n-1``; see ``docs/importers.md``). The same fit gives the axis map: image u moves with
+gyro x and image v with -gyro y, i.e. ``ω_cam = (-ω_y, -ω_x, -ω_z)`` (``"-y,-x,-z"``,
the z sign from det = +1). Readout (33.312 ms) and intrinsics (fx 573.85, fy 575.04,
cx 406.01, cy 309.01 at 800×600) are the upstream project's assumptions.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import ImportFormatError
from ..model import Calibration, CameraModel, DeviceInfo
from ._common import (
    FrameSpec,
    Imported,
    RATE_UNITS,
    base_metadata,
    decode_jpeg_file,
    field_float,
    field_ns,
    file_images,
    format_axis_map,
    frames_from_specs,
    make_gyro,
    parse_axis_map,
    read_rows,
    to_ns,
    to_top_row_start,
)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class FramesCsvOptions:
    """Options of the frames-folder + CSV importer (paths relative to the source folder).

    Attributes
    ----------
    frames : str
        Glob of the frame images.
    frame_number_regex : str
        Regex whose first group is the frame number in a file name (default: its last integer).
    timestamps : str
        Frame-timestamp table; ``timestamp_column`` in ``timestamp_unit``.
    first_row_frame_number : int
        Frame number of the first data row of the timestamp table: frame ``n`` has row
        ``n - first_row_frame_number`` (0-based).
    timestamp_ref : {"start", "mid", "end"}
        What a frame time marks: start of exposure of the top row (Android
        SENSOR_TIMESTAMP), middle of the exposure of the centre row, or end of the last row.
    exposure_column : int or None
        Per-frame exposure in the timestamp table, in ``exposure_unit``.
    exposure_ms : float or None
        Constant exposure when no column gives it (then "assumed").
    gyro : str
        Gyro table; ``gyro_columns`` = indices of (t, wx, wy, wz).
    gyro_type_column : int or None
        For a log that mixes sensors in one table (Android sensor dumps: one row per event
        with the sensor type in a column), the column of the type; only rows whose type is
        ``gyro_type`` are read (others may have any number of fields).
    gyro_type : str
        The gyroscope's type value: ``"4"``, Android's ``Sensor.TYPE_GYROSCOPE`` (``"16"`` is
        TYPE_GYROSCOPE_UNCALIBRATED, whose extra bias columns are ignored); compared as
        numbers when both are numeric, else as text (e.g. ``"gyro"``).
    gyro_time_unit, gyro_rate_unit : str
        ``s``/``ms``/``us``/``ns`` and ``rad/s``/``deg/s``.
    axis_map : str
        ``R_cam_imu`` as signed IMU axes of camera x, y, z (see :func:`parse_axis_map`).
    readout_ms : float
        Rolling-shutter readout (assumed).
    fx, fy, cx, cy : float or None
        Intrinsics in pixels at the frame size; missing focal: ``max(W, H)`` (assumed),
        missing principal point: the image centre.
    td_ms : float
        Clock offset ``t_gyro - t_cam`` (assumed).
    """

    frames: str = "frames/*"
    frame_number_regex: str = r"(\d+)(?!.*\d)"
    timestamps: str = "timestamps.csv"
    timestamp_column: int = 0
    timestamp_unit: str = "ns"
    first_row_frame_number: int = 0
    timestamp_ref: str = "start"
    exposure_column: int | None = None
    exposure_unit: str = "ns"
    exposure_ms: float | None = None
    gyro: str = "gyro.csv"
    gyro_columns: tuple = (0, 1, 2, 3)
    gyro_type_column: int | None = None
    gyro_type: str = "4"
    gyro_time_unit: str = "ns"
    gyro_rate_unit: str = "rad/s"
    axis_map: str = "x,y,z"
    readout_ms: float = 0.0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    td_ms: float = 0.0
    device_model: str = "unknown"
    clock_source: str = "unknown"
    notes: dict = field(default_factory=dict)


#: The CC9 dump (see the module docstring).
CC9 = FramesCsvOptions(
    frames="frames/*.jpg", timestamps="framestamp.txt", timestamp_column=0, timestamp_unit="s",
    first_row_frame_number=1, timestamp_ref="start", exposure_ms=None, gyro="gyro.txt",
    gyro_columns=(3, 0, 1, 2), gyro_time_unit="s", gyro_rate_unit="rad/s", axis_map="-y,-x,-z",
    readout_ms=33.312, fx=573.8534, fy=575.0448, cx=406.0101, cy=309.0112, td_ms=0.0,
    device_model="Xiaomi Mi CC9 (probable; upstream calls the intrinsics 'cc9')", clock_source="same clock (upstream)",
    notes={"import.license": "MIT, Copyright (c) 2023 Li Haipeng (github.com/lhaippp/gyro-video-stabilization)"})

PRESETS = {"cc9": CC9}


def detect_cc9(path: Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / "framestamp.txt").is_file() and (p / "gyro.txt").is_file() and (p / "frames").is_dir()


def options_from(preset: str | None = None, **overrides) -> FramesCsvOptions:
    base = PRESETS[preset] if preset else FramesCsvOptions()
    known = set(FramesCsvOptions.__dataclass_fields__)
    unknown = set(overrides) - known
    if unknown:
        raise ImportFormatError(f"frames_csv: unknown option(s) {', '.join(sorted(unknown))} "
                                f"(known: {', '.join(sorted(known))})")
    if "gyro_columns" in overrides and isinstance(overrides["gyro_columns"], str):
        overrides["gyro_columns"] = tuple(int(c) for c in overrides["gyro_columns"].split(","))
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


def _dump_exposures(path: Path) -> dict[int, int]:
    """frameNum → exposure ns from the CC9 logger dump's ``SOF ... exp time`` lines."""
    pat = re.compile(r"^SOF\s+(\d+),\s*frameNum\s*:\s*(\d+)\s+exp time\s+([0-9.eE+-]+)")
    out = {}
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.startswith("SOF"):
                continue
            m = pat.match(line)
            if not m:
                raise ImportFormatError(f"{path}:{lineno}: SOF line not understood: {line.strip()[:80]!r}")
            out[int(m.group(2))] = int(round(float(m.group(3)) * 1e9))
    return out


def select_type_rows(rows, column: int, wanted: str):
    """The rows whose field ``column`` equals ``wanted`` (numerically when both are
    numbers: ``4``, ``4.0``), and the row count of every type found."""
    def key(v):
        try:
            return float(v)
        except ValueError:
            return v.strip().lower()

    w = key(wanted)
    types: dict[str, int] = {}
    out = []
    for r in rows:
        t = r.fields[column]
        types[t] = types.get(t, 0) + 1
        if key(t) == w:
            out.append(r)
    return out, types


def load(src: str | Path, preset: str | None = None, **options) -> Imported:
    """Import a frames folder + timestamp table + gyro table (see :class:`FramesCsvOptions`)."""
    root = Path(src)
    if not root.is_dir():
        raise ImportFormatError(f"{root}: not a folder (frames_csv imports a folder)")
    o = options_from(preset, **options)
    meta = base_metadata(preset or "frames_csv", root)
    meta.update(o.notes)

    # frames and their numbers
    rx = re.compile(o.frame_number_regex)
    paths = sorted(p for p in root.glob(o.frames) if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise ImportFormatError(f"{root}: no images match {o.frames!r}")
    numbered = []
    for p in paths:
        m = rx.search(p.name)
        if not m:
            raise ImportFormatError(f"{p}: no frame number in the name (regex {o.frame_number_regex!r})")
        numbered.append((int(m.group(1)), p))
    numbered.sort()
    nums = [n for n, _ in numbered]
    dup = [a for a, b in zip(nums, nums[1:]) if a == b]
    if dup:
        raise ImportFormatError(f"{root}: two images with frame number {dup[0]}")

    # frame timestamps
    ts_path = root / o.timestamps
    _, rows = read_rows(ts_path, min_fields=o.timestamp_column + 1)
    if not rows:
        raise ImportFormatError(f"{ts_path}: no timestamps")
    exposures = {}
    exposure_src = None
    if o.exposure_column is not None:
        exposure_src = f"measured: {o.timestamps} column {o.exposure_column}"
    elif o.exposure_ms is not None:
        exposure_src = f"assumed: {o.exposure_ms} ms for every frame"
    elif (root / "gyro_dump.txt").is_file():
        exposures = _dump_exposures(root / "gyro_dump.txt")
        exposure_src = "measured: gyro_dump.txt 'exp time' of the frame's frameNum"
    else:
        raise ImportFormatError(f"{root}: no exposure given: pass exposure_column or exposure_ms")
    readout_ns = int(round(o.readout_ms * 1e6))
    specs = []
    for i, (n, p) in enumerate(numbered):
        r = n - o.first_row_frame_number
        if not 0 <= r < len(rows):
            raise ImportFormatError(
                f"{p}: frame {n} has no timestamp: {ts_path} has {len(rows)} rows for frames "
                f"{o.first_row_frame_number}..{o.first_row_frame_number + len(rows) - 1}")
        row = rows[r]
        if o.exposure_column is not None:
            exp = to_ns(row.fields[o.exposure_column] if o.exposure_column < len(row.fields) else "nan",
                        o.exposure_unit, f"{ts_path}:{row.line}: exposure (column {o.exposure_column})")
        elif o.exposure_ms is not None:
            exp = int(round(o.exposure_ms * 1e6))
        else:
            if n not in exposures:
                raise ImportFormatError(f"{root / 'gyro_dump.txt'}: no SOF line for frameNum {n} ({p.name})")
            exp = exposures[n]
        if exp <= 0:
            raise ImportFormatError(f"{ts_path}:{row.line}: exposure of frame {n} is {exp} ns")
        t = field_ns(ts_path, row, o.timestamp_column, o.timestamp_unit, "frame time")
        t = to_top_row_start(t, o.timestamp_ref, exp, readout_ns, f"{ts_path}:{row.line}")
        specs.append(FrameSpec(sequence=n, timestamp_ns=t, exposure_ns=exp, readout_ns=readout_ns, source_index=i))
    frames = frames_from_specs(specs)

    # gyro
    g_path = root / o.gyro
    if o.gyro_rate_unit not in RATE_UNITS:
        raise ImportFormatError(f"gyro_rate_unit {o.gyro_rate_unit!r} is not one of {', '.join(RATE_UNITS)}")
    ct, cx_, cy_, cz_ = o.gyro_columns
    if o.gyro_type_column is None:
        _, grows = read_rows(g_path, min_fields=max(o.gyro_columns) + 1)
    else:
        _, all_rows = read_rows(g_path, min_fields=int(o.gyro_type_column) + 1)
        grows, types = select_type_rows(all_rows, int(o.gyro_type_column), str(o.gyro_type))
        if not grows:
            raise ImportFormatError(
                f"{g_path}: no rows of type {o.gyro_type!r} in column {o.gyro_type_column}; types found: "
                + ", ".join(f"{t!r} ({n} rows)" for t, n in sorted(types.items())))
        short = next((r for r in grows if len(r.fields) <= max(o.gyro_columns)), None)
        if short is not None:
            raise ImportFormatError(f"{g_path}:{short.line}: gyro row (type {o.gyro_type}) has {len(short.fields)} "
                                    f"field(s), gyro_columns need {max(o.gyro_columns) + 1}")
        meta["import.gyro_rows_by_type"] = ", ".join(f"{t}: {n}" for t, n in sorted(types.items()))
    t = [field_ns(g_path, r, ct, o.gyro_time_unit, "gyro time") for r in grows]
    scale = RATE_UNITS[o.gyro_rate_unit]
    w = np.array([[field_float(g_path, r, c, n) for c, n in ((cx_, "wx"), (cy_, "wy"), (cz_, "wz"))]
                  for r in grows]) * scale
    gyro = make_gyro(t, w, str(g_path), [r.line for r in grows], meta)

    # camera
    img, _ = decode_jpeg_file(numbered[0][1])
    H, W = img.shape[:2]
    if o.fx is None and o.fy is None:
        fx = fy = float(max(W, H))
        meta["provenance.focal_px"] = f"assumed: max(W, H) = {fx:g} px (no intrinsics given)"
    else:
        fx = float(o.fx if o.fx is not None else o.fy)
        fy = float(o.fy if o.fy is not None else o.fx)
        given = any(k in options for k in ("fx", "fy"))
        meta["provenance.focal_px"] = (f"given: fx={fx:g} fy={fy:g}" if given or preset != "cc9" else
                                       f"assumed: fx={fx:g} fy={fy:g} (upstream project's intrinsics)")
    cx = (W - 1) / 2 if o.cx is None else float(o.cx)
    cy = (H - 1) / 2 if o.cy is None else float(o.cy)
    camera = CameraModel(K=np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), width=W, height=H)
    R = parse_axis_map(o.axis_map, "axis_map")
    device = DeviceInfo(model=o.device_model, R_cam_imu=R, clock_source=o.clock_source)
    calibration = Calibration(td_ns=int(round(o.td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              source="assumed")
    meta.update({
        "provenance.timestamps": f"recorder: {o.timestamps} column {o.timestamp_column} ({o.timestamp_unit}), "
                                 f"marks '{o.timestamp_ref}' of exposure (assumed), converted to the top row's start",
        "provenance.frame_mapping": (f"measured: frame n <-> row n - {o.first_row_frame_number} of {o.timestamps} "
                                     f"(established by alignment, see docs/importers.md)" if preset == "cc9" and
                                     "first_row_frame_number" not in options else
                                     f"{'given' if 'first_row_frame_number' in options else 'assumed'}: frame n <-> "
                                     f"row n - {o.first_row_frame_number} of {o.timestamps}"),
        "provenance.exposure": exposure_src,
        "provenance.readout": f"assumed: {o.readout_ms} ms" + (" (upstream's assumption: the frame period)"
                                                                if preset == "cc9" else ""),
        "provenance.td": f"assumed: {o.td_ms} ms",
        "provenance.bias": "assumed: 0",
        "provenance.R_cam_imu": (f"given: {format_axis_map(R)}" if "axis_map" in options else
                                 f"measured: {format_axis_map(R)} (from image motion vs gyro)" if preset == "cc9" else
                                 f"assumed: {format_axis_map(R)} (the default axis_map)"),
        "provenance.readout_direction": "assumed: top-bottom (rows of the stored images)",
        "provenance.distortion": "assumed: none (frames_csv takes no distortion)",
        "provenance.gyro": f"recorder: {o.gyro} columns t,wx,wy,wz = {','.join(map(str, o.gyro_columns))} "
                           f"({o.gyro_time_unit}, {o.gyro_rate_unit})"
                           + (f", rows of type {o.gyro_type} (column {o.gyro_type_column})"
                              if o.gyro_type_column is not None else ""),
    })
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=file_images([p for _, p in numbered]), metadata=meta)


__all__ = ["CC9", "select_type_rows", "FramesCsvOptions", "IMAGE_SUFFIXES", "PRESETS", "detect_cc9", "load", "options_from"]
