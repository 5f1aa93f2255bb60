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
not dominate) is minimised over the grid (extended past its edges,
:attr:`LambdaSelectConfig.extend`), walked downhill from the rule's factor. The held-out error mixes the helpers' own
noise and alignment error, which do not depend on ``λ``, with the estimate's error seen
through ``k_j``: frequencies that every helper's kernel also removes are not tested, so the
minimum of ``S`` lies on the regularised side of the best λ. The λ used is therefore
``2^shift · f_min · λ_rule`` (:attr:`LambdaSelectConfig.shift_octaves`, measured there) and
the result is the estimate at that λ. It is hold-out cross-validation for a regularisation
weight, the helper frames being the held-out data; the solver stays the hyper-Laplacian one
of :mod:`phonedeblur.deconv.solver`.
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
    extend : int
        Factors added beyond each edge of the grid (at the ratio of its two outermost factors),
        reached only where the score still falls there; :attr:`LambdaChoice.at_edge` says when
        the minimum is the last of them.
    shift_octaves : float
        ``log2`` of the step from the score's minimum to the λ used (one more solve unless
        0). The minimum of ``S`` sat 0–2 octaves below the λ of the best PSNR on H.264 and
        JPEG 92 sessions (seeds 900–905, where 0.5 was chosen, and 1300–1307): stepped by 0.5 it
        was within 0.3 dB of the best λ on 41 of 42 (worst 0.43 dB; unstepped 32 of 42, worst
        0.85 dB; one octave 37 of 42). ``benchmarks/bench_robust.py lam`` and docs/deconvolution.md
        (with a fresh set through the pipeline).
    at_edge : {"use", "rule"}
        What a minimum still at the edge gives: that factor (stepped) or the rule's λ. A score
        that keeps falling does not bound λ: on the real VideoIMUCapture recording (its sync
        refused, so the recording's calibration and wrong kernels) it fell to ×1/32; on 1 of 42
        simulator sessions (true kernels) to ×1/32 as well, where it was right.
    """

    factors: tuple = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0, 2.0)
    extend: int = 1
    shift_octaves: float = 0.5
    at_edge: str = "use"

    def __post_init__(self):
        f = tuple(float(x) for x in self.factors)
        if len(f) < 2 or not all(np.isfinite(x) and x > 0 for x in f) or len(set(f)) != len(f):
            raise ValidationError(f"LambdaSelectConfig.factors must be >= 2 distinct positive numbers, got {self.factors}")
        object.__setattr__(self, "factors", tuple(sorted(f)))
        if not (isinstance(self.extend, int) and self.extend >= 0):
            raise ValidationError(f"LambdaSelectConfig.extend must be an int >= 0, got {self.extend!r}")
        if self.at_edge not in ("use", "rule"):
            raise ValidationError(f"LambdaSelectConfig.at_edge must be 'use' or 'rule', got {self.at_edge!r}")
        if not np.isfinite(self.shift_octaves):
            raise ValidationError(f"LambdaSelectConfig.shift_octaves must be finite, got {self.shift_octaves}")


@dataclass
class LambdaChoice:
    """What :func:`cross_validated_lambda` chose, and why.

    Attributes
    ----------
    lam : float
        The λ used (``factor · lam_rule``).
    lam_rule : float
        The λ it started from (the pipeline's rule for the frame).
    factor : float
        ``2^shift_octaves · minimum``, or 1 where ``fallback``.
    minimum : float
        The factor of the lowest score.
    factors, scores : tuple of float
        The factors scored (on the walk) and their score ``S(f)``, lower is better: 1 is the
        error with the rule's λ (with the nearest factor's when 1 is not on the grid).
    at_edge : bool
        The minimum is the smallest or largest factor of the extended grid: the best λ
        may lie further out (seen on real recordings with a wrong calibration, where smoother
        estimates keep predicting the helpers better).
    fallback : bool
        The rule's λ was used because the minimum was at the edge (``LambdaSelectConfig.at_edge
        = "rule"``).
    helpers : int
        Helper observations the choice rests on.
    estimate : (H, W[, C]) float32
        The main frame deconvolved with ``lam`` (linear).
    """

    lam: float
    lam_rule: float
    factor: float
    minimum: float
    factors: tuple
    scores: tuple
    at_edge: bool
    fallback: bool
    helpers: int
    estimate: np.ndarray

    def summary(self) -> dict:
        """JSON-ready record (without the estimate)."""
        return dict(lam=self.lam, lam_rule=self.lam_rule, factor=self.factor, minimum=self.minimum,
                    factors=list(self.factors), scores=list(self.scores), at_edge=self.at_edge, fallback=self.fallback,
                    helpers=self.helpers)


def video_source(metadata: dict) -> str | None:
    """The video a session's frames were decoded from, as its importer recorded it
    (``import.video``: VideoIMUCapture, OpenCamera-Sensors, gcsv, MARS), else None. Such frames
    went through a video codec that removed the noise the λ rule measures, so ``deblur
    --lambda auto`` cross-validates λ for them (docs/deconvolution.md)."""
    v = metadata.get("import.video")
    return str(v) if v else None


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
    """Choose the main frame's λ by the held-out error on the helpers, on the grid
    ``config.factors × lam_rule`` (extended at its edges), stepped by ``config.shift_octaves``
    (module docstring). From the rule's factor (or the nearest) the grid is walked downhill,
    one factor at a time, until the score rises: the grid's minimum wherever the score is
    unimodal on it (the whole grid gave the same minimum on 42 of 42 simulator sessions; 3.8
    factors scored on average instead of 7). Solves: one per factor scored (the rule's own
    reused when given), plus one at the shifted factor.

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
    ref, scores, best = None, {}, [None, None]       # best: (factor, estimate) of the lowest score so far
    keep_rule = config.at_edge == "rule"
    rule = [None]

    def score(f):
        nonlocal ref
        est = np.asarray(rule_estimate if f == 1.0 and rule_estimate is not None else solve(lam0 * f), np.float32)
        e = held_out_error(est, grid, obs)
        if ref is None:
            ref = np.where(np.isfinite(e) & (e > 0), e, np.nan)
            if not np.isfinite(ref).any():
                raise ValidationError("cross_validated_lambda needs at least one helper observation with a "
                                      "non-empty mask")
        scores[f] = float(np.nanmean(e / ref))
        if f == 1.0 and keep_rule:
            rule[0] = est
        if best[0] is None or scores[f] < scores[best[0]]:
            best[:] = [f, est]                   # only the best estimate is kept (memory: one frame)

    g = list(config.factors)
    ladder = list(g)                            # the grid, extended past each edge
    for _ in range(config.extend):
        ladder = [ladder[0] * g[0] / g[1], *ladder, ladder[-1] * g[-1] / g[-2]]
    i = int(np.argmin([abs(np.log(f)) for f in ladder]))       # the rule's own (or nearest): the reference
    score(ladder[i])
    for step in (-1, 1):                        # downhill from the rule, one factor at a time
        j = i + step
        if not 0 <= j < len(ladder):
            continue
        score(ladder[j])
        if scores[ladder[j]] >= scores[ladder[i]]:
            continue
        while 0 <= j + step < len(ladder):
            score(ladder[j + step])
            if scores[ladder[j + step]] >= scores[ladder[j]]:
                break
            j += step
        break
    tried, minimum = sorted(scores), best[0]
    at_edge = minimum in (ladder[0], ladder[-1])
    fallback = at_edge and keep_rule
    factor = 1.0 if fallback else minimum * 2.0 ** config.shift_octaves
    if fallback and rule[0] is not None:
        estimate = rule[0]
    elif factor == minimum:
        estimate = best[1]
    else:
        estimate = np.asarray(solve(lam0 * factor), np.float32)
    return LambdaChoice(lam=lam0 * factor, lam_rule=lam0, factor=factor, minimum=minimum, factors=tuple(tried),
                        scores=tuple(scores[f] for f in tried), at_edge=at_edge, fallback=fallback,
                        helpers=int(np.isfinite(ref).sum()), estimate=estimate)


__all__ = ["LambdaChoice", "LambdaSelectConfig", "cross_validated_lambda", "held_out_error", "video_source"]
