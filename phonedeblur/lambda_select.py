"""The main frame's data weight λ chosen by cross-validation on the helper frames.

Every helper is an independent observation of the same scene, with its own noise and
compression error: the estimate ``Î_λ`` of the main frame, blurred with a helper's kernels
and compared with that helper's own (warped) observation, tells how well ``λ`` recovered
the scene rather than the main frame's noise. Compressed video frames need this most: an
H.264 encoder removes most of the sensor noise, so no single-frame noise measure sees the
error that the deconvolution amplifies (docs/deconvolution.md, *the λ rule*).

For each factor ``f`` of :attr:`LambdaSelectConfig.factors`, the main frame is deconvolved
with ``λ = f · λ_rule`` (``λ_rule``: the pipeline's own λ for the frame), and

    e_j(f) = Σ_x M_j(x) ‖(k_j ⊛ Î_{fλ})(x) − B_j(x)‖² / Σ_x M_j(x)

over each helper ``j`` (``B_j`` its linear observation warped to the main frame, ``k_j``
its kernels at the main frame's tiles, ``M_j`` its valid, observed and agreeing pixels:
:class:`~phonedeblur.deconv.tiled.HelperObservation`). The score ``S(f) = mean_j e_j(f) /
e_j(1)`` (each helper relative to its own error at the rule's λ, so a noisier helper does
not dominate) is minimised over the grid; the result is the estimate at that ``f``. The
held-out error mixes the helpers' own noise and alignment error, which do not depend on
``λ``, with the estimate's error seen through ``k_j``: frequencies that every helper's
kernel also removes are not tested, so the choice can lean to the regularised side (seen
on the H.264 sessions of ``benchmarks/bench_robust.py lam``: up to one octave). It is
hold-out cross-validation for a regularisation weight, the helper frames being the
held-out data; the solver stays the hyper-Laplacian one of :mod:`phonedeblur.deconv.solver`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ValidationError
from .reblur import reblur
from .tiles import TileGrid


@dataclass(frozen=True)
class LambdaSelectConfig:
    """Settings of :func:`cross_validated_lambda`.

    Attributes
    ----------
    factors : tuple of float
        ``λ / λ_rule`` tried, each one full deconvolution of the main frame (1 is the
        rule's own and reuses its estimate when given). Default octaves 1/16 … 2: the best
        λ of H.264 frames at phone bitrates measured 1/11–2× the capped rule's (28 sessions), of
        JPEG 92 frames 1/2–2× (``benchmarks/bench_robust.py lam``).
    """

    factors: tuple = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0, 2.0)

    def __post_init__(self):
        f = tuple(float(x) for x in self.factors)
        if len(f) < 2 or not all(np.isfinite(x) and x > 0 for x in f) or len(set(f)) != len(f):
            raise ValidationError(f"LambdaSelectConfig.factors must be >= 2 distinct positive numbers, got {self.factors}")
        object.__setattr__(self, "factors", tuple(sorted(f)))


@dataclass
class LambdaChoice:
    """What :func:`cross_validated_lambda` chose, and why.

    Attributes
    ----------
    lam : float
        The chosen λ (``factor · lam_rule``).
    lam_rule : float
        The λ it started from (the pipeline's rule for the frame).
    factor : float
    factors, scores : tuple of float
        The grid and its score ``S(f)``, lower is better: 1 is the error with the rule's λ
        (with the smallest factor's when 1 is not on the grid).
    helpers : int
        Helper observations the choice rests on.
    estimate : (H, W[, C]) float32
        The main frame deconvolved with ``lam`` (linear).
    """

    lam: float
    lam_rule: float
    factor: float
    factors: tuple
    scores: tuple
    helpers: int
    estimate: np.ndarray

    def summary(self) -> dict:
        """JSON-ready record (without the estimate)."""
        return dict(lam=self.lam, lam_rule=self.lam_rule, factor=self.factor, factors=list(self.factors),
                    scores=list(self.scores), helpers=self.helpers)


def held_out_error(estimate: np.ndarray, grid: TileGrid, observations) -> np.ndarray:
    """``e_j`` of the module docstring for each observation, shape ``(len(observations),)``:
    mask-weighted mean squared residual of the estimate blurred by the helper's kernels
    (mean over channels; linear intensity²). nan for an observation with an empty mask."""
    out = []
    for ob in observations:
        d = reblur(estimate, grid, ob.kernels) - ob.image
        d2 = (d * d).mean(axis=2) if d.ndim == 3 else d * d
        m = np.ones(d2.shape, np.float32) if ob.mask is None else np.asarray(ob.mask, np.float32)
        s = float(m.sum())
        out.append(float((d2 * m).sum() / s) if s > 0 else float("nan"))
    return np.array(out)


def cross_validated_lambda(solve, lam_rule: float, grid: TileGrid, observations,
                           config: LambdaSelectConfig = LambdaSelectConfig(), *,
                           rule_estimate: np.ndarray | None = None) -> LambdaChoice:
    """Choose the main frame's λ on the grid ``config.factors × lam_rule`` by the held-out
    error on the helpers (module docstring).

    Parameters
    ----------
    solve : callable
        ``solve(lam)`` → the main frame's estimate (linear, on ``grid``) deconvolved with data
        weight ``lam``, every other setting as the caller's own solve.
    lam_rule : float
        The λ the caller's rule gives the frame.
    observations : list of HelperObservation
        The helpers' warped observations, kernels and masks (their ``weight`` is not used).
    rule_estimate : array or None
        ``solve(lam_rule)`` when the caller has it already (saves a solve).

    Raises
    ------
    ValidationError
        Without a helper observation that has a non-empty mask.
    """
    obs = list(observations)
    lam0 = float(lam_rule)
    if not (np.isfinite(lam0) and lam0 > 0):
        raise ValidationError(f"cross_validated_lambda: lam_rule must be > 0, got {lam_rule}")
    order = sorted(config.factors, key=lambda f: (f != 1.0, f))      # the rule's own first: the reference
    ref, scores, best, best_est = None, {}, None, None
    for f in order:
        est = np.asarray(rule_estimate if f == 1.0 and rule_estimate is not None else solve(lam0 * f), np.float32)
        e = held_out_error(est, grid, obs)
        if ref is None:
            ref = np.where(np.isfinite(e) & (e > 0), e, np.nan)
            if not np.isfinite(ref).any():
                raise ValidationError("cross_validated_lambda needs at least one helper observation with a "
                                      "non-empty mask")
        scores[f] = float(np.nanmean(e / ref))
        if best is None or scores[f] < scores[best]:
            best, best_est = f, est                  # only the best estimate is kept (memory: one frame)
    return LambdaChoice(lam=lam0 * best, lam_rule=lam0, factor=best, factors=config.factors,
                        scores=tuple(scores[f] for f in config.factors), helpers=int(np.isfinite(ref).sum()),
                        estimate=best_est)


__all__ = ["LambdaChoice", "LambdaSelectConfig", "cross_validated_lambda", "held_out_error"]
