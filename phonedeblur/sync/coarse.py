"""Coarse gyro-camera initialisation from pixel translation rates (no good guess needed).

Each frame pair gives the image motion of its tracked features, fitted by the
small-rotation flow model (principal-point-centred coordinates, quadratic terms
dropped)::

    du ≈ a − c·(v − cy),   dv ≈ b + c·(u − cx),
    a = f·θy,   b = −f·θx,   c = θz,

where ``θ`` is the rotation vector of ``R_rel = R(t1)ᵀR(t0)`` between the two observation
times (rad, camera frame). The gyro predicts
``θ_k(td) = −C·(Ω(τ1_k + td) − Ω(τ0_k + td)) + b_cam·Δt_k``
with ``Ω`` the cumulative rate integral and ``C = R_cam_imu``. For every offset ``td`` on
a grid (± a few hundred ms) and every candidate axis mapping ``C`` (the 24 signed axis
permutations that are rotations, plus the recording's own), the focal length and the
bias solve a linear least-squares problem (linear in ``f``, ``f·b_x``, ``f·b_y``
and ``b_z``); the score is the fraction of
the measured motion energy explained (an R², 1 is perfect). The best grid point is
refined on a fine grid and by a parabola through the three best points.

This is the "pixel translation rates for initialisation" of seed 001; it gives td to
about a millisecond and focal to a few per cent, inside the EKF's basin.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np

from .tracks import PairTracks
from .transfer import RawGyroTrack

log = logging.getLogger(__name__)


def signed_permutations() -> list[np.ndarray]:
    """The 24 signed 3x3 permutation matrices with determinant +1 (the cube's rotations)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs)):
                M[row, col] = s
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


@dataclass(frozen=True)
class PairMotion:
    """Per-pair fitted image motion: ``a, b`` (px), ``c`` (rad) at mean times ``tau0, tau1`` (ns)."""

    abc: np.ndarray      # (K, 3)
    tau0: np.ndarray     # (K,) camera clock, float ns
    tau1: np.ndarray     # (K,)
    r_typ_px: float      # RMS feature radius from the principal point


@dataclass(frozen=True)
class CoarseResult:
    """Outcome of :func:`coarse_sync`.

    Attributes
    ----------
    td_ns : float
        Clock offset ``t_gyro = t_cam + td``.
    focal_px : float
    bias_rad_s : (3,) float64
        Bias, IMU frame.
    R_cam_imu : (3, 3)
        The axis mapping with the best score.
    score : float
        Explained fraction of the image motion (R²) at the optimum; ≤ 1.
    runner_up_score : float
        Best score of any other axis mapping (ambiguity when close to ``score``).
    given_score : float
        Best score with the recording's own ``R_cam_imu``.
    axes_detected : bool
        True if ``R_cam_imu`` is not the recording's own.
    n_pairs : int
        Frame pairs used.
    td_grid_ns, score_curve : (G,) float64
        The coarse score against td for the chosen mapping (for plots).
    """

    td_ns: float
    focal_px: float
    bias_rad_s: np.ndarray
    R_cam_imu: np.ndarray
    score: float
    runner_up_score: float
    given_score: float
    axes_detected: bool
    n_pairs: int
    td_grid_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    score_curve: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))


def pair_motion(pairs: list[PairTracks], cx: float, cy: float, readout_ns: float,
                min_features: int = 8) -> PairMotion:
    """Fit the small-rotation flow model to every pair with enough features (one trimmed refit).

    Per pair, least squares of ``du = a − c·v``, ``dv = b + c·u`` (principal-point-centred
    ``u, v``) by its 3x3 normal equations; then the rows whose residual exceeds
    ``4·1.4826·MAD + 0.5`` px are dropped and the fit repeated. All pairs are solved at
    once on arrays padded to the largest pair.
    """
    use = [p for p in pairs if len(p) >= min_features]
    if not use:
        return PairMotion(np.zeros((0, 3)), np.zeros(0), np.zeros(0), 1.0)
    K, L = len(use), max(len(p) for p in use)
    valid = np.zeros((K, L), bool)
    P0 = np.zeros((K, L, 2))
    D = np.zeros((K, L, 2))
    for k, p in enumerate(use):
        n = len(p)
        valid[k, :n] = True
        P0[k, :n] = p.pts0
        D[k, :n] = p.pts1 - p.pts0
    u, v = P0[..., 0] - cx, P0[..., 1] - cy
    du, dv = D[..., 0], D[..., 1]
    ka = valid.copy()
    kb = valid.copy()
    sol = np.zeros((K, 3))
    for it in range(2):
        wa, wb = ka.astype(np.float64), kb.astype(np.float64)
        sa, sb = np.sum(wa * v, 1), np.sum(wb * u, 1)
        N = np.zeros((K, 3, 3))
        N[:, 0, 0] = wa.sum(1)
        N[:, 1, 1] = wb.sum(1)
        N[:, 0, 2] = N[:, 2, 0] = -sa
        N[:, 1, 2] = N[:, 2, 1] = sb
        N[:, 2, 2] = np.sum(wa * v * v, 1) + np.sum(wb * u * u, 1)
        rhs = np.stack([np.sum(wa * du, 1), np.sum(wb * dv, 1), -np.sum(wa * v * du, 1) + np.sum(wb * u * dv, 1)], 1)
        ok = np.abs(np.linalg.det(N)) > 1e-9 * np.maximum(N[:, 2, 2], 1.0)
        new = np.zeros((K, 3))
        new[ok] = np.linalg.solve(N[ok], rhs[ok][..., None])[..., 0]
        sol = np.where(ok[:, None], new, sol)
        if it == 1:
            break
        ra = np.abs(sol[:, :1] - sol[:, 2:] * v - du)
        rb = np.abs(sol[:, 1:2] + sol[:, 2:] * u - dv)
        both = np.concatenate([np.where(ka, ra, np.nan), np.where(kb, rb, np.nan)], 1)
        lim = 4.0 * 1.4826 * (np.nanmedian(both, axis=1) + 1e-3) + 0.5
        na, nb = valid & (ra < lim[:, None]), valid & (rb < lim[:, None])
        enough = (na.sum(1) >= 2) & (nb.sum(1) >= 2)
        ka = np.where(enough[:, None], na, ka)
        kb = np.where(enough[:, None], nb, kb)
    tau0 = np.empty(K)
    tau1 = np.empty(K)
    for k, p in enumerate(use):
        t0, t1 = p.times_ns(readout_ns)
        tau0[k], tau1[k] = t0.mean(), t1.mean()
    n = valid.sum(1)
    r2 = np.sum(np.where(valid, u ** 2 + v ** 2, 0.0), 1) / n
    return PairMotion(sol, tau0, tau1, float(np.sqrt(np.mean(r2))))


def _moments(theta_imu: np.ndarray, dt_s: np.ndarray, m: PairMotion) -> dict:
    """Sums over the pairs, per grid row, that every axis mapping's fit is built from.

    ``theta_imu`` (G, K, 3) holds the gyro rotation vectors (IMU frame) of the K pairs for
    the G offsets of the grid, NaN where the gyro does not cover a pair. The fit of
    :func:`_fit_scores` for a mapping ``C`` needs only these second moments, because the
    camera-frame rotation is ``−C θ`` and ``C`` is the same for all pairs: with them the
    24 signed permutations cost O(G) each instead of O(G·K).
    """
    valid = np.all(np.isfinite(theta_imu), axis=-1)         # (G, K)
    th = np.where(valid[..., None], theta_imu, 0.0)
    w = valid.astype(np.float64)
    a, b, c = m.abc[:, 0], m.abc[:, 1], m.abc[:, 2]
    return {
        "n": valid.sum(1),
        "tt": np.einsum("gki,gkj->gij", th, th),             # Σ θ θᵀ
        "td": np.einsum("gki,k->gi", th, dt_s),              # Σ θ Δt
        "ta": np.einsum("gki,k->gi", th, a), "tb": np.einsum("gki,k->gi", th, b),
        "tc": np.einsum("gki,k->gi", th, c),
        "dd": w @ dt_s ** 2, "da": w @ (dt_s * a), "db": w @ (dt_s * b), "dc": w @ (dt_s * c),
        "aa": w @ a ** 2, "bb": w @ b ** 2, "cc": w @ c ** 2,
    }


def _fit_scores(mom: dict, C: np.ndarray, r_typ_px: float, f_range: tuple[float, float], min_valid: int):
    """Least-squares focal/bias and score for every grid row, for one axis mapping ``C``.

    The model (module docstring), with ``φ = −C θ_imu`` the camera-frame rotation of
    ``R_rel`` and ``z = (f, f·b_y, f·b_x)``: ``a ≈ f φ_y − z₁Δt``, ``b ≈ −f φ_x + z₂Δt``
    (normal equations ``N z = r``), and ``c ≈ φ_z − b_z Δt``. The residual sums of
    squares come from the moments (``‖y − A z‖² = yᵀy − 2zᵀAᵀy + zᵀAᵀA z``), so no
    per-pair residual is formed. Returns ``(score, focal, bias_cam)`` of shapes (G,),
    (G,), (G, 3).
    """
    C = np.asarray(C, dtype=np.float64)
    M = np.einsum("ij,gjk,lk->gil", C, mom["tt"], C)        # Σ φ φᵀ
    md = -mom["td"] @ C.T                                   # Σ φ Δt
    ma, mb, mc = -mom["ta"] @ C.T, -mom["tb"] @ C.T, -mom["tc"] @ C.T
    dd = mom["dd"]
    G = dd.shape[0]
    N = np.zeros((G, 3, 3))
    N[:, 0, 0] = M[:, 1, 1] + M[:, 0, 0]
    N[:, 0, 1] = N[:, 1, 0] = -md[:, 1]
    N[:, 0, 2] = N[:, 2, 0] = -md[:, 0]
    N[:, 1, 1] = N[:, 2, 2] = dd
    N += np.eye(3)[None] * 1e-12
    rhs = np.stack([ma[:, 1] - mb[:, 0], -mom["da"], mom["db"]], -1)
    z = np.linalg.solve(N, rhs[..., None])[..., 0]
    ss_ab = mom["aa"] + mom["bb"] - 2 * np.sum(z * rhs, 1) + np.einsum("gi,gij,gj->g", z, N, z)
    # roll: c = φz − bz·Δt
    bz = (md[:, 2] - mom["dc"]) / np.maximum(dd, 1e-30)
    ss_c = (mom["cc"] + M[:, 2, 2] + bz ** 2 * dd - 2 * mc[:, 2] + 2 * bz * mom["dc"] - 2 * bz * md[:, 2])
    r2 = r_typ_px ** 2
    cost = np.maximum(ss_ab, 0.0) + r2 * np.maximum(ss_c, 0.0)
    total = mom["aa"] + mom["bb"] + r2 * mom["cc"]
    score = 1.0 - cost / np.maximum(total, 1e-30)
    f, p, q = z[:, 0], z[:, 1], z[:, 2]
    ok = (mom["n"] >= min_valid) & (f > f_range[0]) & (f < f_range[1])
    score = np.where(ok, score, -np.inf)
    # with φ = −θ_gyro + b·Δt the fitted (f·by, f·bx, bz) above carry the opposite sign
    fs = np.where(f != 0, f, 1.0)
    bias_cam = -np.stack([q / fs, p / fs, bz], -1)
    return score, f, bias_cam


def coarse_sync(pairs: list[PairTracks], track: RawGyroTrack, *, cx: float, cy: float, width: int,
                nominal_focal_px: float, readout_ns: float, R_cam_imu: np.ndarray,
                search_ns: float = 300e6, step_ns: float = 1e6, detect_axes: str = "auto",
                axis_margin: float = 0.05, focal_range: tuple = (0.25, 4.0)) -> CoarseResult:
    """Search td (and the axis mapping) by comparing image motion rates with the gyro.

    Parameters
    ----------
    pairs : list of PairTracks
    track : RawGyroTrack
        Raw gyro (gyro clock).
    cx, cy, width : float, float, int
        Principal point and image width (the focal search range is relative to the
        nominal focal, or to the width when the nominal is not plausible).
    nominal_focal_px, readout_ns : float
        Nominal focal (only to bound the search) and the readout used for observation times.
    R_cam_imu : (3, 3)
        The recording's axis mapping.
    search_ns, step_ns : float
        td is searched over ``[-search_ns, +search_ns]`` in steps of ``step_ns``.
    detect_axes : {"auto", "always", "never"}
        ``"never"``: use ``R_cam_imu``; ``"always"``: the best of the 24 signed
        permutations; ``"auto"``: the recording's own unless a permutation explains
        the motion better by more than ``axis_margin`` (in score).
    focal_range : (lo, hi)
        Admissible focal as multiples of the nominal focal.

    Returns
    -------
    CoarseResult
    """
    m = pair_motion(pairs, cx, cy, readout_ns)
    K = m.abc.shape[0]
    if K < 4:
        return CoarseResult(0.0, nominal_focal_px, np.zeros(3), np.asarray(R_cam_imu), -np.inf, -np.inf, -np.inf,
                            False, K)
    grid = np.arange(-search_ns, search_ns + 0.5 * step_ns, step_ns)
    dt_s = (m.tau1 - m.tau0) * 1e-9

    def thetas(tds):
        s0 = m.tau0[None, :] + tds[:, None]
        s1 = m.tau1[None, :] + tds[:, None]
        return track.integral(s1) - track.integral(s0)

    th = thetas(grid)
    f_range = (focal_range[0] * nominal_focal_px, focal_range[1] * nominal_focal_px)
    min_valid = max(4, int(0.6 * K))
    given = np.asarray(R_cam_imu, dtype=np.float64)
    cands = [given] if detect_axes == "never" else [given] + signed_permutations()
    mom = _moments(th, dt_s, m)
    best = []
    for C in cands:
        s, f, b = _fit_scores(mom, C, m.r_typ_px, f_range, min_valid)
        j = int(np.argmax(s))
        best.append((float(s[j]), j, s))
    given_score = best[0][0]
    perm_scores = [bs[0] for bs in best[1:]]
    if detect_axes == "never" or not perm_scores:
        ci = 0
    else:
        pi = int(np.argmax(perm_scores)) + 1
        if detect_axes == "always" or perm_scores[pi - 1] > given_score + axis_margin:
            ci = pi
        else:
            ci = 0
    C = cands[ci]
    # runner-up: best score of a mapping that is not (numerically) the chosen one
    others = [bs[0] for k, bs in enumerate(best) if not np.allclose(cands[k], C, atol=1e-6)]
    runner = max(others) if others else -np.inf
    score0, j, curve = best[ci]
    if not np.isfinite(score0):
        return CoarseResult(0.0, nominal_focal_px, np.zeros(3), C, -np.inf, runner, given_score, ci != 0, K,
                            grid, curve)
    # fine search around the coarse optimum, then a parabola through the best three
    fine = grid[j] + np.arange(-2 * step_ns, 2 * step_ns + 1, step_ns / 20)
    s_f, f_f, b_f = _fit_scores(_moments(thetas(fine), dt_s, m), C, m.r_typ_px, f_range, min_valid)
    k = int(np.argmax(s_f))
    td = fine[k]
    if 0 < k < fine.size - 1 and np.all(np.isfinite(s_f[k - 1:k + 2])):
        y0, y1, y2 = s_f[k - 1:k + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            td = fine[k] + 0.5 * (y0 - y2) / den * (fine[1] - fine[0])
    s_td, f_td, b_td = _fit_scores(_moments(thetas(np.array([td])), dt_s, m), C, m.r_typ_px, f_range, min_valid)
    bias_imu = C.T @ b_td[0]
    log.info("coarse sync: td %.2f ms, focal %.1f px, score %.4f (runner-up %.4f, given axes %.4f), %d pairs",
             td / 1e6, f_td[0], s_td[0], runner, given_score, K)
    return CoarseResult(float(td), float(f_td[0]), bias_imu, C, float(s_td[0]), float(runner), float(given_score),
                        ci != 0 and not np.allclose(C, given, atol=1e-6), K, grid, curve)


__all__ = ["CoarseResult", "PairMotion", "coarse_sync", "pair_motion", "signed_permutations"]
