"""Dual-lens phones (wide + tele): simulator, per-lens depth-variant kernels, depth, joint deblurring.

Seed 000's third system ("Unconstrained Dual-lens Cameras", Mohan, Girish and Rajagopalan,
ICCV 2019) with the gyro (and without it, :mod:`.blind`): one measured rotation seen
through two lenses with their own intrinsics, exposures, readouts and places on the phone,
rotating about a centre of rotation in the hand. Modules:

* :mod:`.simulate` — the simulated phone and scene with truth (sharp views, depth maps);
* :mod:`.deblur` — kernels, depth between the views, the joint pipeline and its ablation;
* :mod:`.blind` — without the gyro: blind MDFs per lens and the dual-lens prior on their poses.
"""

#: The centre of rotation assumed when none is given (main camera frame, metres): 10 cm
#: behind the main lens, the middle of the 5–15 cm of a hand-held phone (wrist, elbow).
DEFAULT_PIVOT_M = (0.0, 0.0, -0.10)

__all__ = ["DEFAULT_PIVOT_M"]
