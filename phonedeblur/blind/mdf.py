"""Motion density functions (MDF) over a discretised space of camera rotations.

Seed 000 ("Rolling Shutter Cameras", Mohan, Rajagopalan & Seetharaman, ICCV 2017) builds
on the transformation spread function of Whyte et al. (IJCV 2012): a blurred image is a
weighted sum of warped copies of the latent image, one per camera pose ``p`` of a
discretised pose space ``P``::

    B' = Σ_{p ∈ P} w'(p) · L'_p          (seed 000, eq. 2; one "block" of rows)

with ``w'(p) ≥ 0`` the fraction of the exposure the camera spent at pose ``p`` (the MDF,
``Σ_p w'(p) = 1``). Under a rolling shutter every row has its own exposure window, so
seed 000 splits the image into *blocks* of rows whose windows overlap by at least
``Γ(r) ≥ 0.8`` (eq. 1, :func:`phonedeblur.kernels.pose_overlap`) and gives each block its
own MDF ``w_b`` over one shared pose space and one shared latent image.

Pose space
----------
Poses are rotations of the camera about its optical centre relative to the latent
reference orientation ``R_ref`` (a plane at infinity, or a static scene far away): pose
``p = (θx, θy, θz)`` (a rotation vector, radians, camera frame of DESIGN.md) is the
rotation ``R_p`` with ``R(t) = R_ref · R_p``, so a latent point ``x`` is seen at
``x' ~ K R_pᵀ K⁻¹ x`` (DESIGN.md, *pure rotation*). This is the exact homography at any
field of view: a wide-angle lens sees the rotation's perspective (the kernels change
across the frame), a narrow one sees it as in-plane translations ``f·(θy, −θx)`` and a roll
``θz`` (Whyte's and the seed's narrow-FOV model), so one pose space serves both.

The grid is regular: ``θ = index · step`` with ``step = (1/f, 1/f, 1/r_max)`` radians
(one pixel of motion at the image centre for θx, θy; one pixel at the farthest corner for
θz, ``r_max`` its distance from the principal point) — :func:`pose_steps`. An MDF holds
dense weights on the box ``|index| ≤ half`` (``half = (hx, hy, hz)``), zero outside.

From MDF to kernels (efficient filter flow)
-------------------------------------------
Around a point ``c`` the warps are translations to first order, so the blur there is the
kernel ``k_c(s) = Σ_p w(p) δ(s − (H_p(c) − c))`` (bilinear splat; the convention of
:mod:`phonedeblur.kernels`: observed minus latent offset). Tiles with one such kernel each
make the efficient-filter-flow approximation of the sum of warps that the estimation and
the fast latent step use; :func:`mdf_blur` is the sum of warps itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.sparse as sp

from ..errors import ValidationError
from ..kernels import max_block_rows, pose_overlap
from ..motion import OrientationTrack, quat_from_rotvec, quat_to_matrix, quat_to_rotvec, quat_conjugate, \
    quat_multiply
from ..tiles import TileGrid

__all__ = ["MDF", "block_overlap_weights", "block_rows", "grid_indices", "mdf_blur", "mdf_from_track",
           "pose_homographies", "pose_offsets", "pose_steps", "splat_matrix", "tile_grid_for", "tile_kernels"]


# --------------------------------------------------------------------------- blocks (Γ rule)
def block_rows(height: int, exposure_ns: float, readout_ns: float, threshold: float = 0.8) -> np.ndarray:
    """Split ``height`` rows into blocks whose rows share at least ``threshold`` of their poses.

    The largest block allowed is ``r_max = max_block_rows(...)`` rows (``Γ(r_max) ≥
    threshold``, seed 000 eq. 1); the image is cut into ``ceil(height / r_max)`` blocks of
    (nearly) equal height. Returns ``(n_b, 2)`` int64 ``[row0, row1)`` per block.
    """
    if height < 1:
        raise ValidationError(f"block_rows: height must be >= 1, got {height}")
    r = max_block_rows(exposure_ns, readout_ns, height, threshold)
    n = int(np.ceil(height / r))
    edges = np.round(np.linspace(0, height, n + 1)).astype(np.int64)
    return np.stack([edges[:-1], edges[1:]], axis=1)


def block_overlap_weights(blocks: np.ndarray, exposure_ns: float, readout_ns: float, height: int) -> np.ndarray:
    """``G[i, j] = Γ(r_b (j − i + 1))`` for ``j > i`` (0 elsewhere): the weights of seed 000's prior.

    ``r_b`` is the (mean) block height in rows, so ``r_b (j − i + 1)`` rows span blocks
    ``i..j``; ``Γ`` is :func:`phonedeblur.kernels.pose_overlap` (a fraction; the seed writes
    it in percent, a constant factor absorbed by the prior's weight).
    """
    n = len(blocks)
    rb = float(np.mean(blocks[:, 1] - blocks[:, 0]))
    G = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            G[i, j] = float(pose_overlap(rb * (j - i + 1), exposure_ns, readout_ns, height))
    return G


# --------------------------------------------------------------------------- pose grid
def pose_steps(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Grid steps ``(1/f, 1/f, 1/r_max)`` radians (module docstring, *Pose space*)."""
    K = np.asarray(K, dtype=np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    cx, cy = K[0, 2], K[1, 2]
    r_max = max(np.hypot(max(cx, width - 1 - cx), max(cy, height - 1 - cy)), 1.0)
    return np.array([1.0 / f, 1.0 / f, 1.0 / r_max])


def grid_indices(half) -> np.ndarray:
    """All integer indices of the box ``|i_k| ≤ half_k``, ``(n, 3)``, C order of the dense array."""
    hx, hy, hz = (int(h) for h in half)
    ix, iy, iz = np.meshgrid(np.arange(-hx, hx + 1), np.arange(-hy, hy + 1), np.arange(-hz, hz + 1), indexing="ij")
    return np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1)


def pose_homographies(rotvecs: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``H_p = K R_pᵀ K⁻¹`` (latent pixel → observed pixel) of each pose, ``(n, 3, 3)``."""
    R = quat_to_matrix(quat_from_rotvec(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 3)))
    K = np.asarray(K, dtype=np.float64)
    return K @ np.transpose(R, (0, 2, 1)) @ np.linalg.inv(K)


def pose_offsets(rotvecs: np.ndarray, K: np.ndarray, points_uv) -> np.ndarray:
    """Offsets ``H_p(c) − c`` in pixels of each point under each pose: ``(n_points, n_poses, 2)``."""
    H = pose_homographies(rotvecs, K)
    c = np.asarray(points_uv, dtype=np.float64).reshape(-1, 2)
    ch = np.concatenate([c, np.ones((len(c), 1))], axis=1)          # (P, 3)
    x = np.einsum("nij,pj->pni", H, ch)
    return x[..., :2] / x[..., 2:3] - c[:, None, :]


def splat_matrix(offsets: np.ndarray, shape: tuple[int, int], centre: tuple[int, int]) -> sp.csr_matrix:
    """Sparse bilinear splat ``(shape[0]·shape[1], n_poses)``: pose weights → kernel pixels.

    Pixel ``(centre[0] + dy, centre[1] + dx)`` of a ``shape`` array receives the offset
    ``(dx, dy)``; offsets falling outside are dropped (their weight is lost).
    """
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    n = len(off)
    x = off[:, 0] + centre[1]
    y = off[:, 1] + centre[0]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    rows, cols, vals = [], [], []
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            yy, xx = (y0 + dy).astype(np.int64), (x0 + dx).astype(np.int64)
            ok = (yy >= 0) & (yy < shape[0]) & (xx >= 0) & (xx < shape[1])
            rows.append((yy * shape[1] + xx)[ok])
            cols.append(np.flatnonzero(ok))
            vals.append((wy * wx)[ok])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(shape[0] * shape[1], n))


# --------------------------------------------------------------------------- the MDF
@dataclass
class MDF:
    """Per-block motion density functions on one pose grid.

    Attributes
    ----------
    K : (3, 3) float64
        Intrinsics (pixels) of the image the MDF belongs to.
    width, height : int
        That image's size.
    blocks : (n_b, 2) int64
        Rows ``[row0, row1)`` of each block (:func:`block_rows`).
    step : (3,) float64
        Pose grid step, radians (:func:`pose_steps`).
    half : (3,) int
        The grid is ``|index| ≤ half`` per axis.
    weights : (n_b, 2hx+1, 2hy+1, 2hz+1) float64
        ``w_b(p) ≥ 0``; each block sums to 1 (fraction of the exposure).
    source : str
        Where it came from (``"blind"``, ``"gyro"``, ``"truth"``...).
    """

    K: np.ndarray
    width: int
    height: int
    blocks: np.ndarray
    step: np.ndarray
    half: np.ndarray
    weights: np.ndarray
    source: str = "blind"
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64)
        self.blocks = np.asarray(self.blocks, dtype=np.int64).reshape(-1, 2)
        self.step = np.asarray(self.step, dtype=np.float64).reshape(3)
        self.half = np.asarray(self.half, dtype=np.int64).reshape(3)
        w = np.asarray(self.weights, dtype=np.float64)
        want = (len(self.blocks), *(2 * self.half + 1))
        if w.shape != want:
            raise ValidationError(f"MDF.weights has shape {w.shape}, expected {want}")
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValidationError("MDF.weights must be finite and non-negative")
        self.weights = w

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    def rotvecs(self) -> np.ndarray:
        """Rotation vector of every grid cell, ``(n_cells, 3)`` radians (dense C order)."""
        return grid_indices(self.half) * self.step

    def normalised(self) -> "MDF":
        """A copy whose blocks sum to 1 (an empty block stays empty)."""
        w = self.weights.copy()
        s = w.reshape(len(w), -1).sum(axis=1)
        w[s > 0] /= s[s > 0, None, None, None]
        return MDF(self.K, self.width, self.height, self.blocks, self.step, self.half, w, self.source, dict(self.info))

    def mean_pose(self, block: int) -> np.ndarray:
        """Weighted mean rotation vector of one block (radians)."""
        w = self.weights[block].ravel()
        return (self.rotvecs() * w[:, None]).sum(axis=0) / max(w.sum(), 1e-300)

    def block_of_row(self, v: float) -> int:
        """Index of the block holding row ``v``."""
        return int(np.clip(np.searchsorted(self.blocks[:, 1], v, side="right"), 0, self.n_blocks - 1))

    def kernel(self, block: int, point_uv, *, half_px: tuple[int, int] | None = None,
               shift_rad=None) -> np.ndarray:
        """Blur kernel of block ``block`` at latent point ``point_uv`` (efficient filter flow).

        ``half_px = (ry, rx)``: kernel half size (default: what the grid's box reaches).
        ``shift_rad``: a rotation vector subtracted from every pose (a change of latent
        reference, e.g. :meth:`mean_pose` of the centre block). Returns float32 of shape
        ``(2ry+1, 2rx+1)`` summing to 1 (module convention of :mod:`phonedeblur.kernels`).
        """
        w = self.weights[block].ravel()
        nz = np.flatnonzero(w > 0)
        rv = self.rotvecs()[nz]
        if shift_rad is not None:
            rv = rv - np.asarray(shift_rad, dtype=np.float64)
        off = pose_offsets(rv, self.K, point_uv)[0]
        if half_px is None:
            r = int(np.ceil(np.abs(off).max(initial=0.0))) + 1
            half_px = (r, r)
        ry, rx = half_px
        P = splat_matrix(off, (2 * ry + 1, 2 * rx + 1), (ry, rx))
        k = (P @ w[nz]).reshape(2 * ry + 1, 2 * rx + 1)
        s = k.sum()
        if s <= 0:
            k = np.zeros_like(k)
            k[ry, rx] = 1.0
            s = 1.0
        return (k / s).astype(np.float32)


def mdf_from_track(track: OrientationTrack, K: np.ndarray, frame, readout_ns: int, *, blocks=None,
                   threshold: float = 0.8, half=None, step=None, t_ref_ns: int | None = None,
                   samples: int = 256, source: str = "gyro") -> MDF:
    """The MDF of a known camera motion (the gyro's, or the simulator's truth).

    Block ``b`` takes the exposure window of its centre row ``v_b``,
    ``[t_frame + v_b·t_row, + t_e]``, sampled at ``samples`` instants; each instant's pose
    ``R_p = R_refᵀ R(t)`` (rotation vector) is splatted trilinearly into the grid. ``t_ref_ns``
    defaults to the frame's mid-exposure of the centre row (the latent reference of
    DESIGN.md); ``half`` defaults to the box that holds every pose plus one cell.
    """
    H, W = frame.height, frame.width
    if blocks is None:
        blocks = block_rows(H, frame.exposure_ns, readout_ns, threshold)
    blocks = np.asarray(blocks, dtype=np.int64)
    step = pose_steps(K, W, H) if step is None else np.asarray(step, dtype=np.float64)
    t_ref = frame.mid_exposure_ns(readout_ns) if t_ref_ns is None else t_ref_ns
    q_ref = track.at(float(t_ref))
    t_row = readout_ns / max(H - 1, 1)
    s = (np.arange(samples) + 0.5) / samples
    idx = []
    for r0, r1 in blocks:
        v = 0.5 * (r0 + r1 - 1)
        t = frame.timestamp_ns + v * t_row + s * frame.exposure_ns
        q = quat_multiply(quat_conjugate(q_ref)[None], track.at(t))
        idx.append(quat_to_rotvec(q) / step)
    idx = np.stack(idx)                                              # (n_b, samples, 3) grid units
    if half is None:
        half = np.ceil(np.abs(idx).max(axis=(0, 1))).astype(np.int64) + 1
    half = np.asarray(half, dtype=np.int64)
    w = np.zeros((len(blocks), *(2 * half + 1)))
    for b in range(len(blocks)):
        _splat3(w[b], idx[b] + half, np.full(samples, 1.0 / samples))
    mdf = MDF(K, W, H, blocks, step, half, w, source)
    return mdf.normalised()


def _splat3(dense: np.ndarray, pos: np.ndarray, vals: np.ndarray) -> None:
    """Trilinear splat of ``vals`` at fractional ``pos`` (n, 3) into ``dense`` (in place)."""
    p0 = np.floor(pos).astype(np.int64)
    f = pos - p0
    for corner in range(8):
        d = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        p = p0 + d
        wgt = vals * np.prod(np.where(d, f, 1 - f), axis=1)
        ok = np.all((p >= 0) & (p < np.array(dense.shape)), axis=1)
        np.add.at(dense, (p[ok, 0], p[ok, 1], p[ok, 2]), wgt[ok])


def tile_grid_for(mdf: MDF, n_cols: int, overlap_px: int = 16) -> TileGrid:
    """Tiles whose rows are the MDF's blocks and ``n_cols`` equal columns."""
    rows = np.concatenate([mdf.blocks[:, 0], mdf.blocks[-1:, 1]])
    cols = np.round(np.linspace(0, mdf.width, n_cols + 1)).astype(np.int64)
    return TileGrid(mdf.height, mdf.width, rows, cols, overlap_px)


def tile_kernels(mdf: MDF, grid: TileGrid, shift_rad=None) -> list[list[np.ndarray]]:
    """One kernel per tile: tile row ``i`` takes the block of its centre row, rendered at the
    tile centre (efficient filter flow). ``shift_rad``: see :meth:`MDF.kernel`."""
    ny, nx = grid.shape
    out = []
    for i in range(ny):
        row = []
        for j in range(nx):
            u, v = grid.centre(i, j)
            b = mdf.block_of_row(v)
            row.append(mdf.kernel(b, (u, v), shift_rad=shift_rad))
        out.append(row)
    return out


def mdf_blur(latent: np.ndarray, mdf: MDF, *, min_weight: float = 1e-4) -> np.ndarray:
    """The forward model, seed 000 eq. 2: ``B = Σ_p w_b(p) · L_p`` on each block's rows.

    ``L_p`` is the latent image warped by ``H_p = K R_pᵀ K⁻¹`` (OpenCV bilinear, edges
    replicated). Poses with less than ``min_weight`` of a block are skipped (their weight is
    renormalised away). A sum of warps, not the kernels' approximation: the reference the
    tests and the efficient-filter-flow check are measured against.
    """
    L = np.asarray(latent, dtype=np.float32)
    if L.shape[:2] != (mdf.height, mdf.width):
        raise ValidationError(f"mdf_blur: latent {L.shape[:2]} does not match the MDF's {mdf.height}x{mdf.width}")
    out = np.zeros_like(L)
    rv = mdf.rotvecs()
    flat = mdf.weights.reshape(mdf.n_blocks, -1)
    used = np.flatnonzero((flat >= min_weight).any(axis=0))
    Hs = pose_homographies(rv[used], mdf.K)
    wsum = np.zeros(mdf.n_blocks)
    for n, p in enumerate(used):
        wb = np.where(flat[:, p] >= min_weight, flat[:, p], 0.0)
        if not wb.any():
            continue
        warped = cv2.warpPerspective(L, Hs[n], (mdf.width, mdf.height), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        for b, (r0, r1) in enumerate(mdf.blocks):
            if wb[b] > 0:
                out[r0:r1] += np.float32(wb[b]) * warped[r0:r1]
        wsum += wb
    for b, (r0, r1) in enumerate(mdf.blocks):
        if wsum[b] > 0:
            out[r0:r1] /= np.float32(wsum[b])
    return out
