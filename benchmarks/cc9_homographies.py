"""Feature, gyro and upstream homographies on the real CC9 frames (lhaippp/gyro-video-stabilization).

Data: ``shared/data/real/lhaippp_cc9_gyro_video/`` (see its README): 103 consecutive
800x600 frames ``RE_frame-99 … 201``, ``framestamp.txt`` (s), ``gyro.txt``
(``wx,wy,wz,t``, rad/s, s), ``gyro_dump.txt`` (per-frame exposure) and
``gyro_homo_h33_source.npy``, the upstream gyro homographies: ``(101, 10, 9)``, for
``i = 0..100`` the homography (10 row bands) that upstream's ``gyro_aglinment.py`` feeds to
``cv2.warpPerspective`` to carry ``RE_frame-(100+i)`` onto ``RE_frame-(101+i)``, i.e. it
maps pixels of frame ``100+i`` to pixels of frame ``101+i`` — the same direction as our
``Alignment.H`` with helper = frame ``n``, main = frame ``n+1``. Upstream computes band
``b`` from the gyro between ``framestamp[n-1] + b·T/10`` and ``framestamp[n] + b·T/10``
(0-based lines; ``T`` = 33.312 ms), i.e. it takes ``RE_frame-n`` to be line ``n`` (1-based).

What this script does. Frames, frame times, gyro and intrinsics come from the shared
importer (``phonedeblur.importers``, format ``cc9``) when it exists, else (or with
``--raw``) from the raw files, parsed here minimally (frame n ↔ line n of
``framestamp.txt``, exposure from the dump, upstream intrinsics and readout).

1. Feature homographies (ORB, no gyro involved) for the 102 consecutive pairs.
2. The IMU→camera rotation (the 24 axis permutations with signs) and the clock offset
   ``td`` that make our gyro homographies (:func:`phonedeblur.align.gyro_homography`)
   agree best with the feature ones at the image centre: the sync this data set needs,
   by brute force, checked against the importer's axis map.
3. Differences (:func:`phonedeblur.align.corner_error_px`, mean over the four corners,
   px; and the distance of the images of the centre) between features, our gyro, and
   upstream (band 5, the band holding the centre row, and each band), plus the full
   :func:`align_pair` decision per pair.

Run: ``python benchmarks/cc9_homographies.py [--data DIR] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from phonedeblur import align as A
from phonedeblur.model import Calibration, GyroSeries
from phonedeblur.motion import orientation_track
from phonedeblur.sync.coarse import signed_permutations

#: Default ``--data``: ``../shared/data/real`` beside the repository root (the team's shared
#: folder), else ``shared/data/real`` inside it.
_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = next((p / "lhaippp_cc9_gyro_video" for p in (_ROOT.parent / "shared" / "data" / "real",
                                                           _ROOT / "shared" / "data" / "real") if p.is_dir()),
                    _ROOT.parent / "shared" / "data" / "real" / "lhaippp_cc9_gyro_video")

#: Upstream intrinsics at 800x600 (README; upstream's K also has a skew of -0.6974 px).
K_CC9 = np.array([[573.8534, 0.0, 406.0101], [0.0, 575.0448, 309.0112], [0.0, 0.0, 1.0]])
#: Upstream's assumed readout time (the frame period; an assumption, not a measurement).
READOUT_NS = 33_312_000
FIRST, LAST = 99, 201

log = logging.getLogger("cc9")


# --------------------------------------------------------------------------- loading
@dataclass
class Cc9:
    """What this comparison needs: grey frames and reference times by frame number n."""

    frames: dict          # n → (600, 800) uint8
    ref_ns: dict          # n → reference time (mid-exposure, centre row), camera clock, ns
    gyro: GyroSeries      # IMU frame, gyro clock
    K: np.ndarray
    R_given: np.ndarray | None  # the importer's R_cam_imu, None when parsed here
    source: str


def load_importer(data: Path) -> Cc9 | None:
    """The shared importer (``phonedeblur.importers``, format ``cc9``), if present."""
    try:
        from phonedeblur.importers import import_recording
    except ImportError:
        return None
    s = import_recording(data, "cc9")
    frames = {f.sequence: A.to_gray_u8(f.image, f"frame {f.sequence}") for f in s.frames}
    ref = {f.sequence: f.mid_exposure_ns() for f in s.frames}
    return Cc9(frames, ref, s.gyro, s.camera.K, s.device.R_cam_imu, "phonedeblur.importers (cc9)")


def load_raw(data: Path) -> Cc9:
    """Parse the raw files: frame n ↔ line n of framestamp.txt (1-based), exposure from the dump."""
    frames = {}
    for n in range(FIRST, LAST + 1):
        p = data / "frames" / f"RE_frame-{n}.jpg"
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SystemExit(f"cannot read {p}")
        frames[n] = img
    stamps_ns = np.round(np.loadtxt(data / "framestamp.txt", dtype=np.float64) * 1e9).astype(np.int64)
    g = np.loadtxt(data / "gyro.txt", delimiter=",", dtype=np.float64)
    t_ns = np.round(g[:, 3] * 1e9).astype(np.int64)
    keep = np.concatenate([[True], np.diff(t_ns) > 0])  # drop repeated time stamps
    if not keep.all():
        log.info("gyro.txt: dropped %d samples with non-increasing time", int((~keep).sum()))
    gyro = GyroSeries(t_ns[keep], g[keep, :3])
    exposure = {}
    pat = re.compile(r"SOF\s+(\d+),\s*frameNum\s*:(\d+)\s+exp time\s+([0-9.eE+-]+)")
    with open(data / "gyro_dump.txt", encoding="ascii", errors="replace") as fh:
        for line in fh:
            m = pat.match(line)
            if m:
                exposure[int(m.group(2))] = int(round(float(m.group(3)) * 1e9))
    ref = {n: int(stamps_ns[n - 1]) + READOUT_NS // 2 + exposure.get(n, 5_300_000) // 2 for n in frames}
    return Cc9(frames, ref, gyro, K_CC9, None, "raw files parsed by this script")


def make_track(gyro, R_cam_imu, K):
    """Orientation track with td = 0 (query it at ``t_cam + td`` for another offset)."""
    return orientation_track(gyro, Calibration(td_ns=0, focal_px=float(K[0, 0]), source="assumed"), R_cam_imu)


def gyro_Hs(track, td_ns, ref_ns, pairs, K):
    """Our gyro homographies (helper → main) for ``pairs`` with clock offset ``td_ns``."""
    R = track.matrix_at
    return [A.gyro_homography(K, R(float(ref_ns[m] + td_ns)), R(float(ref_ns[h] + td_ns))) for h, m in pairs]


def rotation_only_fit(H, K, width, height):
    """The pure-rotation homography ``K R K⁻¹`` closest to ``H`` on a 9x7 grid of pixels."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    uu, vv = np.meshgrid(np.linspace(0, width - 1, 9), np.linspace(0, height - 1, 7))
    grid = np.stack([uu.ravel(), vv.ravel()], axis=1)
    target = A.apply_homography(H, grid)
    Kinv = np.linalg.inv(K)

    def res(rv):
        return (A.apply_homography(K @ Rotation.from_rotvec(rv).as_matrix() @ Kinv, grid) - target).ravel()

    rv = least_squares(res, np.zeros(3)).x
    return A.gyro_homography(K, np.eye(3), Rotation.from_rotvec(rv).as_matrix())


def stats(x):
    x = np.asarray(x, dtype=np.float64)
    return {"median": float(np.median(x)), "mean": float(np.mean(x)), "p90": float(np.percentile(x, 90)),
            "max": float(np.max(x)), "n": int(x.size)}


def fmt(s):
    return (f"median {s['median']:6.2f}  mean {s['mean']:6.2f}  p90 {s['p90']:6.2f}  max {s['max']:6.2f}"
            f"  (n={s['n']})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--detector", default="orb")
    ap.add_argument("--raw", action="store_true", help="parse the raw files even if the importer exists")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")

    d = None if args.raw else load_importer(args.data)
    if d is None:
        d = load_raw(args.data)
    print(f"data: {d.source}")
    frames, ref_ns, K = d.frames, d.ref_ns, d.K
    # only the span of the frames (plus a margin) is integrated
    gyro = d.gyro.slice_ns(min(ref_ns.values()) - 300_000_000, max(ref_ns.values()) + 300_000_000)
    W, Hh = frames[FIRST].shape[1], frames[FIRST].shape[0]
    pairs = [(n, n + 1) for n in range(FIRST, LAST)]  # helper n → main n+1
    cfg = A.AlignConfig(detector=args.detector)

    # 1. features alone
    t0 = time.perf_counter()
    feat = {}
    for h, m in pairs:
        mt = A.match_features(frames[m], frames[h], cfg)
        fit = A.fit_homography(mt.pts_helper, mt.pts_main, W, Hh, cfg, main_gray=frames[m], helper_gray=frames[h])
        feat[(h, m)] = (fit, len(mt))
    t_feat = time.perf_counter() - t0
    good = [p for p in pairs if feat[p][0].H is not None and feat[p][0].n_inliers >= cfg.min_inliers]
    print(f"features ({cfg.detector}): {len(good)}/{len(pairs)} pairs fitted with >= {cfg.min_inliers} inliers; "
          f"inliers median {np.median([feat[p][0].n_inliers for p in good]):.0f}, inlier RMS median "
          f"{np.median([feat[p][0].inlier_rms_px for p in good]):.3f} px; {t_feat / len(pairs) * 1e3:.0f} ms/pair")
    motion = [A.corner_error_px(feat[p][0].H, np.eye(3), W, Hh) for p in good]
    print(f"inter-frame motion (features vs identity): {fmt(stats(motion))}")

    # 2. axes, mapping and td by agreement with the features. The metric is the RMS
    # difference of where the two homographies put the image centre: the scene is seen
    # from a moving car, so the feature homographies also hold the perspective change of
    # the translation, which no rotation explains; the centre's motion is rotation-dominated.
    Hf_all = [feat[p][0].H for p in good]
    centre = np.array([[(W - 1) / 2.0, (Hh - 1) / 2.0]])
    d_feat = np.array([A.apply_homography(H, centre)[0] for H in Hf_all])

    def centre_rms(Hg):
        d_g = np.array([A.apply_homography(H, centre)[0] for H in Hg])
        return float(np.sqrt(np.mean(np.sum((d_feat - d_g) ** 2, axis=1))))

    best = None
    tracks = {}
    for i, R in enumerate(signed_permutations()):
        tracks[i] = (R, make_track(gyro, R, K))
        for td in range(-50_000_000, 50_000_001, 5_000_000):
            e = centre_rms(gyro_Hs(tracks[i][1], td, ref_ns, good, K))
            if best is None or e < best[0]:
                best = (e, i)
    R_best, track = tracks[best[1]]
    scan = {td: centre_rms(gyro_Hs(track, td, ref_ns, good, K))
            for td in range(-50_000_000, 50_000_001, 1_000_000)}
    td_best, e_best = min(scan.items(), key=lambda kv: kv[1])
    print(f"R_cam_imu = {R_best.astype(int).tolist()} (best of the 24 axis permutations)"
          + ("" if d.R_given is None else
             f"; the importer's: {d.R_given.astype(int).tolist()} "
             f"({'same' if np.allclose(d.R_given, R_best) else 'DIFFERENT'})"))
    period = float(np.median(np.diff(sorted(ref_ns.values()))))
    print(f"td = {td_best / 1e6:+.0f} ms (t_gyro = t_cam + td; frame n <-> framestamp line n; reference "
          f"time = top-row start + {READOUT_NS / 2e6:.3f} ms + exposure/2): centre RMS difference {e_best:.3f} px. "
          f"Mapping frame n to line n-1 instead is the same as td + {period / 1e6:.1f} ms, so alignment "
          f"alone cannot tell the mappings apart; td near 0 (one clock, upstream) favours line n.")
    if d.R_given is not None and not np.allclose(d.R_given, R_best):
        log.warning("the importer's R_cam_imu differs from the best axis map; using the best")
    alt = {"td_line_n_minus_1_ns": td_best + period}

    # 3. comparisons
    H_gyro = dict(zip(pairs, gyro_Hs(track, td_best, ref_ns, pairs, K)))
    up = np.load(args.data / "gyro_homo_h33_source.npy").reshape(-1, 10, 3, 3)
    up_pairs = [(100 + i, 101 + i) for i in range(up.shape[0])]
    H_up = {p: up[i, 5] / up[i, 5, 2, 2] for i, p in enumerate(up_pairs)}
    both = [p for p in good if p in H_up]
    res = {"n_pairs": len(pairs), "n_feature_pairs": len(good), "R_cam_imu": R_best.tolist(),
           "td_ns": td_best, "centre_rms_px": e_best, "source": d.source, **alt, "motion_px": stats(motion)}
    H_rot = {p: rotation_only_fit(feat[p][0].H, K, W, Hh) for p in good}

    def centre_diff(Ha, Hb):
        return float(np.linalg.norm(A.apply_homography(Ha, centre) - A.apply_homography(Hb, centre)))

    rows = [
        ("centre: features vs our gyro", [centre_diff(feat[p][0].H, H_gyro[p]) for p in good]),
        ("centre: features vs upstream (band 5)", [centre_diff(feat[p][0].H, H_up[p]) for p in both]),
        ("centre: our gyro vs upstream (band 5)", [centre_diff(H_gyro[p], H_up[p]) for p in both]),
        ("features vs our gyro", [A.corner_error_px(feat[p][0].H, H_gyro[p], W, Hh) for p in good]),
        ("features vs upstream (band 5)", [A.corner_error_px(feat[p][0].H, H_up[p], W, Hh) for p in both]),
        ("features vs its best rotation-only fit",
         [A.corner_error_px(feat[p][0].H, H_rot[p], W, Hh) for p in good]),
        ("rotation-only fit of features vs our gyro",
         [A.corner_error_px(H_rot[p], H_gyro[p], W, Hh) for p in good]),
        ("features vs inverse upstream (band 5)",
         [A.corner_error_px(feat[p][0].H, np.linalg.inv(H_up[p]), W, Hh) for p in both]),
        ("our gyro vs upstream (band 5)", [A.corner_error_px(H_gyro[p], H_up[p], W, Hh) for p in both]),
        ("our gyro vs inverse upstream (band 5)",
         [A.corner_error_px(H_gyro[p], np.linalg.inv(H_up[p]), W, Hh) for p in both]),
    ]
    print("\ndifferences over pairs, px: 'centre' = distance of the images of the frame centre; the others "
          "= corner_error_px (mean over the 4 corners of the 800x600 frame):")
    for name, vals in rows:
        s = stats(vals)
        res[name] = s
        print(f"  {name:42s} {fmt(s)}")
    per_band = []
    for b in range(10):
        e = [A.corner_error_px(feat[p][0].H, up[up_pairs.index(p), b] / up[up_pairs.index(p), b, 2, 2], W, Hh)
             for p in both]
        per_band.append(float(np.median(e)))
    res["features_vs_upstream_band_median"] = per_band
    print("  features vs upstream, median per band 0..9: " + " ".join(f"{v:.2f}" for v in per_band))

    print("\nfull align_pair decision (gyro-guided, checked, with fallback):")
    methods = {"features": 0, "gyro": 0}
    reasons = []
    t0 = time.perf_counter()
    chosen_err = []
    for h, m in pairs:
        a = A.align_pair(frames[m], frames[h], H_gyro[(h, m)], cfg)
        methods[a.method] += 1
        if a.reason:
            reasons.append(f"{h}->{m}: {a.reason}")
        chosen_err.append(a.gyro_disagreement_px)
    t_align = time.perf_counter() - t0
    print(f"  methods: {methods}; {t_align / len(pairs) * 1e3:.0f} ms/pair; feature-gyro disagreement "
          f"{fmt(stats(np.asarray(chosen_err)[np.isfinite(chosen_err)]))}")
    for r in reasons[:10]:
        print("   ", r)
    res["align_pair_methods"] = methods
    res["align_pair_reasons"] = reasons
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
