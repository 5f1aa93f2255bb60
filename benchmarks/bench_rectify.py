"""Benchmark: rolling-shutter rectification, GL (moderngl/EGL) vs CPU (fixed point + cv2.remap).

Per frame size (720×480 and 1920×1080 by default) it simulates a few strongly skewed frames,
then times, interleaved repetition by repetition so both backends see the same machine
load, the steady-state cost of one frame (upload, warp, float32 readback for GL; inverse
map and remap for CPU), and prints the ratio CPU/GL (> 1: GL is faster). The one-off GL
set-up (context, shaders, mesh for the size) is reported separately, as is the agreement
of the two outputs.

    python benchmarks/bench_rectify.py            # 720x480 and 1080p
    python benchmarks/bench_rectify.py --quick    # fewer repetitions
    python benchmarks/bench_rectify.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace

import numpy as np

from phonedeblur.motion import orientation_track
from phonedeblur.rolling_shutter import GLRectifier, cpu, geometry, rectify_frame
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

SIZES = {"720x480": (720, 480, 700.0), "1080p": (1920, 1080, 1500.0)}


def bench_size(name, reps, gl, frames_n=3):
    W, H, focal = SIZES[name]
    cfg = replace(SimConfig(), width=W, height=H, focal_px=focal, n_frames=frames_n, exposure_ns=1_000_000,
                  readout_ns=30_000_000, noise_std=0.002, shake=ShakeConfig(shake_scale=4.0))
    session, _ = simulate_session("astronaut", cfg, rng=1)
    c = session.truth.calibration
    track = orientation_track(session.truth.gyro, c, session.device.R_cam_imu)
    K = session.camera_for(c).K
    frames = session.frames

    t0 = time.perf_counter()
    gl_first, _ = gl.rectify(frames[0].image, track, K, frames[0], readout_ns=c.readout_ns)
    setup_s = time.perf_counter() - t0

    t_gl, t_cpu, t_map = [], [], []
    for r in range(reps):
        f = frames[r % len(frames)]
        t0 = time.perf_counter()
        og, vg = gl.rectify(f.image, track, K, f, readout_ns=c.readout_ns)
        t_gl.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        warp = geometry.row_warp(track, K, f, cpu.table_rows(H), readout_ns=c.readout_ns,
                                 t_ref_ns=f.mid_exposure_ns(c.readout_ns))
        mu, mv, valid = cpu.inverse_map(warp)
        t1 = time.perf_counter()
        oc = cpu.remap(f.image, mu, mv, valid)
        t_cpu.append(time.perf_counter() - t0)
        t_map.append(t1 - t0)
    both = vg & valid
    d = np.abs(og - oc)[both]
    check = rectify_frame(f.image, track, K, f, readout_ns=c.readout_ns, backend="cpu")[0]
    assert np.array_equal(check, oc)
    gl_s, cpu_s = float(np.median(t_gl)), float(np.median(t_cpu))
    return {"size": name, "width": W, "height": H, "reps": reps,
            "gl_ms": 1e3 * gl_s, "cpu_ms": 1e3 * cpu_s, "cpu_inverse_map_ms": 1e3 * float(np.median(t_map)),
            "cpu_over_gl": cpu_s / gl_s, "gl_first_call_ms": 1e3 * setup_s,
            "gl_vs_cpu_mean_abs_255": float(d.mean()), "gl_vs_cpu_p99_255": float(np.percentile(d, 99))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--reps", type=int, default=None, help="repetitions per size (default 9, --quick 3)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    reps = args.reps or (3 if args.quick else 9)
    gl = GLRectifier()
    t0 = time.perf_counter()
    renderer = gl.renderer  # creates the context
    ctx_s = time.perf_counter() - t0
    rows = [bench_size(n, reps, gl) for n in args.sizes]
    gl.release()
    info = {"renderer": renderer, "context_create_ms": 1e3 * ctx_s, "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "results": rows}
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"GL renderer: {renderer} (context {info['context_create_ms']:.0f} ms); {os.cpu_count()} CPUs")
    print(f"{'size':>8} {'GL ms':>8} {'CPU ms':>8} {'(map ms)':>9} {'CPU/GL':>7} {'GL 1st ms':>10} "
          f"{'|GL-CPU| mean':>14} {'p99':>6}  (/255, interior)")
    for r in rows:
        print(f"{r['size']:>8} {r['gl_ms']:8.1f} {r['cpu_ms']:8.1f} {r['cpu_inverse_map_ms']:9.1f} "
              f"{r['cpu_over_gl']:7.2f} {r['gl_first_call_ms']:10.1f} {r['gl_vs_cpu_mean_abs_255']:14.4f} "
              f"{r['gl_vs_cpu_p99_255']:6.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
