"""Growing the live sync's gyro track: amortised O(1) buffers vs the old concatenation.

``RawGyroTrack.extend`` (``phonedeblur/sync/transfer.py``) is called once per gyro batch
of a live session (200 Hz in batches of 20: 10 calls a second, for hours). It used to
concatenate each batch onto whole copies of its arrays, so a batch cost O(samples so far)
and a session O(n²). Now it appends into buffers whose capacity doubles.

The old method is measured in the same run: the same class with its buffers swapped for
concatenation (``Concatenating``, as in ``tests/test_gyro_track.py``, which checks that
both give bit-identical content). Both run on the same spans of a simulated 200 Hz gyro
fed in 20-sample batches; the new one also on the full ``--minutes`` span. Printed per
span: seconds for each, their ratio, and the cost of the last 1000 batches (flat for the
new, growing for the old). The old method's time over the full span is extrapolated from
its measured spans by a fit ``a·n + b·n²`` and labelled as such.

Timings on a shared machine are noisy; the ratios are what to compare.

Run: ``python benchmarks/bench_gyro_track.py [--minutes 60] [--old-minutes 1 2 4]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from phonedeblur.model import GyroSeries
from phonedeblur.sync import transfer
from phonedeblur.sync.transfer import RawGyroTrack

RATE_HZ = 200
BATCH = 20


class Concatenating:
    """The old growth: a new whole array per append."""

    def __init__(self, dtype, width=None):
        self._shape = () if width is None else (width,)
        self.view = np.zeros((0,) + self._shape, dtype)

    def append(self, rows):
        self.view = np.concatenate([self.view, np.asarray(rows, self.view.dtype).reshape((-1,) + self._shape)])


def gyro(minutes: float, rng) -> tuple[np.ndarray, np.ndarray]:
    n = int(minutes * 60 * RATE_HZ)
    t = (np.arange(n) * (1e9 / RATE_HZ) + rng.normal(0, 2e5, n)).astype(np.int64)
    w = 0.3 * np.sin(2 * np.pi * 4.0 * t[:, None] * 1e-9 + np.arange(3)) + rng.normal(0, 0.01, (n, 3))
    return t, w


def run(t, w, growth) -> tuple[float, float]:
    """(total seconds, seconds of the last 1000 batches) of feeding ``t, w`` in batches."""
    saved = transfer._Growing
    transfer._Growing = growth
    try:
        track = RawGyroTrack()
        nb = (t.size + BATCH - 1) // BATCH
        t0 = time.perf_counter()
        t_tail = t0
        for b in range(nb):
            if b == nb - 1000:
                t_tail = time.perf_counter()
            track.extend(GyroSeries(t[b * BATCH:(b + 1) * BATCH], w[b * BATCH:(b + 1) * BATCH]))
        t1 = time.perf_counter()
        return t1 - t0, t1 - t_tail
    finally:
        transfer._Growing = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="span for the new method")
    ap.add_argument("--old-minutes", type=float, nargs="+", default=[1.0, 2.0, 4.0],
                    help="spans on which both methods run (the old one is quadratic)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t_all, w_all = gyro(max([args.minutes] + args.old_minutes), rng)
    print(f"{RATE_HZ} Hz gyro in batches of {BATCH}; seconds (last 1000 batches)")
    ns, olds = [], []
    for m in args.old_minutes:
        n = int(m * 60 * RATE_HZ)
        new_s, new_tail = run(t_all[:n], w_all[:n], saved_growing)
        old_s, old_tail = run(t_all[:n], w_all[:n], Concatenating)
        ns.append(n)
        olds.append(old_s)
        print(f"{m:6.1f} min {n:8d} samples: new {new_s:7.2f} s ({new_tail:.2f})  old {old_s:7.2f} s "
              f"({old_tail:.2f})  old/new {old_s / new_s:6.1f}x")
    n = int(args.minutes * 60 * RATE_HZ)
    new_s, new_tail = run(t_all[:n], w_all[:n], saved_growing)
    line = f"{args.minutes:6.1f} min {n:8d} samples: new {new_s:7.2f} s ({new_tail:.2f})"
    if len(ns) >= 2:
        A = np.array([[k, k * k] for k in ns], float)
        a, b = np.linalg.lstsq(A, np.array(olds), rcond=None)[0]
        est = a * n + b * n * n
        line += f"  old (extrapolated a·n+b·n² from the spans above) {est:9.0f} s  old/new ~{est / new_s:.0f}x"
    print(line)


saved_growing = transfer._Growing

if __name__ == "__main__":
    main()
