"""Deblurred frames with their tile grid and blur kernels as Foxglove ``ImageAnnotations``.

:func:`write_annotations` writes a small MCAP file (``phonedeblur deblur --annotations
out.mcap``) that Foxglove's Image panel shows as it is: per deblurred frame, at the frame's
timestamp,

* ``/camera/image`` — the blurred input frame (``foxglove.CompressedImage``, JPEG at
  quality 95 for 8-bit frames, PNG otherwise);
* ``/deblurred/image`` — the result (``foxglove.CompressedImage``, PNG, lossless);
* ``/camera/calibration`` — the intrinsics (``foxglove.CameraCalibration``);
* ``/deblurred/annotations`` — ``foxglove.ImageAnnotations``: the tile grid the kernels
  were computed on (cyan ``LINE_LIST``), each tile's blur kernel drawn at true scale where
  it was rendered (``POINTS``, one per kernel pixel of at least 5 % of the kernel's peak,
  yellow, opacity by weight: the spot a point light there becomes) and each tile's
  blurriness ``1/Σk²`` in pixels (``TextAnnotation``). Select it in the Image panel's
  *Annotations* with either image topic.

Coordinates: Foxglove puts the origin at the top-left *corner* of the top-left pixel;
the package's convention (OpenCV's) puts pixel centres at integers, so a point ``(u, v)``
is written at ``(u + 0.5, v + 0.5)`` and a tile edge between columns ``e − 1`` and ``e``
at ``x = e``. Kernel convention (:mod:`phonedeblur.kernels`): ``k[r + dy, c + dx]`` is the
fraction of the exposure a latent point ``p`` is seen at ``p + (dx, dy)``.

The file is a view for Foxglove, not a phonedeblur recording (``phonedeblur info``
refuses it): messages in log-time order, chunk and message indexes and the data CRC, as
every file the package writes (``pymcap-cli doctor --strict-message-order`` passes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from mcap.writer import CompressionType, IndexType, Writer

from recorder_protocol import file_descriptor_set

from . import __version__
from .recording import camera_to_msg, encode_image

__all__ = ["KERNEL_FLOOR", "TOPIC_ANNOTATIONS", "TOPIC_DEBLURRED", "annotations_for", "write_annotations"]

TOPIC_DEBLURRED = "/deblurred/image"
TOPIC_ANNOTATIONS = "/deblurred/annotations"
TOPIC_INPUT = "/camera/image"
TOPIC_CALIBRATION = "/camera/calibration"
#: Kernel pixels drawn: those of at least this fraction of the kernel's largest weight.
KERNEL_FLOOR = 0.05

_CYAN = Color(r=0.0, g=1.0, b=1.0, a=0.8)
_YELLOW = (1.0, 0.85, 0.0)
_TEXT_BG = Color(r=0.0, g=0.0, b=0.0, a=0.5)


def _stamp(msg_time, t_ns: int) -> None:
    msg_time.FromNanoseconds(int(t_ns))


def annotations_for(kernels, timestamp_ns: int) -> ImageAnnotations:
    """``foxglove.ImageAnnotations`` of a frame's :class:`~phonedeblur.kernels.TileKernels`
    (module docstring), stamped ``timestamp_ns`` (the frame's, so Foxglove pairs them)."""
    grid = kernels.grid
    out = ImageAnnotations()
    lines = out.points.add(type=PointsAnnotation.LINE_LIST, outline_color=_CYAN, thickness=1.0)
    _stamp(lines.timestamp, timestamp_ns)
    for e in grid.row_edges[1:-1]:
        lines.points.extend([Point2(x=0.0, y=float(e)), Point2(x=float(grid.width), y=float(e))])
    for e in grid.col_edges[1:-1]:
        lines.points.extend([Point2(x=float(e), y=0.0), Point2(x=float(e), y=float(grid.height))])
    ny, nx = grid.shape
    for i in range(ny):
        for j in range(nx):
            k = np.asarray(kernels.kernels[i][j], np.float64)
            u, v = (float(c) for c in kernels.centres_uv[i, j])
            r, c = k.shape[0] // 2, k.shape[1] // 2
            peak = float(k.max())
            dots = out.points.add(type=PointsAnnotation.POINTS, thickness=1.0,
                                  outline_color=Color(r=_YELLOW[0], g=_YELLOW[1], b=_YELLOW[2], a=1.0))
            _stamp(dots.timestamp, timestamp_ns)
            if peak > 0:
                for a, b in zip(*np.nonzero(k >= KERNEL_FLOOR * peak)):
                    dots.points.append(Point2(x=u + (b - c) + 0.5, y=v + (a - r) + 0.5))
                    dots.outline_colors.append(Color(r=_YELLOW[0], g=_YELLOW[1], b=_YELLOW[2],
                                                     a=float(k[a, b] / peak)))
            text = out.texts.add(text=f"{kernels.blurriness[i, j]:.1f} px", font_size=12.0,
                                 text_color=Color(r=1.0, g=1.0, b=1.0, a=1.0), background_color=_TEXT_BG,
                                 position=Point2(x=float(grid.col_edges[j]) + 3.0, y=float(grid.row_edges[i]) + 14.0))
            _stamp(text.timestamp, timestamp_ns)
    return out


def write_annotations(path: str | Path, session, results) -> int:
    """Write the annotation file of deblurred frames (module docstring); returns the number
    of frames written.

    ``results``: :class:`~phonedeblur.pipeline.DeblurResult` objects of ``session``'s
    frames (any order; written in time order). Log times are the frames' timestamps
    (negative ones as 0: MCAP times are unsigned; the messages keep their own stamps).
    """
    rows = sorted(((session.frames[r.frame_index], r) for r in results), key=lambda fr: fr[0].timestamp_ns)
    frame_id = str(session.metadata.get("import.camera_frame_id", "camera"))
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE, enable_data_crcs=True,
                   index_types=IndexType.CHUNK | IndexType.MESSAGE)
        w.start(profile="", library=f"phonedeblur {__version__}")
        w.add_metadata("phonedeblur.annotations", {
            "writer": f"phonedeblur {__version__}", "what": "deblurred frames with tile grid and kernels",
            "coordinates": "Foxglove image coordinates: origin at the top-left corner of the top-left pixel"})
        channels, schemas = {}, {}

        def channel(topic, cls):
            if topic not in channels:
                name = cls.DESCRIPTOR.full_name
                if name not in schemas:
                    schemas[name] = w.register_schema(name=name, encoding="protobuf",
                                                      data=file_descriptor_set(cls.DESCRIPTOR))
                channels[topic] = w.register_channel(topic=topic, message_encoding="protobuf",
                                                     schema_id=schemas[name])
            return channels[topic]

        seq: dict[str, int] = {}

        def put(topic, msg, t_ns):
            log = max(int(t_ns), 0)
            w.add_message(channel(topic, type(msg)), log_time=log, publish_time=log,
                          data=msg.SerializeToString(), sequence=seq.setdefault(topic, 0))
            seq[topic] += 1

        for n, (frame, r) in enumerate(rows):
            t = frame.timestamp_ns
            if n == 0:
                put(TOPIC_CALIBRATION, camera_to_msg(session.camera, t, frame_id), t)
            fmt_in = "jpeg" if frame.image.dtype == np.uint8 else "png"
            for topic, img, fmt in ((TOPIC_INPUT, frame.image, fmt_in), (TOPIC_DEBLURRED, r.image, "png")):
                msg = CompressedImage(frame_id=frame_id, format=fmt, data=encode_image(img, fmt, 95))
                _stamp(msg.timestamp, t)
                put(topic, msg, t)
            put(TOPIC_ANNOTATIONS, annotations_for(r.kernels, t), t)
        w.finish()
    return len(rows)
