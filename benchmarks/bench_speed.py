"""Speed at phone resolution and strong blur (issue 18): stage times as ratios to an FFT floor.

    python benchmarks/bench_speed.py targets [--quick] [--only 1080p] [--memory] [--repeat 2]
    python benchmarks/bench_speed.py blur    [--quick] [--size 1280x720] [--blurs 5 10 20 40 80] [--gain 0.8]
    python benchmarks/bench_speed.py pixels  [--quick] [--blur 30] [--mp 0.3 1 2 5 12] [--gain 0.8]
    python benchmarks/bench_speed.py profile [--only 720] [--top 30]
    python benchmarks/bench_speed.py sessions [--sessions 6] [--gain 1.6]
    python benchmarks/bench_speed.py seams   [--mcap REC.mcap --frame 15 | --only 1080p [--quick]] [--border-reach 0.5]
                                             [--cg-steps 1 2 3] [--synthetic 5]
    python benchmarks/bench_speed.py select-tiles [--sessions 8]
    python benchmarks/bench_speed.py compare [--sessions 4] [--only 1080p [--quick]] [--margin-in-overlap] [--gain 1.6]
                                             [--helpers-saturated] [--border-i-step cg]
                                             [--helper-border-i-step cg] [--against defaults|mm]

(``PYTHONPATH=.`` from the repository root, or the package installed.)

Cases are simulator sessions (``phonedeblur.simulate``) deblurred with the **true**
calibration and the noise-free truth gyro, so only the deblurring is measured:

* ``720``: the standard 720×480 session (``bench_pipeline.py``'s first session) + 4 helpers;
* ``1080p``: 1920×1080 + 4 helpers, blur ~40 px;
* ``12mp``: 4000×3000 single frame, blur ~45 px.

"Blur" is the largest diameter of the path of a scene point during the main frame's
exposure (:func:`phonedeblur.align.frame_blur_extent_px`, corners and centre). The
simulator's shake is scaled to hit it: the same seed is first simulated at a small size
with the focal length scaled alike (the angular motion depends on the seed and the timing
only), its blur measured, and ``shake_scale`` set in proportion; the blur reached is
printed (the hand-shake model is not exactly linear in the shake at large angles).

The floor: ``scipy.fft.rfft2`` + ``irfft2`` of one float32 channel of the frame's size
(default ``workers``, i.e. one thread), best of 10, measured at the start of the same run.
Every time is reported beside its ratio to that floor: the machine is shared and loaded,
so absolute times are noisy; the ratios less so. When the machine is oversubscribed
(load far above its cores) even the floor is inflated (one sample of 10 rarely runs
unhindered) and the ratios mislead: the process CPU seconds printed beside them
(``time.process_time``, all threads) are then the steadier figure.

``compare``: the defaults (``--margin-in-overlap``, ``--helpers-saturated``: with that option) against the
settings before issue 18 (:func:`reference_config`; ``--against defaults``: against today's defaults)
on the standard 720×480 sessions of ``bench_pipeline.py`` (and one case of the above):
PSNR differences and time ratios measured in the same run. ``--gain G`` brightens every
frame (display values × G, clipped at 255) to make sessions with clipped highlights (the
saturation path); PSNR is then against the truth brightened the same way (a relative
comparison of the two settings, not an absolute score).

``seams``: the main frame's single-frame tile solve (captured from the pipeline with no
helper) re-solved with the MM step everywhere, the CG border step over whole tiles with
``--cg-steps`` steps per β and the CG border step within ``--border-reach`` kernel half-extents of the edge
(``DeconvConfig.border_reach``); per variant the tiles' disagreement over their blending
overlaps (:func:`phonedeblur.tiles.overlap_disagreement`, RMS in display levels 0–255,
mean over adjacent pairs, on observed and on unobserved pixels, and on the pairs where a
CG tile meets an MM tile, and where two CG tiles meet), the CPU seconds, and for a simulated
case the PSNR. A recording (``--mcap``) is deblurred with its own calibration
(``sync_mode="recording"``). ``--synthetic N``: N uniform-blur cases (:func:`synthetic_case`,
320×320, a 25 px motion kernel, 4×4 tiles with 16 px overlaps, the pipeline's radius rule of
12 px), PSNR of the linear image against the truth; there every tile has the same kernel, so
the disagreement is the solver's alone.

Stage times are the pipeline's own (:class:`phonedeblur.job.Job` stage timers:
``kernels``, ``rectify``, ``deconv_main`` (single-frame deconvolution of the main frame),
``deconv_helpers``, ``align``, ``multiframe``, ``guard``, ``total``, then any other stage
the pipeline times, e.g. ``helper_check``). Peak memory
(``--memory``, a separate pass, since tracing slows allocations): the ``tracemalloc`` peak
of the deblur above its inputs (numpy arrays are traced; OpenCV's and the FFT library's
internal scratch and the GL buffers are not), and the process's peak RSS
(``resource.getrusage``, which includes the simulation).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import resource
import time
import tracemalloc
from dataclasses import replace

import numpy as np
import scipy.fft as sfft

from phonedeblur.align import frame_blur_extent_px
from phonedeblur.metrics import psnr
from phonedeblur.motion import orientation_track
from phonedeblur.pipeline import HELPER_DECONV, PipelineConfig, deblur_frame
from phonedeblur.response import GammaResponse
from phonedeblur.saturation import SaturationConfig, clipped_pixels
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

STAGES = ("kernels", "rectify", "deconv_main", "deconv_helpers", "align", "multiframe", "guard", "total")


def fft_floor_s(height: int, width: int, repeat: int = 10) -> float:
    """Best time of ``irfft2(rfft2(x))`` on one float32 ``(height, width)`` channel."""
    x = np.random.default_rng(0).random((height, width), dtype=np.float32)
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        sfft.irfft2(sfft.rfft2(x), s=x.shape)
        best = min(best, time.perf_counter() - t)
    return best


def _config(width, height, n_frames, shake_scale, seed_cfg):
    return replace(SimConfig(), width=width, height=height, focal_px=width * 0.97, n_frames=n_frames,
                   latent_frames=1, shake=ShakeConfig(shake_scale=shake_scale), **seed_cfg)


def _blur_px(session, index):
    s = session
    track = orientation_track(s.truth.gyro, s.truth.calibration, s.device.R_cam_imu)
    K = s.camera_for(s.truth.calibration).K
    return frame_blur_extent_px(track, K, s.frames[index], s.truth.calibration.readout_ns)


def blur_case(width: int, height: int, blur_px: float, helpers: int, *, scene: str = "astronaut", seed: int = 7):
    """(session with truth gyro, main index, blur reached px) of a session whose main frame blurs ~``blur_px``."""
    n = 2 * ((helpers + 1) // 2) + 1
    idx = n // 2
    extra = dict(noise_std=0.01, readout_ns=20_000_000)
    small_w = 320
    small_h = max(int(round(height * small_w / width)), 32)
    s0, _ = simulate_session(scene, _config(small_w, small_h, n, 1.0, extra), rng=seed)
    b0 = _blur_px(s0, idx) * width / small_w
    scale = blur_px / max(b0, 1e-6)
    s, _ = simulate_session(scene, _config(width, height, n, scale, extra), rng=seed)
    return replace(s, gyro=s.truth.gyro), idx, _blur_px(s, idx)


def standard_case():
    """bench_pipeline.py's first 720×480 session (its ``speed`` mode), truth gyro."""
    from bench_pipeline import sessions
    name, s, idx = next(sessions(1, 720, 480))
    return replace(s, gyro=s.truth.gyro), idx, _blur_px(s, idx)


CASES = {
    "720": ("720x480 + 4 helpers (standard session)", lambda q: standard_case(), 4, 0.6),
    "1080p": ("1920x1080 + 4 helpers, ~40 px", lambda q: blur_case(*((960, 540, 20) if q else (1920, 1080, 40)), 4), 4, 5.0),
    "12mp": ("4000x3000 single, ~45 px", lambda q: blur_case(*((1000, 750, 12) if q else (4000, 3000, 45)), 0), 0, 8.0),
}


def clipped_fraction(frame) -> float:
    """Fraction of the frame's pixels at or above the saturation threshold (linear, any channel)."""
    return float(clipped_pixels(GammaResponse(2.2).to_linear(frame.image), SaturationConfig().threshold).mean())


def run_once(session, idx, helpers, config: PipelineConfig | None = None):
    """(DeblurResult, wall seconds, process CPU seconds) of one deblur with the truth calibration.

    CPU seconds (all threads of this process) are less sensitive than wall time to the
    other processes on a loaded machine; with 2 threads they can exceed the wall time."""
    cfg = replace(config or PipelineConfig(), helpers=helpers)
    c = time.process_time()
    t = time.perf_counter()
    r = deblur_frame(session, idx, cfg, calibration=session.truth.calibration)
    return r, time.perf_counter() - t, time.process_time() - c


def peak_memory(session, idx, helpers, config=None):
    """(tracemalloc peak bytes of one deblur above its inputs, process peak RSS bytes)."""
    tracemalloc.start()
    try:
        run_once(session, idx, helpers, config)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _print_result(label, r, wall, cpu, floor, session, idx, target=None):
    ref = session.truth.latent[session.frames[idx].sequence]
    t = r.timings_s
    parts = " ".join(f"{k}={t[k]:.3f}" for k in [*[k for k in STAGES if k in t], *[k for k in t if k not in STAGES]])
    print(f"  {label}: wall {wall:.3f} s = {wall / floor:.0f}x floor (CPU {cpu:.3f} s); tiles {r.kernels.grid.shape}; "
          f"PSNR single {psnr(r.single_image, ref):.2f} dB, final {psnr(r.image, ref):.2f} dB "
          f"(blurred {psnr(session.frames[idx].image, ref):.2f})")
    print(f"    stages s: {parts}")
    if target is not None:
        print(f"    target <= {target:g} s: {'met' if wall <= target else 'NOT met'} ({wall:.2f} s)")


def targets(args):
    names = [args.only] if args.only else list(CASES)
    for name in names:
        label, make, helpers, target = CASES[name]
        s, idx, blur = make(args.quick)
        f = s.frames[idx]
        floor = fft_floor_s(f.height, f.width)
        print(f"{name}: {label}{' (--quick: smaller)' if args.quick else ''}: {f.width}x{f.height}, blur "
              f"{blur:.1f} px; FFT floor {floor * 1e3:.2f} ms; target {target:g} s = {target / floor:.0f}x floor",
              flush=True)
        best = None
        for _ in range(args.repeat):
            res = run_once(s, idx, helpers, variant_config(args))
            if best is None or res[1] < best[1]:
                best = res
        _print_result(f"best of {args.repeat}", *best, floor, s, idx, None if args.quick else target)
        if args.memory:
            peak, rss = peak_memory(s, idx, helpers, variant_config(args))
            print(f"    memory: tracemalloc peak {peak / 2**30:.2f} GiB above inputs; process peak RSS "
                  f"{rss / 2**30:.2f} GiB (includes the simulation)", flush=True)


def blur_table(args):
    w, h = map(int, args.size.split("x"))
    floor = fft_floor_s(h, w)
    print(f"time vs blur, {w}x{h} single frame (helpers 0), FFT floor {floor * 1e3:.2f} ms")
    print(f"{'blur px':>8s} {'tiles':>8s} {'clip %':>6s} {'deconv s':>9s} {'x floor':>8s} {'total s':>8s} {'x floor':>8s} "
          f"{'CPU s':>7s} {'PSNR':>6s}")
    for n, b in enumerate(args.blurs):
        s, idx, blur = blur_case(w, h, b, 0)
        s, refs = brightened(s, args.gain) if args.gain != 1 else (s, s.truth.latent)
        if n == 0:
            run_once(s, idx, 0)          # warm-up (first calls: imports, GL context)
        r, wall, cpu = run_once(s, idx, 0, variant_config(args))
        ref = refs[s.frames[idx].sequence]
        d = r.timings_s["deconv_main"]
        print(f"{blur:8.1f} {str(r.kernels.grid.shape):>8s} {100 * clipped_fraction(s.frames[idx]):6.2f} {d:9.3f} "
              f"{d / floor:8.0f} {wall:8.3f} {wall / floor:8.0f} {cpu:7.2f} {psnr(r.image, ref):6.2f}", flush=True)


def pixel_table(args):
    print(f"time vs pixels, single frame (helpers 0), blur ~{args.blur:g} px at 1920 px width "
          f"(scaled with the width), 4:3, height a multiple of 48")
    print(f"{'size':>10s} {'MP':>5s} {'blur px':>8s} {'tiles':>8s} {'clip %':>6s} {'floor ms':>9s} {'deconv s':>9s} "
          f"{'x floor':>8s} {'total s':>8s} {'x floor':>8s} {'CPU s':>7s}")
    for n, mp in enumerate(args.mp):
        h = max(int(round(np.sqrt(mp * 1e6 * 3 / 4) / 48)) * 48, 48)    # 12 MP: 4032x3024
        w = h * 4 // 3
        s, idx, blur = blur_case(w, h, args.blur * w / 1920, 0)
        if args.gain != 1:
            s, _ = brightened(s, args.gain)
        floor = fft_floor_s(h, w)
        if n == 0:
            run_once(s, idx, 0)          # warm-up
        r, wall, cpu = run_once(s, idx, 0, variant_config(args))
        d = r.timings_s["deconv_main"]
        print(f"{w}x{h:<5d} {w * h / 1e6:5.1f} {blur:8.1f} {str(r.kernels.grid.shape):>8s} "
              f"{100 * clipped_fraction(s.frames[idx]):6.2f} {floor * 1e3:9.2f} "
              f"{d:9.3f} {d / floor:8.0f} {wall:8.3f} {wall / floor:8.0f} {cpu:7.2f}", flush=True)


def reference_config() -> PipelineConfig:
    """The pipeline as it was before issue 18 (the tile solver's reference settings): no
    warm start, every tile of a frame with clipped pixels saturated, the helpers' too
    (``per_tile=False``, ``helpers=True``) and with all their alternations in the warm-started
    multi-frame solve (``warm_inner_iters=None``), the MM I-step at the image border too."""
    base = PipelineConfig()
    old = dict(warm_start_betas=0, margin_in_overlap=False, border_i_step="mm")
    return replace(base, deconv=replace(base.deconv, **old), helper_deconv=replace(base.helper_deconv, **old),
                   saturation=replace(base.saturation, per_tile=False, helpers=True, warm_inner_iters=None))


def variant_config(args) -> PipelineConfig:
    """Today's defaults with the options of the command line (``--margin-in-overlap``,
    ``--helpers-saturated``, ``--border-i-step``, ``--helper-border-i-step``)."""
    new = PipelineConfig()
    if getattr(args, "margin_in_overlap", False):
        new = replace(new, deconv=replace(new.deconv, margin_in_overlap=True),
                      helper_deconv=replace(new.helper_deconv, margin_in_overlap=True))
    if getattr(args, "helpers_saturated", False):
        new = replace(new, saturation=replace(new.saturation, helpers=True))
    if getattr(args, "border_i_step", ""):
        new = replace(new, deconv=replace(new.deconv, border_i_step=args.border_i_step))
    if getattr(args, "sat_warm_iters", None) is not None:
        new = replace(new, saturation=replace(new.saturation, warm_inner_iters=args.sat_warm_iters or None))
    if getattr(args, "cg_iters", None) is not None:
        new = replace(new, deconv=replace(new.deconv, cg_iters=args.cg_iters))
    if getattr(args, "border_reach", None) is not None:
        new = replace(new, deconv=replace(new.deconv, border_reach=args.border_reach if args.border_reach >= 0 else None))
    if getattr(args, "border_min_radius", None) is not None:
        new = replace(new, deconv=replace(new.deconv, border_min_radius_px=args.border_min_radius))
    if getattr(args, "helper_border_i_step", "") and new.helper_deconv is not None:
        new = replace(new, helper_deconv=replace(new.helper_deconv, border_i_step=args.helper_border_i_step))
    return new


def brightened(session, gain: float):
    """The session with every frame's display values × ``gain`` (clipped at 255) and the
    brightened truth as a comparison reference: ``(session, {sequence: reference})``."""
    def up(img):
        return np.clip(np.asarray(img, np.float32) * gain, 0, 255).astype(np.uint8)
    frames = [replace(f, image=up(f.image)) for f in session.frames]
    return replace(session, frames=frames), {k: up(v) for k, v in session.truth.latent.items()}


def compare(args):
    """Today's defaults against :func:`reference_config` on the same sessions, same run:
    PSNR (final, single) difference and CPU/wall time ratios, per session and the mean."""
    from bench_pipeline import sessions
    data = [(n, replace(s, gyro=s.truth.gyro), i) for n, s, i in sessions(args.sessions, 720, 480)]
    if args.only:
        s, idx, _ = CASES[args.only][1](args.quick)
        data.append((args.only + (" (quick)" if args.quick else ""), s, idx))
    print(f"{'session':28s} {'ref dB':>7s} {'new dB':>7s} {'diff':>6s} {'1-frame':>7s} {'ref cpu':>7s} {'new cpu':>7s} "
          f"{'ratio':>6s} {'ref wall':>8s} {'new wall':>8s}")
    rows = []
    for name, s, idx in data:
        ref_img = s.truth.latent[s.frames[idx].sequence]
        if args.gain != 1:
            s, refs = brightened(s, args.gain)
            ref_img = refs[s.frames[idx].sequence]
        out = {}
        new = variant_config(args)
        base = PipelineConfig() if args.against == "defaults" else reference_config()
        if args.against == "mm":
            base = replace(new, deconv=replace(new.deconv, border_i_step="mm"),
                           helper_deconv=None if new.helper_deconv is None else replace(new.helper_deconv, border_i_step="mm"))
        for label, cfg in (("ref", base), ("new", new)):
            r, wall, cpu = run_once(s, idx, cfg.helpers, cfg)
            out[label] = (psnr(r.image, ref_img), psnr(r.single_image, ref_img), cpu, wall)
        (pr, sr, cr, wr), (pn, sn, cn, wn) = out["ref"], out["new"]
        rows.append((pn - pr, sn - sr, cn / cr, wn / wr))
        print(f"{name:28s} {pr:7.3f} {pn:7.3f} {pn - pr:+6.3f} {sn - sr:+7.3f} {cr:7.2f} {cn:7.2f} {cn / cr:6.2f} "
              f"{wr:8.2f} {wn:8.2f}", flush=True)
    m = np.mean(rows, axis=0)
    print(f"mean: final {m[0]:+.3f} dB, single {m[1]:+.3f} dB, CPU time new/ref {m[2]:.2f}, wall new/ref {m[3]:.2f}")


def sessions_mode(args):
    """Today's defaults on the standard 720×480 sessions (truth gyro and calibration, 4
    helpers), ``--gain`` as in ``compare``: per-session PSNR and CPU seconds, to compare two
    trees (run this in each) where no setting switches between them."""
    from bench_pipeline import sessions
    rows = []
    for name, s, idx in sessions(args.sessions, 720, 480):
        s = replace(s, gyro=s.truth.gyro)
        s, refs = brightened(s, args.gain) if args.gain != 1 else (s, s.truth.latent)
        ref = refs[s.frames[idx].sequence]
        r, wall, cpu = run_once(s, idx, PipelineConfig().helpers, variant_config(args))
        rows.append((psnr(r.single_image, ref), psnr(r.image, ref), cpu))
        print(f"{name:28s} single {rows[-1][0]:.3f} final {rows[-1][1]:.3f} dB; CPU {cpu:.2f} s, wall {wall:.2f} s "
              f"(multiframe {r.timings_s.get('multiframe', 0.0):.2f}); clipped {100 * clipped_fraction(s.frames[idx]):.2f} %",
              flush=True)
    m = np.mean(rows, axis=0)
    print(f"mean: single {m[0]:.3f} dB, final {m[1]:.3f} dB, CPU {m[2]:.2f} s")


def _main_solve_inputs(session, idx, config: PipelineConfig, calibration=None):
    """The arguments of the pipeline's first ``deconvolve_tiles`` call (the main frame's
    single-frame solve) for ``session`` frame ``idx`` without helpers: ``(args, kwargs)``."""
    import phonedeblur.pipeline as pl
    from phonedeblur.errors import Cancelled
    calls = []
    solve = pl.deconvolve_tiles

    def capture(*a, **k):
        calls.append((a, {key: v for key, v in k.items() if key != "job"}))
        raise Cancelled("captured")          # stop the pipeline after the main frame's solve inputs

    pl.deconvolve_tiles = capture
    try:
        deblur_frame(session, idx, replace(config, helpers=0), calibration=calibration)
    except Cancelled:
        pass
    finally:
        pl.deconvolve_tiles = solve
    return calls[0]


SYNTHETIC_SCENES = ("coffee", "camera", "astronaut", "chelsea", "rocket")


def synthetic_case(seed: int, size: int = 320, kernel_px: int = 25, sigma: float = 0.01):
    """A uniform blur without tiles in the model: ``(truth, observation, kernel)``, grey, linear.

    Scene ``SYNTHETIC_SCENES[seed % 5]`` (``phonedeblur.simulate.make_canvas``) blurred by a
    random smooth motion path spanning ``kernel_px`` (seeded), ``'valid'`` convolution of a
    larger canvas (the frame's border has real content beyond it, as in a camera), Gaussian
    noise ``sigma``, quantised to 8 bits through γ 2.2. The same construction as
    ``tests/test_deconv.py``'s ``physical_case``."""
    from scipy.signal import fftconvolve

    from phonedeblur.simulate import make_canvas
    rng = np.random.default_rng(seed)
    n = 300
    vel = np.cumsum(rng.normal(size=(n, 2)), 0) * 0.05 + rng.normal(size=2)
    path = np.cumsum(vel, 0)
    path -= 0.5 * (path.max(0) + path.min(0))
    path *= (kernel_px - 1) / max((path.max(0) - path.min(0)).max(), 1e-9)
    r = int(np.ceil(np.abs(path).max())) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1))
    for dx, dy in path:
        ix, iy = int(np.floor(dx)), int(np.floor(dy))
        fx, fy = dx - ix, dy - iy
        k[r + iy:r + iy + 2, r + ix:r + ix + 2] += np.outer([1 - fy, fy], [1 - fx, fx])
    k = (k / k.sum()).astype(np.float32)
    resp = GammaResponse(2.2)
    R = 24
    canvas = make_canvas(SYNTHETIC_SCENES[seed % len(SYNTHETIC_SCENES)], size + 2 * R, size + 2 * R, resp).mean(axis=2)
    src = canvas[R - r:R + size + r, R - r:R + size + r]
    noisy = fftconvolve(src, k, mode="valid") + rng.normal(scale=sigma, size=(size, size))
    obs = resp.to_linear(resp.to_display_u8(noisy.astype(np.float32)))
    return canvas[R:R + size, R:R + size].astype(np.float32), obs, k


def seams(args):
    from phonedeblur.deconv import DeconvConfig, deconvolve_tiles
    from phonedeblur.tiles import TileGrid, overlap_disagreement
    if args.synthetic:
        for seed in range(args.synthetic):
            truth, obs, k = synthetic_case(seed)
            n = obs.shape[0]
            grid = TileGrid.uniform(n, n, 4, 4, overlap_px=16)
            print(f"synthetic seed {seed} ({SYNTHETIC_SCENES[seed % 5]}): {n}x{n}, uniform {k.shape[0]}x{k.shape[1]} "
                  f"kernel in 4x4 tiles")
            _seam_table(args, obs, grid, [[k] * 4 for _ in range(4)], DeconvConfig(border_min_radius_px=12),
                        dict(noise_std=0.01), truth, linear_ref=True)
        return
    ref = None
    if args.mcap:
        from phonedeblur.recording import read_session
        s, _ = read_session(args.mcap)
        (B, grid, kernels, cfg), kw = _main_solve_inputs(s, args.frame, PipelineConfig(sync_mode="recording"))
        label = f"{args.mcap} frame {args.frame}"
    else:
        name = args.only or "1080p"
        s, idx, blur = CASES[name][1](args.quick)
        (B, grid, kernels, cfg), kw = _main_solve_inputs(s, idx, PipelineConfig(), s.truth.calibration)
        ref = s.truth.latent[s.frames[idx].sequence]
        label = f"{name}{' (quick)' if args.quick else ''}, blur {blur:.1f} px"
    _seam_table(args, B, grid, kernels, cfg, kw, ref)


def tile_overhead(grid, kernels, cfg) -> tuple[float, float, float]:
    """Pixels the tile solver processes per frame pixel: the tiles' extents (core + blending
    overlap), their solve regions (+ the kernel radius + ``pad_px`` data margin, clipped to
    the frame) and their periodic FFT domains (+ the unobserved band, rounded up to a fast
    length), each summed over the tiles and divided by the frame's pixels."""
    from phonedeblur.tiles import tile_region
    ext = reg = dom = 0
    ny, nx = grid.shape
    for i in range(ny):
        for j in range(nx):
            ry, rx = kernels[i][j].shape[0] // 2 + cfg.pad_px, kernels[i][j].shape[1] // 2 + cfg.pad_px
            (ys, xs), _ = tile_region(grid, i, j, (ry, rx))
            e = grid.extent(i, j)
            h, w = ys.stop - ys.start, xs.stop - xs.start
            ext += (e[0].stop - e[0].start) * (e[1].stop - e[1].start)
            reg += h * w
            dom += sfft.next_fast_len(h + 2 * ry, real=True) * sfft.next_fast_len(w + 2 * rx, real=True)
    n = grid.height * grid.width
    return ext / n, reg / n, dom / n


def _seam_table(args, B, grid, kernels, cfg, kw, ref, linear_ref=False):
    from phonedeblur.deconv import deconvolve_tiles
    from phonedeblur.tiles import overlap_disagreement
    mask = kw.get("data_mask")
    observed = None if mask is None else (np.asarray(mask) >= 1).astype(np.float64)
    resp = GammaResponse(2.2)
    disp = lambda x: resp.to_display(np.clip(x, 0, None)) * 255
    if not linear_ref:
        print(f"{label}: {B.shape[1]}x{B.shape[0]}, tiles {grid.shape}, kernel half-extents "
              f"{min(max(k.shape) // 2 for r in kernels for k in r)}-{max(max(k.shape) // 2 for r in kernels for k in r)} px, "
              f"unobserved {0 if observed is None else 100 * (1 - observed.mean()):.2f} % of pixels")
        e, r, d = tile_overhead(grid, kernels, cfg)
        print(f"pixels solved per frame pixel: tile extents {e:.2f}, solve regions {r:.2f}, FFT domains {d:.2f}")
    reach = 0.5 if args.border_reach is None else args.border_reach
    variants = [("mm everywhere", replace(cfg, border_i_step="mm"))]
    for n in args.cg_steps:
        variants.append((f"cg border x{n}, whole tiles", replace(cfg, border_i_step="cg", border_reach=None, cg_iters=n)))
    variants.append((f"cg border x{cfg.cg_iters}, reach {reach:g}", replace(cfg, border_i_step="cg", border_reach=reach)))
    print(f"{'variant':26s} {'seam all':>8s} {'observed':>8s} {'unobs.':>8s} {'cg|mm':>6s} {'cg|cg':>6s} {'max':>6s} "
          f"{'CPU s':>6s}" + ("  PSNR" if ref is not None else ""))
    rows, kinds = [], None
    for name, c in variants:
        st = {}
        t = time.process_time()
        out = deconvolve_tiles(B, grid, kernels, c, **kw, stats=st)
        cpu = time.process_time() - t
        pairs = [np.r_[a.ravel(), b.ravel()] for a, b in
                 (overlap_disagreement(st["tiles"], grid, weight=w, transform=disp)
                  for w in (None, observed, None if observed is None else 1 - observed))]
        if ref is None:
            score = None
        elif linear_ref:              # the synthetic case: PSNR of the linear image, [0, 1]
            score = float(10 * np.log10(1 / np.mean((np.clip(out, 0, 1) - np.clip(ref, 0, 1)) ** 2)))
        else:
            score = psnr(resp.to_display_u8(out), ref)
        rows.append((name, pairs, cpu, score))
        if kinds is None and c.border_reach is None and c.border_i_step == "cg":
            # pair classes by the border rule: a CG tile against an MM one, or two CG tiles
            tk = st["settings"] == "cg"
            ny, nx = grid.shape
            a = np.r_[[(tk[i, j], tk[i + 1, j]) for i in range(ny - 1) for j in range(nx)],
                      [(tk[i, j], tk[i, j + 1]) for i in range(ny) for j in range(nx - 1)]].reshape(-1, 2)
            kinds = (a[:, 0] != a[:, 1], a[:, 0] & a[:, 1])
    for name, pairs, cpu, p_ in rows:
        sel = lambda m: float(np.mean(pairs[0][m])) if m.any() else float("nan")
        unobs = float(np.nanmean(pairs[2])) if observed is not None and np.isfinite(pairs[2]).any() else float("nan")
        line = (f"{name:26s} {np.mean(pairs[0]):8.3f} {np.nanmean(pairs[1]):8.3f} {unobs:8.3f} {sel(kinds[0]):6.2f} "
                f"{sel(kinds[1]):6.2f} {np.max(pairs[0]):6.2f} {cpu:6.2f}")
        print(line + ("" if p_ is None else f"  {p_:.3f}"), flush=True)


def select_tiles(args):
    """How many of the penalty's tiles ``"select"`` solves (those its fallback weight
    reaches), per standard 720×480 session (truth calibration and gyro, 4 helpers)."""
    import phonedeblur.pipeline as pl
    from bench_pipeline import sessions
    counts = []
    solve = pl.deconvolve_tiles

    def spy(*a, **kw):
        if "only" in kw:
            counts.append((int(np.sum(kw["only"])), int(np.size(kw["only"]))))
        return solve(*a, **kw)

    pl.deconvolve_tiles = spy
    try:
        for name, s, idx in sessions(args.sessions, 720, 480):
            s = replace(s, gyro=s.truth.gyro)
            r, wall, cpu = run_once(s, idx, PipelineConfig().helpers)
            n, total = counts[-1] if counts else (0, 0)
            print(f"{name:28s} penalty tiles solved {n} of {total}; joint fraction {r.joint_fraction:.3f}; "
                  f"multiframe {r.timings_s.get('multiframe', 0.0):.2f} s, CPU {cpu:.2f} s", flush=True)
    finally:
        pl.deconvolve_tiles = solve


def profile(args):
    label, make, helpers, _ = CASES[args.only or "720"]
    s, idx, blur = make(args.quick)
    run_once(s, idx, helpers)          # warm-up (imports, GL context)
    pr = cProfile.Profile()
    pr.enable()
    one = dict(tile_threads=1, workers=1)
    r, wall, _ = run_once(s, idx, helpers, PipelineConfig(deconv=replace(PipelineConfig().deconv, **one),
                                                          helper_deconv=replace(HELPER_DECONV, **one)))
    pr.disable()
    print(f"{label}: {wall:.3f} s single-threaded tiles under cProfile, stages "
          + " ".join(f"{k}={v:.3f}" for k, v in r.timings_s.items()))
    pstats.Stats(pr).sort_stats("tottime").print_stats(args.top)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["targets", "blur", "pixels", "profile", "compare", "sessions", "seams", "select-tiles"])
    p.add_argument("--quick", action="store_true", help="smaller cases (a smoke run, not the targets)")
    p.add_argument("--only", default="", choices=["", *CASES], help="targets/profile: one case")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--memory", action="store_true", help="targets: also a tracemalloc pass")
    p.add_argument("--size", default="1280x720", help="blur: frame size")
    p.add_argument("--blurs", type=float, nargs="+", default=[5, 10, 20, 40, 80])
    p.add_argument("--blur", type=float, default=30.0, help="pixels: blur at 1920 px width")
    p.add_argument("--mp", type=float, nargs="+", default=[0.3, 1, 2, 5, 12])
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--sessions", type=int, default=4, help="compare: standard 720x480 sessions")
    p.add_argument("--gain", type=float, default=1.0,
                   help="compare/blur/pixels: frames' display values x gain (clipped): > 1 makes clipped "
                        "highlights, e.g. 0.8 removes them (the saturation path's cost apart)")
    p.add_argument("--margin-in-overlap", action="store_true",
                   help="compare: the defaults with DeconvConfig.margin_in_overlap=True")
    p.add_argument("--helpers-saturated", action="store_true",
                   help="compare: the defaults with SaturationConfig.helpers=True (the behaviour before)")
    p.add_argument("--border-i-step", default="", choices=["", "mm", "cg"],
                   help="targets/compare/sessions: the defaults with PipelineConfig.deconv.border_i_step set to this")
    p.add_argument("--border-min-radius", type=int, default=None,
                   help="targets/compare/sessions/blur/pixels: PipelineConfig.deconv.border_min_radius_px")
    p.add_argument("--sat-warm-iters", type=int, default=None,
                   help="as --border-min-radius: PipelineConfig.saturation.warm_inner_iters (0: None)")
    p.add_argument("--border-reach", type=float, default=None,
                   help="PipelineConfig.deconv.border_reach (a negative value: None, the CG over whole border tiles)")
    p.add_argument("--mcap", default="", help="seams: a recording (its own calibration)")
    p.add_argument("--frame", type=int, default=15, help="seams: the recording's main frame")
    p.add_argument("--synthetic", type=int, default=0, help="seams: this many synthetic uniform-blur cases instead")
    p.add_argument("--cg-steps", type=int, nargs="+", default=[1], help="seams: CG steps per β of the CG variants")
    p.add_argument("--cg-iters", type=int, default=None, help="as --border-min-radius: PipelineConfig.deconv.cg_iters")
    p.add_argument("--helper-border-i-step", default="", choices=["", "mm", "cg"],
                   help="targets/compare/sessions: the defaults with PipelineConfig.helper_deconv.border_i_step set to this")
    p.add_argument("--against", default="reference", choices=["reference", "defaults", "mm"],
                   help="compare: the baseline, reference_config() (before issue 18), today's defaults, or "
                        "'mm': the compared settings with border_i_step='mm' (main and helper deconvolution)")
    args = p.parse_args()
    if args.quick and args.mode == "blur" and args.size == "1280x720":
        args.size = "480x320"
    if args.quick and args.mode == "pixels":
        args.mp = [m for m in args.mp if m <= 1] or [0.3]
    {"targets": targets, "blur": blur_table, "pixels": pixel_table, "profile": profile,
     "compare": compare, "sessions": sessions_mode, "seams": seams,
     "select-tiles": select_tiles}[args.mode](args)


if __name__ == "__main__":
    main()
