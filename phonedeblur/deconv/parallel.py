"""Row chunking and row-range threading shared by the w-step and the spectral division."""

from __future__ import annotations

import cv2
import numpy as np

#: Elements per row chunk of the w-step and the spectral division (a few hundred kB of
#: scratch: stays in L2).
CHUNK_ELEMS = 48 * 1024
#: Smallest stack (channels × domain pixels) for which the pixel work is split over threads.
THREAD_MIN_PIXELS = 400_000


def run_rows(pool, nthreads: int, nrows: int, fn):
    """Call ``fn(t, r0, r1)`` on ``nthreads`` contiguous row ranges, on ``pool`` if given."""
    if nthreads == 1:
        fn(0, 0, nrows)
        return None
    bounds = [nrows * t // nthreads for t in range(nthreads + 1)]
    if pool is None:
        for t in range(nthreads):
            fn(t, bounds[t], bounds[t + 1])
        return None
    futures = [pool.submit(fn, t, bounds[t], bounds[t + 1]) for t in range(nthreads)]
    return [f.result() for f in futures]


def min_max(I: np.ndarray, pool, nthreads: int) -> tuple[float, float]:
    """Smallest and largest value of a (C, Hp, Wp) stack."""
    flat = I.reshape(-1, I.shape[-1])
    res = run_rows(pool, nthreads, flat.shape[0], lambda t, a, b: cv2.minMaxLoc(flat[a:b])[:2])
    if res is None:
        return cv2.minMaxLoc(flat)[:2]
    return min(r[0] for r in res), max(r[1] for r in res)


__all__ = ["CHUNK_ELEMS", "THREAD_MIN_PIXELS", "min_max", "run_rows"]
