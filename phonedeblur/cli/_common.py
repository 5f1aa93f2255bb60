"""Shared CLI helpers: consoles, JSON output, and the validators every command uses at the
boundary (numbers, ports, outputs: same-file refusal, no overwrite without --force,
temporary file + rename)."""

from __future__ import annotations

import json
import math
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
from rich.console import Console

#: Width for output that is not a terminal (a pipe, a log file): wide enough that rich
#: never wraps a line or a table row there (greppable logs); ``COLUMNS`` still wins.
PIPE_WIDTH = 10_000


def make_console(stderr: bool = False) -> Console:
    """A rich console: terminal width on a terminal, no wrapping in pipes and files."""
    stream = sys.stderr if stderr else sys.stdout
    tty = hasattr(stream, "isatty") and stream.isatty()
    width = None if tty or os.environ.get("COLUMNS") else PIPE_WIDTH
    return Console(stderr=stderr, highlight=False, width=width, soft_wrap=not tty)


console = make_console()
err_console = make_console(stderr=True)


def json_safe(o):
    """``o`` with numpy values as Python ones and NaN/±Infinity as ``None`` (JSON ``null``:
    strict JSON has no NaN), recursively through dicts, lists and tuples."""
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist())
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (int, np.integer)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(float(o)) else None
    if o is None or isinstance(o, str):
        return o
    return str(o)


def print_json(obj) -> None:
    """Write ``obj`` as strict JSON to stdout (numpy values converted, NaN/Infinity as null)."""
    sys.stdout.write(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def add_json_flag(parser) -> None:
    parser.add_argument("--json", action="store_true", help="machine-readable JSON on stdout")


def speed_or_max(text: str) -> float | None:
    """argparse type for a replay speed or rate: a positive number, or ``max`` (None: as fast as possible)."""
    if text == "max":
        return None
    v = float(text)
    if not v > 0:
        raise ValueError(text)
    return v


def _default(o):
    """``json.dumps`` fallback for numpy values (prefer :func:`json_safe`, which also maps NaN)."""
    return json_safe(o)


# --------------------------------------------------------------------------- validation
# Everything a command is given is checked here, at the boundary, before any work: a bad
# number is a usage error (argparse, exit 64, naming the option); an output that cannot be
# written, that would overwrite something without --force, or that is one of the inputs
# is a PhonedeblurError (exit 2, naming the path) raised before anything is read.

#: Image file types the CLI writes (OpenCV encoders that every build has).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def _number(text: str, conv, name: str):
    import argparse

    try:
        v = conv(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not {name}") from None
    if isinstance(v, float) and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def number(lo: float | None = None, hi: float | None = None, *, integer: bool = False, open_lo: bool = False):
    """argparse ``type=`` for a finite number in ``[lo, hi]`` (``(lo, hi]`` with
    ``open_lo``); NaN and ±inf are refused, and so is ``1e30`` where ``hi`` bounds it."""
    import argparse

    kind = "an integer" if integer else "a number"

    def conv(text: str):
        v = _number(text, int if integer else float, kind)
        if lo is not None and (v <= lo if open_lo else v < lo):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if open_lo else '>='} {lo:g}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{text} must be <= {hi:g}")
        return v

    conv.__name__ = "integer" if integer else "number"
    return conv


positive = number(0, open_lo=True)
non_negative = number(0)
finite = number()
positive_int = number(1, integer=True)
non_negative_int = number(0, integer=True)
#: a time in seconds that fits int64 nanoseconds (±292 years)
time_s = number(-9.2e9, 9.2e9)


def port_url(text: str) -> str:
    """argparse ``type=`` for a link port: a device path, ``pty``, or a pyserial URL; a
    ``socket://HOST:PORT`` must have a port in 0..65535 (0: any free port, for
    ``stream``)."""
    import argparse

    if text.startswith("socket://"):
        host, _, port = text[len("socket://"):].rpartition(":")
        try:
            p = int(port.split("?")[0])
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected socket://HOST:PORT") from None
        if not host or not 0 <= p <= 65535:
            raise argparse.ArgumentTypeError(f"{text!r}: port must be within 0..65535 and a host given")
    elif not text:
        raise argparse.ArgumentTypeError("an empty port")
    return text


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output(path: str | os.PathLike, *, option: str = "--output", inputs=(), outputs=(), force: bool = False,
                 directory: bool = False, suffixes: tuple[str, ...] | None = None) -> Path:
    """Check an output before any work and return it as a ``Path``.

    Refused (:class:`~phonedeblur.errors.PhonedeblurError`, naming ``option`` and the
    path): the same file as one of ``inputs`` (by inode, whatever the spelling) or the
    path of one of the command's other ``outputs``; an
    existing file, or a non-empty output directory, without ``force``; a file output that is
    a directory or whose suffix is not in ``suffixes``; a missing or unwritable parent
    directory (or directory output)."""
    from ..errors import PhonedeblurError

    p = Path(path)
    where = f"{option} {path}"
    for i in inputs:
        if i is not None and (_same_file(p, Path(i)) or p.resolve() == Path(i).resolve()):
            raise PhonedeblurError(f"{where}: is the input {i}; refusing to write over it (choose another path)")
    for o in outputs:
        if o is not None and Path(o).resolve() == p.resolve():
            raise PhonedeblurError(f"{where}: is also another output of this command ({o})")
    if directory:
        if p.exists() and not p.is_dir():
            raise PhonedeblurError(f"{where}: exists and is not a directory")
        if p.is_dir() and not force and any(p.iterdir()):
            raise PhonedeblurError(f"{where}: directory exists and is not empty; pass --force to write into it")
        target = p if p.exists() else p.parent
    else:
        if p.is_dir():
            raise PhonedeblurError(f"{where}: is a directory; give a file name")
        if suffixes is not None and p.suffix.lower() not in suffixes:
            raise PhonedeblurError(f"{where}: unknown or missing file type {p.suffix or '(none)'!r}; "
                                   f"use one of {', '.join(suffixes)}")
        if p.exists() and not force:
            raise PhonedeblurError(f"{where}: exists; pass --force to overwrite it")
        target = p.parent
    target = target if str(target) else Path(".")
    if not target.is_dir():
        raise PhonedeblurError(f"{where}: directory {target} does not exist")
    if not os.access(target, os.W_OK | os.X_OK):
        raise PhonedeblurError(f"{where}: directory {target} is not writable")
    return p


def add_force_flag(parser) -> None:
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix) and rename it to ``path`` once
    the block succeeds, so a failed or interrupted command never leaves half an output
    or destroys a previous one; the temporary file is removed on failure."""
    p = Path(path)
    tmp = p.with_name(f".{p.stem}.partial-{os.getpid()}{p.suffix}")
    try:
        yield tmp
        os.replace(tmp, p)
    finally:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
