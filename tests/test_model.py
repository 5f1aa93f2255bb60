import numpy as np
import pytest

from phonedeblur.errors import ValidationError
from phonedeblur.model import Calibration, CameraModel, DeviceInfo, Frame, GyroSeries, Session


def test_gyro_rejects_non_monotonic_and_names_the_index():
    t = np.array([0, 5_000_000, 5_000_000, 15_000_000], dtype=np.int64)
    with pytest.raises(ValidationError, match="index 2"):
        GyroSeries(t, np.zeros((4, 3)))


def test_gyro_rejects_nan_and_names_the_sample():
    w = np.zeros((3, 3))
    w[1, 2] = np.nan
    with pytest.raises(ValidationError, match="index 1"):
        GyroSeries(np.array([0, 1, 2], dtype=np.int64), w)


def test_gyro_rejects_float_timestamps_and_bad_shapes():
    with pytest.raises(ValidationError, match="integer"):
        GyroSeries(np.array([0.0, 1.0]), np.zeros((2, 3)))
    with pytest.raises(ValidationError, match=r"\(2, 3\)"):
        GyroSeries(np.array([0, 1], dtype=np.int64), np.zeros((2, 2)))


def test_frame_validation():
    img = np.zeros((4, 6, 3), np.uint8)
    with pytest.raises(ValidationError, match="frame 3.*exposure"):
        Frame(img, 3, 0, 0)
    with pytest.raises(ValidationError, match="dtype"):
        Frame(img.astype(np.float32), 3, 0, 10)
    with pytest.raises(ValidationError, match=r"\(H, W\)"):
        Frame(np.zeros((4, 6, 2), np.uint8), 3, 0, 10)
    f = Frame(np.zeros((5, 6), np.uint8), 1, 1000, 10, readout_ns=400)
    assert f.row_start_ns(4) == 1400
    assert f.mid_exposure_ns() == 1000 + 200 + 5


def test_camera_and_device_validation():
    with pytest.raises(ValidationError, match="3x3"):
        CameraModel(np.eye(2), 10, 10)
    with pytest.raises(ValidationError, match="non-finite"):
        CameraModel(np.array([[np.inf, 0, 1], [0, 1, 1], [0, 0, 1]]), 10, 10)
    with pytest.raises(ValidationError, match="not a rotation"):
        DeviceInfo(R_cam_imu=np.diag([1.0, 1.0, -1.0]))
    cam = CameraModel.from_focal(100.0, 11, 7)
    assert cam.K[0, 2] == 5.0 and cam.K[1, 2] == 3.0
    assert cam.with_focal(120.0).focal_px == pytest.approx(120.0)


def test_calibration_validation():
    with pytest.raises(ValidationError, match="focal"):
        Calibration(focal_px=-1)
    with pytest.raises(ValidationError, match="bias"):
        Calibration(focal_px=1, bias_rad_s=[0, np.nan, 0])


def test_session_checks_frame_size_and_order():
    cam = CameraModel.from_focal(100.0, 6, 4)
    g = GyroSeries(np.array([0, 1], dtype=np.int64), np.zeros((2, 3)))
    ok = Frame(np.zeros((4, 6), np.uint8), 0, 100, 10)
    wrong = Frame(np.zeros((5, 6), np.uint8), 1, 200, 10)
    with pytest.raises(ValidationError, match="frame 1 .*6x5.*6x4"):
        Session(cam, DeviceInfo(), Calibration(focal_px=100), (ok, wrong), g)
    with pytest.raises(ValidationError, match="not after"):
        Session(cam, DeviceInfo(), Calibration(focal_px=100), (ok, Frame(ok.image, 1, 100, 10)), g)
