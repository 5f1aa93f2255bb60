"""Multi-frame under strong blur (issue #19): quality against single-frame, alignment, video.

    python benchmarks/bench_multi.py quality [--sessions 40] [--size 400x300]
    python benchmarks/bench_multi.py align   [--sessions 40] [--size 400x300]
    python benchmarks/bench_multi.py video   [--sessions 3] [--frames 7]
    python benchmarks/bench_multi.py real    [recordings/real/cc9_frames99-122.mcap ...]
    python benchmarks/bench_multi.py speed   [--size 720x480] [--repeat 2]

Strong-blur sessions (:func:`strong_sessions`) are built here from the simulator's own
parameters: exposures drawn in 66–120 ms, readout 10–25 ms, a frame rate that fits the
exposure (``fps = 1 / (exposure + readout + 8 ms)``), the simulator's hand-shake model
(drift + 8–12 Hz tremor) scaled so that the main (middle) frame's blur extent is a target
drawn in 20–65 px (the shake scale is found from a cheap probe run with the same seed: the
shake is linear in its scale), noise 0.005/0.01/0.02, JPEG 92, eight scenes. Every session
is deblurred with the TRUE calibration (truth ``td``, focal, readout, bias; the measured,
noisy gyro), so only the multi-frame machinery differs.

``quality``: per session PSNR of single-frame, multi-frame as before issue #19 (features on
deblurred frames at any blur, no guard) and now (blur gate on features and the consistency
guard; ``--no-guard``: without it), and the multi − single differences; the summary checks multi ≥ single − 0.05 dB
on every session and the mean gain.
``align``: every helper of every session: its blur extent, the corner error
(:func:`phonedeblur.align.corner_error_px`, mean of the four corners, against the
noise-free truth gyro's homography) of the gyro homography, of the feature homography on
the deblurred pair (when one was found and accepted), of the photometric refinement
(:func:`phonedeblur.align.refine_helper`: the main estimate re-blurred with the helper's
kernels) and of the cross-blurred one (:func:`phonedeblur.align.refine_cross`: each
observation blurred with the other frame's kernels), each with its measured σ, both with the
correction restricted to a camera rotation (``K``; ``--free-corners``: all eight corner
coordinates); summarised for helpers with 20–40 and 40–100 px blur. ``--perturb-td-ms`` deblurs with a wrong ``td`` (the gyro prior is then off
by pixels) to show what the refinement corrects. ``gyroL`` is the gyro homography from the
prepared (trapezoidal, ``rates="linear"``) track, ``gyro`` the pipeline's
(``PipelineConfig.align_rates="cubic"``), where the refinements start. ``--gyro-only``: the
two gyro homographies alone, no deblurring (seconds per session), and the cubic one's σ from
the gyro's measured noise (:func:`phonedeblur.align.gyro_homography_sigma_px`, what the
pipeline gives gyro-aligned helpers' weights).
``video``: every frame of a session deblurred (each with up to 4 helpers); flicker =
mean over consecutive frames of the mean absolute difference of the outputs, against the
same of the true latent frames (ratio 1 = the truth's own frame-to-frame change), and PSNR
per frame of single and multi.
``speed``: CPU time (process time, all threads) of one strong-blur session's main frame
with 4 helpers, the penalty (``multi_frame="penalty"``) against the joint solve
(``"joint"``) and the choice between them (``"select"``), alternating ``--repeat`` times in the same run; stage times of the last run
of each. Timings on a loaded machine are noisy: compare the ratio.
``quality --joint`` / ``--select``: the ``before`` columns are the penalty (the default
before session 17), ``now`` the joint solve / the per-region choice between the joint solve
and the penalty (``multi_frame="select"``, :func:`phonedeblur.guard.select_joint`, the
default since session 17); with ``--skip-before`` that mode alone. ``joint%``: the share of
the frame the choice took from the joint solve. ``--penalty`` (quality, video): ``now`` is
the penalty alone.
``real``: the real recordings with the recording's calibration: sharpness (p99 edge
slope, :func:`phonedeblur.metrics.sharpness`) of blurred, single, multi (before issue #19,
the penalty without the helper consistency check, the penalty, the joint solve and now, the
default ``"select"``; ``--joint``: the last three; ``--select``: the penalty and now), what the guard gave
back and the main frame's own share of the multi-frame penalty (``--skip-before``: not
the first).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from phonedeblur import align as A
from phonedeblur.metrics import psnr, sharpness
from phonedeblur.model import CameraModel, Frame
from phonedeblur.motion import orientation_track
from phonedeblur.pipeline import PipelineConfig, deblur_frame
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

SCENES = ["rocket", "chelsea", "camera", "immunohistochemistry", "coins", "hubble_deep_field", "clock", "brick"]

#: The pipeline before issue #19: features on deblurred frames whatever their blur, no guard.
BEFORE = PipelineConfig(align_config=replace(PipelineConfig().align_config, max_deblurred_blur_px=1e9), guard=None,
                        helper_check=None, multi_frame="penalty")
#: The default now (blur gate on features, helper consistency check, consistency guard, and
#: since session 17 ``multi_frame="select"``).
NOW = PipelineConfig()
#: The penalty alone (seed 001's multi-frame term; the default before session 17).
PENALTY = PipelineConfig(multi_frame="penalty")
#: Helpers' own observations as joint data terms (``--joint``).
JOINT = PipelineConfig(multi_frame="joint")
#: The per-region choice between the joint solve and the penalty (``--select``).
SELECT = PipelineConfig(multi_frame="select")
#: Without the consistency guard (``--no-guard``).
UNGUARDED = PipelineConfig(guard=None, multi_frame="penalty")
#: Without the helper consistency check and the main frame's share (``--no-check``).
UNCHECKED = PipelineConfig(helper_check=None, multi_frame="penalty")


def strong_session(k: int, width: int = 400, height: int = 300, n_frames: int = 5, seed: int = 500):
    """Session ``k`` of the strong-blur set: (session, info dict). Deterministic in ``k``."""
    rs = np.random.default_rng(10_000 + k)
    exp_ms, ro_ms, target = rs.uniform(66, 120), rs.uniform(10, 25), rs.uniform(20, 65)
    base = replace(SimConfig(), width=width, height=height, focal_px=width * 0.97, n_frames=n_frames,
                   fps=1e3 / (exp_ms + ro_ms + 8), exposure_ns=int(exp_ms * 1e6), readout_ns=int(ro_ms * 1e6),
                   latent_frames=0, noise_std=(0.005, 0.01, 0.02)[k % 3], td_ns=int((k * 37 % 81 - 40) * 1e6))
    # probe: the same seed gives the same shake (hand_shake draws first); blur ∝ shake scale
    probe, _ = simulate_session("flat", replace(base, width=32, height=24), rng=seed + k)
    track = orientation_track(probe.truth.gyro, probe.truth.calibration, probe.device.R_cam_imu)
    K = CameraModel.from_focal(base.focal_px, width, height).K
    f0 = probe.frames[n_frames // 2]
    fake = Frame(np.zeros((height, width), np.uint8), f0.sequence, f0.timestamp_ns, f0.exposure_ns, f0.readout_ns)
    scale = target / max(A.frame_blur_extent_px(track, K, fake), 1e-6)
    scene = SCENES[k % len(SCENES)]
    s, _ = simulate_session(scene, replace(base, shake=ShakeConfig(shake_scale=scale)), rng=seed + k)
    return s, dict(name=f"{scene}/k{k}", exposure_ms=exp_ms, shake_scale=scale)


def _blur(s, track, K, i):
    return A.frame_blur_extent_px(track, K, s.frames[i])


def quality(args):
    w, h = map(int, args.size.split("x"))
    rows, cpu = [], []
    print(f"{'session':26s} {'exp_ms':>6s} {'blur':>5s} {'single':>7s} {'before':>7s} {'now':>7s} "
          f"{'bef-1':>6s} {'now-1':>6s} {'guard%':>6s} {'main%':>6s} {'joint%':>6s}  methods  rho (helper consistency)")
    for k in range(args.first, args.first + args.sessions):
        s, info = strong_session(k, w, h)
        cal, R = s.truth.calibration, s.device.R_cam_imu
        K = s.camera_for(cal).K
        track = orientation_track(s.gyro, cal, R)
        idx = len(s.frames) // 2
        ref = s.truth.latent[s.frames[idx].sequence]
        now = PENALTY if args.penalty else NOW
        if args.no_guard:
            now = replace(now, guard=None)
        if args.no_check:
            now = replace(now, helper_check=None)
        if args.penalty_tolerance is not None:
            now = replace(now, select=replace(now.select, penalty_tolerance=args.penalty_tolerance))
        t0 = time.process_time()
        alt = "joint" if args.joint else "select" if args.select else None
        if alt and args.skip_before:     # the joint solve / the choice alone
            now = replace(now, multi_frame=alt)
        n = deblur_frame(s, idx, replace(now, multi_frame="penalty") if alt and not args.skip_before else now,
                         calibration=cal, R_cam_imu=R)
        t_now = time.process_time() - t0
        if alt and not args.skip_before:     # "before" becomes the penalty (today's), "now" the other mode
            b, t0 = n, time.process_time()
            n = deblur_frame(s, idx, replace(now, multi_frame=alt), calibration=cal, R_cam_imu=R)
            cpu.append((t_now, time.process_time() - t0))
        else:
            b = n if args.skip_before else deblur_frame(s, idx, BEFORE, calibration=cal, R_cam_imu=R)
        p1, pb, pn = psnr(n.single_image, ref), psnr(b.image, ref), psnr(n.image, ref)
        rows.append((p1, pb, pn))
        meth = "".join(r.method[0] for r in b.helpers) + "/" + "".join(r.method[0] for r in n.helpers)
        rho = " ".join(f"{r.consistency:.1f}" for r in n.helpers)
        print(f"{info['name']:26s} {info['exposure_ms']:6.0f} {_blur(s, track, K, idx):5.0f} {p1:7.2f} {pb:7.2f} "
              f"{pn:7.2f} {pb - p1:+6.2f} {pn - p1:+6.2f} {100 * n.guard_fallback_fraction:6.1f} "
              f"{100 * n.main_share:6.1f} {100 * n.joint_fraction:6.1f}  {meth}  rho {rho}", flush=True)
    r = np.array(rows)
    d_b, d_n = r[:, 1] - r[:, 0], r[:, 2] - r[:, 0]
    print(f"{len(r)} sessions: mean single {r[:, 0].mean():.2f}, before {r[:, 1].mean():.2f}, now {r[:, 2].mean():.2f} dB")
    print(f"multi - single: before mean {d_b.mean():+.2f} (min {d_b.min():+.2f}, {np.sum(d_b < -0.05)} sessions "
          f"< -0.05 dB); now mean {d_n.mean():+.2f} (min {d_n.min():+.2f}, {np.sum(d_n < -0.05)} sessions < -0.05 dB)")
    if cpu:
        c = np.array(cpu)
        print(f"('before' = penalty, 'now' = {alt}) CPU s per session (process time, noisy): penalty "
              f"{c[:, 0].mean():.2f}, {alt} {c[:, 1].mean():.2f} (ratio {c[:, 1].sum() / c[:, 0].sum():.2f})")
    print(f"target multi >= single - 0.05 dB on every session: {'met' if np.all(d_n >= -0.05) else 'NOT met'}; "
          f"mean multi - single >= +2.5 dB: {'met' if d_n.mean() >= 2.5 else 'NOT met'}")


def _gyro_summary(label, err):
    e = np.asarray(err, float)
    return (f"{label} {np.median(e):.3f} / {np.percentile(e, 90):.3f} / {e.max():.3f} px, "
            f"{np.mean(e <= 0.3):.0%} <= 0.3 px")


def _align_case(k: int, w: int, h: int, perturb_td_ms: float):
    """Strong-blur session ``k`` for the alignment benches: ``(session, info, calibration (the
    truth, td moved by ``perturb_td_ms``), R_cam_imu, K, true track, measured-gyro track)``."""
    s, info = strong_session(k, w, h)
    cal = s.truth.calibration
    if perturb_td_ms:
        cal = replace(cal, td_ns=cal.td_ns + int(perturb_td_ms * 1e6))
    R = s.device.R_cam_imu
    K = s.camera_for(cal).K
    truth = orientation_track(s.truth.gyro, s.truth.calibration, R)
    return s, info, cal, R, K, truth, orientation_track(s.gyro, cal, R)


def align_gyro(args):
    """``align --gyro-only``: the gyro homographies alone (no deblurring): linear (the
    trapezoid, the prepared track) against the pipeline's ``align_rates="cubic"`` track."""
    from phonedeblur.pipeline import _align_track, _gyro_sigma

    w, h = map(int, args.size.split("x"))
    rows = []
    print(f"{'session':26s} {'helper':>6s} {'blur':>5s} {'linear':>7s} {'cubic':>7s} {'sigma':>7s}")
    for k in range(args.first, args.first + args.sessions):
        s, info, cal, R, K, truth, track = _align_case(k, w, h, args.perturb_td_ms)
        cubic = _align_track(s, list(range(len(s.frames))), track, cal, R, PipelineConfig(align_rates="cubic"))
        idx = len(s.frames) // 2
        main = s.frames[idx]
        noise, period = _gyro_sigma(s, list(range(len(s.frames))), cal)
        for j, hf in enumerate(s.frames):
            if j == idx:
                continue
            Ht = A.frame_gyro_homography(truth, K, main, hf, s.truth.calibration.readout_ns)
            Hs = [A.frame_gyro_homography(t, K, main, hf, cal.readout_ns) for t in (track, cubic)]
            e = [A.corner_error_px(H, Ht, w, h) for H in Hs]
            gap = (hf.mid_exposure_ns(cal.readout_ns) - main.mid_exposure_ns(cal.readout_ns)) * 1e-9
            sig = A.gyro_homography_sigma_px(Hs[1], K, w, h, noise, period, gap)
            blur = A.frame_blur_extent_px(truth, K, hf)
            rows.append((blur, *e, sig))
            print(f"{info['name']:26s} {j:6d} {blur:5.0f} {e[0]:7.3f} {e[1]:7.3f} {sig:7.3f}", flush=True)
    a = np.array(rows, float)
    for lo, hi in ((20, 40), (40, 100)):
        b = a[(a[:, 0] >= lo) & (a[:, 0] < hi)]
        if len(b):
            r = b[:, 2] / b[:, 3]
            print(f"helpers with {lo}-{hi} px blur: {len(b)} (sessions k{args.first}-{args.first + args.sessions - 1}); "
                  f"gyro homography corner error median / p90 / max: {_gyro_summary('linear', b[:, 1])}; "
                  f"{_gyro_summary('cubic', b[:, 2])}; its sigma (gyro noise) {np.median(b[:, 3]):.3f} px median, "
                  f"error / sigma median {np.median(r):.2f} max {r.max():.2f}, error <= 2 sigma on {np.mean(r <= 2):.0%}")


def align(args):
    from phonedeblur.job import Job
    from phonedeblur.pipeline import _align_track, _single
    from phonedeblur.response import GammaResponse

    if args.gyro_only:
        return align_gyro(args)
    w, h = map(int, args.size.split("x"))
    resp = GammaResponse(2.2)
    cfg = PipelineConfig()
    out = []
    print(f"{'session':26s} {'helper':>6s} {'blur':>5s} {'gyroL':>6s} {'gyro':>6s} {'feat':>6s} {'photo':>6s} "
          f"{'sigma':>6s} {'t_s':>5s} {'cross':>6s} {'sigma':>6s} {'t_s':>5s}  notes")
    for k in range(args.first, args.first + args.sessions):
        s, info, cal, R, K, truth, track = _align_case(k, w, h, args.perturb_td_ms)
        fine = _align_track(s, list(range(len(s.frames))), track, cal, R, cfg)    # the pipeline's (cubic)
        idx = len(s.frames) // 2
        main = s.frames[idx]
        m = _single(s, idx, track, K, cal, cfg, Job())
        for j, hf in enumerate(s.frames):
            if j == idx:
                continue
            hs = _single(s, j, track, K, cal, cfg, Job(), grid=m.kernels.grid)
            Ht = A.frame_gyro_homography(truth, K, main, hf, s.truth.calibration.readout_ns)
            H_lin = A.frame_gyro_homography(track, K, main, hf, cal.readout_ns)
            Hg = A.frame_gyro_homography(fine, K, main, hf, cal.readout_ns)
            al = A.align_pair(resp.to_display_u8(m.image), resp.to_display_u8(hs.image), Hg, cfg.align_config)
            t = time.perf_counter()
            Kr = None if args.free_corners else K
            ph = A.refine_helper(m.image, hs.observed_image, hs.kernels, Hg, A.PhotometricConfig(),
                                 helper_mask=hs.observed, K=Kr)
            dt = time.perf_counter() - t
            t = time.perf_counter()
            cr = A.refine_cross(m.observed_image, m.kernels, hs.observed_image, hs.kernels, Hg, A.PhotometricConfig(),
                                main_mask=m.observed, helper_mask=hs.observed, K=Kr)
            dt_c = time.perf_counter() - t
            e = lambda H: A.corner_error_px(H, Ht, w, h)  # noqa: E731
            blur = A.frame_blur_extent_px(truth, K, hf)
            fe = e(al.H) if al.method == "features" else float("nan")
            out.append((blur, e(Hg), fe, e(ph.H), ph.sigma_px, ph.accepted, e(cr.H), cr.sigma_px, cr.accepted,
                        e(H_lin)))
            print(f"{info['name']:26s} {j:6d} {blur:5.0f} {e(H_lin):6.2f} {e(Hg):6.2f} {fe:6.2f} {e(ph.H):6.2f} {ph.sigma_px:6.2f} "
                  f"{dt:5.2f} {e(cr.H):6.2f} {cr.sigma_px:6.2f} {dt_c:5.2f}  {al.reason[:40] or 'features accepted'}; "
                  f"{ph.reason[:50] or 'refined'}; cross: {cr.reason[:50] or 'refined'}", flush=True)
    a = np.array(out, dtype=float)
    for lo, hi in ((20, 40), (40, 100)):
        sel = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if not sel.any():
            continue
        b = a[sel]
        f = b[:, 2][np.isfinite(b[:, 2])]
        print(f"helpers with {lo}-{hi} px blur: {sel.sum()}; corner error median / p90 / max px: "
              f"gyro linear {np.median(b[:, 9]):.2f} / {np.percentile(b[:, 9], 90):.2f} / {b[:, 9].max():.2f}; "
              f"gyro (cubic, the pipeline's) {np.median(b[:, 1]):.2f} / {np.percentile(b[:, 1], 90):.2f} / {b[:, 1].max():.2f}; "
              f"photometric {np.median(b[:, 3]):.2f} / {np.percentile(b[:, 3], 90):.2f} / {b[:, 3].max():.2f} "
              f"({int(b[:, 5].sum())} accepted); cross {np.median(b[:, 6]):.2f} / {np.percentile(b[:, 6], 90):.2f} / "
              f"{b[:, 6].max():.2f} ({int(b[:, 8].sum())} accepted); features accepted on {f.size}: "
              + (f"{np.median(f):.2f} / {np.percentile(f, 90):.2f} / {f.max():.2f}" if f.size else "-"))
        print(f"   share with corner error <= 0.3 px: gyro {np.mean(b[:, 1] <= 0.3):.0%}, photometric "
              f"{np.mean(b[:, 3] <= 0.3):.0%}, cross {np.mean(b[:, 6] <= 0.3):.0%}")
        for label, c_err, c_sig, c_acc in (("photometric", 3, 4, 5), ("cross", 6, 7, 8)):
            acc = b[b[:, c_acc] > 0]
            if len(acc):
                print(f"   accepted {label} refinements ({len(acc)}): error <= 2 sigma on "
                      f"{np.mean(acc[:, c_err] <= 2 * acc[:, c_sig]):.0%}; error <= 0.3 px: refined "
                      f"{np.mean(acc[:, c_err] <= 0.3):.0%}, gyro {np.mean(acc[:, 1] <= 0.3):.0%}")


def video(args):
    w, h = map(int, args.size.split("x"))
    for k in range(args.first, args.first + args.sessions):
        s, info = strong_session(k, w, h, n_frames=args.frames)
        cal, R = s.truth.calibration, s.device.R_cam_imu
        outs, singles, truths = [], [], []
        for i in range(len(s.frames)):
            cfg = JOINT if args.joint else SELECT if args.select else PENALTY if args.penalty else NOW
            r = deblur_frame(s, i, cfg, calibration=cal, R_cam_imu=R)
            outs.append(r.image.astype(np.float64))
            singles.append(r.single_image.astype(np.float64))
            truths.append(s.truth.latent[s.frames[i].sequence].astype(np.float64))
        from phonedeblur.video import flicker as flick
        ft, fo, fs = flick(truths), flick(outs), flick(singles)
        p_m = [psnr(o.astype(np.uint8), t.astype(np.uint8)) for o, t in zip(outs, truths)]
        p_s = [psnr(o.astype(np.uint8), t.astype(np.uint8)) for o, t in zip(singles, truths)]
        print(f"{info['name']}: flicker truth {ft:.2f}, multi {fo:.2f} ({fo / ft - 1:+.1%}), single {fs:.2f} "
              f"({fs / ft - 1:+.1%}) grey levels; PSNR per frame multi " + " ".join(f"{p:.2f}" for p in p_m)
              + "; single " + " ".join(f"{p:.2f}" for p in p_s)
              + f"; multi >= single on {sum(a >= b for a, b in zip(p_m, p_s))}/{len(p_m)} frames", flush=True)


def real(args):
    from phonedeblur.recording import read_session

    for path in args.paths or ["recordings/real/cc9_frames99-122.mcap"]:
        s = read_session(path)[0]
        idx = len(s.frames) // 2
        configs = [("before", BEFORE), ("no check", UNCHECKED), ("penalty", PENALTY), ("joint", JOINT), ("now", NOW)]
        if args.joint:
            configs = configs[2:]
        elif args.select:       # the penalty and the default (the choice) only
            configs = [configs[2], configs[4]]
        for label, cfg in configs[1:] if args.skip_before and not args.joint else configs:
            r = deblur_frame(s, idx, replace(cfg, sync_mode="recording"))
            print(f"{path} frame {idx} [{label}]: sharpness blurred {sharpness(s.frames[idx].image):.1f}, single "
                  f"{sharpness(r.single_image):.1f}, multi {sharpness(r.image):.1f}; guard gave back "
                  f"{100 * r.guard_fallback_fraction:.1f} %; main frame's share {100 * r.main_share:.1f} %; "
                  + (f"from the joint solve {100 * r.joint_fraction:.1f} %; " if cfg.multi_frame == "select" else "")
                  + "helpers "
                  + ", ".join(f"{x.method}(rho {x.consistency:.1f}; {x.reason[:30]})" for x in r.helpers), flush=True)


def speed(args):
    w, h = map(int, args.size.split("x"))
    s, info = strong_session(args.first, w, h)
    cal, R = s.truth.calibration, s.device.R_cam_imu
    idx = len(s.frames) // 2
    ref = s.truth.latent[s.frames[idx].sequence]
    times = {"penalty": [], "joint": [], "select": []}
    last = {}
    for _ in range(args.repeat):
        for mode in times:
            t0 = time.process_time()
            r = deblur_frame(s, idx, replace(NOW, multi_frame=mode), calibration=cal, R_cam_imu=R)
            times[mode].append(time.process_time() - t0)
            last[mode] = r
    for mode, t in times.items():
        r = last[mode]
        st = ", ".join(f"{k} {v:.2f}" for k, v in r.timings_s.items() if k not in ("sync",))
        print(f"{info['name']} {w}x{h}, {len(r.helpers)} helpers, {mode}: CPU s {' '.join(f'{x:.2f}' for x in t)}; "
              f"PSNR single {psnr(r.single_image, ref):.2f} multi {psnr(r.image, ref):.2f}; wall stages: {st}")
    for mode in ("joint", "select"):
        print(f"CPU ratio {mode} / penalty (median of {args.repeat}): "
              f"{np.median(times[mode]) / np.median(times['penalty']):.2f}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["quality", "align", "video", "real", "speed"])
    p.add_argument("--repeat", type=int, default=2, help="speed: alternating runs of each")
    p.add_argument("paths", nargs="*", help="real: recordings")
    p.add_argument("--sessions", type=int, default=None)
    p.add_argument("--first", type=int, default=0, help="index of the first strong-blur session")
    p.add_argument("--size", default="400x300")
    p.add_argument("--frames", type=int, default=7, help="video: frames per session")
    p.add_argument("--no-guard", action="store_true", help="quality: 'now' without the consistency guard")
    p.add_argument("--no-check", action="store_true",
                   help="quality: 'now' without the helper consistency check (PipelineConfig.helper_check=None)")
    p.add_argument("--skip-before", action="store_true",
                   help="quality, real: do not run 'before' (in quality its columns repeat 'now')")
    p.add_argument("--joint", action="store_true",
                   help="quality: compare the penalty ('before' columns) with multi_frame='joint' ('now'); "
                        "with --skip-before the joint solve alone")
    p.add_argument("--select", action="store_true",
                   help="quality: compare the penalty ('before') with multi_frame='select' ('now'); with --skip-before "
                        "the choice alone; video: deblur with multi_frame='select'; real: the penalty and the default ('select') only")
    p.add_argument("--free-corners", action="store_true",
                   help="align: fit all eight corner coordinates (default: the correction is a camera rotation, "
                        "refine_photometric's K)")
    p.add_argument("--penalty", action="store_true",
                   help="quality, video: 'now' is multi_frame='penalty' (the default before session 17)")
    p.add_argument("--penalty-tolerance", type=float, default=None,
                   help="quality --select: SelectConfig.penalty_tolerance (the joint solve also against the penalty's "
                        "result; default off)")
    p.add_argument("--gyro-only", action="store_true",
                   help="align: the gyro homographies alone, linear (trapezoid) and cubic rates (no deblurring)")
    p.add_argument("--perturb-td-ms", type=float, default=0.0, help="align: deblur with td off by this")
    args = p.parse_args()
    if args.sessions is None:
        args.sessions = {"quality": 40, "align": 40, "video": 3, "real": 0, "speed": 1}[args.mode]
    if args.mode == "speed" and args.size == "400x300":
        args.size = "720x480"
    {"quality": quality, "align": align, "video": video, "real": real, "speed": speed}[args.mode](args)


if __name__ == "__main__":
    main()
