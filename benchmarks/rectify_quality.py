"""Quality figures of rolling-shutter rectification against simulator ground truth.

Strong rolling shutter, negligible blur (exposure 1 ms, readout 30 ms, hand shake × 4,
720×480 and 1080p): PSNR of the rectified frame against the global-shutter latent on
the valid interior, next to the unrectified frame's (the baseline); mesh exactness of
the GL warp (interpolated source position vs the fixed-point inverse) for several mesh
spacings; GL vs CPU pixel differences.

    python benchmarks/rectify_quality.py
"""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
from scipy.ndimage import binary_erosion

from phonedeblur.motion import orientation_track
from phonedeblur.rolling_shutter import GLRectifier, cpu, geometry, rectify_frame
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session


def psnr(a, b, m):
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[m]
    return 10 * np.log10(255.0**2 / np.mean(d**2))


def main() -> int:
    base = replace(SimConfig(), exposure_ns=1_000_000, readout_ns=30_000_000, noise_std=0.002,
                   jpeg_quality=98, shake=ShakeConfig(shake_scale=4.0))
    cases = [("astronaut 720x480", replace(base, n_frames=3), "astronaut"),
             ("checker 720x480", replace(base, n_frames=3), "checker"),
             ("astronaut 1080p", replace(base, width=1920, height=1080, focal_px=1500.0, n_frames=1), "astronaut")]
    print(f"{'case':>18} {'frame':>5} {'max skew px':>11} {'PSNR raw':>9} {'PSNR CPU':>9} {'PSNR GL':>8} "
          f"{'|GL-CPU| mean/p99 (/255)':>25}")
    with GLRectifier() as gl:
        for name, cfg, scene in cases:
            s, _ = simulate_session(scene, cfg, rng=3)
            c = s.truth.calibration
            track = orientation_track(s.truth.gyro, c, s.device.R_cam_imu)
            K = s.camera_for(c).K
            for f in s.frames:
                warp = geometry.row_warp(track, K, f, cpu.table_rows(f.height), readout_ns=c.readout_ns,
                                         t_ref_ns=f.mid_exposure_ns(c.readout_ns))
                mu, mv, _ = cpu.inverse_map(warp)
                oc, vc = rectify_frame(f.image, track, K, f, readout_ns=c.readout_ns, backend="cpu")
                og, vg = rectify_frame(f.image, track, K, f, readout_ns=c.readout_ns, backend="gl", rectifier=gl)
                m = binary_erosion(vc & vg, iterations=2)
                lat = s.truth.latent[f.sequence]
                skew = np.hypot(mu - np.arange(f.width), mv - np.arange(f.height)[:, None])[vc].max()
                d = np.abs(oc - og)[m]
                print(f"{name:>18} {f.sequence:>5} {skew:11.1f} {psnr(f.image, lat, m):9.2f} {psnr(oc, lat, m):9.2f} "
                      f"{psnr(og, lat, m):8.2f} {d.mean():12.4f} / {np.percentile(d, 99):.4f}")
            # mesh exactness for several spacings, on the last frame
            print(f"{'':>18} mesh (cols x rows px): max |GL source - CPU source| px")
            for cs, rs_ in ((8, 2), (16, 4), (32, 8), (64, 16)):
                g = GLRectifier(col_step_px=cs, row_step_px=rs_)
                g._ctx, g._prog = gl.ctx, gl._prog  # share the context for this measurement
                gu, gv, gval = g.source_map(g.warp_for(track, K, f, readout_ns=c.readout_ns,
                                                       t_ref_ns=f.mid_exposure_ns(c.readout_ns)))
                both = gval & vc
                err = np.hypot(gu - mu, gv - mv)[both]
                print(f"{'':>18}   {cs:>3} x {rs_:<3}: max {err.max():.4f}, p99 {np.percentile(err, 99):.4f}")
                for key in list(g._meshes):
                    g._drop_mesh(key)
    return 0


if __name__ == "__main__":
    sys.exit(main())
