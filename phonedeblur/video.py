"""Deblurred frames as a video file, and the flicker measure of a frame sequence.

``deblur --all --video OUT.mp4`` (issue #19, *video deblurring*) writes every deblurred
frame of a recording into one H.264 video through PyAV (``av``, a declared dependency),
each frame at its own presentation time: ``pts = (t_i − t_0)`` of the frame timestamps
(start of exposure of the top row, int64 ns, :mod:`phonedeblur.model`) in units of
:data:`TIME_BASE` (10 µs), so frames that could not be deblurred (skipped) leave a gap in
time instead of shifting every later frame. H.264 4:2:0 needs even sizes: a frame with an
odd width or height is padded by repeating its last column / row (stated in
:func:`write_video`'s record). The encoder's quality is ``crf`` (x264's constant rate factor;
default 16, assumed "visually lossless" for deblurred photos; settable).

Flicker (:func:`flicker`): the mean over consecutive frames of the mean absolute
difference, in grey levels of the 8-bit display image, ``F = 1/(N−1) Σ_i mean|O_{i+1} − O_i|``;
for a deblurred sequence it is compared with the same of the true latent frames
(``benchmarks/bench_multi.py video``: ``F_out / F_truth − 1``, within ±10 % targeted).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterable

import numpy as np

from .errors import ValidationError

#: Video container suffixes :func:`write_video` accepts.
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov")
#: Presentation-time unit of the written stream, seconds.
TIME_BASE = Fraction(1, 100_000)


@dataclass(frozen=True)
class VideoRecord:
    """What :func:`write_video` wrote.

    Attributes
    ----------
    path : str
    frames : int
    width, height : int
        Of the encoded stream (the frames' size, padded to even).
    padded : tuple of int
        Columns and rows added by repeating the last one (0 or 1 each).
    rate_hz : float
        The nominal frame rate written in the container: 1 / the median frame interval.
    duration_s : float
        Time of the last frame minus the first.
    codec : str
    crf : int
    """

    path: str
    frames: int
    width: int
    height: int
    padded: tuple
    rate_hz: float
    duration_s: float
    codec: str
    crf: int


def nominal_rate(timestamps_ns) -> Fraction:
    """1 / the median interval of increasing frame timestamps (ns) as a fraction (Hz); 30 Hz
    (assumed, named in :class:`VideoRecord`) for a single frame."""
    t = np.asarray(timestamps_ns, np.int64)
    if t.size < 2:
        return Fraction(30)
    d = float(np.median(np.diff(t)))
    return Fraction(1e9 / d).limit_denominator(1001)


def write_video(path, frames: Iterable[np.ndarray], timestamps_ns, *, crf: int = 16,
                codec: str = "libx264") -> VideoRecord:
    """Write 8-bit frames (``(H, W)`` grey or ``(H, W, 3)`` RGB, all one size) as a video.

    Parameters
    ----------
    path : str or Path
        ``.mp4``, ``.mkv`` or ``.mov``.
    frames : iterable of uint8 arrays
    timestamps_ns : sequence of int
        Each frame's timestamp (ns, strictly increasing); the presentation times are
        relative to the first.
    crf : int
        x264 constant rate factor, 0 (lossless) … 51.
    codec : str
        An encoder PyAV has (``libx264`` default).

    Raises
    ------
    ValidationError
        No frame, sizes or dtypes that differ, timestamps not increasing or not one per
        frame, an unknown suffix or codec, or PyAV missing.
    """
    try:
        import av
    except ImportError as e:   # a declared dependency; a broken install says so
        raise ValidationError(f"{path}: writing a video needs PyAV (pip install av): {e}") from None
    p = Path(path)
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValidationError(f"{path}: unknown video type {p.suffix or '(none)'!r}; "
                              f"use one of {', '.join(VIDEO_SUFFIXES)}")
    if codec not in av.codecs_available:
        raise ValidationError(f"{path}: PyAV has no {codec!r} encoder")
    if not (isinstance(crf, (int, np.integer)) and 0 <= crf <= 51):
        raise ValidationError(f"write_video: crf must be an integer in 0..51, got {crf!r}")
    frames = list(frames)
    t = np.asarray(timestamps_ns, np.int64)
    if not frames:
        raise ValidationError(f"{path}: no frame to write")
    if t.shape != (len(frames),):
        raise ValidationError(f"{path}: {t.size} timestamps for {len(frames)} frames")
    if np.any(np.diff(t) <= 0):
        raise ValidationError(f"{path}: frame timestamps must increase strictly")
    shape = frames[0].shape
    for n, f in enumerate(frames):
        if f.dtype != np.uint8 or f.shape != shape or f.ndim not in (2, 3) or (f.ndim == 3 and f.shape[2] != 3):
            raise ValidationError(f"{path}: frame {n} is {f.dtype} {f.shape}; expected uint8 {shape} (grey or RGB)")
    h, w = shape[:2]
    pad = (w % 2, h % 2)
    rate = nominal_rate(t)
    ticks = [int(round((x - t[0]) * 1e-9 / TIME_BASE)) for x in t]
    if len(set(ticks)) != len(ticks):
        raise ValidationError(f"{path}: two frames closer than {float(TIME_BASE) * 1e6:.0f} µs")
    with av.open(str(p), "w") as c:
        s = c.add_stream(codec, rate=rate)
        s.width, s.height, s.pix_fmt = w + pad[0], h + pad[1], "yuv420p"
        s.codec_context.time_base = TIME_BASE
        s.options = {"crf": str(int(crf))}
        for f, tick in zip(frames, ticks):
            img = np.pad(f, ((0, pad[1]), (0, pad[0])) + ((0, 0),) * (f.ndim - 2), mode="edge")
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24" if img.ndim == 3 else "gray")
            vf.pts, vf.time_base = tick, TIME_BASE
            for pkt in s.encode(vf):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return VideoRecord(path=str(p), frames=len(frames), width=w + pad[0], height=h + pad[1], padded=pad,
                       rate_hz=float(rate), duration_s=float(t[-1] - t[0]) * 1e-9, codec=codec, crf=int(crf))


def read_video(path) -> tuple[list[np.ndarray], np.ndarray]:
    """Every frame of a video as RGB uint8 and its presentation time in ns (PyAV)."""
    import av

    out, ts = [], []
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        for f in c.decode(s):
            out.append(f.to_ndarray(format="rgb24"))
            ts.append(int(round(float(f.pts * f.time_base) * 1e9)))
    return out, np.array(ts, np.int64)


def flicker(frames) -> float:
    """``F = 1/(N−1) Σ_i mean|O_{i+1} − O_i|`` of a frame sequence (grey levels; see the module docs)."""
    seq = [np.asarray(f, np.float64) for f in frames]
    if len(seq) < 2:
        raise ValidationError(f"flicker needs at least 2 frames, got {len(seq)}")
    if any(f.shape != seq[0].shape for f in seq):
        raise ValidationError("flicker: frames differ in size")
    return float(np.mean([np.abs(b - a).mean() for a, b in zip(seq[:-1], seq[1:])]))


__all__ = ["TIME_BASE", "VIDEO_SUFFIXES", "VideoRecord", "flicker", "nominal_rate", "read_video", "write_video"]
