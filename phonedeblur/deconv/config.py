"""Settings of the deconvolution (defaults chosen by measurement, docs/deconvolution.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ValidationError

BOUNDARIES = ("masked", "replicate", "circular")
I_STEPS = ("mm", "cg")


@dataclass(frozen=True)
class DeconvConfig:
    """Settings of :func:`deconvolve` (defaults chosen by measurement, docs/deconvolution.md).

    Attributes
    ----------
    alpha : float
        Exponent of the gradient prior ``|∇I|^α``, in (0, 1]. 2/3 and 1/2 use closed-form
        w-solvers, 1 soft-thresholding, others a lookup table.
    lam : float or None
        Data-term weight λ. ``None``: :func:`default_lambda` of the noise std (given or
        estimated by :func:`estimate_noise_std`).
    beta0, beta_rate, beta_max : float
        Continuation schedule of the splitting weight β: ``beta0 · beta_rate**n ≤ beta_max``.
    inner_iters : int
        Alternations (w-step then I-step) per β value.
    mu : float
        Multi-frame penalty weight relative to λ (the objective has ``λμ/2 · Σ w_i‖I − I_i‖²``
        with ``w_i = μ_i/Σμ_j``). Used only when helpers are given.
    pad_px : int
        Extra unobserved margin beyond the kernel radius on each side of the periodic
        domain (the domain is then rounded up to a fast FFT length). 2 measured equal to
        4 (0 loses 0.05 dB) and it shrinks many domains to a smaller fast length.
    boundary : {"masked", "replicate", "circular"}
        ``"masked"``: exact non-circular model (majorise–minimise, see module docs).
        ``"replicate"``: pad with edge values, treat them as data (cheaper, loses dB).
        ``"circular"``: no padding (only for synthetic circular blur).
    workers : int or None
        ``scipy.fft`` worker threads, also the threads that share the w-step and the
        spectral division of large images; ``None``: all CPUs (one per tile when tiles run
        in parallel).
    tile_threads : int or None
        Threads solving tiles of :func:`deconvolve_tiles` in parallel; ``None``: all CPUs.
    boundary_momentum : float
        Extrapolation ``γ`` of the boundary completion, ``C_t = k⊛(I_t + γ(I_t − I_{t−1}))``
        on the unobserved band (speeds up the slow majorise–minimise convergence there;
        0 is plain MM). 1.5 measured best with one step per β (2 is worse); when β
        repeats (``inner_iters`` > 1) it is capped at 1 there, where more diverges
        (docs/deconvolution.md).

    warm_start_betas : int
        A multi-frame solve given the main frame's single-frame estimate (the pipeline's)
        starts from that estimate and skips the first ``warm_start_betas`` β values of
        the schedule, each with its ``inner_iters`` alternations (0: the full continuation
        from the blurred image, the behaviour before; until session 16 it skipped
        ``warm_start_betas`` alternations, the same when ``inner_iters`` is 1, and nearly
        nothing of the saturated tiles' 16 per β). Default 2 (of 7): −0.005 dB mean (worst −0.014) over 6 standard 720×480
        sessions and a 960×540 one with 20 px blur, CPU time of the whole pipeline ×0.94
        (noisy); 3 lost −0.03 dB (worst −0.075), 4 −0.11 dB
        (``benchmarks/bench_speed.py compare --sessions 6 --only 1080p --quick``).
    warm_inner_iters : int or None
        Alternations per β of a warm-started solve (one given the single-frame estimate,
        see ``warm_start_betas``); None: ``inner_iters``. The pipeline's saturated tiles
        set it from ``SaturationConfig.warm_inner_iters``.
    margin_in_overlap : bool
        :func:`deconvolve_tiles`: each tile is solved on its extent (core + blending
        overlap) enlarged by a data margin of the kernel radius + ``pad_px``; True counts
        the blending overlap towards that margin (``max(radius + pad_px − overlap_px, 0)``
        more pixels), False (default) adds the whole margin beyond the overlap. True, with
        ``warm_start_betas=2``, against both off: −0.011 dB mean (worst −0.032) on the final
        images of 6 standard 720×480 sessions and a 960×540 20 px one, CPU time of the
        whole pipeline ×0.85; but the single-frame image of the 20 px session lost 0.107 dB
        and a 96×112 frame in 2×2 tiles with a 15 px kernel 0.33 dB (small tiles, large
        kernel: ``tests/test_deconv.py``), hence off by default
        (``benchmarks/bench_speed.py compare --sessions 6 --only 1080p --quick
        --margin-in-overlap``; loaded machine, times noisy).

    i_step : {"mm", "cg"}
        How the masked I-step is solved (``boundary="masked"``). ``"mm"`` (default, the
        reference): one majorise–minimise step per alternation, the completion of the
        unobserved pixels from the previous iterate (:mod:`.boundary`). ``"cg"``:
        ``cg_iters`` conjugate-gradient steps on the masked quadratic itself, preconditioned
        by the FFT-diagonal I-step (:meth:`Solver.solve`, *CG I-step*); joint data terms
        (``observations``) always take ``"mm"``.
    cg_iters : int
        Conjugate-gradient steps per alternation with ``i_step="cg"`` (and ``border_i_step``).
    border_i_step : {"mm", "cg"}
        :func:`deconvolve_tiles`: the I-step of the tiles whose solve region touches the
        image border (there the unobserved band lies next to output pixels, and one
        majorise–minimise step per β leaves it under-converged with a large kernel) and
        holds no pixel of ``holes``, where that tile's kernel has a half-extent of at least
        ``border_min_radius_px``; the other tiles take ``i_step``. ``"mm"``: as every other
        tile, the behaviour before. Measured in docs/speed.md, *CG I-step*.
    border_reach : float or None
        :func:`deconvolve_tiles`: where a tile takes ``border_i_step``, it is also solved
        with ``i_step`` and the two solutions are combined per pixel with the weight
        :func:`~phonedeblur.deconv.tiled.border_weight` (1 within ``border_reach`` kernel
        half-extents of the image edge, 0 beyond one more half-extent), so that deeper in,
        where the tile meets its neighbours, it converged like them (the seam of
        docs/speed.md, *CG border seams*; the border tiles pay both solves). None: the
        border step over the whole tile (session 17).
    border_min_radius_px : int
        Smallest kernel half-extent (px, the larger of rows and columns) for which a border
        tile takes ``border_i_step`` (small kernels converge at the border with the MM
        step, and there the CG step costs up to ×2.9 the solve for nothing).

    Which variant computes the boundary completion (band strips or domain FFTs, the same
    minimiser) is an argument of :func:`deconvolve`, not a setting: it changes the time
    only.
    """

    alpha: float = 2.0 / 3.0
    lam: float | None = None
    beta0: float = 4.0
    beta_rate: float = 2.0 * math.sqrt(2.0)
    beta_max: float = 4096.0
    inner_iters: int = 1
    mu: float = 0.3
    pad_px: int = 2
    boundary: str = "masked"
    workers: int | None = None
    tile_threads: int | None = None
    boundary_momentum: float = 1.5
    warm_start_betas: int = 2
    warm_inner_iters: int | None = None
    margin_in_overlap: bool = False
    i_step: str = "mm"
    cg_iters: int = 1
    border_i_step: str = "mm"
    border_min_radius_px: int = 0
    border_reach: float | None = None

    def __post_init__(self):
        if not 0.0 < self.alpha <= 1.0:
            raise ValidationError(f"DeconvConfig.alpha must be in (0, 1], got {self.alpha}")
        if self.lam is not None and not self.lam > 0:
            raise ValidationError(f"DeconvConfig.lam must be > 0 or None, got {self.lam}")
        if not (self.beta0 > 0 and self.beta_rate > 1 and self.beta_max >= self.beta0):
            raise ValidationError(f"DeconvConfig beta schedule invalid: beta0={self.beta0}, "
                                  f"beta_rate={self.beta_rate}, beta_max={self.beta_max}")
        if self.warm_inner_iters is not None and self.warm_inner_iters < 1:
            raise ValidationError(f"DeconvConfig.warm_inner_iters must be >= 1 or None, got {self.warm_inner_iters}")
        if self.warm_start_betas < 0:
            raise ValidationError(f"DeconvConfig.warm_start_betas must be >= 0, got {self.warm_start_betas}")
        if self.inner_iters < 1 or self.pad_px < 0 or self.mu < 0:
            raise ValidationError(f"DeconvConfig: inner_iters={self.inner_iters} must be >= 1, "
                                  f"pad_px={self.pad_px} and mu={self.mu} >= 0")
        if self.boundary not in BOUNDARIES:
            raise ValidationError(f"DeconvConfig.boundary must be one of {BOUNDARIES}, got {self.boundary!r}")

        if self.i_step not in I_STEPS:
            raise ValidationError(f"DeconvConfig.i_step must be one of {I_STEPS}, got {self.i_step!r}")
        if self.border_i_step not in I_STEPS:
            raise ValidationError(f"DeconvConfig.border_i_step must be one of {I_STEPS}, got {self.border_i_step!r}")
        if self.border_min_radius_px < 0:
            raise ValidationError(f"DeconvConfig.border_min_radius_px must be >= 0, got {self.border_min_radius_px}")
        if self.border_reach is not None and not self.border_reach >= 0:
            raise ValidationError(f"DeconvConfig.border_reach must be >= 0 or None, got {self.border_reach}")
        if self.cg_iters < 1:
            raise ValidationError(f"DeconvConfig.cg_iters must be >= 1, got {self.cg_iters}")

    def betas(self) -> list[float]:
        """The β continuation schedule, one entry per alternation."""
        out, b = [], float(self.beta0)
        while b <= self.beta_max * (1 + 1e-9):
            out.extend([b] * self.inner_iters)
            b *= self.beta_rate
        return out


__all__ = ["BOUNDARIES", "DeconvConfig", "I_STEPS"]
