"""Importers: real sample recordings, synthetic fixtures with known truth, errors, parsers."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from decimal import Decimal
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phonedeblur.errors import ImportFormatError
from phonedeblur.importers import convert, detect_format, import_recording, load
from phonedeblur.importers import _common as C
from phonedeblur.importers import gcsv as G
from phonedeblur.importers import videoimucapture as V
from phonedeblur.recording import read_session

# the real samples: ../shared/data/real beside the repository root, else shared/data/real in
# it; the tests that need them skip when neither exists
_ROOT = Path(__file__).resolve().parents[1]
REAL = next((p for p in (_ROOT.parent / "shared" / "data" / "real", _ROOT / "shared" / "data" / "real")
             if p.is_dir()), _ROOT / "shared" / "data" / "real")
CC9 = REAL / "lhaippp_cc9_gyro_video"
VIC = REAL / "videoimucapture_sevivi"
MARS = REAL / "mars_honorv10_vio_common"
FIX = Path(__file__).resolve().parent / "fixtures" / "importers"
needs_real = pytest.mark.skipif(not CC9.is_dir(), reason="real sample recordings not present")

_spec = importlib.util.spec_from_file_location("make_fixtures", FIX / "make_fixtures.py")
MF = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(MF)


def gyro_cam(session) -> np.ndarray:
    return session.gyro.omega_rad_s @ session.device.R_cam_imu.T


def doctor(path) -> subprocess.CompletedProcess:
    exe = shutil.which("pymcap-cli") or str(Path(sys.executable).parent / "pymcap-cli")
    return subprocess.run([exe, "doctor", str(path)], capture_output=True, text=True, timeout=120)


# --------------------------------------------------------------------------- real samples
@needs_real
def test_cc9_imports_with_measured_exposure_and_exact_times():
    s = import_recording(CC9, stop=12)
    assert detect_format(CC9) == "cc9"
    assert len(s.frames) == 12 and (s.camera.width, s.camera.height) == (800, 600)
    lines = (CC9 / "framestamp.txt").read_text().split()
    f = s.frames[0]
    assert f.sequence == 99  # RE_frame-99.jpg
    assert f.timestamp_ns == int(Decimal(lines[98]) * 10**9)  # frame n <-> line n (1-based)
    dump = [ln for ln in (CC9 / "gyro_dump.txt").read_text().splitlines() if "frameNum :99 " in ln]
    assert f.exposure_ns == round(float(dump[0].split()[-1]) * 1e9)
    assert 405 < s.gyro.rate_hz < 420
    np.testing.assert_array_equal(s.device.R_cam_imu, [[0, -1, 0], [-1, 0, 0], [0, 0, -1]])
    assert s.calibration.source == "assumed" and s.calibration.readout_ns == 33_312_000
    for key in ("provenance.exposure", "provenance.readout", "provenance.frame_mapping", "provenance.R_cam_imu"):
        assert key in s.metadata
    assert s.metadata["provenance.exposure"].startswith("measured")


def _flow_vs_gyro(session, shift_rows: int = 0):
    """Correlation (u, v) of tracked image motion with the gyro-predicted motion
    (du = -f·Δθ_y, dv = f·Δθ_x, camera frame) between consecutive frames; ``shift_rows``
    re-times each frame with the timestamp of frame ``i + shift_rows`` (mapping test)."""
    w = gyro_cam(session)
    t = session.gyro.timestamps_ns
    cum = np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None] * 1e-9, axis=0)])
    fr = session.frames
    times = [f.mid_exposure_ns() for f in fr]
    meas, pred = [], []
    for i in range(max(0, -shift_rows), min(len(fr) - 1, len(fr) - 1 - shift_rows)):
        a = cv2.cvtColor(fr[i].image, cv2.COLOR_RGB2GRAY)
        b = cv2.cvtColor(fr[i + 1].image, cv2.COLOR_RGB2GRAY)
        p = cv2.goodFeaturesToTrack(a, 200, 0.01, 8)
        q, ok, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, winSize=(21, 21), maxLevel=3)
        meas.append(np.median((q - p)[ok[:, 0] == 1, 0], axis=0))
        t0, t1 = times[i + shift_rows], times[i + 1 + shift_rows]
        d = np.array([np.interp(t1, t, cum[:, j]) - np.interp(t0, t, cum[:, j]) for j in range(3)])
        pred.append([-session.calibration.focal_px * d[1], session.calibration.focal_px * d[0]])
    meas, pred = np.array(meas), np.array(pred)
    return [float(np.corrcoef(meas[:, k], pred[:, k])[0, 1]) for k in range(2)]


@needs_real
def test_cc9_axis_map_and_frame_mapping_agree_with_image_motion():
    s = import_recording(CC9, stop=60)
    r_n = _flow_vs_gyro(s, 0)
    r_prev = _flow_vs_gyro(s, -1)  # the "n-1" hypothesis
    assert min(r_n) > 0.85, r_n
    assert min(r_n) > max(r_prev) + 0.1, (r_n, r_prev)


@needs_real
def test_mars_imports_with_recorder_readout():
    s = import_recording(MARS)
    assert detect_format(MARS) == "mars"
    assert len(s.frames) == 25
    assert (s.camera.width, s.camera.height) == (1280, 720)  # rotated back to the sensor orientation
    assert s.calibration.source == "recorder"
    assert s.calibration.readout_ns == 20_733_000 and s.frames[0].exposure_ns == 10_000_000
    assert s.camera.focal_px == pytest.approx(980.4812, abs=1e-3)
    assert s.device.clock_source == "REALTIME"
    assert s.frames[0].timestamp_ns == 28670339410000 and s.frames[0].sequence == 205
    assert 95 < s.gyro.rate_hz < 105


@needs_real
def test_videoimucapture_metadata_parses():
    cap = V.read_metadata(VIC / "video_meta.pb3")
    assert len(cap.video_meta) == 633 and len(cap.imu) == 2238
    assert list(cap.camera_meta.intrinsic_params)[:4] == pytest.approx([993.1973, 993.1973, 479.0, 640.0], abs=1e-3)
    assert cap.camera_meta.sensor_orientation == 90
    assert cap.video_meta[0].frame_readout_ns == 32212173
    # the same content as a delimited MessageWrapper stream (newer app versions) reads the same
    out = bytearray()
    for m in ([V.MessageWrapper(camera_meta=cap.camera_meta)] + [V.MessageWrapper(imu_data=x) for x in cap.imu[:50]]
              + [V.MessageWrapper(frame_meta=x) for x in cap.video_meta[:20]]):
        b = m.SerializeToString()
        n = len(b)
        while True:
            out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
            n >>= 7
            if not n:
                break
        out += b
    p = Path(pytest.importorskip("tempfile").mkdtemp()) / "video_meta.pb3"
    p.write_bytes(bytes(out))
    cap2 = V.read_metadata(p)
    assert len(cap2.imu) == 50 and len(cap2.video_meta) == 20
    assert cap2.video_meta[5].time_ns == cap.video_meta[5].time_ns
    p.write_bytes(bytes(out[:-7]))
    with pytest.raises(ImportFormatError, match="video_meta.pb3"):
        V.read_metadata(p)


@needs_real
@pytest.mark.slow
def test_videoimucapture_imports_and_drops_repeated_video_frames():
    imp = load(VIC, stop=4)
    assert imp.metadata["import.format"] == "videoimucapture"
    assert "[2, 103]" in imp.metadata["provenance.frame_mapping"]
    s, _ = imp.to_session()
    assert (s.camera.width, s.camera.height) == (1280, 960)
    assert s.camera.K[0, 2] == pytest.approx(640.0, abs=0.01) and s.camera.K[1, 2] == pytest.approx(480.0, abs=0.01)
    assert s.calibration.source == "recorder" and s.calibration.readout_ns == 32_212_173
    assert s.calibration.bias_rad_s == pytest.approx([0.00171, -0.00248, 0.00033], abs=2e-4)
    assert s.frames[0].timestamp_ns == 159538623860688
    assert s.device.clock_source == "REALTIME"
    np.testing.assert_array_equal(s.device.R_cam_imu, [[0, -1, 0], [-1, 0, 0], [0, 0, -1]])


# --------------------------------------------------------------------------- fixtures with truth
def test_opencamera_fixture_recovers_truth():
    s = import_recording(FIX / "opencamera_sensors")
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    assert detect_format(FIX / "opencamera_sensors") == "opencamera"
    np.testing.assert_array_equal([f.timestamp_ns for f in s.frames], frame_ns)
    np.testing.assert_array_equal(s.gyro.timestamps_ns, gyro_ns)
    np.testing.assert_allclose(gyro_cam(s), w_cam, atol=1e-8)
    assert np.mean(np.abs(s.frames[2].image.astype(float) - images[2])) < 12  # mp4v is lossy
    assert s.calibration.source == "assumed"


def test_gcsv_fixture_recovers_truth_and_readout():
    s = import_recording(FIX / "gcsv")
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    assert detect_format(FIX / "gcsv") == "gcsv"
    shift = int(s.metadata["import.time_shift_ns"].split()[0])
    np.testing.assert_array_equal(np.array([f.timestamp_ns for f in s.frames]) - shift,
                                  np.round(np.arange(MF.N) * 1e9 / MF.FPS).astype(np.int64))
    np.testing.assert_array_equal(s.gyro.timestamps_ns - shift, gyro_ns - frame_ns[0])
    np.testing.assert_allclose(gyro_cam(s), w_cam, atol=MF.GCSV_GSCALE)
    assert s.calibration.readout_ns == 12_500_000
    assert s.metadata["provenance.readout"].startswith("recorder")


def test_gcsv_header_errors_name_the_line(tmp_path):
    MF.make_gcsv(tmp_path)
    g = tmp_path / "clip.gcsv"
    text = g.read_text()
    g.write_text(text.replace("orientation,YxZ", "orientation,XYz"))  # a reflection
    with pytest.raises(ImportFormatError, match=r"clip.gcsv:4.*reflection"):
        import_recording(tmp_path, "gcsv")
    g.write_text(text.replace("orientation,YxZ", "orientation,XXZ"))
    with pytest.raises(ImportFormatError, match=r"clip.gcsv:4"):
        import_recording(tmp_path, "gcsv")
    lines = text.splitlines()
    lines[20] = "7,12,abc,3,0,0,0"
    g.write_text("\n".join(lines))
    with pytest.raises(ImportFormatError, match=r"clip.gcsv:21"):
        import_recording(tmp_path, "gcsv")
    g.write_text("hello\n")
    with pytest.raises(ImportFormatError, match=r"clip.gcsv:1: not a gcsv"):
        import_recording(tmp_path, "gcsv")


def test_ros2_fixture_compressed_with_camera_info():
    bag = FIX / "ros2" / "bag.mcap"
    assert detect_format(bag) == "ros2"
    imp = load(bag, axis_map=MF.ROS_AXIS_MAP)
    s, encoded = imp.to_session()
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    np.testing.assert_array_equal([f.timestamp_ns for f in s.frames], frame_ns)  # header stamps, not log times
    np.testing.assert_allclose(gyro_cam(s), w_cam, atol=1e-12)
    np.testing.assert_allclose(s.camera.K.ravel(), MF.ROS_K)
    assert s.camera.distortion is not None and s.camera.distortion[0] == pytest.approx(0.01)
    assert all(e is not None and e[:3] == b"\xff\xd8\xff" for e in encoded)  # original JPEG bytes kept
    assert s.metadata["provenance.focal_px"].startswith("recorder")


def test_ros2_raw_images_and_topic_choice(tmp_path):
    bag = MF.make_ros2_bag(tmp_path / "raw.mcap", raw=True, second_imu=True)
    with pytest.raises(ImportFormatError, match=r"several imu topics \(/imu, /imu2\)"):
        import_recording(bag)
    s = import_recording(bag, imu_topic="/imu2", image_topic="/camera/image")
    _, images, _, _ = MF.truth()
    np.testing.assert_array_equal(s.frames[3].image, images[3])  # rgb8 decoded exactly
    with pytest.raises(ImportFormatError, match="no topic '/nope'"):
        import_recording(bag, imu_topic="/nope")
    with pytest.raises(ImportFormatError, match="is sensor_msgs/msg/Imu, not"):
        import_recording(bag, imu_topic="/imu", image_topic="/imu2")



# --------------------------------------------------------------------------- rosbag2 directories
def _calibration_msg(path):
    """The foxglove.CameraCalibration written into a recording (decoded with its schema)."""
    from phonedeblur.recording import TOPIC_CAMERA_CALIBRATION, iter_raw_messages
    from recorder_protocol import CameraCalibration
    for m in iter_raw_messages(path):
        if m.topic == TOPIC_CAMERA_CALIBRATION:
            return CameraCalibration.FromString(m.data)
    raise AssertionError("no calibration message")


@pytest.mark.parametrize("encoding", ["jpeg", "rgb8", "bgr8", "mono8"])
def test_rosbag2_directory_split_files_tf_and_images(tmp_path, encoding):
    bag = MF.make_rosbag2(tmp_path / "rosbag2_2026_12_15-06_00_00", encoding=encoding, split=3)
    assert sorted(f.name for f in bag.iterdir()) == ["metadata.yaml"] + [f"{bag.name}_{i}.mcap" for i in range(3)]
    assert detect_format(bag) == "ros2"
    imp = load(bag)
    s, encoded = imp.to_session()
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    # split files joined: every frame and every gyro sample, across the three files
    np.testing.assert_array_equal([f.timestamp_ns for f in s.frames], frame_ns)
    np.testing.assert_array_equal(s.gyro.timestamps_ns, gyro_ns)
    # axes from /tf_static (base_link -> camera_link -> camera_optical_frame, base_link -> imu_link)
    np.testing.assert_allclose(s.device.R_cam_imu, MF.R_ROS_CAM_IMU_TF, atol=1e-12)
    np.testing.assert_allclose(gyro_cam(s), w_cam, atol=1e-12)
    assert s.metadata["provenance.R_cam_imu"].startswith("recorder: /tf_static from 'imu_link' to "
                                                         "'camera_optical_frame'")
    assert s.metadata["import.camera_frame_id"] == "camera_optical_frame"
    if encoding == "jpeg":
        assert all(e is not None and e[:3] == b"\xff\xd8\xff" for e in encoded)
    elif encoding == "mono8":
        np.testing.assert_array_equal(s.frames[4].image, cv2.cvtColor(images[4], cv2.COLOR_RGB2GRAY))
    else:
        np.testing.assert_array_equal(s.frames[4].image, images[4])  # rgb8 and bgr8 both give RGB


def test_rosbag2_distortion_and_frame_id_reach_the_recording(tmp_path):
    bag = MF.make_rosbag2(tmp_path / "bag8", encoding="rgb8", split=2, distortion_model="rational_polynomial")
    s = import_recording(bag)
    np.testing.assert_allclose(s.camera.distortion, MF.ROS_K8)
    out = tmp_path / "out.mcap"
    convert(bag, out)
    msg = _calibration_msg(out)
    assert msg.distortion_model == "rational_polynomial"
    np.testing.assert_allclose(list(msg.D), MF.ROS_K8)
    assert msg.frame_id == "camera_optical_frame"
    back, report = read_session(out)
    np.testing.assert_allclose(back.camera.distortion, MF.ROS_K8)
    np.testing.assert_allclose(back.device.R_cam_imu, MF.R_ROS_CAM_IMU_TF, atol=1e-12)
    assert doctor(out).returncode == 0
    # plumb_bob (5 coefficients) is written as plumb_bob
    bag5 = MF.make_rosbag2(tmp_path / "bag5", encoding="rgb8", split=1)
    convert(bag5, tmp_path / "out5.mcap")
    msg5 = _calibration_msg(tmp_path / "out5.mcap")
    assert msg5.distortion_model == "plumb_bob" and list(msg5.D) == pytest.approx([0.01, -0.002, 0, 0, 0])


def test_rosbag2_axis_map_overrides_tf_and_no_tf_is_assumed(tmp_path):
    bag = MF.make_rosbag2(tmp_path / "b", encoding="rgb8", split=1)
    s = import_recording(bag, axis_map="x,y,z")
    np.testing.assert_array_equal(s.device.R_cam_imu, np.eye(3))
    assert s.metadata["provenance.R_cam_imu"].startswith("given: axis_map x,y,z (given); /tf_static has")
    no_tf = MF.make_rosbag2(tmp_path / "n", encoding="rgb8", split=1, tf=False)
    s = import_recording(no_tf)
    assert s.metadata["provenance.R_cam_imu"] == "assumed: axis_map x,y,z (no /tf_static topic)"


def test_rosbag2_without_metadata_yaml_joins_files_by_split_index(tmp_path):
    bag = MF.make_rosbag2(tmp_path / "raw", encoding="rgb8", split=3, metadata=False)
    (bag / "raw_2.mcap").rename(bag / "raw_10.mcap")  # _10 sorts after _1 by number, before it by name
    s = import_recording(bag, fmt="ros2")
    np.testing.assert_array_equal(s.gyro.timestamps_ns, MF.truth()[2])


def test_rosbag2_sqlite_and_zero_stamps_say_what_to_do(tmp_path):
    db = MF.make_rosbag2(tmp_path / "old", encoding="rgb8", split=1, storage="sqlite3")
    assert detect_format(db) == "ros2"
    with pytest.raises(ImportFormatError, match=r"(?s)SQLite.*ros2 bag convert -i .*old -o convert.yaml"):
        import_recording(db)
    with pytest.raises(ImportFormatError, match=r"(?s)a SQLite \(.db3\) ROS 2 bag.*storage_id: mcap"):
        import_recording(db / "old_0.db3", fmt="ros2")
    z = MF.make_rosbag2(tmp_path / "z", encoding="rgb8", split=1, zero_stamps=True)
    with pytest.raises(ImportFormatError, match=r"header.stamp is 0 in all \d+ Imu messages on /imu/data.*"
                                                r"--set time_source=log"):
        import_recording(z)
    s = import_recording(z, time_source="log")
    np.testing.assert_array_equal(s.gyro.timestamps_ns, MF.truth()[2] + 3_000_000)


def test_cli_imports_rosbag2_directory_without_traceback(tmp_path, capsys):
    from phonedeblur.cli import main
    bag = MF.make_rosbag2(tmp_path / "bag", encoding="jpeg", split=2)
    out = tmp_path / "o.mcap"
    assert main(["import", str(bag), "-o", str(out), "--format", "ros2"]) == 0
    assert doctor(out).returncode == 0
    db = MF.make_rosbag2(tmp_path / "old", encoding="rgb8", split=1, storage="sqlite3")
    rc = main(["import", str(db), "-o", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err
    assert rc != 0 and "ros2 bag convert" in err and "Traceback" not in err


def test_cli_import_then_info_and_mcap_doctor(tmp_path):
    from phonedeblur.cli import main
    out = tmp_path / "oc.mcap"
    assert main(["import", str(FIX / "opencamera_sensors"), "-o", str(out), "--readout-ms", "20"]) == 0
    session, report = read_session(out)
    assert len(session.frames) == MF.N and session.frames[0].readout_ns == 20_000_000
    assert session.metadata["import.format"] == "opencamera"
    assert session.metadata["provenance.readout"] == "assumed: 20.0 ms (not logged by the app)"
    r = doctor(out)
    assert r.returncode == 0, r.stdout + r.stderr
    bag_out = tmp_path / "bag.mcap"
    assert main(["import", str(FIX / "ros2" / "bag.mcap"), "-o", str(bag_out), "--format", "ros2",
                 f"--axis-map={MF.ROS_AXIS_MAP}"]) == 0
    assert doctor(bag_out).returncode == 0
    p = subprocess.run([sys.executable, "-m", "phonedeblur", "info", str(bag_out), "--json"],
                       capture_output=True, text=True, timeout=120)
    info = json.loads(p.stdout)
    assert info["frames"]["rate_hz"] == pytest.approx(30.0, rel=1e-3)
    assert info["gyro"]["rate_hz"] == pytest.approx(200.0, rel=1e-3)


@needs_real
def test_real_conversion_passes_mcap_doctor(tmp_path):
    out = tmp_path / "cc9.mcap"
    counts = convert(CC9, out, stop=5, gyro_margin_s=0.2, license="MIT (test)")
    assert counts["frames"] == counts["frames_original_jpeg"] == 5
    assert doctor(out).returncode == 0
    s, report = read_session(out)
    assert not report.problems and len(s.gyro) < 300
    assert s.metadata["import.license"] == "MIT (test)"
    assert s.metadata["import.frame_selection"] == "frames[:5:1] of 103"
    assert s.frames[0].image.shape == (600, 800, 3)


# --------------------------------------------------------------------------- frames_csv and errors
def _csv_recording(root: Path, gyro_lines: list[str]) -> Path:
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    (root / "frames").mkdir(parents=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(root / "frames" / f"img_{i:03d}.png"), im[..., ::-1])
    (root / "timestamps.csv").write_text("t_us\n" + "".join(f"{t / 1000:.3f}\n" for t in frame_ns))
    (root / "gyro.csv").write_text("\n".join(gyro_lines) + "\n")
    return root


def test_frames_csv_units_axes_and_mid_exposure(tmp_path):
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    R = C.parse_axis_map("z,-x,-y")
    w_imu = np.degrees(w_cam @ R)  # deg/s, ω_imu = Rᵀ ω_cam
    lines = [f"{t / 1e6:.6f};{w[0]:.9f};{w[1]:.9f};{w[2]:.9f}" for t, w in zip(gyro_ns, w_imu)]
    root = _csv_recording(tmp_path / "rec", lines)
    s = import_recording(root, "frames_csv", timestamp_unit="us", timestamp_ref="mid", exposure_ms=8.0,
                         readout_ms=20.0, gyro_time_unit="ms", gyro_rate_unit="deg/s", axis_map="z,-x,-y",
                         fx=70.0, fy=70.0)
    np.testing.assert_array_equal([f.timestamp_ns for f in s.frames], frame_ns - 10_000_000 - 4_000_000)
    np.testing.assert_array_equal([f.image for f in s.frames], images)  # PNG: lossless
    np.testing.assert_allclose(gyro_cam(s), w_cam, atol=1e-7)
    np.testing.assert_array_equal(s.gyro.timestamps_ns, gyro_ns)


def test_frames_csv_errors_name_file_and_line(tmp_path):
    frame_ns, _, gyro_ns, w_cam = MF.truth()
    good = [f"{t},{w[0]},{w[1]},{w[2]}" for t, w in zip(gyro_ns, w_cam)]
    bad = list(good)
    bad[7] = f"{gyro_ns[7]},0.1,oops,0.3"
    root = _csv_recording(tmp_path / "a", bad)
    with pytest.raises(ImportFormatError, match=r"gyro.csv:8: wy \(column 2\) is not a number: 'oops'"):
        import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=5)
    back = list(good)
    back[9], back[10] = back[10], back[9]
    root = _csv_recording(tmp_path / "b", back)
    with pytest.raises(ImportFormatError, match=r"gyro.csv: gyro time goes back at line 11"):
        import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=5)
    with pytest.raises(ImportFormatError, match="unknown option"):
        import_recording(root, "frames_csv", timestamp_units="us")
    with pytest.raises(ImportFormatError, match="format not recognised"):
        detect_format(root)
    with pytest.raises(ImportFormatError, match="unknown import format"):
        import_recording(root, "nope")
    (tmp_path / "c").mkdir()
    with pytest.raises(ImportFormatError, match="no images match"):
        import_recording(tmp_path / "c", "frames_csv")


def test_repeated_gyro_timestamps_are_dropped_and_counted(tmp_path):
    frame_ns, _, gyro_ns, w_cam = MF.truth()
    lines = [f"{t},{w[0]},{w[1]},{w[2]}" for t, w in zip(gyro_ns, w_cam)]
    lines.insert(5, lines[4])
    root = _csv_recording(tmp_path / "r", lines)
    s = import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=5)
    assert len(s.gyro) == len(gyro_ns)
    assert s.metadata["import.gyro_repeated_timestamps_dropped"] == "1"


# --------------------------------------------------------------------------- maths and parsers
@pytest.mark.parametrize("rotation", ["none", "cw", "ccw", "180"])
def test_rotated_camera_projects_like_rotated_pixels(rotation):
    cam = C.CameraModel(K=np.array([[300.0, 0, 70.2], [0, 310.0, 41.7], [0, 0, 1]]), width=160, height=90)
    X = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0], [0.05, 0.1, 1.0]])
    u = (cam.K @ X.T).T
    u = u[:, :2] / u[:, 2:]
    img = np.zeros((cam.height, cam.width), np.uint8)
    for x, y in np.round(u).astype(int):
        img[y, x] = 255
    rot = C.rotate_image(img, rotation)
    cam2 = C.rotate_camera(cam, rotation)
    assert rot.shape == (cam2.height, cam2.width)
    X2 = X @ C.rotation_camera_frame(rotation).T
    u2 = (cam2.K @ X2.T).T
    u2 = u2[:, :2] / u2[:, 2:]
    for x, y in np.round(u2).astype(int):
        assert rot[y, x] == 255


signed_perms = st.permutations([0, 1, 2]).flatmap(
    lambda p: st.tuples(st.just(p), st.lists(st.sampled_from([-1, 1]), min_size=3, max_size=3)))


@given(signed_perms)
def test_axis_map_round_trip(ps):
    perm, signs = ps
    R = np.zeros((3, 3))
    for i, (j, s) in enumerate(zip(perm, signs)):
        R[i, j] = s
    spec = C.format_axis_map(R)
    if np.linalg.det(R) > 0:
        np.testing.assert_array_equal(C.parse_axis_map(spec), R)
    else:
        with pytest.raises(ImportFormatError, match="reflection"):
            C.parse_axis_map(spec)


@given(st.integers(min_value=0, max_value=10**18))
def test_seconds_text_converts_to_exact_ns(ns):
    text = f"{Decimal(ns) / Decimal(10**9):.9f}"
    assert C.to_ns(text, "s", "t") == ns
    assert C.to_ns(f"{Decimal(ns) / Decimal(10**6)}", "ms", "t") == ns


@settings(max_examples=60, deadline=None)
@given(st.text(alphabet="GYROFLW IMU LOGtxyz,0123456789.-\n", max_size=300))
def test_gcsv_parser_fails_only_with_import_errors(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("g") / "x.gcsv"
    p.write_text(text)
    try:
        G.parse_gcsv(p)
    except ImportFormatError:
        pass


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=200))
def test_videoimucapture_metadata_garbage_fails_cleanly(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("v") / "video_meta.pb3"
    p.write_bytes(data)
    try:
        V.read_metadata(p)
    except ImportFormatError as e:
        assert "video_meta.pb3" in str(e)


# --------------------------------------------------------------------------- gcsv videofilename (#23.8)
@pytest.mark.parametrize("name", ["../outside.mp4", "ABSOLUTE", "sub/../../outside.mp4", "link.mp4"])
def test_gcsv_videofilename_must_stay_in_the_recordings_folder(tmp_path, name):
    rec = MF.make_gcsv(tmp_path / "rec")
    outside = tmp_path / "outside.mp4"
    shutil.copy(rec / "clip.mp4", outside)  # a readable video elsewhere on the disk
    (rec / "clip.mp4").unlink()
    if name == "ABSOLUTE":
        name = str(outside)
    if name == "link.mp4":
        (rec / "link.mp4").symlink_to(outside)
    g = rec / "clip.gcsv"
    g.write_text(g.read_text().replace("videofilename,clip.mp4", f"videofilename,{name}"))
    with pytest.raises(ImportFormatError, match=r"points outside the recording's folder.*--set video=PATH"):
        import_recording(g)
    # explicitly given, the same video is used
    s = import_recording(g, video=str(outside))
    assert len(s.frames) == MF.N and s.metadata["import.video"] == "outside.mp4"


def test_gcsv_videofilename_inside_the_folder_still_works(tmp_path):
    rec = MF.make_gcsv(tmp_path / "rec")
    (rec / "media").mkdir()
    (rec / "clip.mp4").rename(rec / "media" / "take1.mp4")
    g = rec / "clip.gcsv"
    g.write_text(g.read_text().replace("videofilename,clip.mp4", "videofilename,media/../media/take1.mp4"))
    assert len(import_recording(g).frames) == MF.N
    with pytest.raises(ImportFormatError, match="video nope.mp4: no such file"):
        import_recording(g, video="nope.mp4")


# --------------------------------------------------------------------------- Android mixed-sensor logs
def test_frames_csv_android_mixed_sensor_log_reads_type_4_rows(tmp_path):
    """One table of sensor events ``timestamp_ns,type,v0,v1,v2[,...]`` as Android sensor
    dumps write it: accelerometer (1), magnetometer (2), gyroscope (4), light (5, one
    value), uncalibrated gyro (16, six values); only type 4 is the gyro."""
    frame_ns, images, gyro_ns, w_cam = MF.truth()
    R = C.parse_axis_map("-y,-x,-z")
    w_imu = w_cam @ R
    events = []
    for t, w in zip(gyro_ns, w_imu):
        events.append((int(t) - 1500, f"{int(t) - 1500},1,0.1,9.8,0.3"))
        events.append((int(t), f"{int(t)},4,{w[0]:.12f},{w[1]:.12f},{w[2]:.12f}"))
        events.append((int(t) + 700, f"{int(t) + 700},16,{w[0] + 0.5:.6f},0,0,0.01,0.02,0.03"))
    events += [(int(gyro_ns[k]) + 300, f"{int(gyro_ns[k]) + 300},5,312.0") for k in range(0, len(gyro_ns), 7)]
    events += [(int(gyro_ns[k]) + 900, f"{int(gyro_ns[k]) + 900},2,12.0,-3.0,40.0") for k in range(0, len(gyro_ns), 3)]
    lines = ["timestamp_ns,type,v0,v1,v2"] + [line for _, line in sorted(events)]
    root = _csv_recording(tmp_path / "rec", lines)
    s = import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=8.0, gyro_columns="0,2,3,4",
                         gyro_type_column=1, gyro_type="4", axis_map="-y,-x,-z")
    np.testing.assert_array_equal(s.gyro.timestamps_ns, gyro_ns)
    np.testing.assert_allclose(gyro_cam(s), w_cam, atol=1e-9)
    assert s.metadata["import.gyro_rows_by_type"].startswith("1: ")
    assert "rows of type 4 (column 1)" in s.metadata["provenance.gyro"]
    # the uncalibrated gyro (16) is another choice; an absent type lists what is there
    s16 = import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=8.0, gyro_columns="0,2,3,4",
                           gyro_type_column=1, gyro_type="16.0")
    assert len(s16.gyro) == len(gyro_ns)
    with pytest.raises(ImportFormatError, match=r"no rows of type '9' in column 1; types found: '1' \(\d+ rows\)"):
        import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=8.0, gyro_columns="0,2,3,4",
                         gyro_type_column=1, gyro_type="9")
    with pytest.raises(ImportFormatError, match=r"gyro.csv:\d+: gyro row \(type 5\) has 3 field\(s\)"):
        import_recording(root, "frames_csv", timestamp_unit="us", exposure_ms=8.0, gyro_columns="0,2,3,4",
                         gyro_type_column=1, gyro_type="5")


# --------------------------------------------------------------------------- exact video timestamps (PyAV)
def test_video_times_are_the_containers_exact_pts(tmp_path):
    """A variable-frame-rate video with a 1/90000 s time base: the frame times are the
    container's pts exactly (int ns), from PyAV, not a float from OpenCV."""
    av = pytest.importorskip("av")
    from fractions import Fraction
    pts = [0, 2999, 6007, 9000, 12071, 15013, 18000]  # 1/90000 s ticks, uneven
    path = tmp_path / "vfr.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4")
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        s.codec_context.time_base = s.time_base = Fraction(1, 90000)
        for i, t in enumerate(pts):
            f = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 30 * i, np.uint8), format="rgb24")
            f.pts, f.time_base = t, Fraction(1, 90000)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    info = C.video_info(path)
    assert info["pts_source"] == "container pts (PyAV)" and info["count"] == len(pts)
    with av.open(str(path)) as c:
        tb = Fraction(c.streams.video[0].time_base)
        got_ticks = [f.pts for f in c.decode(video=0)]
    want = [int(round(t * tb * 10**9)) for t in got_ticks]
    np.testing.assert_array_equal(info["pts_ns"], want)
    assert info["pts_ns"].dtype == np.int64
    # and within a microsecond of the times written (the muxer may rescale the time base)
    np.testing.assert_allclose(info["pts_ns"], np.array(pts) * 1e9 / 90000, atol=1e3)


def test_lossless_import_keeps_raw_pixels_exactly(tmp_path):
    from phonedeblur.cli import main
    bag = MF.make_rosbag2(tmp_path / "raw", encoding="rgb8", split=1)
    _, images, _, _ = MF.truth()
    out = tmp_path / "png.mcap"
    assert main(["import", str(bag), "-o", str(out), "--lossless"]) == 0
    s, _ = read_session(out)
    np.testing.assert_array_equal(np.stack([f.image for f in s.frames]), images)  # bit-exact
    assert all(f.jpeg_quality is None for f in s.frames)
    lossy = convert(bag, tmp_path / "jpg.mcap", quality=90)
    assert lossy["frames_png"] == 0
    s2, _ = read_session(tmp_path / "jpg.mcap")
    assert not np.array_equal(s2.frames[0].image, images[0]) and s2.frames[0].jpeg_quality == 90
    # frames that come as JPEG keep their bytes either way
    assert convert(MF.make_rosbag2(tmp_path / "j", split=1), tmp_path / "j.mcap", lossless=True)["frames_png"] == 0


# --------------------------------------------------------------------------- provenance of every value
def _imports(tmp_path):
    frame_ns, _, gyro_ns, w_cam = MF.truth()
    lines = [f"{t / 1e6:.6f};{w[0]:.9f};{w[1]:.9f};{w[2]:.9f}" for t, w in zip(gyro_ns, w_cam)]
    yield "frames_csv", load(_csv_recording(tmp_path / "csv", lines), "frames_csv", timestamp_unit="us",
                             exposure_ms=8.0, gyro_time_unit="ms")
    yield "ros2", load(MF.make_rosbag2(tmp_path / "bag", encoding="rgb8", split=1))
    yield "ros2 (no CameraInfo, no TF)", load(MF.make_ros2_bag(tmp_path / "b.mcap", raw=True))
    yield "gcsv", load(FIX / "gcsv")
    yield "opencamera", load(FIX / "opencamera_sensors")
    if MARS.is_dir():
        yield "mars", load(MARS)
    if CC9.is_dir():
        yield "cc9", load(CC9, stop=2)


def test_every_importer_names_the_source_of_every_value(tmp_path):
    """Nothing assumed silently: each value of provenance.NAMES has an entry whose source
    is one of provenance.SOURCES, in every importer."""
    from phonedeblur.provenance import NAMES, SOURCES, provenance
    seen = []
    for fmt, imp in _imports(tmp_path):
        prov = provenance(imp.metadata)
        missing = sorted(set(NAMES) - set(prov))
        assert missing == [], f"{fmt}: no provenance for {missing}"
        bad = {n: s for n, (s, _) in prov.items() if s not in SOURCES}
        assert bad == {}, f"{fmt}: unknown sources {bad}"
        seen.append(fmt)
    assert len(seen) >= 5
