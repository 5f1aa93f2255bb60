"""Matplotlib helpers for reports: kernel grids over images.

Figures are built with :class:`matplotlib.figure.Figure` on the Agg canvas, never through
``pyplot``, so nothing opens a window and the global backend is left alone. Save with
``fig.savefig(path)``.

Image coordinates follow DESIGN.md: pixel ``(u, v)`` has its centre at ``(u, v)``, so an
``H × W`` image spans ``[-0.5, W − 0.5] × [-0.5, H − 0.5]`` and tile edge ``e`` (between
pixels ``e − 1`` and ``e``) is drawn at ``e − 0.5``.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .errors import ValidationError


def _new_axes(ax, width: int, height: int, figwidth_in: float):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=(figwidth_in, figwidth_in * height / max(width, 1) + 0.3), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _display(image: np.ndarray) -> tuple[np.ndarray, str | None]:
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValidationError(f"plot: image must be (H, W) or (H, W, 3), got {img.shape}")
    if img.dtype == np.uint16:
        img = img.astype(np.float32) / 65535.0
    elif img.dtype != np.uint8:
        img = np.clip(img.astype(np.float32), 0.0, 1.0)
    return img, ("gray" if img.ndim == 2 else None)


def plot_kernel_grid(image: np.ndarray, tile_kernels, ax=None, *, true_scale: bool = False,
                     kernel_fill: float = 0.8, cmap: str = "magma", show_blurriness: bool = True,
                     title: str | None = None, figwidth_in: float = 8.0) -> Figure:
    """Draw the tile grid of a frame and each tile's blur kernel over the image.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8, uint16 or float in [0, 1]
        The frame (display-referred) the kernels belong to.
    tile_kernels : phonedeblur.kernels.TileKernels
        Grid and kernels (``grid`` must match the image size).
    ax : matplotlib Axes, optional
        Draw into this axes; by default a new Agg figure is made.
    true_scale : bool
        Draw each kernel at its real size in image pixels (so the blur can be compared with
        the image) instead of magnified to ``kernel_fill`` of its tile core.
    kernel_fill : float
        Fraction of the smaller core side a magnified kernel occupies.
    cmap : str
        Colormap of the kernels; their opacity follows the kernel value.
    show_blurriness : bool
        Write each tile's blurriness (``1/Σk²``, px) in its corner.
    title : str, optional
    figwidth_in : float
        Width of a new figure, inches.

    Returns
    -------
    Figure
        The figure holding ``ax``.
    """
    grid = tile_kernels.grid
    img, gray = _display(image)
    H, W = img.shape[:2]
    if (grid.height, grid.width) != (H, W):
        raise ValidationError(f"plot_kernel_grid: grid is {grid.width}x{grid.height}, image is {W}x{H}")
    fig, ax = _new_axes(ax, W, H, figwidth_in)
    scale = {"vmin": 0, "vmax": 255 if img.dtype == np.uint8 else 1} if gray else {}
    ax.imshow(img, cmap=gray, extent=(-0.5, W - 0.5, H - 0.5, -0.5), interpolation="nearest", **scale)
    for e in grid.row_edges[1:-1]:
        ax.axhline(e - 0.5, color="cyan", lw=0.8, alpha=0.8)
    for e in grid.col_edges[1:-1]:
        ax.axvline(e - 0.5, color="cyan", lw=0.8, alpha=0.8)
    colours = colormaps[cmap]
    ny, nx = grid.shape
    scales = []
    for i in range(ny):
        for j in range(nx):
            k = np.asarray(tile_kernels.kernels[i][j], dtype=np.float64)
            kh, kw = k.shape
            u, v = tile_kernels.centres_uv[i, j]
            if true_scale:
                half_w, half_h = kw / 2.0, kh / 2.0
            else:
                rows, cols = grid.core(i, j)
                side = kernel_fill * min(rows.stop - rows.start, cols.stop - cols.start)
                s = side / max(kh, kw)
                scales.append(s)
                half_w, half_h = 0.5 * kw * s, 0.5 * kh * s
            rgba = colours(k / max(k.max(), 1e-12))
            rgba[..., 3] = np.clip(k / max(k.max(), 1e-12) * 1.5, 0.0, 1.0)
            ax.imshow(rgba, extent=(u - half_w, u + half_w, v + half_h, v - half_h), interpolation="nearest",
                      zorder=3)
            if show_blurriness:
                rows, cols = grid.core(i, j)
                ax.text(cols.start + 2, rows.start + 2, f"{tile_kernels.blurriness[i, j]:.1f}", color="yellow",
                        fontsize=7, va="top", ha="left", zorder=4)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    size = "true size (1 kernel pixel = 1 image pixel)" if true_scale else (
        f"magnified ×{min(scales):.1f}" + (f"–{max(scales):.1f}" if max(scales) > min(scales) * 1.01 else ""))
    ax.set_title(title or f"blur kernel of each of {ny}×{nx} tiles ({size}); latent orientation at "
                          f"t_ref = {tile_kernels.t_ref_ns * 1e-9:.6f} s (camera clock)", fontsize=9)
    ax.set_xlabel(f"cyan: tile edges; kernels {size}, drawn at their tile's centre"
                  + ("; yellow: blurriness 1/Σk² (px, the kernel's effective support)" if show_blurriness else ""),
                  fontsize=8)
    return fig


def plot_kernel(kernel: np.ndarray, ax=None, *, cmap: str = "magma", title: str | None = None) -> Figure:
    """One kernel with its offset axes (``dx``, ``dy`` in pixels, observed minus latent)."""
    k = np.asarray(kernel, dtype=np.float64)
    r, c = (k.shape[0] - 1) // 2, (k.shape[1] - 1) // 2
    fig, ax = _new_axes(ax, k.shape[1], k.shape[0], 3.0)
    ax.imshow(k, cmap=cmap, extent=(-c - 0.5, c + 0.5, r + 0.5, -r - 0.5), interpolation="nearest")
    ax.plot([0], [0], "+", color="cyan")
    ax.set_xlabel("dx (px)")
    ax.set_ylabel("dy (px)")
    cb = fig.colorbar(ax.images[0], ax=ax, shrink=0.8)
    cb.set_label("kernel weight (sums to 1)", fontsize=8)
    ax.set_title(title or f"blur kernel {k.shape[1]}×{k.shape[0]} px; +: zero offset", fontsize=9)
    return fig


__all__ = ["plot_kernel", "plot_kernel_grid"]
