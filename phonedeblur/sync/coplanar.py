"""Translation-tolerant refinement of the calibration: coplanarity (epipolar) residuals.

The EKF (:mod:`.ekf`) predicts where a feature goes under the gyro's rotation alone; a
camera that also translates (walking, a car) moves near features by parallax the rotation
cannot explain, and the rotation-only fit bends td, focal, readout and bias to absorb it.
The coplanarity constraint does not need the depth: for a feature seen along the ray
``r0 = K⁻¹x0`` in one frame and ``r1 = K⁻¹x1`` in the next, the two rays and the
camera's translation ``t`` between the two rows' times lie in one plane,

``r1 · (t × R r0) = 0``,   i.e.  ``tᵀ n = 0`` with ``n = R r0 × r1``,

where ``R`` is the camera-frame rotation from the gyro at the calibration being tested
(the same per-row, exposure-averaged rotation as the EKF's measurement,
:mod:`.transfer`). Its pixel-unit form is the Sampson distance of the essential matrix
``E = [t]×R``::

    d = f · r1ᵀ E r0 / sqrt((E r0)_x² + (E r0)_y² + (Eᵀ r1)_x² + (Eᵀ r1)_y²)

(Hartley & Zisserman 2004, §11.4.3), with ``E r0 = t × R r0`` and ``Eᵀ r1 = Rᵀ (r1 × t)``,
both linear in ``t``, so ``d² = (tᵀn)² / (tᵀ A t)``.

The translation direction is a nuisance unknown per group of ``pairs_per_direction``
consecutive frame pairs (1: per pair, issue 15's formulation). For given parameters it is
profiled out (variable projection): iteratively reweighted, ``t`` is the eigenvector of
the smallest eigenvalue of ``Σ w_k n_k n_kᵀ / (tᵀA_k t)`` (denominators and robust
weights from the previous iterate). td, focal, readout and the gyro bias then minimise
``Σ ρ(d_k)`` with a robust loss (``scipy.optimize.least_squares``, ``loss="soft_l1"``,
scale ``pixel_sigma_px``): moving objects and hands get small weights instead of a hard
gate only.

What it cannot see: a flow that a translation explains as well as the parameters do. A
per-pair free direction absorbs any flow that is the same over the image (a small
rotation about the camera's x or y axis looks like a sideways translation to first order
in the field of view), so a gyro bias about x/y, and a td error times the angular
acceleration, are observed only through the perspective (second-order) terms and the
roll; the readout (a row-dependent flow) and the roll stay observable. Hence the
covariance it returns (Gauss–Newton, scaled by the robust residual variance) is wider
than the EKF's on a purely rotating camera — the price of not assuming that the camera
does not translate.

References
----------
R. Hartley, A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., 2004,
§9.6 (essential matrix), §11.4.3 (Sampson distance).
G. Golub, V. Pereyra, "Separable nonlinear least squares: the variable projection
method and its applications", Inverse Problems 19, 2003.
Seed 001 (``shared/seeds``): "optimization on coplanarity constraints" as the method in
development after the EKF.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .transfer import RawGyroTrack, camera_rotations, covered_pairs

__all__ = ["CoplanarResult", "coplanar_refine", "coplanar_residuals", "coplanar_cross_validate"]


@dataclass(frozen=True)
class CoplanarResult:
    """The coplanarity fit.

    Attributes
    ----------
    x : (6,)
        td_ms, focal_px, readout_ms, bias (rad/s, IMU frame): :data:`.ekf.STATE_NAMES`.
    std : (6,)
        One-sigma of ``x`` (Gauss–Newton with the nuisance directions profiled out, scaled
        by the robust residual variance, at least 1).
    covariance : (6, 6)
    median_px, median_start_px : float
        Median |Sampson distance| (px) at ``x`` and at the starting point.
    inlier_fraction : float
        Fraction of features with a robust weight above 0.5 (``|d|`` below √3 times the
        loss's scale, :func:`_weights`).
    n_features, n_pairs, n_groups : int
    directions : (G, 3)
        The translation direction of each group (unit, camera frame of the second frame).
    success : bool
    message : str
    residual_variance_px2 : float
        The robust-weighted residual variance ``Σ w d² / dof`` (px²) before the floor at
        ``scale_px²`` that scales ``covariance``.
    """

    x: np.ndarray
    std: np.ndarray
    covariance: np.ndarray
    median_px: float
    median_start_px: float
    inlier_fraction: float
    n_features: int
    n_pairs: int
    n_groups: int
    directions: np.ndarray = field(repr=False)
    success: bool = True
    message: str = ""
    residual_variance_px2: float = float("nan")

    def as_dict(self) -> dict:
        return {"td_ms": float(self.x[0]), "focal_px": float(self.x[1]), "readout_ms": float(self.x[2]),
                "bias_rad_s": [float(v) for v in self.x[3:6]], "std": [float(v) for v in self.std],
                "median_px": self.median_px, "median_start_px": self.median_start_px,
                "inlier_fraction": self.inlier_fraction, "n_features": self.n_features, "n_pairs": self.n_pairs,
                "n_groups": self.n_groups, "success": self.success, "message": self.message,
                "residual_variance_px2": self.residual_variance_px2}


class _Problem:
    """The features of the usable pairs, flattened, with their group of shared translation."""

    def __init__(self, pairs, track: RawGyroTrack, C, cx: float, cy: float, pairs_per_direction: int):
        self.track, self.C, self.cx, self.cy = track, np.asarray(C, np.float64), float(cx), float(cy)
        self.pairs = [p for p in pairs if len(p) >= 3]
        self.pts0 = np.concatenate([p.pts0 for p in self.pairs]) if self.pairs else np.zeros((0, 2))
        self.pts1 = np.concatenate([p.pts1 for p in self.pairs]) if self.pairs else np.zeros((0, 2))
        k = max(1, int(pairs_per_direction))
        self.group = np.concatenate([np.full(len(p), i // k) for i, p in enumerate(self.pairs)]).astype(int) \
            if self.pairs else np.zeros(0, int)
        self.n_groups = int(self.group.max()) + 1 if self.group.size else 0
        self.e0 = np.concatenate([np.full(len(p), float(p.exposure0_ns)) for p in self.pairs]) if self.pairs else None
        self.e1 = np.concatenate([np.full(len(p), float(p.exposure1_ns)) for p in self.pairs]) if self.pairs else None
        self.dirs = np.tile([0.0, 0.0, 1.0], (max(self.n_groups, 1), 1))
        self.weights = np.ones(self.pts0.shape[0])

    def rotations(self, x) -> np.ndarray:
        s0, s1 = [], []
        for p in self.pairs:
            t0, t1 = p.row_start_ns(max(x[2], 0.0) * 1e6)
            s0.append(t0 + x[0] * 1e6)
            s1.append(t1 + x[0] * 1e6)
        s0, s1 = np.concatenate(s0), np.concatenate(s1)
        R = self.track.relative_raw(s0, s1, self.e0, self.e1)
        return camera_rotations(R, (s1 - s0) * 1e-9, np.asarray(x[3:6], np.float64), self.C)

    def rays(self, pts, f):
        r = np.ones((pts.shape[0], 3))
        r[:, 0] = (pts[:, 0] - self.cx) / f
        r[:, 1] = (pts[:, 1] - self.cy) / f
        return r

    def geometry(self, x):
        """``n = R r0 × r1`` (M, 3) and the Sampson denominators' quadratic forms ``A`` (M, 3, 3)."""
        f = float(x[1])
        R = self.rotations(x)
        q = np.einsum("nij,nj->ni", R, self.rays(self.pts0, f))
        r1 = self.rays(self.pts1, f)
        n = np.cross(q, r1)
        # (E r0)_xy = (t × q)_xy = rows 0, 1 of -[q]× t ; (Eᵀ r1)_xy = (Rᵀ (r1 × t))_xy = rows 0, 1 of Rᵀ[r1]× t
        from .transfer import skew

        M1 = -skew(q)[:, :2, :]
        M2 = (np.transpose(R, (0, 2, 1)) @ skew(r1))[:, :2, :]
        A = np.einsum("nki,nkj->nij", M1, M1) + np.einsum("nki,nkj->nij", M2, M2)
        return n, A

    def distances(self, x, scale_px: float, iterations: int = 3) -> np.ndarray:
        """Sampson distances (px) at ``x`` with each group's direction profiled out (IRLS)."""
        n, A = self.geometry(x)
        f = float(x[1])
        w = self.weights.copy()
        d = np.zeros(n.shape[0])
        for _ in range(iterations):
            den = np.maximum(np.einsum("ni,nij,nj->n", self.dirs[self.group], A, self.dirs[self.group]), 1e-18)
            for g in range(self.n_groups):
                m = self.group == g
                if m.sum() < 2:
                    continue
                S = np.einsum("n,ni,nj->ij", w[m] / den[m], n[m], n[m])
                vals, vecs = np.linalg.eigh(S)
                self.dirs[g] = vecs[:, 0]
            t = self.dirs[self.group]
            den = np.maximum(np.einsum("ni,nij,nj->n", t, A, t), 1e-18)
            d = f * np.einsum("ni,ni->n", t, n) / np.sqrt(den)
            w = _weights(d, scale_px)
        self.weights = w
        return d


def _weights(d: np.ndarray, scale: float) -> np.ndarray:
    """IRLS weights of scipy's ``soft_l1`` loss ``ρ(z) = 2(√(1+z) − 1)``, ``z = (d/scale)²``:
    ``ρ'(z) = 1/√(1+z)`` (1 for small residuals, ``scale/|d|`` for large ones)."""
    return 1.0 / np.sqrt(1.0 + (d / scale) ** 2)


def coplanar_residuals(pairs, track: RawGyroTrack, x, C, cx: float, cy: float, pairs_per_direction: int = 1,
                       scale_px: float = 0.5) -> np.ndarray:
    """Sampson distances (px) of every feature of ``pairs`` at state ``x`` (see the module
    docstring), each group's translation direction profiled out."""
    prob = _Problem(pairs, track, C, cx, cy, pairs_per_direction)
    if not prob.pairs:
        return np.zeros(0)
    return prob.distances(np.asarray(x, np.float64), scale_px, iterations=4)


def _tangent(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector ``t``."""
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    u = np.cross(t, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(t, u)], axis=1)


def _rho(d: np.ndarray, scale: float) -> float:
    """scipy's soft-L1 cost ``Σ 2(√(1 + (d/scale)²) − 1)`` (units of scale²-free)."""
    return float(np.sum(2.0 * (np.sqrt(1.0 + (d / scale) ** 2) - 1.0)))


def coplanar_refine(pairs, track: RawGyroTrack, x0, C, cx: float, cy: float, *, pairs_per_direction: int = 1,
                    scale_px: float = 0.5, estimate_readout: bool = True, max_readout_ms: float | None = None,
                    margin_ms: float = 5.0, iterations: int = 25) -> CoplanarResult:
    """Minimise the robust coplanarity cost over td, focal, readout and bias from ``x0``.

    Levenberg–Marquardt on the reduced problem (variable projection, Kaufman's form): at
    each iterate the groups' translation directions are profiled out by IRLS
    (:meth:`_Problem.distances`); the parameters' Jacobian ``J_θ`` (forward differences,
    directions held) has, group by group, its part along the directions' own Jacobian
    ``J_t`` (analytic, in the 2-d tangent plane of each unit direction) projected out, so
    the step and the covariance ``s²·(J_θᵀ P J_θ)⁻¹`` only credit what a translation cannot
    explain. Robust weights are the soft-L1 loss's IRLS weights (scale ``scale_px``);
    ``s²`` is the weighted residual variance, at least ``scale_px²`` (as the EKF's
    variance factor is applied only when it widens).

    Parameters
    ----------
    pairs : list of PairTracks
        Undistorted tracks (as the EKF uses them); pairs the gyro does not cover within
        ``margin_ms`` of ``x0``'s td and readout are left out.
    track : RawGyroTrack
    x0 : (6,)
        Starting point (units of :data:`.ekf.STATE_NAMES`), e.g. the EKF's estimate.
    C, cx, cy
        ``R_cam_imu`` and the principal point.
    pairs_per_direction : int
        Consecutive pairs sharing one translation direction (default 1: one per pair).
    scale_px : float
        Scale of the soft-L1 loss (px; default 0.5, the EKF's pixel sigma).
    estimate_readout : bool
        False keeps the readout at ``x0``'s.
    max_readout_ms : float, optional
        Upper bound of the readout (e.g. the frame period); default unbounded.
    margin_ms : float
        How far td and the readout may move from ``x0`` (ms): the pairs kept are those the
        gyro covers within it, and the steps are clipped to it.
    iterations : int
        At most this many Levenberg–Marquardt iterations (default 25).
    """
    from dataclasses import replace

    x0 = np.asarray(x0, np.float64).copy()
    if max_readout_ms is not None:
        x0[2] = min(x0[2], float(max_readout_ms))
    a = set(covered_pairs(track, pairs, (x0[0] - margin_ms) * 1e6, (max(x0[2], 0.0) + margin_ms) * 1e6))
    b = set(covered_pairs(track, pairs, (x0[0] + margin_ms) * 1e6, max(x0[2] - margin_ms, 0.0) * 1e6))
    c = set(covered_pairs(track, pairs, (x0[0] + margin_ms) * 1e6, (max(x0[2], 0.0) + margin_ms) * 1e6))
    keep = sorted(a & b & c)
    prob = _Problem([pairs[k] for k in keep], track, C, cx, cy, pairs_per_direction)
    empty = CoplanarResult(x0, np.full(6, np.nan), np.full((6, 6), np.nan), float("nan"), float("nan"), 0.0, 0,
                           len(prob.pairs), prob.n_groups, np.zeros((0, 3)), False, "")
    if prob.pts0.shape[0] < 30 or len(prob.pairs) < 3:
        return replace(empty, message=f"only {prob.pts0.shape[0]} features in {len(prob.pairs)} covered pairs")
    free = np.flatnonzero([True, True, bool(estimate_readout), True, True, True])
    step = np.array([0.01, 1e-4 * x0[1], 0.01, 1e-5, 1e-5, 1e-5])
    lo = np.array([x0[0] - margin_ms, 0.2 * x0[1], max(x0[2] - margin_ms, 0.0), -np.inf, -np.inf, -np.inf])
    hi = np.array([x0[0] + margin_ms, 5.0 * x0[1], x0[2] + margin_ms, np.inf, np.inf, np.inf])
    if max_readout_ms is not None:
        hi[2] = min(hi[2], float(max_readout_ms))

    def profiled(x):
        d = prob.distances(x, scale_px, iterations=3)
        return d, _rho(d, scale_px)

    def reduced_jacobian(x, d):
        n, A = prob.geometry(x)
        f = float(x[1])
        t = prob.dirs[prob.group]
        w = np.sqrt(_weights(d, scale_px))
        J = np.empty((d.size, free.size))
        dirs, wts = prob.dirs.copy(), prob.weights.copy()
        for j, i in enumerate(free):
            xx = x.copy()
            xx[i] += step[i]
            n2, A2 = prob.geometry(xx)
            den2 = np.maximum(np.einsum("ni,nij,nj->n", t, A2, t), 1e-18)
            d2 = float(xx[1]) * np.einsum("ni,ni->n", t, n2) / np.sqrt(den2)
            J[:, j] = (d2 - d) / step[i]
        prob.dirs, prob.weights = dirs, wts
        den = np.maximum(np.einsum("ni,nij,nj->n", t, A, t), 1e-18)
        tn = np.einsum("ni,ni->n", t, n)
        g = f * (n / np.sqrt(den)[:, None] - (tn / den ** 1.5)[:, None] * np.einsum("nij,nj->ni", A, t))
        Jw, rw = J * w[:, None], d * w
        for k in range(prob.n_groups):
            m = prob.group == k
            if m.sum() < 3:
                Jw[m], rw[m] = 0.0, 0.0
                continue
            Jt = (g[m] @ _tangent(prob.dirs[k])) * w[m, None]
            Q, _ = np.linalg.qr(Jt)
            Jw[m] -= Q @ (Q.T @ Jw[m])
            rw[m] -= Q @ (Q.T @ rw[m])
        return Jw, rw

    prob.distances(x0, scale_px, iterations=6)
    x = x0.copy()
    d, cost = profiled(x)
    d_start = d.copy()
    lam, msg, ok = 1e-3, "iteration limit", True
    for _ in range(int(iterations)):
        Jw, rw = reduced_jacobian(x, d)
        H = Jw.T @ Jw
        g = Jw.T @ rw
        improved = False
        # the reference cost, profiled from the same direction/weight state as every candidate
        # below: the IRLS profile is not converged after 3 rounds, and comparing a candidate's
        # cost with one reached from another state let that difference (≈ 1 cost unit, measured
        # on a 74-pair session) reject every small step ("no step lowers the cost" at the start)
        state = prob.dirs.copy(), prob.weights.copy()
        d, cost = profiled(x)
        prob.dirs, prob.weights = state[0].copy(), state[1].copy()
        for _ in range(8):
            try:
                delta = -np.linalg.solve(H + lam * np.diag(np.maximum(np.diag(H), 1e-12)), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            xn = x.copy()
            xn[free] += delta
            xn = np.clip(xn, lo, hi)
            dn, cn = profiled(xn)
            if cn < cost:
                improved = True
                rel = (cost - cn) / max(cost, 1e-12)
                x, d, cost = xn, dn, cn
                lam = max(lam / 3, 1e-9)
                break
            prob.dirs, prob.weights = state[0].copy(), state[1].copy()
            lam *= 4
        if not improved:
            msg = "converged (no step lowers the cost)"
            break
        if rel < 1e-7:
            msg = "converged (relative cost change < 1e-7)"
            break
    Jw, rw = reduced_jacobian(x, d)
    w = _weights(d, scale_px)
    dof = max(d.size - free.size - 2 * prob.n_groups, 1)
    s2_raw = float(np.sum(w * d ** 2)) / dof
    s2 = max(s2_raw, scale_px ** 2)
    cov = np.zeros((6, 6))
    try:
        cov[np.ix_(free, free)] = np.linalg.inv(Jw.T @ Jw) * s2
    except np.linalg.LinAlgError:
        cov[np.ix_(free, free)] = np.inf
        ok = False
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return CoplanarResult(x=x, std=std, covariance=cov, median_px=float(np.median(np.abs(d))),
                          median_start_px=float(np.median(np.abs(d_start))), inlier_fraction=float(np.mean(w > 0.5)),
                          n_features=int(d.size), n_pairs=len(prob.pairs), n_groups=prob.n_groups,
                          directions=prob.dirs.copy(), success=ok, message=msg,
                          residual_variance_px2=s2_raw)


def coplanar_cross_validate(pairs, track: RawGyroTrack, fit: CoplanarResult, x_nominal, C, cx: float, cy: float,
                            *, blocks: int = 5, pairs_per_direction: int = 1, scale_px: float = 0.5,
                            estimate_readout: bool = True, max_readout_ms: float | None = None,
                            margin_ms: float = 5.0, iterations: int = 10) -> dict:
    """Block cross-validation of a coplanarity fit: held-out Sampson distances and a jackknife.

    The pairs are cut into ``blocks`` contiguous blocks in time. For each block ``k``,
    :func:`coplanar_refine` from ``fit.x`` over the *other* blocks gives ``x₋ₖ``; the
    Sampson distances of block ``k``'s features (which that refit never saw) at ``x₋ₖ``
    are the held-out residuals, those at ``x_nominal`` (the recording's calibration) and
    at ``fit.x`` the nominal and in-sample ones, on the same features (each pair's
    translation direction is a nuisance, profiled out on that pair's own features for
    every calibration alike, :func:`coplanar_residuals`). Only held-out pairs the gyro
    covers at all three calibrations (``margin_ms``) are scored. The spread of the
    ``x₋ₖ`` is the delete-one-block jackknife standard error
    ``σ²_jack = (K−1)/K · Σₖ (x₋ₖ − x̄)²`` (Efron & Tibshirani 1993, §11.2; blocks keep an
    error that persists for a while — a moving object, a stretch of parallax — in one
    sample), as :func:`phonedeblur.sync.offline._block_jackknife` does for the EKF.

    Returns the same keys as that function (``blocks``, ``pairs``, ``jack_std`` in the
    units of :data:`.ekf.STATE_NAMES`, the blocks' ``td_ms`` / ``focal_px`` /
    ``readout_ms`` / ``bias_rad_s``, ``heldout_median_px``, ``insample_median_px``,
    ``nominal_median_px``) plus ``heldout_ratio`` (nominal / held-out median),
    ``stalled_refits`` (refits that did not move from ``fit.x``) and ``method =
    "coplanarity"``; or ``{"skipped": why}`` (too few pairs, or every refit stalled, which
    would make the jackknife a false zero).
    """
    K = int(blocks)
    n = len(pairs)
    if K < 3 or n < 2 * K:
        return {"skipped": f"too few pairs for {K}-block cross-validation ({n}, need {2 * K})"}
    edges = np.linspace(0, n, K + 1).round().astype(int)
    parts = [list(pairs[edges[k]:edges[k + 1]]) for k in range(K)]
    x_full = np.asarray(fit.x, np.float64)
    x_nom = np.asarray(x_nominal, np.float64)
    m_ns = float(margin_ms) * 1e6
    xs, held, ins, nom = [], [], [], []
    for k in range(K):
        train = [p for j, b in enumerate(parts) if j != k for p in b]
        r = coplanar_refine(train, track, x_full, C, cx, cy, pairs_per_direction=pairs_per_direction,
                            scale_px=scale_px, estimate_readout=estimate_readout, max_readout_ms=max_readout_ms,
                            margin_ms=margin_ms, iterations=iterations)
        x = np.asarray(r.x, np.float64)
        xs.append(x)
        test = parts[k]
        ok = None
        for xx in (x, x_full, x_nom):
            c = set(covered_pairs(track, test, xx[0] * 1e6, max(xx[2], 0.0) * 1e6, m_ns))
            ok = c if ok is None else ok & c
        test = [test[i] for i in sorted(ok)]
        if not test:
            continue
        held.append(np.abs(coplanar_residuals(test, track, x, C, cx, cy, pairs_per_direction, scale_px)))
        ins.append(np.abs(coplanar_residuals(test, track, x_full, C, cx, cy, pairs_per_direction, scale_px)))
        nom.append(np.abs(coplanar_residuals(test, track, x_nom, C, cx, cy, pairs_per_direction, scale_px)))
    X = np.array(xs)
    stalled = int(np.sum(np.all(X == x_full[None], axis=1)))
    if stalled == K:
        return {"skipped": f"none of the {K} refits moved from the estimate (the optimiser stalled): the blocks "
                           f"say nothing about its spread"}
    jack = np.sqrt((K - 1) / K * np.sum((X - X.mean(axis=0)) ** 2, axis=0))
    cat = lambda a: np.concatenate(a) if a else np.zeros(0)  # noqa: E731
    med = lambda a: float(np.median(a)) if a.size else float("nan")  # noqa: E731
    h, i, m = med(cat(held)), med(cat(ins)), med(cat(nom))
    return {"method": "coplanarity", "blocks": K, "pairs": [len(b) for b in parts], "jack_std": jack.tolist(),
            "td_ms": X[:, 0].tolist(), "focal_px": X[:, 1].tolist(), "readout_ms": X[:, 2].tolist(),
            "bias_rad_s": X[:, 3:6].tolist(), "heldout_median_px": h, "insample_median_px": i,
            "nominal_median_px": m, "heldout_ratio": m / h if h > 0 else float("nan"),
            "scored_features": int(cat(held).size), "stalled_refits": stalled}
