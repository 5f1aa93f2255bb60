"""The coplanarity (epipolar) refinement of the sync: exact on a translating camera, and
it recovers what the rotation-only model cannot."""

import numpy as np

from phonedeblur.model import GyroSeries
from phonedeblur.sync.coplanar import coplanar_cross_validate, coplanar_refine, coplanar_residuals
from phonedeblur.sync.tracks import PairTracks
from phonedeblur.sync.transfer import RawGyroTrack, exp_so3, transfer_errors

W, H, F = 320, 240, 300.0
CX, CY = (W - 1) / 2, (H - 1) / 2


def _scene(readout_ns=20_000_000, speed=(1.0, 0.1, 0.8), n_frames=16, noise=0.0, seed=0):
    """A rolling-shutter camera rotating at a varying rate and translating at ``speed`` m/s
    through points at 2–20 m, seen without blur (exposure 0); gyro = camera axes, td = 0."""
    g = np.random.default_rng(seed)
    t_g = np.arange(-100, 800) * 2_500_000                     # 400 Hz gyro, ns
    ts = t_g * 1e-9
    omega = np.stack([0.3 * np.sin(2 * np.pi * 1.3 * ts), 0.25 * np.cos(2 * np.pi * 0.9 * ts),
                      0.15 * np.sin(2 * np.pi * 0.7 * ts + 1.0)], axis=1)
    gyro = GyroSeries(t_g.astype(np.int64), omega)
    track = RawGyroTrack.from_gyro(gyro, upsample=8)
    v = np.asarray(speed, float)
    n = 400
    uv = np.stack([g.uniform(20, W - 20, n), g.uniform(20, H - 20, n)], axis=1)
    depth = g.uniform(2.0, 20.0, n)
    rays = np.stack([(uv[:, 0] - CX) / F, (uv[:, 1] - CY) / F, np.ones(n)], axis=1)
    t_ref = 100_000_000.0
    R_ref = _orientation(track, np.array([t_ref]))[0]
    X = (R_ref @ (rays * depth[:, None]).T).T + v * t_ref * 1e-9          # world points

    def observe(t_frame):
        row = np.full(n, H / 2)
        for _ in range(6):                                                # rolling shutter fixed point
            t = t_frame + row / (H - 1) * readout_ns
            R = _orientation(track, t)
            Xc = np.einsum("nji,nj->ni", R, X - v[None] * t[:, None] * 1e-9)
            u = F * Xc[:, 0] / Xc[:, 2] + CX
            row = F * Xc[:, 1] / Xc[:, 2] + CY
        return np.stack([u, row], axis=1) + g.normal(0, noise, (n, 2))

    frames = [100_000_000 + k * 33_333_333 for k in range(n_frames)]
    obs = [observe(float(t)) for t in frames]
    pairs = []
    for k in range(n_frames - 1):
        a, b = obs[k], obs[k + 1]
        ok = np.all((a > 2) & (a < [W - 3, H - 3]) & (b > 2) & (b < [W - 3, H - 3]), axis=1)
        pairs.append(PairTracks(k, k + 1, frames[k], frames[k + 1], 0, 0, H, a[ok], b[ok]))
    return pairs, track


def _orientation(track, t):
    """Body-to-world rotation matrices of the gyro track at times ``t`` (ns)."""
    from phonedeblur.motion import quat_to_matrix

    return quat_to_matrix(track.at(np.asarray(t, float)))


def test_coplanarity_is_exact_under_translation_where_the_rotation_only_transfer_is_not():
    pairs, track = _scene()
    x = np.array([0.0, F, 20.0, 0.0, 0.0, 0.0])
    d = coplanar_residuals(pairs, track, x, np.eye(3), CX, CY)
    e = transfer_errors(track, pairs, 0.0, F, 20e6, np.zeros(3), np.eye(3), CX, CY)
    assert d.size == e.size > 1000
    assert np.median(np.abs(d)) < 1e-3 and np.median(e) > 0.5          # parallax of a car-speed translation
    # a wrong readout breaks the coplanarity (a row-dependent flow no translation explains)
    bad = coplanar_residuals(pairs, track, x + [0, 0, 5.0, 0, 0, 0], np.eye(3), CX, CY)
    assert np.median(np.abs(bad)) > 20 * np.median(np.abs(d))


def test_coplanar_refine_recovers_readout_and_bias_of_a_translating_camera():
    pairs, track = _scene(noise=0.1, seed=1)
    truth = np.array([0.0, F, 20.0, 0.0, 0.0, 0.0])
    start = truth + [0.8, 0.0, 3.0, 0.004, -0.003, 0.006]
    r = coplanar_refine(pairs, track, start, np.eye(3), CX, CY, max_readout_ms=33.3)
    err = r.x - truth
    assert r.success and r.n_pairs == len(pairs) and r.median_px < r.median_start_px
    assert abs(err[2]) < 0.5 and np.abs(err[3:]).max() < 1.5e-3 and abs(err[0]) < 0.5, err
    assert abs(err[1]) / F < 0.02, err
    # the stated one-sigma is finite and the errors are within 3 of it
    assert np.all(np.isfinite(r.std)) and np.all(np.abs(err) <= 3 * r.std + 1e-9), (err, r.std)
    # the bound is kept
    r2 = coplanar_refine(pairs, track, truth + [0, 0, 12.0, 0, 0, 0], np.eye(3), CX, CY, max_readout_ms=25.0,
                         margin_ms=15.0)
    assert r2.x[2] <= 25.0 + 1e-9


def test_coplanar_cross_validation_scores_held_out_pairs_against_the_nominal():
    pairs, track = _scene(noise=0.1, seed=2, n_frames=21)
    truth = np.array([0.0, F, 20.0, 0.0, 0.0, 0.0])
    fit = coplanar_refine(pairs, track, truth + [0.5, 3.0, 2.0, 0.002, 0.0, -0.002], np.eye(3), CX, CY,
                          max_readout_ms=33.3)
    wrong = truth + [20.0, 0.15 * F, 6.0, 0.0, 0.0, 0.0]     # a recorder's nominal: td and focal far off
    cv = coplanar_cross_validate(pairs, track, fit, wrong, np.eye(3), CX, CY, blocks=5, max_readout_ms=33.3)
    assert cv["blocks"] == 5 and sum(cv["pairs"]) == len(pairs) and cv["scored_features"] > 1000
    # (a per-pair free translation absorbs much of a wrong calibration's flow: the Sampson distance is
    # far less sensitive than the rotation-only transfer, hence the large error of this nominal)
    assert cv["heldout_median_px"] < 0.1 and cv["nominal_median_px"] > 1.5 * cv["heldout_median_px"], cv
    # the blocks agree with the truth within a few of their jackknife sigmas (noise 0.1 px)
    jk = np.asarray(cv["jack_std"])
    assert np.all(np.isfinite(jk)) and jk[2] < 1.0 and abs(np.mean(cv["readout_ms"]) - 20.0) < 1.0, cv
    # with the truth as "nominal" the held-out fit is no better: nothing to gain, and it says so
    same = coplanar_cross_validate(pairs, track, fit, truth, np.eye(3), CX, CY, blocks=5, max_readout_ms=33.3)
    assert same["heldout_ratio"] < 1.1, same
    assert "skipped" in coplanar_cross_validate(pairs[:5], track, fit, truth, np.eye(3), CX, CY, blocks=5)
