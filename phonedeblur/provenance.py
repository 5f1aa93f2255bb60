"""Where each value of a session came from: recorder, assumed, given, estimated.

A session's ``metadata`` (written into the recording, read back by
:func:`~phonedeblur.recording.read_session`) holds one ``provenance.NAME`` entry per
value an importer, the simulator or the sync had to decide, as the text
``"SOURCE: detail"``. ``SOURCE`` is one of :data:`SOURCES`:

* ``recorder`` — measured or stated by the recording app or the device;
* ``assumed`` — not in the data: our default (or a documented upstream assumption);
* ``given`` — set explicitly by the user (``phonedeblur import --set focal_px=…``,
  ``--exposure-ms``), possibly overriding the recorder;
* ``estimated`` — estimated from the data (``phonedeblur sync``);
* ``measured`` — derived from the data by the importer (e.g. the axis mapping of the CC9
  preset measured from image motion against the gyro).

:data:`NAMES` lists the values every importer accounts for. :func:`mark` writes an
entry, :func:`provenance` parses all of them, :func:`assumptions` returns those that
are assumed (what ``info`` and the sync report flag), and :func:`gyro_coverage` says
which frames the gyro covers. Nothing here prints; :func:`describe` returns text lines
for the CLI.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PREFIX = "provenance."
#: The sources a provenance entry may name (first word before the colon).
SOURCES = ("recorder", "assumed", "given", "estimated", "measured")
#: Values an importer must account for (``provenance.NAME``), with a label for display.
NAMES = {
    "exposure": "exposure time",
    "focal_px": "focal length",
    "readout": "rolling-shutter readout",
    "readout_direction": "readout direction",
    "td": "gyro-camera clock offset td",
    "bias": "gyro bias",
    "R_cam_imu": "IMU-camera axes (R_cam_imu)",
    "timestamps": "frame timestamps",
    "frame_mapping": "frame mapping",
    "gyro": "gyro",
    "distortion": "lens distortion",
}
#: Values the sync estimates itself (an assumption about them is only its starting point).
SYNC_ESTIMATES = ("focal_px", "readout", "td", "bias", "R_cam_imu")


def mark(metadata: dict, name: str, source: str, detail: str) -> dict:
    """Record where value ``name`` came from: ``metadata["provenance.NAME"] = "SOURCE: detail"``.

    ``source`` must be one of :data:`SOURCES`. Returns ``metadata`` (changed in place).
    """
    if source not in SOURCES:
        raise ValueError(f"provenance source {source!r} is not one of {', '.join(SOURCES)}")
    metadata[PREFIX + name] = f"{source}: {detail}"
    return metadata


def parse(text: str) -> tuple[str, str]:
    """``"assumed: 10 ms"`` → ``("assumed", "10 ms")``; an unknown first word gives ``("?", text)``."""
    head, sep, rest = str(text).partition(":")
    word = head.strip().split(" ")[0].lower() if head.strip() else ""
    if sep and word in SOURCES:
        return word, rest.strip()
    return "?", str(text).strip()


def provenance(metadata: dict) -> dict[str, tuple[str, str]]:
    """Every ``provenance.*`` entry as ``{name: (source, detail)}``."""
    return {k[len(PREFIX):]: parse(v) for k, v in (metadata or {}).items() if str(k).startswith(PREFIX)}


def assumptions(metadata: dict, names=None) -> dict[str, str]:
    """The values marked ``assumed``: ``{name: detail}`` (optionally only ``names``)."""
    out = {n: d for n, (s, d) in provenance(metadata).items() if s == "assumed"}
    if names is not None:
        out = {n: d for n, d in out.items() if n in names}
    return out


def assumption_lines(metadata: dict, names=None) -> list[str]:
    """``["exposure time: 10 ms (ROS image messages carry none)", ...]`` for display."""
    return [f"{NAMES.get(n, n)}: {d}" for n, d in assumptions(metadata, names).items()]


# --------------------------------------------------------------------------- gyro coverage
@dataclass(frozen=True)
class GyroCoverage:
    """Which frames the gyro covers at a given td.

    A frame is covered when ``[t + td, t + td + readout + exposure]`` (its whole exposure,
    all rows, on the gyro clock) lies inside the gyro's time span.

    Attributes
    ----------
    covered : (N,) bool
        Per frame index.
    td_ns : int
        The clock offset used (``t_gyro = t_cam + td``).
    gyro_span_ns : (int, int)
        First and last gyro sample time (gyro clock); ``(0, 0)`` without samples.
    """

    covered: np.ndarray
    td_ns: int
    gyro_span_ns: tuple

    @property
    def n_frames(self) -> int:
        return int(self.covered.size)

    @property
    def n_covered(self) -> int:
        return int(np.count_nonzero(self.covered))

    @property
    def complete(self) -> bool:
        return bool(self.covered.all())

    def ranges(self, covered: bool = True) -> list[tuple[int, int]]:
        """Runs of frame indices ``(first, last)`` (inclusive) that are (not) covered."""
        idx = np.flatnonzero(self.covered == covered)
        out = []
        for i in idx:
            if out and i == out[-1][1] + 1:
                out[-1] = (out[-1][0], int(i))
            else:
                out.append((int(i), int(i)))
        return out

    def describe(self) -> str:
        """``"the gyro covers frames 0–6 of 10 (not 7–9)"`` (frame indices)."""
        def fmt(rs):
            return ", ".join(f"{a}" if a == b else f"{a}–{b}" for a, b in rs) or "none"
        if self.complete:
            return f"the gyro covers all {self.n_frames} frames"
        if self.n_covered == 0:
            return f"the gyro covers none of the {self.n_frames} frames at td {self.td_ns / 1e6:.1f} ms"
        word = "frame" if self.n_covered == 1 else "frames"
        return (f"the gyro covers {word} {fmt(self.ranges(True))} of {self.n_frames} (frame indices; "
                f"not {fmt(self.ranges(False))}) at td {self.td_ns / 1e6:.1f} ms")


def gyro_coverage(session, td_ns: int | None = None, margin_ns: int = 0) -> GyroCoverage:
    """Which frames of ``session`` the gyro covers at ``td_ns`` (default: its calibration's).

    ``margin_ns`` widens each frame's window on both sides (e.g. the sync's td search).
    """
    td = int(session.calibration.td_ns if td_ns is None else td_ns)
    g = session.gyro.timestamps_ns
    n = len(session.frames)
    if g.size < 2:
        return GyroCoverage(np.zeros(n, bool), td, (0, 0))
    ok = np.array([f.timestamp_ns + td - margin_ns >= g[0] and
                   f.timestamp_ns + td + f.readout_ns + f.exposure_ns + margin_ns <= g[-1]
                   for f in session.frames], bool)
    return GyroCoverage(ok, td, (int(g[0]), int(g[-1])))


WARNING_PREFIX = "warning."


def warn(metadata: dict, name: str, text: str) -> dict:
    """Record a consistency warning about value ``name`` (``metadata["warning.NAME"]``)."""
    metadata[WARNING_PREFIX + name] = str(text)
    return metadata


def warnings(metadata: dict) -> dict[str, str]:
    """Every ``warning.*`` entry as ``{name: text}``."""
    return {k[len(WARNING_PREFIX):]: str(v) for k, v in (metadata or {}).items()
            if str(k).startswith(WARNING_PREFIX)}


def describe(session) -> list[str]:
    """Text lines for ``info``: the gyro coverage, every assumed value, every warning."""
    lines = [gyro_coverage(session).describe()]
    lines += [f"assumed: {line}" for line in assumption_lines(session.metadata)]
    lines += [f"warning: {NAMES.get(n, n)}: {t}" for n, t in warnings(session.metadata).items()]
    return lines


# --------------------------------------------------------------------------- focal sanity
#: Plausible horizontal (long-side) field of view of a phone camera, degrees: a 5x
#: telephoto is about 15°, an ultra-wide about 110–120°.
FOV_RANGE_DEG = (12.0, 125.0)


def focal_check(focal_px: float, width: int, height: int, *, reference_focal_px: float | None = None,
                reference_size: tuple | None = None, focal_mm: float | None = None,
                sensor_size_mm: tuple | None = None, tolerance: float = 0.08) -> list[str]:
    """Sanity-check a focal length (px) against the image size and the sensor geometry.

    * Field of view: ``2·atan(max(W, H) / 2f)`` must lie in :data:`FOV_RANGE_DEG`.
    * Sensor-array intrinsics: a recorder that gives the lens calibration in pixels of the
      sensor array (``reference_focal_px`` at ``reference_size``, e.g. Android
      LENS_INTRINSIC_CALIBRATION at PRE_CORRECTION_ACTIVE_ARRAY_SIZE) implies, for an
      output that shows the whole array width, ``f_out = f_array · max(W, H) / max(Wa, Ha)``
      (long side against long side, so a rotated output compares correctly).
    * Physical: ``f_out = focal_mm / sensor_long_side_mm · max(W, H)`` likewise.

    A binned output keeps the ratio 1; a crop (digital zoom, EIS margin) makes the true
    focal *larger* than the full-array value by the crop factor (typically 1.0–1.3). A
    stated focal that differs by more than ``tolerance`` (relative) is reported: either
    the value is in the wrong pixels (a 2–4x factor: array pixels, not output pixels) or
    the output is cropped.

    Returns a list of warning texts (empty when consistent).
    """
    out = []
    long_side = float(max(width, height))
    fov = float(np.degrees(2 * np.arctan(long_side / (2 * focal_px))))
    if not FOV_RANGE_DEG[0] <= fov <= FOV_RANGE_DEG[1]:
        out.append(f"focal {focal_px:.1f} px at {width}x{height} means a {fov:.0f}° field of view (long side), "
                   f"outside the {FOV_RANGE_DEG[0]:.0f}–{FOV_RANGE_DEG[1]:.0f}° of phone cameras: is it in "
                   f"the pixels of another image size?")
    expected = []
    if reference_focal_px and reference_size and max(reference_size) > 0:
        expected.append((reference_focal_px * long_side / float(max(reference_size)),
                         f"the sensor-array focal {reference_focal_px:.1f} px at "
                         f"{reference_size[0]}x{reference_size[1]}"))
    if focal_mm and sensor_size_mm and max(sensor_size_mm) > 0:
        expected.append((focal_mm / float(max(sensor_size_mm)) * long_side,
                         f"the lens {focal_mm:g} mm on a {sensor_size_mm[0]:g}x{sensor_size_mm[1]:g} mm sensor"))
    for f_exp, what in expected:
        r = focal_px / f_exp
        if abs(r - 1) > tolerance:
            hint = (" (the value looks like sensor-array pixels, not output pixels)" if r > 1.5 else
                    " (a cropped or stabilised output?)" if r > 1 else " (a smaller focal than the full sensor "
                    "width allows: wrong pixels?)")
            out.append(f"focal {focal_px:.1f} px at {width}x{height} is {r:.2f}x the {f_exp:.1f} px that "
                       f"{what} implies for an uncropped output{hint}")
    return out


__all__ = [
    "FOV_RANGE_DEG", "GyroCoverage", "NAMES", "PREFIX", "SOURCES", "SYNC_ESTIMATES", "WARNING_PREFIX",
    "assumption_lines", "assumptions", "describe", "focal_check", "gyro_coverage", "mark", "parse",
    "provenance", "warn", "warnings"
]
