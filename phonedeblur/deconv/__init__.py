"""Fast non-blind deconvolution under a hyper-Laplacian gradient prior (Krishnan & Fergus 2009).

The blurred image is ``B = k ⊛ L + n`` (DESIGN.md; kernel convention of
:mod:`phonedeblur.kernels`: odd ``(2r+1, 2c+1)`` float32, sum 1,
``k[r+dy, c+dx]`` = fraction of the exposure during which a latent point is seen at
``p + (dx, dy)``, so ``B = scipy.signal.convolve(L, k, mode="same")`` for uniform blur).
Images are linear float32 intensity, roughly in ``[0, 1]``. The objective ([KF09] eq. 1
plus seed 001's multi-frame penalty) and the β continuation are in :mod:`.solver`.

The package, one module per part of the method:

* :mod:`.config` — :class:`DeconvConfig`;
* :mod:`.noise` — :func:`estimate_noise_std` and the noise-aware :func:`default_lambda`;
* :mod:`.prior` — the w-step: :func:`shrink` (closed forms for α = 1/2, 2/3, 1, a table
  otherwise, [KF09] eqs. 5, 11, 12) and the solver's per-β table fused with ``β ∂ᵀw``;
* :mod:`.spectral` — the FFT I-step ([KF09] eq. 3);
* :mod:`.boundary` — the masked boundary (majorise–minimise completion), band-strip and
  FFT variants behind one interface (the FFT one is the reference);
* :mod:`.solver` — :class:`~.solver.Solver` and :func:`deconvolve` (one kernel);
* :mod:`.tiled` — :func:`deconvolve_tiles` (a kernel per tile, seamless blending) and
  :func:`deconvolve_display`;
* :mod:`.parallel` — row chunking and threads.

Helper weights ``μ_i`` of the multi-frame penalty are ``1 / blurriness`` of the helper's
kernel, with the one blurriness of the package, :func:`phonedeblur.kernels.blurriness`
(``1/Σk²``, the kernel's effective support in pixels).

References
----------
[KF09] D. Krishnan, R. Fergus, "Fast image deconvolution using hyper-Laplacian priors",
NIPS 2009.
"""

from .config import DeconvConfig
from .noise import default_lambda, estimate_noise_std
from .prior import shrink
from .solver import deconvolve
from .tiled import deconvolve_display, deconvolve_tiles

__all__ = ["DeconvConfig", "deconvolve", "deconvolve_tiles", "deconvolve_display", "estimate_noise_std",
           "default_lambda", "shrink"]
