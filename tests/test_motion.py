"""Orientation from gyro against closed forms: exponential map, slerp, integration, coverage."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from phonedeblur.errors import GyroCoverageError
from phonedeblur.model import Calibration, GyroSeries
from phonedeblur.motion import (OrientationTrack, integrate_rates, orientation_track, quat_conjugate,
                                quat_from_rotvec, quat_multiply, quat_to_matrix,
                                quat_to_rotvec, rotation_homography, slerp)


def rodrigues(axis, angle):
    """Closed-form rotation matrix about a unit axis."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


unit_axes = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)


@settings(max_examples=60, deadline=None)
@given(axis=unit_axes, angle=st.floats(-3.0, 3.0), frac=st.floats(0.0, 1.0))
def test_slerp_of_axis_rotation_is_the_fractional_rotation(axis, angle, frac):
    a = np.asarray(axis) / np.linalg.norm(axis)
    q1 = quat_from_rotvec(a * angle)
    q = slerp(np.array([1.0, 0, 0, 0]), q1, frac)
    assert np.allclose(quat_to_matrix(q), rodrigues(a, frac * angle), atol=1e-9)
    # the sign of q1 does not matter (shortest path either way)
    assert np.allclose(quat_to_matrix(slerp(np.array([1.0, 0, 0, 0]), -q1, frac)), rodrigues(a, frac * angle),
                       atol=1e-9)


def test_slerp_between_two_general_orientations():
    qa = quat_from_rotvec([0.3, -0.2, 0.1])
    step = quat_from_rotvec(np.array([0.0, 0.0, 0.8]))
    qb = quat_multiply(qa, step)
    for s in (0.0, 0.25, 0.5, 1.0):
        expect = quat_to_matrix(qa) @ rodrigues([0, 0, 1], 0.8 * s)
        assert np.allclose(quat_to_matrix(slerp(qa, qb, s)), expect, atol=1e-12)
    # tiny angles take the linear branch and stay unit
    qc = quat_multiply(qa, quat_from_rotvec([1e-12, 0, 0]))
    out = slerp(qa, qc, 0.5)
    assert np.isclose(np.linalg.norm(out), 1.0) and np.allclose(out, qa, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(axis=unit_axes, angle=st.floats(0.0, 3.1))
def test_exponential_map_matches_rodrigues_and_inverts(axis, angle):
    a = np.asarray(axis) / np.linalg.norm(axis)
    q = quat_from_rotvec(a * angle)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(quat_to_matrix(q), rodrigues(a, angle), atol=1e-10)
    assert np.allclose(quat_to_rotvec(q), a * angle, atol=1e-9)
    assert np.allclose(quat_to_matrix(quat_multiply(q, quat_conjugate(q))), np.eye(3), atol=1e-12)


def test_small_angle_branch_of_exponential_map():
    rv = np.array([1e-10, -2e-10, 3e-10])
    assert np.allclose(quat_from_rotvec(rv), [1.0, *(rv / 2)], atol=1e-20)
    assert np.allclose(quat_to_matrix(quat_from_rotvec(rv)), Rotation.from_rotvec(rv).as_matrix(), atol=1e-15)


def test_constant_rate_integrates_exactly_on_uneven_samples():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.integers(3_000_000, 7_000_000, 200)).astype(np.int64)  # 3–7 ms, uneven
    omega = np.array([0.4, -1.1, 0.7])
    q = integrate_rates(t, np.tile(omega, (t.size, 1)))
    dt = (t - t[0]) * 1e-9
    expect = quat_from_rotvec(dt[:, None] * omega)
    assert np.allclose(quat_to_matrix(q), quat_to_matrix(expect), atol=1e-10)


def test_integration_uses_body_frame_rates():
    """dR/dt = R [ω]×: a rotation about x then about y composes on the right."""
    t = np.array([0, 100_000_000, 200_000_000], np.int64)
    w = np.array([[5.0, 0, 0], [5.0, 0, 0], [0, 5.0, 0]])  # mean rates: (5,0,0) then (2.5,2.5,0)
    q = integrate_rates(t, w)
    R1 = rodrigues([1, 0, 0], 0.5)
    R2 = R1 @ rodrigues([1, 1, 0], np.hypot(0.25, 0.25))
    assert np.allclose(quat_to_matrix(q[1]), R1, atol=1e-12)
    assert np.allclose(quat_to_matrix(q[2]), R2, atol=1e-12)


def make_gyro(rate_hz=200.0, duration_s=1.0, omega_cam=(0.0, 0.6, 0.0), R_cam_imu=np.eye(3), bias=np.zeros(3),
              t0_ns=5_000_000_000, gap=None):
    period = int(round(1e9 / rate_hz))
    t = t0_ns + np.arange(int(duration_s * rate_hz) + 1, dtype=np.int64) * period
    if gap is not None:
        t = t[(t < gap[0]) | (t > gap[1])]
    w_imu = np.asarray(omega_cam) @ np.asarray(R_cam_imu) + bias  # ω_imu = R_cam_imuᵀ ω_cam
    return GyroSeries(t, np.tile(w_imu, (t.size, 1)))


def test_orientation_track_applies_bias_axes_and_clock_offset():
    R_cam_imu = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    omega = np.array([0.2, 0.5, -0.3])
    bias = np.array([0.01, -0.02, 0.03])
    td = 7_000_000
    g = make_gyro(omega_cam=omega, R_cam_imu=R_cam_imu, bias=bias)
    track = orientation_track(g, Calibration(td_ns=td, bias_rad_s=bias), R_cam_imu)
    assert track.start_ns == g.timestamps_ns[0] - td
    t_a, t_b = track.start_ns + 123_456_789, track.start_ns + 654_321_000
    # between knots too: slerp of a constant rate is exact
    rel = track.relative(t_a, t_b)                      # R(t_b)ᵀ R(t_a) = exp(−[ω](t_b − t_a))
    assert np.allclose(rel, rodrigues(omega, -np.linalg.norm(omega) * (t_b - t_a) * 1e-9), atol=1e-10)
    R = track.matrix_at(np.array([t_a, t_b], dtype=np.float64))
    assert np.allclose(R[0].T @ R[1], rodrigues(omega, np.linalg.norm(omega) * (t_b - t_a) * 1e-9), atol=1e-10)


def test_pan_moves_the_centre_pixel_by_f_tan_angle():
    f = 800.0
    K = np.array([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    g = make_gyro(omega_cam=(0.0, 0.6, 0.0))
    track = orientation_track(g, Calibration(), np.eye(3))
    t0 = track.start_ns + 100_000_000
    dt = 50_000_000
    x = rotation_homography(K, track.relative(t0, t0 + dt)) @ np.array([320.0, 240.0, 1.0])
    # a rotation about +y (camera) moves scene points towards −x in the image
    assert np.isclose(x[0] / x[2], 320.0 - f * np.tan(0.6 * dt * 1e-9), atol=1e-8)
    assert np.isclose(x[1] / x[2], 240.0, atol=1e-9)


def test_base_ns_keeps_nanoseconds_at_epoch_scale():
    g_small = make_gyro(omega_cam=(0.3, 0.0, 1.2), t0_ns=0)
    big = 1_700_000_000_000_000_000
    g_big = GyroSeries(g_small.timestamps_ns + big, g_small.omega_rad_s)
    tr_small = orientation_track(g_small, Calibration(), np.eye(3))
    tr_big = orientation_track(g_big, Calibration(), np.eye(3))
    t = np.array([1_234_567.25, 400_000_000.5, 987_654_321.75])
    assert np.allclose(tr_big.at(t, base_ns=big), tr_small.at(t), atol=1e-13)
    assert np.allclose(tr_big.matrix_at(t - 1000, base_ns=big + 1000), tr_small.matrix_at(t), atol=1e-13)


def test_gap_inside_the_window_is_an_error_naming_it():
    gap = (5_400_000_000, 5_460_000_000)                         # 60 ms without samples: 70 ms between knots
    track = orientation_track(make_gyro(gap=gap), Calibration(), np.eye(3))
    with pytest.raises(GyroCoverageError, match=r"gap of 70\.0 ms between 5395000000 and 5465000000 ns"):
        track.at(np.linspace(5_350_000_000, 5_500_000_000, 10))
    with pytest.raises(GyroCoverageError, match="gap"):
        track.check_window(5_390_000_000, 5_470_000_000)
    # windows on either side are fine
    track.at(np.linspace(5_100_000_000, 5_390_000_000, 10))
    track.at(np.linspace(5_470_000_000, 5_900_000_000, 10))


def test_time_outside_the_span_is_an_error_not_an_extrapolation():
    track = orientation_track(make_gyro(), Calibration(td_ns=2_000_000), np.eye(3))
    with pytest.raises(GyroCoverageError, match="outside the gyro span"):
        track.at(track.start_ns - 1)
    with pytest.raises(GyroCoverageError, match="outside the gyro span"):
        track.at(np.array([track.start_ns + 10.0, track.end_ns + 1.0]))
    with pytest.raises(GyroCoverageError, match="outside the gyro span"):
        track.at(5.0, base_ns=track.end_ns)
    assert np.allclose(track.at(track.end_ns), track.quats[-1])
    with pytest.raises(GyroCoverageError, match="at least 2"):
        orientation_track(GyroSeries(np.array([1], np.int64), np.zeros((1, 3))), Calibration(), np.eye(3))


def test_track_quaternions_are_unit_and_start_at_identity():
    rng = np.random.default_rng(3)
    t = np.arange(2000, dtype=np.int64) * 1_000_000
    q = integrate_rates(t, rng.normal(0, 2.0, (t.size, 3)))
    assert np.allclose(q[0], [1, 0, 0, 0])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    tr = OrientationTrack(t, q, 4e6)
    mid = tr.at(t[:-1] + 500_000)
    assert np.allclose(np.linalg.norm(mid, axis=-1), 1.0)


def _tremor_gyro(rate_hz=200.0, f_hz=11.0, amp=0.8, dur_s=1.0):
    t = np.round(np.arange(0.0, dur_s, 1.0 / rate_hz) * 1e9).astype(np.int64)
    w = np.zeros((t.size, 3))
    w[:, 2] = amp * np.sin(2 * np.pi * f_hz * t * 1e-9)
    return GyroSeries(t, w)


def _tremor_angle(t_ns, f_hz=11.0, amp=0.8):
    # θ(t) = ∫ A sin(2πft) dt about a fixed axis (z): A/(2πf) (1 − cos 2πft)
    return amp / (2 * np.pi * f_hz) * (1 - np.cos(2 * np.pi * f_hz * t_ns * 1e-9))


def test_cubic_rates_integrate_tremor_far_better_than_the_trapezoid():
    # 11 Hz tremor sampled at 200 Hz (the simulator's and many phones' gyro rate): the
    # trapezoid and slerp between knots err by up to 4e-4 rad here (measured), the spline by 6e-6
    g = _tremor_gyro()
    t = np.linspace(100e6, 900e6, 57) + 1_700_000.0      # off the knots
    errs = {}
    for rates in ("linear", "cubic"):
        tr = orientation_track(g, Calibration(), np.eye(3), rates=rates)
        R = tr.matrix_at(t)
        ang = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        errs[rates] = np.max(np.abs(ang - _tremor_angle(t)))
    assert errs["linear"] > 1e-4
    assert errs["cubic"] < 2e-5
    assert errs["cubic"] < errs["linear"] / 20


def test_cubic_rates_keep_gaps_as_errors_and_constant_rates_exact():
    gap = (5_400_000_000, 5_460_000_000)
    track = orientation_track(make_gyro(gap=gap), Calibration(), np.eye(3), rates="cubic")
    assert track.times_ns.size > 7 * make_gyro(gap=gap).timestamps_ns.size   # 8 sub-steps per interval
    with pytest.raises(GyroCoverageError, match=r"gap of 70\.0 ms"):
        track.at(np.linspace(5_350_000_000, 5_500_000_000, 10))
    track.at(np.linspace(5_470_000_000, 5_900_000_000, 10))
    omega = np.array([0.2, 0.5, -0.3])
    tr = orientation_track(make_gyro(omega_cam=omega), Calibration(), np.eye(3), rates="cubic")
    t_a, t_b = tr.start_ns + 123_456_789, tr.start_ns + 654_321_000
    assert np.allclose(tr.relative(t_a, t_b), rodrigues(omega, -np.linalg.norm(omega) * (t_b - t_a) * 1e-9),
                       atol=1e-10)


def test_unknown_rate_interpolation_is_a_validation_error():
    from phonedeblur.errors import ValidationError
    with pytest.raises(ValidationError, match="rates must be one of"):
        orientation_track(make_gyro(), Calibration(), np.eye(3), rates="quadratic")
    with pytest.raises(ValidationError, match="substeps"):
        orientation_track(make_gyro(), Calibration(), np.eye(3), rates="cubic", substeps=0)
