"""White-dots evaluation of rendered blur kernels (seed 001): a measurement, not a library stage.

Used by ``benchmarks/bench_kernels.py --accuracy`` and by ``tests/test_kernels.py``; moved out
of :mod:`phonedeblur.kernels` (issue 14) because nothing in the package calls it. Run from the
repository root; the benchmark imports it as ``white_dots``, the tests as
``benchmarks.white_dots``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from phonedeblur.errors import ValidationError
from phonedeblur.kernels import KernelConfig, render_kernels
from phonedeblur.model import Frame
from phonedeblur.motion import OrientationTrack

@dataclass(frozen=True)
class DotMatch:
    """Rendered kernels against the observed images of point lights (seed 001's white dots).

    One entry per dot kept (fully inside the frame, ``border_px`` away from its edges).

    Attributes
    ----------
    uv : (D, 2) float64
        Latent dot centroids ``(u, v)``.
    ncc : (D,) float64
        Normalised cross-correlation of the observed and predicted dot windows.
    centroid_err_px : (D,) float64
        Distance between the observed and predicted window centroids.
    extent_px : (D,) float64
        Blur extent: the longer side of the rendered kernel's support minus 1, pixels.
    """

    uv: np.ndarray
    ncc: np.ndarray
    centroid_err_px: np.ndarray
    extent_px: np.ndarray


def find_dots(latent: np.ndarray, *, threshold: float = 0.25) -> np.ndarray:
    """Centroids ``(u, v)`` (D, 2) of bright dots in a sharp linear (H, W) image.

    Pixels brighter than ``threshold`` of the way from the median (background) to the
    maximum form the dots; components touching the image edge are dropped.
    """
    from scipy import ndimage

    img = np.asarray(latent, dtype=np.float64)
    bg = float(np.median(img))
    mask = img - bg > threshold * (img.max() - bg)
    lab, n = ndimage.label(mask)
    if n == 0:
        return np.zeros((0, 2))
    idx = np.arange(1, n + 1)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    keep = idx[~np.isin(idx, edge)]
    cy_cx = np.array(ndimage.center_of_mass(np.clip(img - bg, 0, None), lab, keep)).reshape(-1, 2)
    return cy_cx[:, ::-1].copy()


def match_dots(observed: np.ndarray, latent: np.ndarray, track: OrientationTrack, K: np.ndarray, frame: Frame,
               *, readout_ns: int, t_ref_ns: int | None = None, config: KernelConfig = KernelConfig(),
               border_px: int = 2, patch_radius: int = 4, centroid_margin_px: int = 2) -> DotMatch:
    """Compare the observed images of point lights with latent dots blurred by rendered kernels.

    Parameters
    ----------
    observed : (H, W) float
        The blurred frame in linear intensity (e.g. ``GammaResponse.to_linear`` of the
        frame, channel mean).
    latent : (H, W) float
        The sharp latent image at ``R_ref`` in linear intensity (simulator: ``truth.latent``).
    track, K, frame, readout_ns, t_ref_ns, config
        As for :func:`render_kernels`.
    border_px : int
        Dots whose comparison window comes closer than this to the frame edge are skipped.
    patch_radius : int
        Half-size of the latent patch taken around each dot.
    centroid_margin_px : int
        Centroids are taken over the pixels where the prediction exceeds 5 % of its peak,
        grown by this many pixels (sensor noise over a large empty window would otherwise
        dominate them); NCC uses the whole window.

    Returns
    -------
    DotMatch

    Notes
    -----
    Each dot's prediction is its latent patch (background removed) convolved with the
    kernel rendered at the dot; the predictions of all dots are summed into one image so
    that long trails that reach a neighbour's window are predicted too. The window of a
    dot is the support of its own prediction. Background of each image: its median.
    """
    from scipy import ndimage
    from scipy.signal import convolve

    obs = np.asarray(observed, dtype=np.float64)
    lat = np.asarray(latent, dtype=np.float64)
    H, W = obs.shape
    uv = find_dots(lat)
    if len(uv) == 0:
        raise ValidationError(f"frame {frame.sequence}: no dots found in the latent image")
    pts = np.round(uv).astype(np.int64)
    ks = render_kernels(track, K, frame, pts, readout_ns=readout_ns, t_ref_ns=t_ref_ns, config=config)
    lat0 = lat - np.median(lat)
    obs0 = obs - np.median(obs)
    pred = np.zeros_like(obs)
    pr = patch_radius
    windows = []
    for (u, v), k in zip(pts, ks):
        ry, rx = (k.shape[0] - 1) // 2, (k.shape[1] - 1) // 2
        if v - pr < 0 or u - pr < 0 or v + pr >= H or u + pr >= W:
            windows.append(None)
            continue
        patch = convolve(lat0[v - pr:v + pr + 1, u - pr:u + pr + 1], k.astype(np.float64), mode="full")
        y0, x0 = v - pr - ry, u - pr - rx
        y1, x1 = y0 + patch.shape[0], x0 + patch.shape[1]
        cy0, cx0, cy1, cx1 = max(y0, 0), max(x0, 0), min(y1, H), min(x1, W)
        if cy1 > cy0 and cx1 > cx0:
            pred[cy0:cy1, cx0:cx1] += patch[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
        inside = y0 >= border_px and x0 >= border_px and y1 <= H - border_px and x1 <= W - border_px
        windows.append((slice(y0, y1), slice(x0, x1)) if inside else None)
    keep, ncc, cerr, ext = [], [], [], []
    for d, win in enumerate(windows):
        if win is None:
            continue
        a, b = obs0[win], pred[win]
        a_c, b_c = a - a.mean(), b - b.mean()
        ncc.append(float((a_c * b_c).sum() / np.sqrt((a_c ** 2).sum() * (b_c ** 2).sum() + 1e-30)))
        # centroids over the predicted support grown by ``centroid_margin_px`` (noise and
        # quantisation over a large empty window would otherwise dominate the centroid)
        m = ndimage.binary_dilation(b > 0.05 * b.max(), iterations=centroid_margin_px)
        yy, xx = np.mgrid[win]
        ca = np.array([(a * xx)[m].sum(), (a * yy)[m].sum()]) / a[m].sum()
        cb = np.array([(b * xx)[m].sum(), (b * yy)[m].sum()]) / b[m].sum()
        cerr.append(float(np.hypot(*(ca - cb))))
        k = ks[d]
        nz_r, nz_c = np.flatnonzero(k.any(axis=1)), np.flatnonzero(k.any(axis=0))
        ext.append(float(max(nz_r[-1] - nz_r[0], nz_c[-1] - nz_c[0])))
        keep.append(d)
    return DotMatch(uv=uv[keep], ncc=np.array(ncc), centroid_err_px=np.array(cerr), extent_px=np.array(ext))


__all__ = ["DotMatch", "find_dots", "match_dots"]
