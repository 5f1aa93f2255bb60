"""Files for Foxglove and the MCAP tools: every shipped and freshly written recording passes
``pymcap-cli doctor --strict-message-order``, carries a correct data-section CRC, a
per-sample gyro topic the Plot panel draws as a line, and R_cam_imu as a FrameTransform."""

from __future__ import annotations

import importlib.util
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

from phonedeblur.cli import main
from phonedeblur.importers import convert
from phonedeblur.recording import (
    TOPIC_GYRO,
    TOPIC_GYRO_SAMPLE,
    TOPIC_TF,
    iter_raw_messages,
    quaternion_from_matrix,
    read_session,
    write_session,
)

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "tests" / "fixtures" / "importers"
SHIPPED = sorted(p for d in ("recordings", "tests/fixtures") for p in (ROOT / d).rglob("*.mcap"))
_spec = importlib.util.spec_from_file_location("make_fixtures", FIX / "make_fixtures.py")
MF = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(MF)


def strict_doctor(path: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("pymcap-cli") or str(Path(sys.executable).parent / "pymcap-cli")
    return subprocess.run([exe, "doctor", "--strict-message-order", str(path)], capture_output=True, text=True,
                          timeout=300, env={"COLUMNS": "200", "PATH": str(Path(sys.executable).parent)})


def data_section_crc(path: Path) -> tuple[int, int]:
    """(CRC stored in the DataEnd record, CRC32 of every byte before it)."""
    b = Path(path).read_bytes()
    footer = len(b) - 8 - 29  # Footer: opcode, length, summary_start, summary_offset_start, summary_crc
    assert b[footer] == 0x02, "no footer"
    summary_start = struct.unpack_from("<Q", b, footer + 9)[0]
    end = summary_start if summary_start else footer
    data_end = end - 13  # DataEnd: opcode 0x0F, length 4, data_section_crc
    assert b[data_end] == 0x0F, "no DataEnd record before the summary"
    return struct.unpack_from("<I", b, data_end + 9)[0], zlib.crc32(b[:data_end])


@pytest.mark.parametrize("path", SHIPPED, ids=[str(p.relative_to(ROOT)) for p in SHIPPED])
def test_shipped_files_pass_strict_doctor(path):
    r = strict_doctor(path)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.fixture(scope="module")
def fresh(tmp_path_factory, small_sim):
    """Files written just now by every writer: simulate (CLI), write_session, import (ROS 2
    directory, OpenCamera), replay --record (the live recorder)."""
    d = tmp_path_factory.mktemp("fresh")
    out = {}
    out["simulate"] = d / "sim.mcap"
    assert main(["simulate", "-o", str(out["simulate"]), "--width", "96", "--height", "64", "--frames", "5",
                 "--focal-px", "90", "--seed", "3"]) == 0
    out["write_session"] = d / "ws.mcap"
    write_session(out["write_session"], *small_sim[:1], encoded_frames=small_sim[1])
    out["import_ros2"] = d / "ros2.mcap"
    convert(MF.make_rosbag2(d / "bag", encoding="jpeg", split=2), out["import_ros2"])
    out["import_opencamera"] = d / "oc.mcap"
    convert(FIX / "opencamera_sensors", out["import_opencamera"], readout_ms=20)
    out["replay_record"] = d / "live.mcap"
    assert main(["replay", str(out["simulate"]), "--speed", "max", "--record", str(out["replay_record"]),
                 "--no-sync", "--quiet"]) == 0
    return out


@pytest.mark.parametrize("kind", ["simulate", "write_session", "import_ros2", "import_opencamera", "replay_record"])
def test_fresh_files_pass_strict_doctor_with_data_crc(fresh, kind):
    path = fresh[kind]
    r = strict_doctor(path)
    assert r.returncode == 0, r.stdout + r.stderr
    stored, computed = data_section_crc(path)
    assert stored == computed != 0


@pytest.mark.parametrize("kind", ["simulate", "import_ros2", "replay_record"])
def test_gyro_sample_topic_is_every_sample_at_its_time(fresh, kind):
    session, report = read_session(fresh[kind])
    t, w = [], []
    for m in iter_raw_messages(fresh[kind]):
        if m.topic == TOPIC_GYRO_SAMPLE:
            assert m.schema_name == "foxglove.Vector3"
            v = Vector3.FromString(m.data)
            t.append(m.log_time_ns)
            w.append([v.x, v.y, v.z])
    np.testing.assert_array_equal(t, session.gyro.timestamps_ns)  # one message per sample, at its time
    np.testing.assert_array_equal(w, session.gyro.omega_rad_s)   # exactly the gyro (rad/s, IMU frame)
    assert not report.problems and TOPIC_GYRO_SAMPLE not in report.ignored_topics


def test_frame_transform_is_r_cam_imu(fresh):
    for kind, child in (("import_ros2", "camera_optical_frame"), ("simulate", "camera")):
        session, _ = read_session(fresh[kind])
        tfs = [FrameTransform.FromString(m.data) for m in iter_raw_messages(fresh[kind]) if m.topic == TOPIC_TF]
        assert len(tfs) == 1
        tf = tfs[0]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("imu", child)
        from scipy.spatial.transform import Rotation
        R_parent_child = Rotation.from_quat([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w]).as_matrix()
        # p_imu = R p_cam, so R = R_imu_cam = R_cam_imuᵀ
        np.testing.assert_allclose(R_parent_child, session.device.R_cam_imu.T, atol=1e-12)
    np.testing.assert_allclose(read_session(fresh["import_ros2"])[0].device.R_cam_imu, MF.R_ROS_CAM_IMU_TF,
                               atol=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_quaternion_from_matrix_matches_scipy(seed):
    from scipy.spatial.transform import Rotation
    R = Rotation.random(random_state=seed).as_matrix()
    if seed < 4:  # the branches of Shepperd's method: 180° turns about each axis, and identity
        R = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)][seed]
    q = quaternion_from_matrix(R)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
    assert q[3] >= 0


def test_gyro_batches_still_the_source_of_truth(fresh):
    n_batch = sum(1 for m in iter_raw_messages(fresh["simulate"]) if m.topic == TOPIC_GYRO)
    session, _ = read_session(fresh["simulate"])
    assert n_batch == -(-len(session.gyro) // 20)


def test_deblur_annotations_file_shows_tiles_and_kernels_in_foxglove(small_recording, tmp_path, capsys):
    """``deblur --annotations``: the input and deblurred frame and foxglove.ImageAnnotations at
    the frame's time — the tile grid at the kernels' tile edges, every kernel pixel above the
    floor at its place (Foxglove's corner-origin coordinates), the blurriness per tile —
    valid per the foxglove schemas and for the strict doctor."""
    import json

    import cv2
    from google.protobuf import descriptor_pb2
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
    from mcap.reader import make_reader

    from phonedeblur.foxglove_annotations import KERNEL_FLOOR, TOPIC_ANNOTATIONS, TOPIC_DEBLURRED
    from phonedeblur.pipeline import PipelineConfig, deblur_frame

    ann, png = tmp_path / "a.mcap", tmp_path / "d.png"
    assert main(["deblur", str(small_recording), "-o", str(png), "--frame", "2", "--helpers", "0",
                 "--sync", "recording", "--annotations", str(ann), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    r = strict_doctor(ann)
    assert r.returncode == 0, r.stdout + r.stderr
    assert data_section_crc(ann)[0] == data_section_crc(ann)[1] != 0
    session, _ = read_session(small_recording)
    res = deblur_frame(session, 2, PipelineConfig(helpers=0, sync_mode="recording"))
    t = session.frames[2].timestamp_ns
    with open(ann, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name: s for s in reader.get_summary().schemas.values()}
        msgs = {ch.topic: (sch.name, m) for sch, ch, m in reader.iter_messages()}
    fds = descriptor_pb2.FileDescriptorSet.FromString(schemas["foxglove.ImageAnnotations"].data)
    assert "foxglove/ImageAnnotations.proto" in [f.name for f in fds.file]
    name, m = msgs[TOPIC_ANNOTATIONS]
    assert name == "foxglove.ImageAnnotations" and m.log_time == t
    a = ImageAnnotations.FromString(m.data)
    grid, k = res.kernels.grid, res.kernels
    lines = a.points[0]
    assert lines.type == PointsAnnotation.LINE_LIST
    ys = sorted({p.y for p in lines.points if p.x == 0.0})
    xs = sorted({p.x for p in lines.points if p.y == 0.0})
    assert ys == [float(e) for e in grid.row_edges[1:-1]] and xs == [float(e) for e in grid.col_edges[1:-1]]
    ny, nx = grid.shape
    assert len(a.points) == 1 + ny * nx and len(a.texts) == ny * nx == summary["tiles"][0] * summary["tiles"][1]
    for n, dots in enumerate(a.points[1:]):
        i, j = divmod(n, nx)
        kern = k.kernels[i][j]
        u, v = k.centres_uv[i, j]
        r_, c_ = kern.shape[0] // 2, kern.shape[1] // 2
        want = {(u + dx - c_ + 0.5, v + dy - r_ + 0.5) for dy, dx in zip(*np.nonzero(kern >= KERNEL_FLOOR * kern.max()))}
        assert dots.type == PointsAnnotation.POINTS and {(p.x, p.y) for p in dots.points} == want
        assert max(c.a for c in dots.outline_colors) == pytest.approx(1.0)
        assert a.texts[n].text == f"{k.blurriness[i, j]:.1f} px"
        assert dots.timestamp.ToNanoseconds() == t == a.texts[n].timestamp.ToNanoseconds()
    name, m = msgs[TOPIC_DEBLURRED]
    img = CompressedImage.FromString(m.data)
    assert img.format == "png" and img.timestamp.ToNanoseconds() == t
    decoded = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, cv2.imread(str(png)))   # the deblurred frame itself, lossless
    assert {"/camera/image", "/camera/calibration"} <= set(msgs)


def test_annotations_with_blind_are_refused_before_any_work(small_recording, tmp_path, capsys):
    ann = tmp_path / "a.mcap"
    assert main(["deblur", str(small_recording), "-o", str(tmp_path / "d.png"), "--blind",
                 "--annotations", str(ann)]) == 2
    assert "--annotations draws the gyro pipeline's tile kernels" in capsys.readouterr().err
    assert not ann.exists() and not (tmp_path / "d.png").exists()
