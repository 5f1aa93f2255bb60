"""Make docs/images/before_after.png: the README's first command's input and output, cropped.

    phonedeblur deblur recordings/astronaut_shake.mcap -o deblurred.png
    python docs/images/make_before_after.py deblurred.png
"""

import sys
from pathlib import Path

import cv2
import numpy as np

from phonedeblur.recording import read_session

root = Path(__file__).resolve().parents[2]
session, _ = read_session(root / "recordings/astronaut_shake.mcap")
frame = session.frames[len(session.frames) // 2]
out = cv2.imread(sys.argv[1])
blurred = frame.image[..., ::-1]
y, x, h, w = 60, 150, 260, 330
gap = np.full((h, 6, 3), 255, np.uint8)
cv2.imwrite(str(root / "docs/images/before_after.png"),
            np.hstack([blurred[y:y + h, x:x + w], gap, out[y:y + h, x:x + w]]))
