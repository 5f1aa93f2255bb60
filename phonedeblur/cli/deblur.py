"""``phonedeblur deblur``: deblur a frame of a recording and write an image."""

from __future__ import annotations

import cv2

from ..errors import PhonedeblurError
from ..pipeline import PipelineConfig, deblur_frame
from ..recording import read_session
from ._common import add_json_flag, console, print_json


def add_parser(sub) -> None:
    p = sub.add_parser("deblur", help="deblur a frame of a recording",
                       description="Deblur one frame of a recording using the gyro and write it as an image.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("-o", "--output", required=True, help="output image (.png, .jpg)")
    p.add_argument("--frame", type=int, default=None, help="frame index (default: the middle frame)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    session, report = read_session(args.recording)
    if not session.frames:
        raise PhonedeblurError(f"{args.recording}: no frames")
    index = len(session.frames) // 2 if args.frame is None else args.frame
    result = deblur_frame(session, index, PipelineConfig())
    img = result.image[..., ::-1] if result.image.ndim == 3 else result.image
    if not cv2.imwrite(args.output, img):
        raise PhonedeblurError(f"{args.output}: could not write the image")
    summary = {"output": args.output, "frame_index": index, "sequence": result.sequence,
               "kernel_size": list(result.kernel.shape), "timings_s": result.timings_s}
    if args.json:
        print_json(summary)
    else:
        console.print(f"wrote {args.output}: frame {index} (sequence {result.sequence}), kernel "
                      f"{result.kernel.shape[1]}x{result.kernel.shape[0]}, "
                      + ", ".join(f"{k} {v:.3f} s" for k, v in result.timings_s.items()))
    return 0
