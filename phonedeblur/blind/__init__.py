"""Blind rolling-shutter deblurring without a gyro (seed 000, Mohan et al., ICCV 2017).

* :mod:`.mdf` — the discretised pose space, per-block motion density functions, their
  kernels (efficient filter flow) and the sum-of-warps forward model;
* :mod:`.estimate` — block split by ``Γ(r) ≥ 0.8``, coarse-to-fine alternating MDF and
  latent estimation with the Γ prior; :func:`refine_mdf` starts from a given MDF (the gyro's);
* :mod:`.latent` — the L0-regularised intermediate latent (Xu et al. 2013), per tile;
* :mod:`.deblur` — the final deconvolution and the session-level API.
"""

from .deblur import BlindResult, deblur_frame_blind, deblur_image_blind, final_latent
from .estimate import BlindConfig, BlindEstimate, estimate_mdf, refine_mdf
from .mdf import MDF, block_overlap_weights, block_rows, mdf_blur, mdf_from_track, pose_steps, tile_kernels

__all__ = ["BlindConfig", "BlindEstimate", "BlindResult", "MDF", "block_overlap_weights", "block_rows",
           "deblur_frame_blind", "deblur_image_blind", "estimate_mdf", "final_latent", "mdf_blur",
           "mdf_from_track", "pose_steps", "refine_mdf", "tile_kernels"]
