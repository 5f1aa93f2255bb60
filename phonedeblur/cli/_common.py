"""Shared CLI helpers: consoles, JSON output, number formatting."""

from __future__ import annotations

import json
import math
import os
import sys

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
