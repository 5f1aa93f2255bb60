"""Shared CLI helpers: consoles, JSON output, number formatting."""

from __future__ import annotations

import json
import sys

import numpy as np
from rich.console import Console

console = Console(highlight=False)
err_console = Console(stderr=True, highlight=False)


def _default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return str(o)


def print_json(obj) -> None:
    """Write ``obj`` as JSON to stdout (numpy values converted)."""
    sys.stdout.write(json.dumps(obj, indent=2, default=_default) + "\n")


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
