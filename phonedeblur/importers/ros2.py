"""ROS 2 bags in MCAP: ``sensor_msgs/msg/Imu`` + ``Image`` or ``CompressedImage`` (+ ``CameraInfo``).

Messages are CDR-decoded by mcap-ros2-support. Topics are chosen by type (one of each
kind must exist) or by name (``imu_topic``, ``image_topic``, ``camera_info_topic``).

Conversions and assumptions (each recorded in ``metadata``):

* Times are ``header.stamp`` (``time_source="header"``, the sensor time a driver
  stamps) or the bag's log time (``"log"``), as int ns. What an image stamp marks is
  driver-specific: ``timestamp_ref`` (``start``/``mid``/``end``, default ``start``).
* Gyro: ``angular_velocity`` (rad/s, REP 103) in the IMU message's frame. Bags carry no
  exposure and no rolling-shutter readout: ``exposure_ms`` (default 10, assumed) and
  ``readout_ms`` (default 0). Without TF the IMU → camera-optical rotation is
  ``axis_map`` (default identity, assumed; for a REP 103 body frame x forward, y left,
  z up and a forward camera, use ``-y,-z,x``).
* Intrinsics: ``CameraInfo.k`` and ``d`` (plumb_bob / rational_polynomial) where there
  is a CameraInfo topic ("recorder"), else a focal length of ``max(W, H)`` (assumed).
* Images: ``Image`` encodings mono8, mono16, rgb8, bgr8, rgba8, bgra8; ``CompressedImage``
  JPEG or PNG (JPEG bytes are kept as they are).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImportFormatError
from ..model import Calibration, CameraModel, DeviceInfo
from ._common import (
    FrameSpec,
    Imported,
    base_metadata,
    format_axis_map,
    frames_from_specs,
    make_gyro,
    parse_axis_map,
    to_top_row_start,
)

log = logging.getLogger(__name__)

IMU = "sensor_msgs/msg/Imu"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"


def _reader(fh):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    return make_reader(fh, decoder_factories=[DecoderFactory()])


def _topics(path: Path) -> dict[str, str]:
    """topic → schema name of every channel (from the summary, else by scanning)."""
    from mcap.exceptions import McapError
    with open(path, "rb") as fh:
        try:
            summary = _reader(fh).get_summary()
        except (McapError, ValueError, EOFError) as e:
            raise ImportFormatError(f"{path}: not a readable MCAP file: {e}") from None
        if summary is None:
            out = {}
            fh.seek(0)
            for schema, channel, _ in _reader(fh).iter_messages(log_time_order=False):
                out[channel.topic] = schema.name if schema else ""
            return out
        return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "")
                for c in summary.channels.values()}


def detect(path: str | Path) -> bool:
    p = Path(path)
    if not (p.is_file() and p.suffix == ".mcap"):
        return False
    with open(p, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            return False
    try:
        return IMU in _topics(p).values()
    except ImportFormatError:
        return False


def _pick(topics: dict, types: tuple, wanted: str | None, what: str, path: Path, required: bool = True):
    if wanted:
        if wanted not in topics:
            raise ImportFormatError(f"{path}: no topic {wanted!r}; topics: {', '.join(sorted(topics))}")
        if topics[wanted] not in types:
            raise ImportFormatError(f"{path}: topic {wanted!r} is {topics[wanted]}, not {' or '.join(types)}")
        return wanted
    found = sorted(t for t, s in topics.items() if s in types)
    if not found:
        if required:
            raise ImportFormatError(f"{path}: no {what} topic ({' or '.join(types)}); topics: "
                                    + ", ".join(f"{t} [{s}]" for t, s in sorted(topics.items())))
        return None
    if len(found) > 1:
        raise ImportFormatError(f"{path}: several {what} topics ({', '.join(found)}): choose one with "
                                f"--{what.replace(' ', '-')}-topic")
    return found[0]


def _stamp_ns(msg, log_time: int, source: str) -> int:
    if source == "log":
        return int(log_time)
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def decode_ros_image(msg, schema: str, where: str) -> tuple[np.ndarray, bytes | None]:
    """An RGB/grey uint8/uint16 array (and JPEG bytes to keep) from an Image or CompressedImage."""
    if schema == COMPRESSED:
        data = bytes(msg.data)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ImportFormatError(f"{where}: CompressedImage (format {msg.format!r}) could not be decoded")
        if img.ndim == 3:
            img = np.ascontiguousarray(img[..., :3][..., ::-1])
        return img, (data if data[:3] == b"\xff\xd8\xff" and img.dtype == np.uint8 else None)
    enc = msg.encoding.lower()
    chans, dtype = {"mono8": (1, np.uint8), "8uc1": (1, np.uint8), "mono16": (1, np.uint16), "16uc1": (1, np.uint16),
                    "rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "rgba8": (4, np.uint8), "bgra8": (4, np.uint8),
                    "8uc3": (3, np.uint8)}.get(enc, (None, None))
    if chans is None:
        raise ImportFormatError(f"{where}: Image encoding {msg.encoding!r} is not supported "
                                f"(mono8, mono16, rgb8, bgr8, rgba8, bgra8)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * chans * item or buf.size < step * h:
        raise ImportFormatError(f"{where}: Image data is {buf.size} bytes, {w}x{h} {msg.encoding} with step "
                                f"{step} needs {step * h}")
    rows = buf[:step * h].reshape(h, step)[:, :w * chans * item]
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    arr = arr.astype(dtype).reshape(h, w, chans) if chans > 1 else arr.astype(dtype).reshape(h, w)
    if enc in ("bgr8", "bgra8"):
        arr = arr[..., [2, 1, 0]]
    elif chans == 4:
        arr = arr[..., :3]
    return np.ascontiguousarray(arr), None


def load(src: str | Path, *, imu_topic: str | None = None, image_topic: str | None = None,
         camera_info_topic: str | None = None, time_source: str = "header", timestamp_ref: str = "start",
         exposure_ms: float = 10.0, readout_ms: float = 0.0, axis_map: str = "x,y,z",
         td_ms: float = 0.0) -> Imported:
    """Import a ROS 2 MCAP bag (see the module docstring)."""
    path = Path(src)
    if time_source not in ("header", "log"):
        raise ImportFormatError(f"time_source {time_source!r}: header or log")
    topics = _topics(path)
    imu_t = _pick(topics, (IMU,), imu_topic, "imu", path)
    img_t = _pick(topics, (IMAGE, COMPRESSED), image_topic, "image", path)
    info_t = _pick(topics, (CAMERA_INFO,), camera_info_topic, "camera info", path, required=False)
    meta = base_metadata("ros2", path, **{"import.imu_topic": imu_t, "import.image_topic": img_t,
                                          "import.camera_info_topic": info_t or "none"})
    exposure_ns, readout_ns = int(round(exposure_ms * 1e6)), int(round(readout_ms * 1e6))
    if exposure_ns <= 0:
        raise ImportFormatError(f"exposure_ms must be > 0, got {exposure_ms}")

    t_g, w_g, stamps, info, imu_frame, cam_frame, size = [], [], [], None, None, None, None
    with open(path, "rb") as fh:
        for k, (schema, channel, message, msg) in enumerate(_reader(fh).iter_decoded_messages(
                topics=[t for t in (imu_t, img_t, info_t) if t])):
            where = f"{path}: {channel.topic} message at log time {message.log_time} ns"
            if channel.topic == imu_t:
                cov = list(msg.angular_velocity_covariance)
                if cov and cov[0] == -1:
                    raise ImportFormatError(f"{where}: angular_velocity_covariance[0] = -1: the IMU has no gyro data")
                t_g.append(_stamp_ns(msg, message.log_time, time_source))
                w_g.append([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z])
                imu_frame = imu_frame or msg.header.frame_id
            elif channel.topic == img_t:
                stamps.append((_stamp_ns(msg, message.log_time, time_source), len(stamps), message.log_time))
                cam_frame = cam_frame or msg.header.frame_id
                if size is None and schema.name == IMAGE:
                    size = (int(msg.width), int(msg.height))
            elif info is None:
                info = msg
    if not t_g:
        raise ImportFormatError(f"{path}: no messages on {imu_t}")
    if not stamps:
        raise ImportFormatError(f"{path}: no messages on {img_t}")
    order = np.argsort(np.array(t_g), kind="stable")
    gyro = make_gyro(np.array(t_g, np.int64)[order], np.array(w_g)[order], f"{path}: {imu_t}", meta=meta)
    img_schema = topics[img_t]

    def images(specs):
        """Decode the wanted messages; streams when specs are in message order, else buffers."""
        idx = [s.source_index for s in specs]
        in_order = all(b > a for a, b in zip(idx, idx[1:]))
        want = set(idx)
        got, pos = {}, 0
        with open(path, "rb") as fh:
            k = -1
            for schema, channel, message, msg in _reader(fh).iter_decoded_messages(topics=[img_t]):
                k += 1
                if k not in want:
                    continue
                item = decode_ros_image(msg, schema.name, f"{path}: {img_t} message {k} "
                                                          f"(log time {message.log_time} ns)")
                if in_order:
                    yield item
                    pos += 1
                    if pos == len(idx):
                        return
                else:
                    got[k] = item
        if in_order:
            raise ImportFormatError(f"{path}: {img_t} message {idx[pos]} vanished on the second read")
        for i in idx:
            if i not in got:
                raise ImportFormatError(f"{path}: {img_t} message {i} vanished on the second read")
            yield got.pop(i)

    first_img, _ = next(images([FrameSpec(0, 0, 1, 0, 0)]))
    H, W = first_img.shape[:2]
    if info is not None and len(info.k) == 9 and info.k[0] > 0:
        if (int(info.width), int(info.height)) not in ((W, H), (0, 0)):
            raise ImportFormatError(f"{path}: {info_t} is {info.width}x{info.height}, images are {W}x{H}")
        d = np.array(list(info.d), float) if len(info.d) else None
        if d is not None and info.distortion_model not in ("plumb_bob", "rational_polynomial", ""):
            log.warning("%s: distortion model %s is not OpenCV's; distortion dropped", path, info.distortion_model)
            d = None
        camera = CameraModel(K=np.array(list(info.k), float).reshape(3, 3), width=W, height=H, distortion=d)
        meta["provenance.focal_px"] = f"recorder: {info_t} k (and d, {info.distortion_model or 'none'})"
        focal_measured = True
    else:
        camera = CameraModel.from_focal(float(max(W, H)), W, H)
        meta["provenance.focal_px"] = "assumed: max(W, H) px (no CameraInfo)"
        focal_measured = False

    specs = []
    seen = set()
    for t, idx, log_t in stamps:
        if t in seen:
            raise ImportFormatError(f"{path}: {img_t} message {idx} (log time {log_t} ns) repeats stamp {t} ns")
        seen.add(t)
        t0 = to_top_row_start(t, timestamp_ref, exposure_ns, readout_ns, f"{path}: {img_t} message {idx}")
        specs.append(FrameSpec(sequence=idx, timestamp_ns=t0, exposure_ns=exposure_ns, readout_ns=readout_ns,
                               source_index=idx))
    frames = frames_from_specs(specs)
    R = parse_axis_map(axis_map, "axis_map")
    device = DeviceInfo(model=f"ROS 2 bag (imu frame {imu_frame or '?'}, camera frame {cam_frame or '?'})",
                        R_cam_imu=R, clock_source="ROS time" if time_source == "header" else "bag log time")
    calibration = Calibration(td_ns=int(round(td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              source="assumed")
    meta.update({
        "provenance.timestamps": f"recorder: {'header.stamp' if time_source == 'header' else 'log time'}, marks "
                                 f"'{timestamp_ref}' of exposure (assumed), converted to the top row's start",
        "provenance.frame_mapping": f"one frame per {img_t} message ({img_schema})",
        "provenance.exposure": f"assumed: {exposure_ms} ms (ROS image messages carry none)",
        "provenance.readout": f"assumed: {readout_ms} ms",
        "provenance.td": f"assumed: {td_ms} ms",
        "provenance.bias": "assumed: 0",
        "provenance.R_cam_imu": f"assumed: axis_map {format_axis_map(R)} (no TF read)",
        "provenance.gyro": f"recorder: {imu_t} angular_velocity (rad/s)",
    })
    if focal_measured:
        meta["provenance.calibration_source"] = "assumed (readout and td are not in a bag)"
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=images, metadata=meta)
