"""Import third-party recordings (phone-logger apps, ROS 2 bags) as phonedeblur sessions.

One module per format; each has ``detect(path) -> bool`` and ``load(path, **options) ->
Imported``. :func:`import_recording` returns a :class:`~phonedeblur.model.Session`;
:func:`convert` streams straight into a recording (bounded memory, original JPEG bytes
kept). Formats (``FORMATS``):

``videoimucapture``  VideoIMUCapture-Android: video + ``video_meta.pb3``
``mars``             MARS logger: ``movie.mp4``, ``movie_metadata.csv``, ``gyro_accel.csv``
``opencamera``       OpenCamera-Sensors: video + ``*gyro.csv`` + ``*timestamps.csv``
``gcsv``             Gyroflow ``.gcsv`` gyro log beside its video
``cc9``              the CC9 frames + ``framestamp.txt`` + ``gyro.txt`` dump (a ``frames_csv`` preset)
``frames_csv``       a frames folder + frame-timestamp table + gyro table, options for all
``ros2``             ROS 2 bag in MCAP: ``sensor_msgs/msg/Imu`` + ``Image``/``CompressedImage`` (+ ``CameraInfo``)

Every importer converts to our conventions (int64 ns, frame time = start of exposure of
the top row on the camera clock, gyro rad/s in the IMU frame with ``R_cam_imu``) and
records in ``session.metadata`` where each value came from (``provenance.*``: "recorder"
= measured by the recording app or device, "assumed" = our default or a given option).
"""

from __future__ import annotations

import importlib
import inspect
import logging
from dataclasses import replace
from pathlib import Path

from ..errors import ImportFormatError
from ..job import Job
from ..model import Session
from ..provenance import assumption_lines, warnings
from ._common import OVERRIDES, Imported, apply_overrides, write_imported

log = logging.getLogger(__name__)

#: format name → (module, extra keyword options applied before the caller's)
FORMATS = {
    "videoimucapture": ("videoimucapture", {}),
    "mars": ("mars", {}),
    "opencamera": ("opencamera_sensors", {}),
    "gcsv": ("gcsv", {}),
    "cc9": ("frames_csv", {"preset": "cc9"}),
    "frames_csv": ("frames_csv", {}),
    "ros2": ("ros2", {}),
}
#: Order in which :func:`detect_format` tries the formats (most specific first).
DETECT_ORDER = ("ros2", "videoimucapture", "mars", "gcsv", "opencamera", "cc9")


def _module(fmt: str):
    if fmt not in FORMATS:
        raise ImportFormatError(f"unknown import format {fmt!r}; known: {', '.join(FORMATS)}")
    return importlib.import_module(f"{__name__}.{FORMATS[fmt][0]}")


def _detector(fmt: str):
    mod = _module(fmt)
    return mod.detect_cc9 if fmt == "cc9" else getattr(mod, "detect", None)


def detect_format(path: str | Path) -> str:
    """The format name of ``path`` (a file or folder), or ImportFormatError saying what was tried."""
    p = Path(path)
    if not p.exists():
        raise ImportFormatError(f"{p}: no such file or folder")
    for fmt in DETECT_ORDER:
        try:
            det = _detector(fmt)
        except ImportError as e:  # a format whose optional dependency is missing
            log.debug("format %s unavailable: %s", fmt, e)
            continue
        try:
            if det is not None and det(p):
                log.info("%s: detected format %s", p, fmt)
                return fmt
        except OSError as e:
            log.debug("%s: detector %s failed: %s", p, fmt, e)
    raise ImportFormatError(
        f"{p}: format not recognised (tried {', '.join(DETECT_ORDER)}); pass --format "
        f"(frames_csv takes options for any frames folder + CSV)")


def load(src: str | Path, fmt: str | None = None, **options) -> Imported:
    """Import ``src`` as an :class:`Imported` (pixels decoded lazily).

    ``first``, ``stop``, ``step`` select frames (``frames[first:stop:step]``),
    ``gyro_margin_s`` keeps only the gyro within that many seconds of the kept frames,
    ``license`` is stored as ``import.license``; ``focal_px`` (px) and ``exposure_ms`` are
    set over whatever the format found (:func:`~._common.apply_overrides`, marked
    ``given``; ``exposure_ms`` also reaches a format that takes it, for its timestamp
    conversion); other options go to the format's ``load``.
    """
    fmt = fmt or detect_format(src)
    first, stop, step = options.pop("first", None), options.pop("stop", None), options.pop("step", 1)
    margin = options.pop("gyro_margin_s", None)
    notice = options.pop("license", None)
    mod_opts = dict(FORMATS[fmt][1] if fmt in FORMATS else {})
    overrides = {k: options.pop(k) for k in OVERRIDES if options.get(k) is not None}
    options = {k: v for k, v in options.items() if k not in OVERRIDES}
    mod_opts.update({k: v for k, v in options.items() if v is not None})
    mod = _module(fmt)
    if "exposure_ms" in overrides:
        params = inspect.signature(mod.load).parameters
        if "exposure_ms" in params or any(p.kind is p.VAR_KEYWORD for p in params.values()):
            mod_opts["exposure_ms"] = overrides["exposure_ms"]
    try:
        imported = mod.load(src, **mod_opts)
    except TypeError as e:
        raise ImportFormatError(f"format {fmt}: bad option(s): {e}") from None
    if overrides:
        imported = apply_overrides(imported, **overrides)
    if first is not None or stop is not None or step != 1:
        imported = imported.select(first, stop, step)
    if margin is not None:
        imported = imported.trim_gyro(float(margin))
    if notice:
        imported = replace(imported, metadata={**imported.metadata, "import.license": str(notice)})
    return imported


def import_recording(src: str | Path, fmt: str | None = None, *, job: Job | None = None, **options) -> Session:
    """Import a third-party recording as a :class:`~phonedeblur.model.Session`.

    Parameters
    ----------
    src : path
        The recording (file or folder, as the format has it).
    fmt : str or None
        A name of ``FORMATS``; ``None`` detects it (:func:`detect_format`).
    **options
        ``first``/``stop``/``step`` select frames; the rest are the format's options
        (see each module's ``load``).
    job : Job, optional
        Progress ``("import", done, total)`` per decoded frame; cancellable.

    All frames are decoded into memory; for long videos select frames, or use
    :func:`convert`, which streams.
    """
    session, _ = load(src, fmt, **options).to_session(job)
    return session


def convert(src: str | Path, output: str | Path, fmt: str | None = None, *, quality: int = 95,
            job: Job | None = None, lossless: bool = False, **options) -> dict:
    """Import ``src`` and write it as a phonedeblur recording at ``output``; returns counts.

    Frames that come as JPEG keep their bytes; the others are encoded as JPEG at
    ``quality``, or as PNG with ``lossless`` (no loss beyond the source's own)."""
    imported = load(src, fmt, **options)
    counts = write_imported(imported, output, quality=quality, job=job, lossless=lossless)
    counts["format"] = imported.metadata.get("import.format", fmt or "?")
    counts["assumed"] = assumption_lines(imported.metadata)
    counts["warnings"] = [f"{k}: {v}" for k, v in warnings(imported.metadata).items()]
    return counts


__all__ = ["FORMATS", "Imported", "convert", "detect_format", "import_recording", "load"]
