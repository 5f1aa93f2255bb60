"""CLI start-up time: ``phonedeblur --help`` and ``phonedeblur info --help`` as separate
processes, against the bare interpreter (``python -c pass``) and against building the
parser with every subcommand imported (what ``--help`` did before the lazy registry),
timed in the same run. Prints the median wall time of each (s) and its ratio to the bare
interpreter.

Run from the repository root: ``PYTHONPATH=$PWD python benchmarks/bench_cli_startup.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

CASES = {
    "python -c pass (baseline)": ["-c", "pass"],
    "phonedeblur --help": ["-m", "phonedeblur", "--help"],
    "phonedeblur info --help": ["-m", "phonedeblur", "info", "--help"],
    "all subcommands imported": ["-c", "from phonedeblur.cli import build_parser; build_parser(full=True)"],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="runs per case (median reported)")
    args = ap.parse_args()
    env = dict(os.environ)
    times = {k: [] for k in CASES}
    for _ in range(args.repeat):
        for name, argv in CASES.items():
            t = time.perf_counter()
            subprocess.run([sys.executable, *argv], env=env, stdout=subprocess.DEVNULL, check=True)
            times[name].append(time.perf_counter() - t)
    base = statistics.median(times["python -c pass (baseline)"])
    for name, ts in times.items():
        m = statistics.median(ts)
        print(f"{name:32s} {m:7.3f} s  x{m / base:5.1f} of the bare interpreter")


if __name__ == "__main__":
    main()
