"""Shared machinery of the importers: the imported-recording plan, text tables, time and
unit conversion, axis maps, image rotation, video decoding, and writing.

An importer turns a third-party recording into an :class:`Imported`: everything a
:class:`~phonedeblur.model.Session` holds except the decoded pixels, plus a way to decode
them (``images``) lazily and in order. That lets ``phonedeblur import`` stream a long video
into MCAP with bounded memory (:func:`write_imported`) while
:func:`~phonedeblur.importers.import_recording` materialises a ``Session``.

Conventions are those of :mod:`phonedeblur.model`: int64 ns, a frame's timestamp is the
start of exposure of its top row (camera clock), gyro in rad/s in the IMU frame with
``ω_cam = R_cam_imu · ω_imu``. Where a source says something else, the importer converts
and records in ``metadata`` (``provenance.*`` keys, see :mod:`phonedeblur.provenance`)
whether each value was measured by the recorder, assumed by us or given by the user:
importers write them with :func:`mark` (the one mechanism; ``info`` and the sync report
show every ``assumed`` one), and :func:`apply_overrides` applies what the user sets
(``focal_px``, ``exposure_ms``) over whatever the importer found, recorder values included.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field, replace
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import cv2
import numpy as np

from .. import __version__
from ..errors import ImportFormatError, ValidationError
from ..job import Job, as_job
from ..model import Calibration, CameraModel, DeviceInfo, Frame, GyroSeries, Session
from ..provenance import assumptions, focal_check, mark, parse, provenance, warn  # noqa: F401 (importers use these)
from ..recording import GYRO_BATCH, RecordingWriter

log = logging.getLogger(__name__)

#: Nanoseconds per unit for the time units the importers accept.
TIME_UNITS_NS = {"s": Decimal(10) ** 9, "ms": Decimal(10) ** 6, "us": Decimal(10) ** 3, "ns": Decimal(1)}
#: rad/s per unit for the angular-rate units the importers accept.
RATE_UNITS = {"rad/s": 1.0, "deg/s": np.pi / 180.0}
#: What a source timestamp marks, and how to move it to the start of the top row.
TIMESTAMP_REFS = ("start", "mid", "end")


@dataclass(frozen=True)
class FrameSpec:
    """One frame to import: timing (already converted) and where its pixels are.

    Attributes
    ----------
    sequence : int
        Frame number (the recorder's where it has one).
    timestamp_ns : int
        Start of exposure of the top row, camera clock (after rotation to the readout
        direction: the top row of the *imported* image).
    exposure_ns, readout_ns : int
    source_index : int
        Index of the pixels in the source (video frame number, file list position).
    """

    sequence: int
    timestamp_ns: int
    exposure_ns: int
    readout_ns: int
    source_index: int


#: ``images(specs)`` yields ``(image, encoded_or_None)`` for each spec, in the given order.
ImageSource = Callable[[Sequence[FrameSpec]], Iterator[tuple[np.ndarray, "bytes | None"]]]


@dataclass(frozen=True)
class Imported:
    """A third-party recording converted to our conventions, pixels not yet decoded."""

    camera: CameraModel
    device: DeviceInfo
    calibration: Calibration
    gyro: GyroSeries
    frames: tuple
    images: ImageSource
    metadata: dict = field(default_factory=dict)

    def select(self, first: int | None = None, stop: int | None = None, step: int = 1) -> "Imported":
        """Keep frames ``frames[first:stop:step]`` (indices into the imported frame list)."""
        if step < 1:
            raise ImportFormatError(f"frame step must be >= 1, got {step}")
        kept = self.frames[slice(first, stop, step)]
        if not kept:
            raise ImportFormatError(f"frame selection [{first}:{stop}:{step}] of {len(self.frames)} "
                                    f"frames is empty")
        meta = dict(self.metadata)
        if len(kept) != len(self.frames):
            meta["import.frame_selection"] = (f"frames[{first if first is not None else ''}:"
                                              f"{stop if stop is not None else ''}:{step}] of "
                                              f"{len(self.frames)}")
        return replace(self, frames=tuple(kept), metadata=meta)

    def trim_gyro(self, margin_s: float) -> "Imported":
        """Keep gyro samples within ``margin_s`` seconds of the first and last frame."""
        t0 = self.frames[0].timestamp_ns - int(margin_s * 1e9)
        t1 = self.frames[-1].timestamp_ns + self.frames[-1].readout_ns + self.frames[-1].exposure_ns \
            + int(margin_s * 1e9)
        g = self.gyro.slice_ns(t0, t1)
        if len(g) == 0:
            raise ImportFormatError(f"no gyro samples within {margin_s} s of the frames")
        meta = dict(self.metadata)
        meta["import.gyro_trimmed"] = f"kept {len(g)} of {len(self.gyro)} samples within {margin_s} s of the frames"
        return replace(self, gyro=g, metadata=meta)

    def iter_frames(self, job: Job | None = None) -> Iterator[tuple[Frame, "bytes | None"]]:
        """Decode the frames in order: ``(Frame, original encoded bytes or None)``.

        ``job``: progress ``("import", done, total)`` per frame; a cancel raises
        :class:`~phonedeblur.errors.Cancelled`."""
        job = as_job(job)
        n = 0
        for spec, (img, enc) in zip(self.frames, self.images(self.frames)):
            if (img.shape[1], img.shape[0]) != (self.camera.width, self.camera.height):
                raise ImportFormatError(
                    f"{self.metadata.get('import.source', '?')}: frame {spec.sequence} (source index "
                    f"{spec.source_index}) is {img.shape[1]}x{img.shape[0]}, expected "
                    f"{self.camera.width}x{self.camera.height}")
            yield Frame(img, spec.sequence, spec.timestamp_ns, spec.exposure_ns, spec.readout_ns), enc
            n += 1
            job.progress("import", n, len(self.frames))
        if n != len(self.frames):
            raise ImportFormatError(f"{self.metadata.get('import.source', '?')}: only {n} of "
                                    f"{len(self.frames)} frames could be decoded")

    def to_session(self, job: Job | None = None) -> tuple[Session, list]:
        """Materialise a :class:`Session` and the per-frame original bytes (None: re-encode)."""
        frames, encoded = [], []
        for f, enc in self.iter_frames(job):
            frames.append(f)
            encoded.append(enc)
        session = Session(camera=self.camera, device=self.device, calibration=self.calibration,
                          frames=tuple(frames), gyro=self.gyro, metadata=dict(self.metadata))
        return session, encoded


#: Values the user can set on any import (``--set NAME=VALUE``), overriding the recorder.
OVERRIDES = ("focal_px", "exposure_ms")


def apply_overrides(imported: "Imported", *, focal_px: float | None = None,
                    exposure_ms: float | None = None) -> "Imported":
    """Set the focal length (px, at the imported image size) and/or the exposure (ms) of
    every frame, whatever the importer found, and mark them ``given`` in the provenance.

    Overriding a recorder value is logged as a warning and recorded in the provenance
    entry ("given: 600 px (overrides recorder: ...)"). The frames' start-of-exposure
    timestamps are kept as the importer computed them. The given focal is checked with
    :func:`~phonedeblur.provenance.focal_check` (field of view), a warning recorded as
    ``warning.focal_px``.
    """
    meta = dict(imported.metadata)
    camera, cal, frames = imported.camera, imported.calibration, imported.frames
    where = meta.get("import.source", "?")
    if focal_px is not None:
        f = float(focal_px)
        if not np.isfinite(f) or f <= 0:
            raise ImportFormatError(f"focal_px={focal_px!r}: must be a positive number of pixels")
        src, detail = parse(meta.get("provenance.focal_px", "assumed: (unknown)"))
        was = f"{camera.focal_px:g} px, {src}: {detail}"
        if src == "recorder":
            log.warning("%s: focal_px %g px given; overrides the recorder's %g px", where, f, camera.focal_px)
        camera = camera.with_focal(f)
        cal = replace(cal, focal_px=camera.focal_px)
        mark(meta, "focal_px", "given", f"{f:g} px (import option; was {was})")
        meta.pop("warning.focal_px", None)
        for w in focal_check(f, camera.width, camera.height):
            warn(meta, "focal_px", w)
    if exposure_ms is not None:
        e = int(round(float(exposure_ms) * 1e6))
        if e <= 0:
            raise ImportFormatError(f"exposure_ms={exposure_ms!r}: must be > 0")
        src, detail = parse(meta.get("provenance.exposure", "assumed: (unknown)"))
        old = sorted({s.exposure_ns for s in frames})
        old_txt = (f"{old[0] / 1e6:g} ms" if len(old) == 1 else
                   f"{old[0] / 1e6:g}–{old[-1] / 1e6:g} ms") if old else "none"
        if src == "recorder":
            log.warning("%s: exposure %g ms given; overrides the recorder's %s", where, exposure_ms, old_txt)
        frames = tuple(replace(s, exposure_ns=e) for s in frames)
        was = "" if (old == [e] and src == "assumed") else f"; was {old_txt}, {src}: {detail}"
        mark(meta, "exposure", "given", f"{float(exposure_ms):g} ms (import option{was})")
    return replace(imported, camera=camera, calibration=cal, frames=frames, metadata=meta)


def base_metadata(fmt: str, src: Path, **extra: str) -> dict:
    """The ``import.*`` keys every importer writes."""
    meta = {"import.format": fmt, "import.source": str(src), "import.importer": f"phonedeblur {__version__}"}
    meta.update({k: str(v) for k, v in extra.items()})
    return meta


# --------------------------------------------------------------------------- text tables
@dataclass(frozen=True)
class Row:
    """One data line of a text table: its 1-based line number and its fields (strings)."""

    line: int
    fields: list


def read_rows(path: Path, *, delimiter: str | None = None, comment: str = "#",
              header: str = "auto", min_fields: int = 1) -> tuple[list[str] | None, list[Row]]:
    """Split a text table into rows of string fields.

    Parameters
    ----------
    delimiter : str or None
        Field separator; ``None`` accepts commas, semicolons, tabs and runs of spaces.
    comment : str
        Lines starting with this (after whitespace) are skipped.
    header : {"auto", "yes", "no"}
        ``auto``: the first data line is a header when its first field is not a number.
    min_fields : int
        Every data line must have at least this many fields.

    Returns
    -------
    header_fields : list of str or None
    rows : list of Row
    """
    try:
        text = Path(path).read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise ImportFormatError(f"{path}: file not found") from None
    except UnicodeDecodeError as e:
        raise ImportFormatError(f"{path}: not a text file (byte {e.start} is not UTF-8)") from None
    split = (lambda s: [f.strip() for f in s.split(delimiter)]) if delimiter else \
        (lambda s: [f for f in re.split(r"\s*[,;\t]\s*|\s+", s.strip()) if f != ""])
    head, rows = None, []
    for lineno, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if not s or (comment and s.startswith(comment)):
            continue
        fields = split(s)
        if head is None and not rows and header != "no":
            if header == "yes" or not _is_number(fields[0]):
                head = fields
                continue
        if len(fields) < min_fields:
            raise ImportFormatError(f"{path}:{lineno}: {len(fields)} field(s), expected at least "
                                    f"{min_fields}: {s[:80]!r}")
        rows.append(Row(lineno, fields))
    return head, rows


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def field_float(path: Path, row: Row, col: int, name: str) -> float:
    """Field ``col`` of ``row`` as a finite float, or an error naming file, line and field."""
    try:
        v = float(row.fields[col])
    except IndexError:
        raise ImportFormatError(f"{path}:{row.line}: no column {col} ({name}); the line has "
                                f"{len(row.fields)} field(s)") from None
    except ValueError:
        raise ImportFormatError(f"{path}:{row.line}: {name} (column {col}) is not a number: "
                                f"{row.fields[col]!r}") from None
    if not np.isfinite(v):
        raise ImportFormatError(f"{path}:{row.line}: {name} (column {col}) is not finite: {row.fields[col]!r}")
    return v


def field_ns(path: Path, row: Row, col: int, unit: str, name: str = "time") -> int:
    """Field ``col`` of ``row`` as integer ns, converted exactly (decimal) from ``unit``."""
    try:
        s = row.fields[col]
    except IndexError:
        raise ImportFormatError(f"{path}:{row.line}: no column {col} ({name}); the line has "
                                f"{len(row.fields)} field(s)") from None
    return to_ns(s, unit, f"{path}:{row.line}: {name} (column {col})")


def to_ns(value, unit: str, where: str) -> int:
    """A time in ``unit`` (a string or number, exact for decimal strings) as int ns."""
    if unit not in TIME_UNITS_NS:
        raise ImportFormatError(f"{where}: unknown time unit {unit!r} (one of {', '.join(TIME_UNITS_NS)})")
    try:
        d = Decimal(str(value).strip())
    except InvalidOperation:
        raise ImportFormatError(f"{where}: not a number: {value!r}") from None
    if not d.is_finite():
        raise ImportFormatError(f"{where}: not finite: {value!r}")
    return int((d * TIME_UNITS_NS[unit]).to_integral_value())


def make_gyro(t_ns: Sequence[int], omega: np.ndarray, where: str, lines: Sequence[int] | None = None,
              meta: dict | None = None) -> GyroSeries:
    """A :class:`GyroSeries` from parsed samples: exact repeats of a timestamp are dropped
    (counted in ``meta["import.gyro_repeated_timestamps_dropped"]``); a timestamp that goes
    back is an error naming its line."""
    t = np.asarray(t_ns, dtype=np.int64)
    w = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    if t.size == 0:
        raise ImportFormatError(f"{where}: no gyro samples")
    d = np.diff(t)
    back = np.flatnonzero(d < 0)
    if back.size:
        i = int(back[0]) + 1
        at = f"line {lines[i]}" if lines is not None else f"sample {i}"
        raise ImportFormatError(f"{where}: gyro time goes back at {at}: {t[i - 1]} ns then {t[i]} ns")
    keep = np.concatenate([[True], d > 0])
    if not keep.all() and meta is not None:
        meta["import.gyro_repeated_timestamps_dropped"] = str(int((~keep).sum()))
    try:
        return GyroSeries(t[keep], w[keep])
    except ValidationError as e:
        raise ImportFormatError(f"{where}: {e}") from e


# --------------------------------------------------------------------------- axes
_AXES = {"x": 0, "y": 1, "z": 2}


def parse_axis_map(spec: str, where: str = "axis map") -> np.ndarray:
    """``R_cam_imu`` from a string such as ``"-y,-x,-z"``: camera x, y, z in IMU axes.

    The three comma-separated entries are the camera axes (OpenCV: x right, y down,
    z forward) expressed as signed IMU axes, so ``"-y,-x,-z"`` means
    ``ω_cam_x = -ω_imu_y``, ``ω_cam_y = -ω_imu_x``, ``ω_cam_z = -ω_imu_z``. The result
    must be a proper rotation (determinant +1).
    """
    parts = [p.strip().lower() for p in spec.split(",")]
    if len(parts) != 3:
        raise ImportFormatError(f"{where}: {spec!r} needs three comma-separated signed axes, e.g. '-y,-x,-z'")
    R = np.zeros((3, 3))
    for i, p in enumerate(parts):
        sign = -1.0 if p.startswith("-") else 1.0
        a = p.lstrip("+-")
        if a not in _AXES:
            raise ImportFormatError(f"{where}: {p!r} in {spec!r} is not x, y or z (optionally signed)")
        R[i, _AXES[a]] = sign
    return check_rotation(R, f"{where} {spec!r}")


def check_rotation(R: np.ndarray, where: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise ImportFormatError(f"{where}: not a rotation: {np.round(R, 6).tolist()}")
    if np.linalg.det(R) < 0:
        raise ImportFormatError(f"{where}: a reflection (determinant -1), not a rotation: "
                                f"{R.astype(int).tolist() if np.all(R == np.round(R)) else R.tolist()}")
    return R


def format_axis_map(R: np.ndarray) -> str:
    """Inverse of :func:`parse_axis_map` for signed permutations; else the matrix as text."""
    out = []
    for row in np.asarray(R):
        j = int(np.argmax(np.abs(row)))
        if not np.isclose(abs(row[j]), 1) or np.count_nonzero(np.round(row, 9)) != 1:
            return str(np.round(R, 6).tolist())
        out.append(("-" if row[j] < 0 else "") + "xyz"[j])
    return ",".join(out)


# --------------------------------------------------------------------------- rotation
#: Image rotations by name → (OpenCV rotate code or None).
ROTATIONS = {"none": None, "cw": cv2.ROTATE_90_CLOCKWISE, "ccw": cv2.ROTATE_90_COUNTERCLOCKWISE,
             "180": cv2.ROTATE_180}


def rotate_image(image: np.ndarray, rotation: str) -> np.ndarray:
    code = ROTATIONS[rotation]
    return image if code is None else np.ascontiguousarray(cv2.rotate(image, code))


def rotation_camera_frame(rotation: str) -> np.ndarray:
    """``R_new_old``: how camera-frame vectors change when the image is rotated.

    For ``cw`` a pixel ``(u, v)`` of a ``W×H`` image goes to ``(H-1-v, u)``, so
    ``x' = -y, y' = x``; for ``ccw`` it goes to ``(v, W-1-u)``, so ``x' = y, y' = -x``;
    for ``180`` to ``(W-1-u, H-1-v)``, so ``x' = -x, y' = -y``; ``z`` is unchanged.
    """
    return {"none": np.eye(3),
            "cw": np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]]),
            "ccw": np.array([[0., 1, 0], [-1, 0, 0], [0, 0, 1]]),
            "180": np.diag([-1., -1, 1])}[rotation]


def rotate_camera(camera: CameraModel, rotation: str) -> CameraModel:
    """The intrinsics of the rotated image (pixel-centre origin, see :func:`rotation_camera_frame`)."""
    if rotation == "none":
        return camera
    K, W, H = camera.K, camera.width, camera.height
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if rotation == "cw":
        K2, size = [[fy, 0, H - 1 - cy], [0, fx, cx], [0, 0, 1]], (H, W)
    elif rotation == "ccw":
        K2, size = [[fy, 0, cy], [0, fx, W - 1 - cx], [0, 0, 1]], (H, W)
    else:
        K2, size = [[fx, 0, W - 1 - cx], [0, fy, H - 1 - cy], [0, 0, 1]], (W, H)
    return CameraModel(K=np.array(K2, float), width=size[0], height=size[1], distortion=camera.distortion)


def readout_rotation(direction: str) -> str:
    """The image rotation that makes a sensor readout run top-to-bottom along rows.

    ``direction`` is where the readout runs in the stored image: ``top-bottom``,
    ``bottom-top``, ``left-right`` or ``right-left``.
    """
    table = {"top-bottom": "none", "bottom-top": "180", "left-right": "cw", "right-left": "ccw"}
    if direction not in table:
        raise ImportFormatError(f"unknown readout direction {direction!r} (one of {', '.join(table)})")
    return table[direction]


def to_top_row_start(t_ns: int, ref: str, exposure_ns: int, readout_ns: int, where: str) -> int:
    """Move a frame time that marks ``ref`` to the start of exposure of the top row.

    ``start``: unchanged (Android SENSOR_TIMESTAMP). ``mid``: the middle of the exposure of
    the centre row, ``t + readout/2 + exposure/2`` (as :meth:`Frame.mid_exposure_ns`).
    ``end``: the end of exposure of the last row, ``t + readout + exposure``.
    """
    if ref == "start":
        return int(t_ns)
    if ref == "mid":
        return int(round(t_ns - 0.5 * readout_ns - 0.5 * exposure_ns))
    if ref == "end":
        return int(t_ns - readout_ns - exposure_ns)
    raise ImportFormatError(f"{where}: timestamp reference {ref!r} is not one of {', '.join(TIMESTAMP_REFS)}")


# --------------------------------------------------------------------------- images
def decode_jpeg_file(path: Path, rotation: str = "none") -> tuple[np.ndarray, bytes | None]:
    """Read an image file: RGB (or grey) array and, if JPEG and not rotated, its bytes."""
    data = Path(path).read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImportFormatError(f"{path}: image could not be decoded ({len(data)} bytes)")
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., :3][..., ::-1])
    is_jpeg = data[:3] == b"\xff\xd8\xff"
    if rotation != "none":
        return rotate_image(img, rotation), None
    return img, (data if is_jpeg and img.dtype == np.uint8 else None)


def file_images(paths: Sequence[Path], rotation: str = "none") -> ImageSource:
    """An :data:`ImageSource` over image files, ``source_index`` indexing ``paths``."""
    def images(specs):
        for s in specs:
            yield decode_jpeg_file(paths[s.source_index], rotation)
    return images


def open_video(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ImportFormatError(f"{path}: OpenCV cannot open this video (backend "
                                f"{cap.getBackendName() if hasattr(cap, 'getBackendName') else '?'})")
    try:
        cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)  # we rotate explicitly, by the readout direction
    except cv2.error:  # pragma: no cover - old OpenCV
        pass
    return cap


def video_pts_ns(path: Path) -> np.ndarray | None:
    """Every frame's presentation time in ns from the container (PyAV), exactly:
    ``(pts − stream start) · time_base`` in rational arithmetic, rounded once to ns.

    OpenCV's ``CAP_PROP_POS_MSEC`` is a float in ms derived by the backend (frame index ×
    average rate where a stream lacks timestamps); the container's own timestamps are what
    the recorder wrote. None when PyAV is not installed, cannot read the file, or a frame
    has no pts.
    """
    try:
        import av
    except ImportError:
        return None
    from fractions import Fraction

    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                return None
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            tb = Fraction(s.time_base)
            start = s.start_time or 0
            out = []
            for frame in c.decode(s):
                if frame.pts is None:
                    return None
                out.append(int(round((frame.pts - start) * tb * 1_000_000_000)))
    except (av.FFmpegError, OSError, ValueError) as e:
        log.debug("%s: PyAV cannot read the timestamps: %s", path, e)
        return None
    return np.array(out, dtype=np.int64)


def video_info(path: Path) -> dict:
    """Frame count (by decoding, not the container's guess), size, and presentation times:
    ``pts_ns`` (int64) from the container via PyAV where it reads them and agrees on the
    frame count, else from OpenCV's ``CAP_PROP_POS_MSEC``; ``pts_source`` says which;
    ``pts_ms`` (float) as before."""
    cap = open_video(path)
    pts = []
    while cap.grab():
        pts.append(cap.get(cv2.CAP_PROP_POS_MSEC))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    cap.release()
    exact = video_pts_ns(path)
    if exact is not None and len(exact) == len(pts):
        pts_ns, source = exact, "container pts (PyAV)"
    else:
        if exact is not None:
            log.warning("%s: PyAV decodes %d frames, OpenCV %d; using OpenCV's times", path, len(exact), len(pts))
        pts_ns, source = np.round(np.array(pts, float) * 1e6).astype(np.int64), "OpenCV CAP_PROP_POS_MSEC"
    return {"count": len(pts), "width": w, "height": h, "pts_ms": pts_ns / 1e6, "pts_ns": pts_ns,
            "pts_source": source}


def iter_video(path: Path, *, gray_small: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(index, RGB uint8 image)`` for every frame (``gray_small``: a grey image
    shrunk by this factor instead, for cheap analysis)."""
    cap = open_video(path)
    i = 0
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if gray_small:
                g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
                yield i, cv2.resize(g, (g.shape[1] // gray_small, g.shape[0] // gray_small),
                                    interpolation=cv2.INTER_AREA)
            else:
                yield i, np.ascontiguousarray(bgr[..., ::-1])
            i += 1
    finally:
        cap.release()


def video_images(path: Path, rotation: str = "none") -> ImageSource:
    """An :data:`ImageSource` over a video, ``source_index`` being the decoded frame number.

    Frames are read sequentially (seeking is not frame-exact in every container); specs
    must be in increasing ``source_index`` order.
    """
    def images(specs):
        want = [s.source_index for s in specs]
        if any(b <= a for a, b in zip(want, want[1:])):
            raise ImportFormatError(f"{path}: video frames must be requested in increasing order")
        it = iter(want)
        nxt = next(it, None)
        for i, rgb in iter_video(path):
            if nxt is None:
                break
            if i == nxt:
                yield rotate_image(rgb, rotation), None
                nxt = next(it, None)
        if nxt is not None:
            raise ImportFormatError(f"{path}: the video ends before frame {nxt}")
    return images


def repeated_video_frames(path: Path, n_extra: int, *, max_shift_px: float = 0.05) -> list[int]:
    """Find ``n_extra`` video frames that repeat their predecessor (frame-rate conversion).

    A re-encoder that forces a constant frame rate fills gaps by repeating the previous
    picture; re-encoded, the copy differs by compression noise but shows no motion at all.
    For each consecutive pair the median displacement of tracked corners (pyramidal
    Lucas-Kanade on a grey half-size image, in full-size pixels) is measured; the
    ``n_extra`` pairs that moved least are the repeats if each moved less than
    ``max_shift_px``. Hand-held frames move by more: on the VideoIMUCapture sample the
    two repeats move 0.00 and 0.01 px, the stillest genuine pair 0.2 px.

    Returns the indices of the repeating (second) frames, or raises ImportFormatError.
    """
    prev = None
    shifts = []
    for i, g in iter_video(path, gray_small=2):
        if prev is not None:
            shifts.append(2.0 * _median_flow(prev, g))
        prev = g
    shifts = np.array(shifts)
    order = np.argsort(shifts, kind="stable")[:n_extra]
    if len(order) < n_extra or np.any(shifts[order] >= max_shift_px):
        raise ImportFormatError(
            f"{path}: {n_extra} more video frame(s) than metadata records, but no {n_extra} "
            f"repeated frame(s) found (least motion {np.round(shifts[order], 3).tolist()} px at pairs "
            f"{order.tolist()}); give the mapping explicitly (video_offset)")
    log.info("%s: repeated frames %s (motion %s px)", path, (order + 1).tolist(), np.round(shifts[order], 3).tolist())
    return sorted(int(k) + 1 for k in order)


def _median_flow(a: np.ndarray, b: np.ndarray) -> float:
    """Length of the median corner displacement from grey image ``a`` to ``b`` (px).

    Corners must track forward and back to within 1 px; with fewer than 10 such corners
    the pair is undecided (``inf``), so a blurred, featureless pair is never taken for a
    repeat.
    """
    p = cv2.goodFeaturesToTrack(a, 300, 0.01, 8)
    if p is None or len(p) < 10:
        return float(np.inf)
    q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, winSize=(21, 21), maxLevel=4)
    r, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, None, winSize=(21, 21), maxLevel=4)
    ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((r - p)[:, 0], axis=1) < 1.0)
    if ok.sum() < 10:
        return float(np.inf)
    return float(np.linalg.norm(np.median((q - p)[ok, 0], axis=0)))


# --------------------------------------------------------------------------- writing
def write_imported(imported: Imported, output: str | Path, *, quality: int = 95, job: Job | None = None,
                   lossless: bool = False) -> dict:
    """Stream an :class:`Imported` into a recording with bounded memory.

    The same layout as :func:`phonedeblur.recording.write_session` (camera and calibration
    first, then frames and gyro batches interleaved by time). Frames whose source is JPEG
    are written with their original bytes; the others are encoded as JPEG at ``quality``,
    or as PNG (lossless, 8 or 16 bit) with ``lossless``. Returns counts.
    """
    meta = {k: str(v) for k, v in imported.metadata.items()}
    gt = imported.gyro.timestamps_ns
    starts = [f.timestamp_ns for f in imported.frames[:1]] + [int(t) for t in gt[:1]]
    t0 = min(starts, default=0)
    if t0 < 0:
        raise ImportFormatError(f"{imported.metadata.get('import.source', '?')}: times before 0 ns ({t0} ns) "
                                f"cannot be written (MCAP log times are unsigned)")
    w = RecordingWriter(output, frame_id=meta.get("import.camera_frame_id", "camera"))
    w.start(imported.device, extra_metadata=meta)
    w.add_camera(imported.camera, t0)
    w.add_calibration(imported.calibration, t0)
    gi, n_frames, n_orig, n_png = 0, 0, 0, 0

    def flush_gyro(until_ns):
        nonlocal gi
        while gi < len(gt) and gt[gi] <= until_ns:
            j = min(gi + GYRO_BATCH, len(gt))
            w.add_gyro(GyroSeries(gt[gi:j], imported.gyro.omega_rad_s[gi:j]))
            gi = j

    for frame, enc in imported.iter_frames(job):
        flush_gyro(frame.timestamp_ns)
        w.add_frame(frame, encoding="png" if lossless and enc is None else "jpeg", quality=quality, encoded=enc)
        n_frames += 1
        n_orig += enc is not None
        n_png += lossless and enc is None
    flush_gyro(np.iinfo(np.int64).max)
    w.finish()
    return {"frames": n_frames, "frames_original_jpeg": n_orig, "frames_png": int(n_png), "gyro_samples": int(len(gt))}


def frames_from_specs(specs: Iterable[FrameSpec]) -> tuple:
    """Sort specs by time and check that times increase strictly."""
    out = tuple(sorted(specs, key=lambda s: s.timestamp_ns))
    for a, b in zip(out, out[1:]):
        if b.timestamp_ns <= a.timestamp_ns:
            raise ImportFormatError(f"frames {a.sequence} and {b.sequence} have the same timestamp "
                                    f"{a.timestamp_ns} ns")
    return out


# --------------------------------------------------------------------------- Android orientation
#: Android device frame (x right, y up, z out of the screen, natural portrait) → upright
#: rear-camera frame (OpenCV axes).
R_UPRIGHT_DEVICE = np.diag([1.0, -1.0, -1.0])
#: sensor_orientation (degrees clockwise from sensor to upright) → rotation back to the sensor.
UNDO_SENSOR_ORIENTATION = {0: "none", 90: "ccw", 180: "180", 270: "cw"}


def android_orientation(width: int, height: int, sensor_orientation_deg: int,
                        rotate: str = "auto") -> tuple[str, np.ndarray]:
    """Image rotation and ``R_cam_imu`` for an Android rear-camera video.

    The sensor reads out along its rows; a video may be stored in the sensor's orientation
    (landscape for a 90° sensor, often with a rotation tag we ignore) or already rotated
    upright (portrait). ``auto`` rotates a portrait video of a 90°/270° sensor back to the
    sensor orientation, so the readout runs top to bottom. Either way the image ends in
    sensor orientation and ``R_cam_imu = R_rot(undo sensor orientation) · diag(1, -1, -1)``.
    With an explicit ``rotate`` the rotation is applied to the stored image and
    ``R_cam_imu`` follows it, assuming the stored image was upright when it is portrait.
    """
    so = int(sensor_orientation_deg) % 360
    undo = UNDO_SENSOR_ORIENTATION.get(so, "none")
    portrait = height > width
    if rotate == "auto":
        rotation = undo if (portrait and so in (90, 270)) else "none"
        return rotation, rotation_camera_frame(undo) @ R_UPRIGHT_DEVICE
    if rotate not in ROTATIONS:
        raise ImportFormatError(f"rotate={rotate!r}: one of auto, {', '.join(ROTATIONS)}")
    # stored image axes: upright if portrait, else the sensor's (undo already applied)
    base = R_UPRIGHT_DEVICE if portrait or so in (0, 180) else rotation_camera_frame(undo) @ R_UPRIGHT_DEVICE
    return rotate, rotation_camera_frame(rotate) @ base



__all__ = [
    "FrameSpec", "ImageSource", "Imported", "OVERRIDES", "RATE_UNITS", "ROTATIONS", "R_UPRIGHT_DEVICE",
    "Row", "TIMESTAMP_REFS", "TIME_UNITS_NS", "UNDO_SENSOR_ORIENTATION", "android_orientation",
    "apply_overrides", "base_metadata", "check_rotation", "decode_jpeg_file", "field_float", "field_ns",
    "file_images", "format_axis_map", "frames_from_specs", "iter_video", "make_gyro", "open_video",
    "parse_axis_map", "read_rows", "readout_rotation", "repeated_video_frames", "rotate_camera",
    "rotate_image", "rotation_camera_frame", "to_ns", "to_top_row_start", "video_images", "video_info", "video_pts_ns",
    "write_imported"
]
