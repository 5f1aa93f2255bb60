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


# ----------------------------------------------------------------------------- split / blend

def tile_region(grid: TileGrid, i: int, j: int, margin_px=0) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Support of tile ``(i, j)`` enlarged by ``margin_px`` and where its extent lies in it.

    Parameters
    ----------
    grid : TileGrid
    i, j : int
        Tile row and column.
    margin_px : int or (int, int)
        Extra rows / columns on each side beyond the extent (e.g. the kernel radius, so a
        deconvolution of the region is exact on the extent); clipped to the image.

    Returns
    -------
    region : (slice, slice)
        Rows and columns of the image to process.
    inner : (slice, slice)
        The tile's :meth:`TileGrid.extent`, relative to ``region``.
    """
    my, mx = (margin_px, margin_px) if np.isscalar(margin_px) else margin_px
    ey, ex = grid.extent(i, j)
    ry = slice(max(ey.start - int(my), 0), min(ey.stop + int(my), grid.height))
    rx = slice(max(ex.start - int(mx), 0), min(ex.stop + int(mx), grid.width))
    return (ry, rx), (slice(ey.start - ry.start, ey.stop - ry.start), slice(ex.start - rx.start, ex.stop - rx.start))


def split_tiles(image: np.ndarray, grid: TileGrid, margin_px=0) -> list[list[np.ndarray]]:
    """Views of ``image`` (``(H, W[, C])``) over each tile's :func:`tile_region`."""
    img = np.asarray(image)
    if img.shape[:2] != (grid.height, grid.width):
        raise ValidationError(f"split_tiles: image shape {img.shape} does not match grid {grid.height}x{grid.width}")
    ny, nx = grid.shape
    return [[img[tile_region(grid, i, j, margin_px)[0]] for j in range(nx)] for i in range(ny)]


def _ramp_1d(edges: np.ndarray, k: int, overlap: int, size: int) -> np.ndarray:
    """1-D window of tile ``k`` along one axis, over its extent.

    At each interior edge ``e`` the weight falls from 1 to 0 across ``[e − o, e + o)`` as
    ``½(1 + cos(π t))``, ``t = (x + ½ − (e − o)) / 2o`` (pixel centres), and the neighbour's
    weight is its complement, so the windows of one axis sum to 1 (a partition of unity)
    wherever the overlap is at most half the smallest core. At the image border: 1.
    """
    o = min(overlap, int(np.min(np.diff(edges))) // 2)
    start, stop = max(int(edges[k]) - overlap, 0), min(int(edges[k + 1]) + overlap, size)
    x = np.arange(start, stop, dtype=np.float64) + 0.5
    w = np.ones(x.size)
    if o > 0:
        if k > 0:
            t = np.clip((x - (edges[k] - o)) / (2 * o), 0, 1)
            w *= 0.5 * (1 - np.cos(np.pi * t))
        if k < edges.size - 2:
            t = np.clip((x - (edges[k + 1] - o)) / (2 * o), 0, 1)
            w *= 0.5 * (1 + np.cos(np.pi * t))
    elif k > 0 or k < edges.size - 2:
        core = (x >= edges[k]) & (x < edges[k + 1])
        w *= core
    return w


def tile_window(grid: TileGrid, i: int, j: int) -> np.ndarray:
    """Blending weight of tile ``(i, j)`` over its :meth:`TileGrid.extent`, float32.

    Separable raised-cosine ramps (:func:`_ramp_1d`); the windows of all tiles sum to 1 at
    every pixel, are C¹-smooth, and equal 1 in the part of a core farther than the overlap
    from any neighbour.
    """
    wy = _ramp_1d(grid.row_edges, i, grid.overlap_px, grid.height)
    wx = _ramp_1d(grid.col_edges, j, grid.overlap_px, grid.width)
    return np.outer(wy, wx).astype(np.float32)


def blend_tiles(tiles, grid: TileGrid) -> np.ndarray:
    """Blend per-tile results (each over its :meth:`TileGrid.extent`) into one image.

    Parameters
    ----------
    tiles : list of ny lists of nx arrays
        Tile ``(i, j)`` shaped like ``grid.extent(i, j)`` (``(h, w)`` or ``(h, w, C)``).
    grid : TileGrid

    Returns
    -------
    (H, W[, C]) float32
        ``Σ w_ij · tile_ij / Σ w_ij`` with the windows of :func:`tile_window` (the
        normalisation only matters where the overlap had to be clipped).
    """
    ny, nx = grid.shape
    if len(tiles) != ny or any(len(row) != nx for row in tiles):
        raise ValidationError(f"blend_tiles: expected {ny} rows of {nx} tiles")
    first = np.asarray(tiles[0][0])
    extra = first.shape[2:]
    acc = np.zeros((grid.height, grid.width) + extra, np.float32)
    wsum = np.zeros((grid.height, grid.width), np.float32)
    for i in range(ny):
        for j in range(nx):
            sl = grid.extent(i, j)
            t = np.asarray(tiles[i][j], dtype=np.float32)
            want = (sl[0].stop - sl[0].start, sl[1].stop - sl[1].start)
            if t.shape[:2] != want or t.shape[2:] != extra:
                raise ValidationError(f"blend_tiles: tile ({i}, {j}) has shape {t.shape}, expected {want + extra}")
            w = tile_window(grid, i, j)
            acc[sl] += t * (w[..., None] if extra else w)
            wsum[sl] += w
    if np.any(wsum <= 0):
        raise ValidationError("blend_tiles: some pixels are covered by no tile window")
    return acc / (wsum[..., None] if extra else wsum)


def tiles_reaching(pixels: np.ndarray, grid: TileGrid) -> np.ndarray:
    """``(ny, nx)`` bool: which tiles' :meth:`TileGrid.extent` holds a True pixel of ``pixels`` (``(H, W)``)."""
    p = np.asarray(pixels, dtype=bool)
    if p.shape != (grid.height, grid.width):
        raise ValidationError(f"tiles_reaching: pixels has shape {p.shape}, expected {(grid.height, grid.width)}")
    ny, nx = grid.shape
    return np.array([[bool(p[grid.extent(i, j)].any()) for j in range(nx)] for i in range(ny)]).reshape(ny, nx)


def overlap_disagreement(tiles, grid: TileGrid, weight=None, transform=None) -> tuple[np.ndarray, np.ndarray]:
    """How much adjacent tiles' solutions disagree where they overlap: the seam the blend hides.

    :func:`blend_tiles` ramps from one tile's solution to its neighbour's across their
    common overlap (``2·overlap_px`` wide); where the two differ by ``d`` there, the blended
    image carries a ramp of height ``d`` across the tile boundary that the image content
    does not have, a seam. A model and solver that are consistent across tiles (the same
    kernel on both and converged) give ``d`` ≈ 0 away from the image border.

    Parameters
    ----------
    tiles : list of ny lists of nx arrays
        Per-tile solutions over their :meth:`TileGrid.extent` (``deconvolve_tiles(...,
        stats=...)["tiles"]``), ``(h, w)`` or ``(h, w, C)``.
    grid : TileGrid
    weight : (H, W) array, optional
        Pixel weights of the mean (e.g. a data mask, or ``1 − mask`` for the unobserved
        pixels); None: all 1. A pair whose overlap has no weight gets nan.
    transform : callable, optional
        Applied to both solutions before differencing (e.g. to display levels).

    Returns
    -------
    across_rows : (ny − 1, nx) float64
        Weighted RMS of ``tile(i, j) − tile(i+1, j)`` over their common overlap (channels
        pooled), the seam along the horizontal boundary between them.
    across_cols : (ny, nx − 1) float64
        The same for ``tile(i, j) − tile(i, j+1)`` (vertical boundaries).
    """
    ny, nx = grid.shape
    if len(tiles) != ny or any(len(row) != nx for row in tiles):
        raise ValidationError(f"overlap_disagreement: expected {ny} rows of {nx} tiles")
    if weight is not None:
        weight = np.asarray(weight, np.float64)
        if weight.shape != (grid.height, grid.width):
            raise ValidationError(f"overlap_disagreement: weight has shape {weight.shape}, "
                                  f"expected {(grid.height, grid.width)}")
    f = (lambda x: x) if transform is None else transform

    def pair(a, b):
        ea, eb = grid.extent(*a), grid.extent(*b)
        rs = slice(max(ea[0].start, eb[0].start), min(ea[0].stop, eb[0].stop))
        cs = slice(max(ea[1].start, eb[1].start), min(ea[1].stop, eb[1].stop))
        if rs.stop <= rs.start or cs.stop <= cs.start:
            return float("nan")
        cut = lambda e, t: np.asarray(t, np.float64)[rs.start - e[0].start:rs.stop - e[0].start,
                                                       cs.start - e[1].start:cs.stop - e[1].start]
        d = f(cut(ea, tiles[a[0]][a[1]])) - f(cut(eb, tiles[b[0]][b[1]]))
        d2 = (d * d).mean(axis=2) if d.ndim == 3 else d * d
        w = np.ones(d2.shape) if weight is None else weight[rs, cs]
        return float(np.sqrt((w * d2).sum() / w.sum())) if w.sum() > 0 else float("nan")

    across_rows = np.array([[pair((i, j), (i + 1, j)) for j in range(nx)] for i in range(ny - 1)]).reshape(ny - 1, nx)
    across_cols = np.array([[pair((i, j), (i, j + 1)) for j in range(nx - 1)] for i in range(ny)]).reshape(ny, nx - 1)
    return across_rows, across_cols


__all__ = ["TileGrid", "blend_tiles", "overlap_disagreement", "split_tiles", "tile_region", "tile_window",
           "tiles_reaching"]
