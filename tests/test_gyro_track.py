"""``RawGyroTrack`` grows in amortised O(1) per sample, with the same content as before.

The track used to concatenate every batch onto whole copies of its arrays (quadratic over
a long live session). Now it appends into buffers whose capacity doubles. The old method
is the same arithmetic with every buffer replaced by concatenation: that is
``Concatenating`` below, swapped in for the buffers, and the content must be equal bit
for bit (``benchmarks/bench_gyro_track.py`` measures the speed of both in one run).
"""

from __future__ import annotations

import numpy as np
import pytest

from phonedeblur.model import GyroSeries
from phonedeblur.sync import transfer
from phonedeblur.sync.transfer import RawGyroTrack

FIELDS = ("times_ns", "omega", "quats", "cumulative", "quat_integral", "raw_times_ns", "raw_omega")


class Concatenating:
    """The old growth: a new whole array per append (``np.concatenate``)."""

    def __init__(self, dtype, width=None):
        self._shape = () if width is None else (width,)
        self.view = np.zeros((0,) + self._shape, dtype)

    def append(self, rows):
        self.view = np.concatenate([self.view, np.asarray(rows, self.view.dtype).reshape((-1,) + self._shape)])


def _gyro(rng, n=6000):
    t = np.cumsum(rng.integers(4_000_000, 6_000_000, n)).astype(np.int64)
    t[n // 3:] += 40_000_000            # a gap: its interval is linear, not cubic
    w = rng.normal(0, 1, (n, 3))
    return t, w


def _feed(track, t, w, rng):
    i = 0
    while i < t.size:
        k = int(rng.integers(1, 40))
        track.extend(GyroSeries(t[i:i + k], w[i:i + k]))
        if rng.random() < 0.1:                         # repeated / late samples are ignored
            track.extend(GyroSeries(t[max(i - 3, 0):i + 1], w[max(i - 3, 0):i + 1]))
        i += k
    track.flush()
    return track


@pytest.mark.parametrize("seed", [0, 1])
def test_growing_buffers_give_the_content_of_concatenation(seed, monkeypatch):
    t, w = _gyro(np.random.default_rng(seed))
    growing = transfer._Growing
    new = _feed(RawGyroTrack(), t, w, np.random.default_rng(100 + seed))
    monkeypatch.setattr(transfer, "_Growing", Concatenating)
    old = _feed(RawGyroTrack(), t, w, np.random.default_rng(100 + seed))
    assert isinstance(old._t_buf, Concatenating) and isinstance(new._t_buf, growing)
    for name in FIELDS:
        a, b = getattr(new, name), getattr(old, name)
        assert a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b), name
    s = np.linspace(new.start_ns, new.end_ns - 1e7, 500)
    assert np.array_equal(new.window_mean(s, 8e6), old.window_mean(s, 8e6))
    assert len(new) == 4 * (t.size - 1) + 1


def test_views_taken_earlier_keep_their_content():
    """A view handed out before more samples came (and the buffer moved) is unchanged."""
    t, w = _gyro(np.random.default_rng(3), n=400)
    tr = RawGyroTrack()
    tr.extend(GyroSeries(t[:100], w[:100]))
    early = tr.quats
    snapshot = early.copy()
    for i in range(100, 400, 20):
        tr.extend(GyroSeries(t[i:i + 20], w[i:i + 20]))
    assert np.array_equal(early, snapshot) and np.array_equal(tr.quats[:len(early)], snapshot)
    assert tr._q_buf._a.shape[0] < 4 * len(tr)       # capacity at most doubles past the content
