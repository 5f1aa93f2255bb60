"""Spatially varying blur: each tile deconvolved with its own kernel, tiles blended without seams."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ValidationError
from ..job import Job, as_job
from ..tiles import TileGrid, blend_tiles, tile_region
from .config import DeconvConfig
from .noise import default_lambda, estimate_noise_std
from .solver import check_data_mask, deconvolve_with_target, frame_helper_terms, tile_helper_target
from .spectral import check_kernel


@dataclass(frozen=True)
class HelperObservation:
    """One helper's own observation for the joint solve of :func:`deconvolve_tiles`.

    Attributes
    ----------
    image : (H, W[, C]) float32
        The helper's linear (rectified) observation warped to the main frame's geometry.
    mask : (H, W) float32 or None
        Its data weight in [0, 1] (valid after the warp, observed, agreeing); None: all 1.
    kernels : list of ny lists of nx kernels
        The helper's blur kernels at the main frame's tiles (main-frame geometry).
    weight : (ny, nx) float
        ``λ_j / λ`` per tile (noise and alignment confidence); a tile where it is 0 leaves
        the helper out.
    """

    image: np.ndarray
    mask: np.ndarray | None
    kernels: list
    weight: np.ndarray


def deconvolve_tiles(blurred: np.ndarray, grid: TileGrid, kernels, config: DeconvConfig = DeconvConfig(), *,
                     helpers=None, helper_weights=None, helper_masks=None, noise_std: float | None = None,
                     main_estimate=None, data_mask=None, job: Job | None = None,
                     observations=None, hole_config: DeconvConfig | None = None, holes=None,
                     only=None, fill=None, stats: dict | None = None) -> np.ndarray:
    """Deconvolve each tile with its own kernel and blend the tiles with smooth windows.

    Each tile ``(i, j)`` is solved on its extent (core + ``grid.overlap_px``) enlarged by the
    kernel radius plus ``config.pad_px`` on every side (less ``grid.overlap_px`` with
    ``config.margin_in_overlap``, at least 0), clipped to the image (beyond the
    image the masked boundary model takes over), cropped back to its extent and blended
    with :func:`phonedeblur.tiles.blend_tiles` (raised-cosine partition of unity across the
    overlaps, so no seams).

    Parameters
    ----------
    blurred : (H, W[, 3]) float32, linear intensity
    grid : TileGrid of the image (``grid.height, grid.width == H, W``)
    kernels : list of ny lists of nx kernels
    config : DeconvConfig
    helpers : list of (H, W[, 3]) arrays, optional
        Aligned deblurred helper images.
    helper_weights : list of (ny, nx) arrays, optional
        Per-tile ``μ_i`` of each helper (default 1).
    helper_masks : list of (H, W) arrays, optional
        Valid-pixel masks of the helpers.
    noise_std : float, optional
        Noise std for the default λ; estimated once on the whole image if None.
    main_estimate : (H, W[, 3]) array, optional
        Single-frame result for the main image, used where helper masks leave pixels
        uncovered (see :func:`deconvolve`).
    data_mask : (H, W) array, optional
        Observed pixels of ``blurred`` (see :func:`deconvolve`), cut per tile like it.
    observations : list of HelperObservation, optional
        The helpers' own observations as joint data terms (``λ_j = λ ·
        weight[i, j]``, :mod:`phonedeblur.deconv.solver`, *Joint data terms*), each cut per
        tile like ``blurred``; with ``main_estimate`` the solve is warm-started from it.
    config.border_i_step, config.border_min_radius_px
        The I-step (``DeconvConfig.i_step``) of the tiles whose solve region touches the
        image border and holds no pixel of ``holes``, where their kernel's half-extent is
        at least ``border_min_radius_px``.
    hole_config : DeconvConfig, optional
        Settings of the tiles whose solve region (extent and data margin) holds a pixel
        of ``holes``; the other tiles use ``config``. The pipeline passes the frame's
        saturated settings (more alternations per β, :func:`phonedeblur.saturation.saturated_config`)
        with ``holes`` its excluded clipped pixels, so only the tiles whose data term has a
        clipped hole pay for its slow completion (a tile without one sees the same data
        as in a frame without clipping).
    holes : (H, W) bool array, optional
        Needed with ``hole_config``.
    job : Job, optional
        Progress ``("tiles", done, ny·nx)`` after each tile; cancellation is checked before
        each tile and raises :class:`~phonedeblur.errors.Cancelled` naming it.
    only : (ny, nx) bool array, optional
        Solve only these tiles; every other tile takes ``fill`` over its extent (so the
        result is exact wherever every tile covering a pixel was solved: at the pixels of
        the solved tiles' extents that no skipped tile's extent reaches). The pipeline's
        ``"select"`` solves the penalty only on the tiles its choice takes from
        (:func:`phonedeblur.guard.select_fallback`).
    fill : (H, W[, C]) array
        Needed with ``only``.
    stats : dict, optional
        Filled with ``tiles`` (ny lists of nx arrays: each tile's solution over its
        :meth:`~phonedeblur.tiles.TileGrid.extent`, before blending; for
        :func:`phonedeblur.tiles.overlap_disagreement`) and ``settings`` (``(ny, nx)``
        array of str: ``"hole"`` where the tile took ``hole_config``, else the I-step it
        took, ``"mm"`` or ``"cg"``).

    Returns
    -------
    (H, W[, 3]) float32
    """
    B = np.asarray(blurred, dtype=np.float32)
    if B.ndim not in (2, 3) or B.shape[:2] != (grid.height, grid.width):
        raise ValidationError(f"deconvolve_tiles: image shape {B.shape} does not match grid "
                              f"{grid.height}x{grid.width}")
    ny, nx = grid.shape
    if len(kernels) != ny or any(len(row) != nx for row in kernels):
        raise ValidationError(f"deconvolve_tiles: kernels must be {ny} lists of {nx} kernels")
    nh = 0 if helpers is None else len(helpers)
    if helper_weights is not None:
        if len(helper_weights) != nh:
            raise ValidationError(f"helper_weights has {len(helper_weights)} entries for {nh} helpers")
        helper_weights = [np.asarray(w, dtype=np.float64) for w in helper_weights]
        for h, w in enumerate(helper_weights):
            if w.shape != (ny, nx):
                raise ValidationError(f"helper_weights[{h}] has shape {w.shape}, expected {(ny, nx)}")
    mask = check_data_mask(data_mask, B.shape[:2], config.boundary)
    if not np.all(np.isfinite(B)):
        raise ValidationError("deconvolve_tiles: blurred image has non-finite values")
    if config.lam is None and noise_std is None:
        noise_std = estimate_noise_std(B)
    lam = float(config.lam) if config.lam is not None else default_lambda(noise_std)
    # the helpers' masked images and masks once for the frame; each tile weighs its block
    terms = frame_helper_terms(B.shape, helpers, helper_masks) if nh else None
    I0 = None
    if nh and main_estimate is not None:
        I0 = np.asarray(main_estimate, dtype=np.float32)
        if I0.shape != B.shape:
            raise ValidationError(f"main_estimate has shape {I0.shape}, expected {B.shape}")
    obs = list(observations) if observations else []
    for n, o in enumerate(obs):
        if o.image.shape != B.shape:
            raise ValidationError(f"observations[{n}] image has shape {o.image.shape}, expected {B.shape}")
        if o.mask is not None and o.mask.shape != B.shape[:2]:
            raise ValidationError(f"observations[{n}] mask has shape {o.mask.shape}, expected {B.shape[:2]}")
        if np.shape(o.weight) != (ny, nx) or len(o.kernels) != ny or any(len(r) != nx for r in o.kernels):
            raise ValidationError(f"observations[{n}]: weight and kernels must be on the {ny}x{nx} tile grid")
    if obs and I0 is None and main_estimate is not None:
        I0 = np.asarray(main_estimate, dtype=np.float32)
        if I0.shape != B.shape:
            raise ValidationError(f"main_estimate has shape {I0.shape}, expected {B.shape}")
    if (hole_config is None) != (holes is None):
        raise ValidationError("deconvolve_tiles: hole_config and holes go together")
    if holes is not None:
        holes = np.asarray(holes, dtype=bool)
        if holes.shape != B.shape[:2]:
            raise ValidationError(f"deconvolve_tiles: holes has shape {holes.shape}, expected {B.shape[:2]}")
    if (only is None) != (fill is None):
        raise ValidationError("deconvolve_tiles: only and fill go together")
    if only is not None:
        only = np.asarray(only, dtype=bool)
        if only.shape != (ny, nx):
            raise ValidationError(f"deconvolve_tiles: only has shape {only.shape}, expected {(ny, nx)}")
        fill = np.asarray(fill, dtype=np.float32)
        if fill.shape != B.shape:
            raise ValidationError(f"deconvolve_tiles: fill has shape {fill.shape}, expected {B.shape}")
    total = ny * nx
    outs = [[None] * nx for _ in range(ny)]
    taken = np.empty((ny, nx), dtype=object)
    job = as_job(job)

    def solve(i, j):
        job.check(f"before deconvolving tile ({i}, {j}) of {ny}x{nx}")
        k = check_kernel(kernels[i][j], f"deconvolve_tiles tile ({i}, {j})")
        cut = grid.overlap_px if config.margin_in_overlap else 0
        active = [(o, check_kernel(o.kernels[i][j], f"deconvolve_tiles helper {n} tile ({i}, {j})"))
                  for n, o in enumerate(obs) if float(o.weight[i, j]) > 0]
        hk = [kj for _, kj in active]
        ry = max([k.shape[0] // 2] + [x.shape[0] // 2 for x in hk])
        rx = max([k.shape[1] // 2] + [x.shape[1] // 2 for x in hk])
        margin = (max(ry + config.pad_px - cut, 0), max(rx + config.pad_px - cut, 0))
        region, inner = tile_region(grid, i, j, margin)
        cfg = hole_tile_config if holes is not None and holes[region].any() else tile_config
        if cfg is tile_config and config.border_i_step != config.i_step and \
                max(k.shape) // 2 >= config.border_min_radius_px and touches_border(region, B.shape):
            cfg = border_tile_config
        Bt = B[region]
        mt = None if mask is None else check_data_mask(mask[region], Bt.shape[:2], config.boundary)
        target, I0t = None, None if I0 is None else I0[region]
        if nh:
            target, cover = tile_helper_target(terms, None if helper_weights is None else
                                               [w[i, j] for w in helper_weights], region)
            if cover is not None:
                # where the helpers lack data, the main frame's own single-frame estimate
                # (see "Helper masks" in phonedeblur.deconv.solver)
                if I0t is None:
                    I0t = deconvolve_with_target(Bt, k, cfg, lam, data_mask=mt)
                target += (1 - cover)[..., None] * (I0t[..., None] if I0t.ndim == 2 else I0t)
        data_terms = []
        for o, kj in active:
            wj = float(o.weight[i, j])
            mj = None if o.mask is None else np.asarray(o.mask[region], np.float32)
            if mj is not None and not mj.any():
                continue
            data_terms.append((np.asarray(o.image[region], np.float32), mj, kj, lam * wj))
        if data_terms and cfg is border_tile_config:
            cfg = tile_config                   # joint data terms always take the MM step
        out = deconvolve_with_target(Bt, k, cfg, lam, target, data_mask=mt, main_estimate=I0t,
                                     observations=data_terms or None)
        if cfg is border_tile_config and config.border_reach is not None:
            # the border step only near the image edge, the other tiles' step deeper in:
            # where this tile meets a neighbour it then converged like the neighbour
            out_in = deconvolve_with_target(Bt, k, tile_config, lam, target, data_mask=mt, main_estimate=I0t)
            om = border_weight(region, B.shape, config.border_reach, max(k.shape) // 2)
            out = out_in + (om[..., None] if out.ndim == 3 else om) * (out - out_in)
        outs[i][j] = out[inner]
        taken[i, j] = "hole" if cfg is hole_tile_config and holes is not None else cfg.i_step

    # Tiles are independent: solve them on a thread pool (numpy and scipy.fft release the
    # GIL), each tile's FFTs single-threaded so the pool does not oversubscribe the cores.
    threads = config.tile_threads or (os.cpu_count() or 1)
    tile_config = replace(config, workers=1) if threads > 1 and config.workers is None else config
    border_tile_config = replace(tile_config, i_step=config.border_i_step)
    hole_tile_config = hole_config
    if hole_config is not None and threads > 1 and hole_config.workers is None:
        hole_tile_config = replace(hole_config, workers=1)
    order = [(i, j) for i in range(ny) for j in range(nx)]
    if only is not None:
        for i, j in order:
            if not only[i, j]:
                outs[i][j] = fill[grid.extent(i, j)]
                taken[i, j] = "skipped"
        order = [(i, j) for i, j in order if only[i, j]]
        total = len(order)
    if threads > 1 and total > 1:
        if holes is not None:       # the slow tiles first, so that no thread is left with one at the end
            order.sort(key=lambda ij: not holes[grid.extent(*ij)].any())
        with ThreadPoolExecutor(max_workers=min(threads, total)) as pool:
            futures = [pool.submit(solve, i, j) for i, j in order]
            for n, fut in enumerate(futures):
                fut.result()
                job.progress("tiles", n + 1, total)
    else:
        for n, (i, j) in enumerate(order):
            solve(i, j)
            job.progress("tiles", n + 1, total)
    if stats is not None:
        stats.update(tiles=outs, settings=taken.astype(str))
    return blend_tiles(outs, grid)


def border_weight(region, shape, reach: float, radius_px: int) -> np.ndarray:
    """Weight of the border I-step over ``region`` of an image of ``shape`` (float32, [0, 1]).

    ``ω = clip(1 − (d − reach·r) / r, 0, 1)`` with ``d`` a pixel's distance (px) to the
    nearest image edge (0 on the edge row or column) and ``r = max(radius_px, 1)`` the
    tile kernel's half-extent: 1 within ``reach·r`` of the edge, 0 beyond ``(reach + 1)·r``
    (``DeconvConfig.border_reach``).
    """
    r = float(max(int(radius_px), 1))
    ys = np.arange(region[0].start, region[0].stop, dtype=np.float32)
    xs = np.arange(region[1].start, region[1].stop, dtype=np.float32)
    dy = np.minimum(ys, shape[0] - 1 - ys)
    dx = np.minimum(xs, shape[1] - 1 - xs)
    d = np.minimum(dy[:, None], dx[None, :])
    return np.clip(1 - (d - np.float32(reach * r)) / np.float32(r), 0, 1).astype(np.float32)


def touches_border(region, shape) -> bool:
    """Whether the ``(rows, cols)`` slices ``region`` reach an edge of an image of ``shape``."""
    return region[0].start == 0 or region[1].start == 0 or region[0].stop == shape[0] or region[1].stop == shape[1]


def deconvolve_display(image: np.ndarray, grid: TileGrid, kernels, config: DeconvConfig = DeconvConfig(), *,
                       response=None, **kwargs) -> np.ndarray:
    """Display-referred image in, display-referred uint8 out: undo the camera response,
    :func:`deconvolve_tiles` in linear intensity, re-apply the response.

    ``response`` defaults to :class:`phonedeblur.response.GammaResponse` (γ = 2.2); any
    object with ``to_linear`` and ``to_display_u8`` works. Helpers in ``kwargs`` must already
    be linear.
    """
    from ..response import GammaResponse
    resp = GammaResponse() if response is None else response
    lin = resp.to_linear(image)
    return resp.to_display_u8(deconvolve_tiles(lin, grid, kernels, config, **kwargs))



__all__ = ["HelperObservation", "border_weight", "deconvolve_display", "deconvolve_tiles", "touches_border"]
