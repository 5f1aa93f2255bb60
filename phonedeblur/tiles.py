"""Tile grids: the image split into overlapping tiles, each deblurred with its own kernel.

A :class:`TileGrid` is pure geometry. Kernel builders (:mod:`phonedeblur.kernels`) choose
a grid and attach one kernel per tile; the deconvolution splits an image along it and
blends the results back with smooth windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ValidationError


@dataclass(frozen=True)
class TileGrid:
    """Tiles of an ``(height, width)`` image.

    The *cores* partition the image: tile ``(i, j)`` owns rows
    ``row_edges[i]:row_edges[i+1]`` and columns ``col_edges[j]:col_edges[j+1]``. Each tile
    extends ``overlap_px`` beyond its core on every side (clipped to the image); blending
    windows fall off across that overlap.

    Attributes
    ----------
    height, width : int
    row_edges : (ny + 1,) int64, from 0 to height, strictly increasing
    col_edges : (nx + 1,) int64, from 0 to width, strictly increasing
    overlap_px : int
    """

    height: int
    width: int
    row_edges: np.ndarray
    col_edges: np.ndarray
    overlap_px: int = 16

    def __post_init__(self):
        for name, edges, size in (("row_edges", self.row_edges, self.height), ("col_edges", self.col_edges, self.width)):
            e = np.asarray(edges, dtype=np.int64)
            if e.ndim != 1 or e.size < 2 or e[0] != 0 or e[-1] != size or np.any(np.diff(e) <= 0):
                raise ValidationError(f"TileGrid.{name} must increase strictly from 0 to {size}, got {e.tolist()}")
            object.__setattr__(self, name, e)
        if self.overlap_px < 0:
            raise ValidationError(f"TileGrid.overlap_px must be >= 0, got {self.overlap_px}")

    @classmethod
    def uniform(cls, height: int, width: int, ny: int, nx: int, overlap_px: int = 16) -> "TileGrid":
        """``ny × nx`` tiles of (nearly) equal size."""
        return cls(height, width, np.round(np.linspace(0, height, ny + 1)).astype(np.int64),
                   np.round(np.linspace(0, width, nx + 1)).astype(np.int64), overlap_px)

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``: number of tile rows and columns."""
        return (self.row_edges.size - 1, self.col_edges.size - 1)

    def core(self, i: int, j: int) -> tuple[slice, slice]:
        """Rows and columns owned by tile ``(i, j)``."""
        return (slice(int(self.row_edges[i]), int(self.row_edges[i + 1])),
                slice(int(self.col_edges[j]), int(self.col_edges[j + 1])))

    def extent(self, i: int, j: int) -> tuple[slice, slice]:
        """Core plus overlap, clipped to the image."""
        o = self.overlap_px
        return (slice(max(int(self.row_edges[i]) - o, 0), min(int(self.row_edges[i + 1]) + o, self.height)),
                slice(max(int(self.col_edges[j]) - o, 0), min(int(self.col_edges[j + 1]) + o, self.width)))

    def centre(self, i: int, j: int) -> tuple[float, float]:
        """``(u, v)`` pixel centre of tile ``(i, j)``'s core."""
        return (0.5 * (self.col_edges[j] + self.col_edges[j + 1] - 1),
                0.5 * (self.row_edges[i] + self.row_edges[i + 1] - 1))
