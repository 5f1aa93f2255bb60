"""ROS 2 bags: a ``ros2 bag record`` directory (``metadata.yaml`` + split ``_N.mcap``
files) or one ``.mcap`` file, with ``sensor_msgs/msg/Imu`` + ``Image`` or
``CompressedImage`` (+ ``CameraInfo``, + ``/tf_static``).

Messages are CDR-decoded by mcap-ros2-support. Topics are chosen by type (one of each
kind must exist) or by name (``imu_topic``, ``image_topic``, ``camera_info_topic``,
``tf_topic``). A directory's files are read in the order ``metadata.yaml`` lists them
(``relative_file_paths``; without ``metadata.yaml``, ``*_N.mcap`` by ``N``), as one bag:
message indices run across the split files. A SQLite bag (``.db3``, the default storage
before ROS 2 Iron) is refused with the ``ros2 bag convert`` command that makes it MCAP.

Conversions and assumptions (each recorded in ``metadata``):

* Times are ``header.stamp`` (``time_source="header"``, the sensor time a driver
  stamps) or the bag's log time (``"log"``, when the bag was written), as int ns. A topic
  whose stamps are all zero (a driver that does not stamp) is an error that names
  ``time_source="log"``. What an image stamp marks is driver-specific:
  ``timestamp_ref`` (``start``/``mid``/``end``, default ``start``).
* Gyro: ``angular_velocity`` (rad/s, REP 103) in the IMU message's ``frame_id``. Bags
  carry no exposure and no rolling-shutter readout: ``exposure_ms`` (default 10,
  assumed) and ``readout_ms`` (default 0, assumed).
* ``R_cam_imu``: from the static transforms (``tf2_msgs/msg/TFMessage`` on
  ``/tf_static``) between the IMU's and the image's ``frame_id`` ("recorder"), the image
  frame being an optical frame (REP 103 ``*_optical``: x right, y down, z forward, as
  OpenCV). A TF transform with ``header.frame_id = P``, ``child_frame_id = C`` and
  rotation ``q`` maps C coordinates to P coordinates, ``p_P = R(q) p_C + t``; the chain
  from the IMU frame to the camera frame gives ``R_cam_imu = R_cam_root · R_root_imu``.
  An explicit ``axis_map`` wins over TF; with neither it is the identity (assumed; for a
  REP 103 body frame x forward, y left, z up and a forward camera, use ``-y,-z,x``).
* Intrinsics: ``CameraInfo.k`` and ``d`` (``plumb_bob`` / ``rational_polynomial``, the
  coefficients OpenCV uses; ``d`` is written into the recording's
  ``foxglove.CameraCalibration`` ``D`` with its ``distortion_model``) where there is a
  CameraInfo topic ("recorder"), else a focal length of ``max(W, H)`` (assumed). Other
  models (``equidistant``) are dropped with a warning.
* The source ``frame_id`` of the images is kept (``import.camera_frame_id``; the
  recording's image and calibration messages carry it), as is the IMU's
  (``import.imu_frame_id``).
* Images: ``Image`` encodings mono8, mono16, rgb8, bgr8, rgba8, bgra8; ``CompressedImage``
  JPEG or PNG (JPEG bytes are kept as they are).
"""

from __future__ import annotations

import logging
import re
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from ..errors import ImportFormatError
from ..model import CameraModel, Calibration, DeviceInfo
from ..provenance import mark
from ._common import (
    FrameSpec,
    Imported,
    base_metadata,
    check_rotation,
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
TF = "tf2_msgs/msg/TFMessage"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
#: ROS distortion models whose coefficients are OpenCV's ``(k1, k2, p1, p2, k3[, k4, k5, k6])``.
OPENCV_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")


def convert_hint(bag: Path) -> str:
    """How to turn a SQLite (.db3) bag into an MCAP one (ROS 2 Humble or newer)."""
    out = bag.with_name(bag.stem + "_mcap") if bag.is_file() else bag.with_name(bag.name + "_mcap")
    return (f"convert it with ROS 2 (Humble or newer, with rosbag2_storage_mcap installed): write a file "
            f"convert.yaml containing\n  output_bags:\n  - uri: {out}\n    storage_id: mcap\n    all: true\n"
            f"then run `ros2 bag convert -i {bag if bag.is_dir() else bag.parent} -o convert.yaml` "
            f"and import {out}")


def _read_metadata(meta_path: Path) -> dict:
    import yaml

    try:
        doc = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise ImportFormatError(f"{meta_path}: not a readable rosbag2 metadata.yaml: {e}") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise ImportFormatError(f"{meta_path}: no rosbag2_bagfile_information: not a ROS 2 bag's metadata.yaml")
    return info


def _split_index(p: Path) -> tuple:
    m = re.search(r"_(\d+)\.mcap$", p.name)
    return (int(m.group(1)) if m else -1, p.name)


def bag_files(path: str | Path) -> list[Path]:
    """The MCAP files of a bag, in order: a ``ros2 bag record`` directory or one file.

    A directory's ``metadata.yaml`` lists them (``relative_file_paths``, relative to the
    directory; ROS 2 Foxy wrote them relative to its parent, also accepted); without it,
    the directory's ``*.mcap`` sorted by their ``_N`` split index. SQLite storage and
    file-compressed bags are errors saying what to do.
    """
    p = Path(path)
    if p.is_file():
        with open(p, "rb") as fh:
            magic = fh.read(16)
        if magic == SQLITE_MAGIC or p.suffix == ".db3":
            raise ImportFormatError(f"{p}: a SQLite (.db3) ROS 2 bag; phonedeblur reads MCAP bags: {convert_hint(p)}")
        if magic[:8] != MCAP_MAGIC:
            raise ImportFormatError(f"{p}: not an MCAP file (starts with {magic[:8]!r})")
        return [p]
    if not p.is_dir():
        raise ImportFormatError(f"{p}: no such file or folder")
    meta = p / "metadata.yaml"
    if meta.is_file():
        info = _read_metadata(meta)
        storage = str(info.get("storage_identifier", ""))
        if storage == "sqlite3":
            raise ImportFormatError(f"{p}: a SQLite (sqlite3 storage) ROS 2 bag; phonedeblur reads MCAP bags: "
                                    f"{convert_hint(p)}")
        if info.get("compression_mode") == "file" and info.get("compression_format"):
            raise ImportFormatError(f"{p}: files compressed as a whole ({info.get('compression_format')}); "
                                    f"decompress them (`ros2 bag decompress` or `zstd -d`) and edit "
                                    f"metadata.yaml, or re-record with --storage mcap and its chunk compression")
        if storage not in ("mcap", ""):
            raise ImportFormatError(f"{meta}: storage {storage!r} is not mcap")
        rel = info.get("relative_file_paths") or []
        files = []
        for r in rel:
            cands = [p / r, p.parent / r, p / Path(r).name]
            found = next((c for c in cands if c.is_file()), None)
            if found is None:
                raise ImportFormatError(f"{meta}: lists {r}, which is not in {p}")
            files.append(found)
        if not files:
            raise ImportFormatError(f"{meta}: relative_file_paths is empty")
        return files
    files = sorted(p.glob("*.mcap"), key=_split_index)
    if not files:
        if any(p.glob("*.db3")):
            raise ImportFormatError(f"{p}: a SQLite (.db3) ROS 2 bag; phonedeblur reads MCAP bags: {convert_hint(p)}")
        raise ImportFormatError(f"{p}: neither metadata.yaml nor *.mcap: not a ROS 2 bag directory")
    return files


def _reader(fh):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    return make_reader(fh, decoder_factories=[DecoderFactory()])


def _file_topics(path: Path) -> dict[str, str]:
    """topic → schema name of every channel of one file (from the summary, else by scanning)."""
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


def _topics(files: list[Path]) -> dict[str, str]:
    out: dict[str, str] = {}
    for f in files:
        for t, s in _file_topics(f).items():
            if out.setdefault(t, s) != s:
                raise ImportFormatError(f"{f}: topic {t} is {s} here and {out[t]} in an earlier file")
    return out


def _iter_decoded(files: list[Path], topics: list[str]):
    """``(file, schema, channel, message, decoded)`` over the files in order, log-time order in each."""
    for f in files:
        with open(f, "rb") as fh:
            for schema, channel, message, msg in _reader(fh).iter_decoded_messages(topics=topics):
                yield f, schema, channel, message, msg


def detect(path: str | Path) -> bool:
    """A ``ros2 bag record`` directory (MCAP or SQLite storage), a ``.db3`` file, or an
    ``.mcap`` with an Imu topic. SQLite bags are detected so that importing them says how
    to convert them."""
    p = Path(path)
    if p.is_dir():
        meta = p / "metadata.yaml"
        if meta.is_file() and meta.stat().st_size < 10_000_000:
            try:
                return "rosbag2_bagfile_information" in meta.read_text(encoding="utf-8", errors="replace")
            except OSError:
                return False
        return False
    if not p.is_file():
        return False
    with open(p, "rb") as fh:
        magic = fh.read(16)
    if magic == SQLITE_MAGIC and p.suffix == ".db3":
        return True
    if not (p.suffix == ".mcap" and magic[:8] == MCAP_MAGIC):
        return False
    try:
        return IMU in _file_topics(p).values()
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


def quaternion_matrix(x: float, y: float, z: float, w: float, where: str) -> np.ndarray:
    """The rotation matrix of a unit quaternion ``(x, y, z, w)`` (Hamilton, as ROS and
    scipy); a quaternion whose norm is off by more than 1e-3 is an error."""
    q = np.array([x, y, z, w], float)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ImportFormatError(f"{where}: rotation quaternion {q.tolist()} is not a unit quaternion (norm {n:.6g})")
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(q / n).as_matrix()


def tf_rotation(edges: dict[tuple[str, str], np.ndarray], target: str, source: str) -> np.ndarray | None:
    """``R_target_source`` (maps ``source``-frame vectors to the ``target`` frame) through a
    tree of static transforms, or None when the frames are not connected.

    ``edges[(parent, child)] = R_parent_child`` (TF: ``p_parent = R p_child + t``). A breadth-
    first walk from ``target`` accumulates ``R_target_v = R_target_u · R_u_v`` with
    ``R_u_v = R_parent_child`` along an edge and its transpose against it.
    """
    nbr: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (par, child), R in edges.items():
        nbr.setdefault(par, []).append((child, R))
        nbr.setdefault(child, []).append((par, R.T))
    if target not in nbr or source not in nbr:
        return None
    seen = {target: np.eye(3)}
    todo = deque([target])
    while todo:
        u = todo.popleft()
        for v, R_uv in nbr[u]:
            if v not in seen:
                seen[v] = seen[u] @ R_uv
                todo.append(v)
    return seen.get(source)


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


def _zero_stamps(name: str, topic: str, n: int, path: Path) -> ImportFormatError:
    return ImportFormatError(
        f"{path}: header.stamp is 0 in all {n} {name} messages on {topic}: the driver did not stamp them. "
        f"Use the bag's log times instead (when each message was recorded, later than the sensor by the "
        f"transport delay): `phonedeblur import ... --set time_source=log`, time_source='log' in Python")


def load(src: str | Path, *, imu_topic: str | None = None, image_topic: str | None = None,
         camera_info_topic: str | None = None, tf_topic: str = "/tf_static", time_source: str = "header",
         timestamp_ref: str = "start", exposure_ms: float = 10.0, readout_ms: float = 0.0,
         axis_map: str | None = None, td_ms: float = 0.0) -> Imported:
    """Import a ROS 2 bag: a ``ros2 bag record`` directory or an ``.mcap`` file (see the
    module docstring). ``axis_map`` (signed IMU axes of camera x, y, z) overrides TF."""
    path = Path(src)
    if time_source not in ("header", "log"):
        raise ImportFormatError(f"time_source {time_source!r}: header or log")
    files = bag_files(path)
    topics = _topics(files)
    imu_t = _pick(topics, (IMU,), imu_topic, "imu", path)
    img_t = _pick(topics, (IMAGE, COMPRESSED), image_topic, "image", path)
    info_t = _pick(topics, (CAMERA_INFO,), camera_info_topic, "camera info", path, required=False)
    tf_t = tf_topic if tf_topic and topics.get(tf_topic) == TF else None
    meta = base_metadata("ros2", path, **{"import.imu_topic": imu_t, "import.image_topic": img_t,
                                          "import.camera_info_topic": info_t or "none",
                                          "import.bag_files": ", ".join(f.name for f in files)})
    exposure_ns, readout_ns = int(round(exposure_ms * 1e6)), int(round(readout_ms * 1e6))
    if exposure_ns <= 0:
        raise ImportFormatError(f"exposure_ms must be > 0, got {exposure_ms}")

    t_g, w_g, stamps, info, imu_frame, cam_frame = [], [], [], None, None, None
    tf_edges: dict[tuple[str, str], np.ndarray] = {}
    for f, schema, channel, message, msg in _iter_decoded(files, [t for t in (imu_t, img_t, info_t, tf_t) if t]):
        where = f"{f}: {channel.topic} message at log time {message.log_time} ns"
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
        elif channel.topic == tf_t:
            for tr in msg.transforms:
                r = tr.transform.rotation
                tf_edges[(tr.header.frame_id, tr.child_frame_id)] = quaternion_matrix(
                    r.x, r.y, r.z, r.w, f"{where}: {tr.header.frame_id} -> {tr.child_frame_id}")
        elif info is None:
            info = msg
    if not t_g:
        raise ImportFormatError(f"{path}: no messages on {imu_t}")
    if not stamps:
        raise ImportFormatError(f"{path}: no messages on {img_t}")
    if time_source == "header":
        if not any(t_g):
            raise _zero_stamps("Imu", imu_t, len(t_g), path)
        if not any(s[0] for s in stamps):
            raise _zero_stamps("image", img_t, len(stamps), path)
    order = np.argsort(np.array(t_g), kind="stable")
    gyro = make_gyro(np.array(t_g, np.int64)[order], np.array(w_g)[order], f"{path}: {imu_t}", meta=meta)
    img_schema = topics[img_t]

    def images(specs):
        """Decode the wanted messages; streams when specs are in message order, else buffers."""
        idx = [s.source_index for s in specs]
        in_order = all(b > a for a, b in zip(idx, idx[1:]))
        want = set(idx)
        got, pos, k = {}, 0, -1
        for f, schema, channel, message, msg in _iter_decoded(files, [img_t]):
            k += 1
            if k not in want:
                continue
            item = decode_ros_image(msg, schema.name, f"{f}: {img_t} message {k} (log time {message.log_time} ns)")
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
        model = info.distortion_model or ("plumb_bob" if d is not None else "none")
        if d is not None and model not in OPENCV_DISTORTION_MODELS:
            log.warning("%s: distortion model %s does not use OpenCV's coefficients; distortion dropped",
                        path, model)
            meta["import.distortion_dropped"] = f"{model} {d.tolist()} (not OpenCV's model)"
            d = None
        camera = CameraModel(K=np.array(list(info.k), float).reshape(3, 3), width=W, height=H, distortion=d)
        meta["provenance.focal_px"] = f"recorder: {info_t} k"
        meta["provenance.distortion"] = (f"recorder: {info_t} d ({model}, {len(d)} coefficients)" if d is not None
                                         else f"recorder: none ({info_t} distortion_model {model!r})")
        focal_measured = True
    else:
        camera = CameraModel.from_focal(float(max(W, H)), W, H)
        meta["provenance.focal_px"] = "assumed: max(W, H) px (no CameraInfo)"
        meta["provenance.distortion"] = "assumed: none (no CameraInfo)"
        focal_measured = False

    specs = []
    seen = set()
    for t, idx, log_t in stamps:
        if t in seen:
            raise ImportFormatError(f"{path}: {img_t} message {idx} (log time {log_t} ns) repeats stamp {t} ns"
                                    + ("; if the driver does not stamp images, pass time_source=log"
                                       if time_source == "header" else ""))
        seen.add(t)
        t0 = to_top_row_start(t, timestamp_ref, exposure_ns, readout_ns, f"{path}: {img_t} message {idx}")
        specs.append(FrameSpec(sequence=idx, timestamp_ns=t0, exposure_ns=exposure_ns, readout_ns=readout_ns,
                               source_index=idx))
    frames = frames_from_specs(specs)

    R_tf = tf_rotation(tf_edges, cam_frame, imu_frame) if (tf_edges and cam_frame and imu_frame) else None
    if axis_map is not None:
        R = parse_axis_map(axis_map, "axis_map")
        r_prov = f"assumed: axis_map {format_axis_map(R)} (given)" + (
            f"; {tf_t} has {format_axis_map(R_tf)}" if R_tf is not None else "")
    elif R_tf is not None:
        R = check_rotation(R_tf, f"{path}: {tf_t} {imu_frame} -> {cam_frame}")
        r_prov = (f"recorder: {tf_t} from {imu_frame!r} to {cam_frame!r} ({format_axis_map(R)}), "
                  f"{cam_frame!r} taken as an optical frame (x right, y down, z forward)")
        if "optical" not in cam_frame:
            log.warning("%s: image frame_id %r does not look like an optical frame (REP 103 '*_optical'); "
                        "R_cam_imu from TF assumes it is one; pass axis_map if it is a body frame", path, cam_frame)
    else:
        R = np.eye(3)
        why = (f"{tf_t} does not connect {imu_frame!r} and {cam_frame!r}" if tf_t else f"no {tf_topic} topic")
        r_prov = f"assumed: axis_map x,y,z ({why})"
    device = DeviceInfo(model=f"ROS 2 bag (imu frame {imu_frame or '?'}, camera frame {cam_frame or '?'})",
                        R_cam_imu=R, clock_source="ROS time" if time_source == "header" else "bag log time")
    calibration = Calibration(td_ns=int(round(td_ms * 1e6)), focal_px=camera.focal_px, readout_ns=readout_ns,
                              source="assumed")
    if cam_frame:
        meta["import.camera_frame_id"] = cam_frame
    if imu_frame:
        meta["import.imu_frame_id"] = imu_frame
    mark(meta, "timestamps", "recorder", f"{'header.stamp' if time_source == 'header' else 'log time'}, marks "
                                         f"'{timestamp_ref}' of exposure (assumed), converted to the top row's start")
    mark(meta, "frame_mapping", "recorder", f"one frame per {img_t} message ({img_schema})")
    mark(meta, "exposure", "assumed", f"{exposure_ms} ms (ROS image messages carry none)")
    mark(meta, "readout", "assumed", f"{readout_ms} ms (ROS image messages carry none)")
    mark(meta, "readout_direction", "assumed", "top-bottom (rows of the image as stored)")
    mark(meta, "td", "assumed", f"{td_ms} ms")
    mark(meta, "bias", "assumed", "0")
    src, _, detail = r_prov.partition(": ")
    mark(meta, "R_cam_imu", src if src != "assumed" or "(given)" not in detail else "given", detail)
    mark(meta, "gyro", "recorder", f"{imu_t} angular_velocity (rad/s)")
    if focal_measured:
        meta["provenance.calibration_source"] = "assumed: readout and td (not in a bag)"
    return Imported(camera=camera, device=device, calibration=calibration, gyro=gyro, frames=frames,
                    images=images, metadata=meta)


__all__ = [
    "CAMERA_INFO", "COMPRESSED", "IMAGE", "IMU", "MCAP_MAGIC", "OPENCV_DISTORTION_MODELS", "SQLITE_MAGIC",
    "TF", "bag_files", "convert_hint", "decode_ros_image", "detect", "load", "quaternion_matrix",
    "tf_rotation"
]
