"""Camera response: display-referred pixels ↔ linear intensity.

Deblurring happens in linear float32 intensity in ``[0, 1]`` (the blur model is linear);
files hold display-referred 8- or 16-bit values. The default response is a plain gamma
curve (seed 001: "we apply a simple gamma curve"), ``display = linear ** (1/gamma)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GammaResponse:
    """``display = linear ** (1/gamma)``, both in [0, 1]. ``gamma = 1`` is linear."""

    gamma: float = 2.2

    def to_linear(self, image: np.ndarray) -> np.ndarray:
        """uint8/uint16 (or float display values in [0, 1]) → linear float32 in [0, 1]."""
        img = np.asarray(image)
        if img.dtype == np.uint8:
            x = img.astype(np.float32) / 255.0
        elif img.dtype == np.uint16:
            x = img.astype(np.float32) / 65535.0
        else:
            x = np.clip(img.astype(np.float32), 0.0, 1.0)
        return np.power(x, np.float32(self.gamma)) if self.gamma != 1 else x

    def to_display(self, linear: np.ndarray) -> np.ndarray:
        """Linear float → display float32 in [0, 1] (clipped)."""
        x = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
        return np.power(x, np.float32(1.0 / self.gamma)) if self.gamma != 1 else x

    def to_display_u8(self, linear: np.ndarray) -> np.ndarray:
        """Linear float → display uint8 (rounded)."""
        return np.round(self.to_display(linear) * 255.0).astype(np.uint8)


__all__ = ["GammaResponse"]
