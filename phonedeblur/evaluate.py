"""Offline evaluation: quality and speed of the pipeline against ground truth and baselines.

For a session with ground truth (the simulator's), the main frame is deblurred by

* ``single`` and ``multi`` — the pipeline with the *estimated* calibration (sync run here);
* ``oracle_single`` and ``oracle_multi`` — the same pipeline with the true calibration, the
  noise-free truth gyro (exact kernels) and gyro alignment;
* ``richardson_lucy`` and ``wiener`` — scikit-image's deconvolutions, tile by tile with
  the pipeline's own kernels, blended the same way;
* ``blind`` — the no-gyro baseline: :func:`phonedeblur.blind.deblur_frame_blind` (per-block
  motion densities estimated from the image alone, Mohan et al., ICCV 2017), with the
  values it has to assume (focal length, readout, camera response) listed;

and each is scored against the sharp latent image (PSNR full frame and interior, SSIM,
and ``psnr_aligned``: interior PSNR after undoing a global sub-pixel translation of at
most 8 px, :func:`phonedeblur.blind.compare.aligned_psnr` — a blind result is referred to
its own estimate of the latent pose, so this is its fair score; Köhler et al., ECCV 2012,
align every method before scoring).
Sessions without ground truth get the same runs minus the truth columns, and a
no-reference sharpness. All numbers are plain data (JSON-ready); :func:`report_sections`
turns them, with figures, into HTML sections.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from .blind import BlindConfig
from .errors import Cancelled, PhonedeblurError
from .job import Job, as_job
from .metrics import psnr, sharpness, ssim
from .model import Session
from .pipeline import DeblurResult, PipelineConfig, deblur_frame
from .prepare import prepare
from .response import GammaResponse
from .tiles import blend_tiles, tile_region

log = logging.getLogger(__name__)

METHODS = ("blurred", "single", "multi", "oracle_single", "oracle_multi", "richardson_lucy", "wiener", "blind")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings.

    Attributes
    ----------
    pipeline : PipelineConfig
    border_px : int
        Margin excluded from the "interior" scores (24 px).
    baselines : bool
        Run the Richardson–Lucy and Wiener baselines.
    rl_iters : int
        Richardson–Lucy iterations (30, scikit-image's default) where the baselines are not
        tuned.
    wiener_balance : float
        Wiener regularisation (scikit-image's ``balance``), 0.05, where not tuned.
    tune_baselines : bool
        With ground truth, run each baseline for every value of its grid and report the best
        (highest interior PSNR) with its parameter: the baseline's best case, an upper bound
        (tuned on each session's truth, which the pipeline's parameters are not). Without
        ground truth, or False: the fixed ``rl_iters`` / ``wiener_balance``.
    rl_iters_grid, wiener_balance_grid : tuple
        The values tried: iterations 1–50, balance 0.005–5 (log-spaced).
    frame : int or None
        Main frame index; default the frame with ground truth closest to the middle.
    blind : bool
        With ``baselines``, also run the blind (no-gyro) baseline on the main frame (a few
        seconds to a minute per 720×480 frame: the slowest baseline).
    blind_config : BlindConfig
        Its settings (defaults: :class:`~phonedeblur.blind.BlindConfig`).
    """

    pipeline: PipelineConfig = PipelineConfig()
    border_px: int = 24
    baselines: bool = True
    rl_iters: int = 30
    wiener_balance: float = 0.05
    tune_baselines: bool = True
    rl_iters_grid: tuple = (1, 2, 3, 5, 10, 20, 30, 50)
    wiener_balance_grid: tuple = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
    frame: int | None = None
    blind: bool = True
    blind_config: BlindConfig = BlindConfig()


def _scores(img: np.ndarray, ref: np.ndarray | None, border: int) -> dict:
    out = {"sharpness": sharpness(img, border_px=border)}
    if ref is not None:
        from .blind.compare import aligned_psnr

        out.update(psnr=psnr(img, ref), psnr_interior=psnr(img, ref, border_px=border),
                   ssim=ssim(img, ref), ssim_interior=ssim(img, ref, border_px=border),
                   psnr_aligned=aligned_psnr(img, ref, border_px=border)[0])
    return out


def baseline_tiles(method: str, linear: np.ndarray, result: DeblurResult, config: EvalConfig,
                   parameter: float | None = None) -> np.ndarray:
    """scikit-image's ``richardson_lucy`` or ``wiener``, tile by tile with ``result``'s kernels.

    ``parameter``: the iterations (Richardson–Lucy) or ``balance`` (Wiener); default the
    config's ``rl_iters`` / ``wiener_balance``.
    """
    if parameter is None:
        parameter = config.rl_iters if method == "richardson_lucy" else config.wiener_balance
    from skimage.restoration import richardson_lucy, wiener

    tk = result.kernels
    ny, nx = tk.grid.shape
    chans = linear[..., None] if linear.ndim == 2 else linear
    outs = [[None] * nx for _ in range(ny)]
    for i in range(ny):
        for j in range(nx):
            k = tk.kernels[i][j].astype(np.float64)
            region, inner = tile_region(tk.grid, i, j, (k.shape[0] // 2 + 4, k.shape[1] // 2 + 4))
            tile = chans[region].astype(np.float64)
            res = np.empty_like(tile)
            for c in range(tile.shape[2]):
                if method == "richardson_lucy":
                    res[..., c] = richardson_lucy(tile[..., c], k, num_iter=int(parameter), clip=False)
                else:
                    res[..., c] = wiener(tile[..., c], k, balance=float(parameter), clip=False)
            outs[i][j] = res[inner].astype(np.float32)
    out = blend_tiles(outs, tk.grid)
    return out[..., 0] if linear.ndim == 2 else out


def _sync_errors(cal, truth) -> dict:
    return {"td_error_ms": (cal.td_ns - truth.td_ns) / 1e6,
            "focal_error_pct": 100.0 * (cal.focal_px - truth.focal_px) / truth.focal_px,
            "readout_error_ms": (cal.readout_ns - truth.readout_ns) / 1e6,
            "bias_error_rad_s": float(np.linalg.norm(cal.bias_rad_s - truth.bias_rad_s))}


def evaluate_session(session: Session, config: EvalConfig = EvalConfig(), *, name: str = "session",
                     job: Job | None = None) -> tuple[dict, dict]:
    """Evaluate one session.

    ``job``: progress and cancellation (stages ``sync``, ``pipeline``, ``oracle``,
    ``richardson_lucy``, ``wiener``, ``blind`` and the pipeline's own); the seconds
    reported are those stages' times. A blind baseline that fails (e.g. a frame too small)
    is reported as ``{"failed": why}``, not raised.

    Returns
    -------
    numbers : dict
        ``{"name", "frame_index", "sequence", "has_truth", "methods": {method: scores and
        seconds}, "sync": {...}, "timings_s": {...}, "helpers": [...]}`` — JSON-ready.
    images : dict
        ``{method: uint8 image}`` plus ``"truth"``, and ``"_result"`` (the estimated-pipeline
        :class:`~phonedeblur.pipeline.DeblurResult`) for figures.
    """
    truth = session.truth
    has_truth = truth is not None and bool(truth.latent)
    if config.frame is not None:
        idx = config.frame
    elif has_truth:
        seqs = [i for i, f in enumerate(session.frames) if f.sequence in truth.latent]
        idx = min(seqs, key=lambda i: abs(i - (len(session.frames) - 1) / 2))
    else:
        idx = len(session.frames) // 2
    main = session.frames[idx]
    ref = truth.latent.get(main.sequence) if has_truth else None
    if has_truth and ref is None:
        raise PhonedeblurError(f"{name}: frame {idx} has no ground-truth latent image")
    b = config.border_px
    numbers = {"name": name, "frame_index": idx, "sequence": main.sequence, "has_truth": has_truth,
               "width": main.width, "height": main.height, "methods": {}, "sync": {}}
    images = {"blurred": main.image}
    numbers["methods"]["blurred"] = _scores(main.image, ref, b)

    job = as_job(job).child()
    # an evaluation reports a failed sync and goes on with the recording's calibration
    prep = prepare(session, config.pipeline, job, allow_unsynced=True)
    cal = prep.calibration
    if prep.sync_failure:
        log.warning("%s: %s; evaluating with the recording's calibration", name, prep.sync_failure)
    images["_sync"] = prep.sync if prep.sync_failure is None else None
    numbers["sync"] = {"seconds": prep.timings_s.get("sync", 0.0), "failed": prep.sync_failure,
                       "summary": None if prep.sync_failure else prep.sync_summary(), "how": prep.how,
                       "calibration": cal.as_dict()}
    if has_truth:
        numbers["sync"]["errors"] = _sync_errors(cal, truth.calibration)

    with job.stage("pipeline"):
        res = deblur_frame(session, idx, config.pipeline, prepared=prep, job=job)
    numbers["timings_s"] = res.timings_s
    numbers["helpers"] = [vars(h) for h in res.helpers]
    numbers["tiles"] = list(res.kernels.grid.shape)
    t_single = sum(res.timings_s.get(k, 0.0) for k in ("kernels", "rectify", "deconv_main"))
    images["single"], images["multi"] = res.single_image, res.image
    numbers["methods"]["single"] = {**_scores(res.single_image, ref, b), "seconds": t_single}
    numbers["methods"]["multi"] = {**_scores(res.image, ref, b), "seconds": res.timings_s.get("total")}
    images["_result"] = res

    if has_truth and truth.gyro is not None:
        oracle_session = replace(session, gyro=truth.gyro)
        ocfg = replace(config.pipeline, align_mode="gyro")
        with job.stage("oracle"):
            o = deblur_frame(oracle_session, idx, ocfg, calibration=truth.calibration,
                             R_cam_imu=session.device.R_cam_imu, job=job)
        images["oracle_single"], images["oracle_multi"] = o.single_image, o.image
        numbers["methods"]["oracle_single"] = _scores(o.single_image, ref, b)
        numbers["methods"]["oracle_multi"] = {**_scores(o.image, ref, b), "seconds": job.timings_s["oracle"]}

    if config.baselines:
        resp = GammaResponse(config.pipeline.gamma)
        lin = resp.to_linear(main.image)
        tune = config.tune_baselines and ref is not None
        for m in ("richardson_lucy", "wiener"):
            rl = m == "richardson_lucy"
            grid = (config.rl_iters_grid if rl else config.wiener_balance_grid) if tune else \
                (config.rl_iters if rl else config.wiener_balance,)
            best, tried = None, []
            with job.stage(m):
                for prm in grid:
                    out = resp.to_display_u8(baseline_tiles(m, lin, res, config, prm))
                    sc = _scores(out, ref, b)
                    tried.append({"parameter": prm, "psnr_interior": sc.get("psnr_interior")})
                    if best is None or (tune and sc["psnr_interior"] > best[1]["psnr_interior"]):
                        best = (out, sc, prm)
            images[m] = best[0]
            numbers["methods"][m] = {**best[1], "seconds": job.timings_s[m] / len(grid), "parameter": best[2],
                                     "parameter_name": "iterations" if rl else "balance",
                                     "tuning": "best of grid on the ground truth" if tune else "fixed",
                                     "grid": tried}
    if config.baselines and config.blind:
        from .blind import deblur_frame_blind

        try:
            with job.stage("blind"):
                br = deblur_frame_blind(session, idx, config.blind_config, job=job)
        except Cancelled:
            raise
        except PhonedeblurError as e:
            log.warning("%s: blind baseline failed: %s", name, e)
            numbers["methods"]["blind"] = {"failed": str(e)}
        else:
            images["blind"] = br.image
            numbers["methods"]["blind"] = {**_scores(br.image, ref, b), "seconds": job.timings_s["blind"],
                                           "assumed": br.assumed, "blocks": int(br.mdf.n_blocks)}
    if ref is not None:
        images["truth"] = ref
    return numbers, images


def overall(per_session: list[dict]) -> dict:
    """Mean of each method's scores over the sessions that have them."""
    out = {}
    for m in METHODS:
        rows = [s["methods"][m] for s in per_session if m in s["methods"]]
        if rows:
            keys = {k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and v is not None}
            out[m] = {k: float(np.mean([r[k] for r in rows if r.get(k) is not None])) for k in sorted(keys)}
            out[m]["sessions"] = len(rows)
    return out


def report_sections(numbers: dict, images: dict, session: Session) -> list[dict]:
    """HTML sections (tables and figures) for one evaluated session."""
    from . import report
    from .plots import plot_kernel_grid

    rows = []
    for m in METHODS:
        if m in numbers["methods"]:
            rows.append({"method": m, **numbers["methods"][m]})
    cols = ["method", "psnr", "psnr_interior", "psnr_aligned", "ssim", "sharpness", "seconds", "parameter"] \
        if numbers["has_truth"] else ["method", "sharpness", "seconds", "parameter"]
    for r in rows:
        if "parameter_name" in r:
            r["parameter"] = f"{r['parameter_name']} {r['parameter']:g} ({r['tuning']})"
        if r["method"] == "blind":
            r["method"] = "blind (no gyro)"
            r["parameter"] = f"failed: {r['failed']}" if "failed" in r else \
                f"{r['blocks']} block(s); image alone, values assumed (below)"
    html = [f"<p>frame {numbers['frame_index']} (sequence {numbers['sequence']}), "
            f"{numbers['width']}×{numbers['height']}, {numbers['tiles'][0]}×{numbers['tiles'][1]} tiles. "
            f"Interior: {numbers.get('border_px', 24)} px border excluded. Seconds: wall time of the method "
            f"(a baseline's: one run of its grid). Baselines (scikit-image, the pipeline's own kernels, tile by "
            f"tile): with ground truth each is run over its parameter grid and its best interior PSNR shown, an "
            f"upper bound tuned on the truth; the pipeline's parameters are its defaults. psnr_aligned: interior "
            f"PSNR after undoing a global sub-pixel translation (at most 8 px), the fair score of a method that "
            f"chooses its own latent pose.</p>",
            report.table(rows, cols)]
    blind = numbers["methods"].get("blind")
    if blind is not None:
        assumed = "; ".join(f"{k} {v}" for k, v in blind.get("assumed", {}).items())
        html.append("<p class='note'>blind (no gyro): the main frame deblurred from its pixels alone "
                    "(phonedeblur.blind: per-block camera-motion densities, Mohan et al., ICCV 2017), the "
                    "baseline for what the gyro adds"
                    + (f". Assumed: {report.html.escape(assumed)}." if assumed else ".") + "</p>")
    sync = numbers["sync"]
    c = sync["calibration"]
    srow = {"source": c["source"], "td_ms": c["td_ms"], "focal_px": c["focal_px"], "readout_ms": c["readout_ms"],
            "seconds": sync["seconds"]}
    scols = ["source", "td_ms", "focal_px", "readout_ms", "seconds"]
    if "errors" in sync:
        srow.update(sync["errors"])
        scols += ["td_error_ms", "focal_error_pct", "readout_error_ms", "bias_error_rad_s"]
    if sync.get("summary"):
        srow["verdict"] = sync["summary"].get("verdict")
        scols.insert(1, "verdict")
    if sync.get("failed"):
        html.append(f"<p><b>sync failed</b>: {report.html.escape(sync['failed'])} — evaluated with the "
                    f"recording's calibration.</p>")
    html += ["<h3>calibration</h3>", report.table([srow], scols)]
    html += ["<h3>time per stage (s)</h3>", report.table([numbers["timings_s"]], list(numbers["timings_s"]))]
    if numbers["helpers"]:
        html += ["<h3>helpers</h3>", report.table(numbers["helpers"], ["index", "sequence", "method", "n_inliers",
                                                                      "gyro_disagreement_px", "weight_mean",
                                                                      "blurriness_mean", "valid_fraction",
                                                                      "used_fraction"])]
    res = images["_result"]
    idx = numbers["frame_index"]
    cal_used = resolve_used_calibration(session, numbers)
    figs = [("gyro angular rate (rad/s) with the frames' exposures, the main frame in orange",
             report.figure_png(report.gyro_figure(session, idx, cal_used)))]
    t0 = session.frames[0].timestamp_ns
    kt = (res.kernels.t_ref_ns - t0) * 1e-9
    figs.append((f"blur kernels of the main frame from the gyro and the {cal_used.source} calibration",
                 report.figure_png(plot_kernel_grid(
                     session.frames[idx].image, res.kernels,
                     title=f"blur kernels of frame {idx} (sequence {numbers['sequence']}): "
                           f"{numbers['tiles'][0]}×{numbers['tiles'][1]} tiles, latent orientation at "
                           f"{kt:.4f} s after the first frame"))))
    sync_result = images.get("_sync")
    if sync_result is not None and getattr(sync_result, "pairs", None):
        import os
        import tempfile

        from .sync.plot import plot_sync

        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "sync.png")
            plot_sync(session, sync_result, path)
            with open(path, "rb") as f:
                figs.append(("image motion measured by tracking vs predicted by the gyro, before/after sync",
                             f.read()))
    crops = {k: v for k, v in images.items() if not k.startswith("_")}
    main = images["blurred"]
    g = main.astype(np.float64).mean(axis=2) if main.ndim == 3 else main.astype(np.float64)
    gy, gx = np.gradient(g)
    e = gx**2 + gy**2
    bs = 200
    h, w = g.shape
    best = max(((e[y:y + bs, x:x + bs].sum(), (x + bs // 2, y + bs // 2))
                for y in range(0, max(h - bs, 1), 40) for x in range(0, max(w - bs, 1), 40)), key=lambda t: t[0])[1]
    ref = images.get("truth")
    html += ["<h3>full-resolution crops (the most textured 200×200 region of the main frame)</h3>",
             report.crops_html(crops, best, bs, reference=ref)]
    if ref is not None:
        html += ["<p class='note'>PSNR of each crop against the same crop of the ground truth (dB).</p>"]
        figs.append(("error maps: |method − ground truth| per pixel, one colour scale for all",
                     report.figure_png(report.error_map_figure({k: v for k, v in crops.items() if k != "truth"},
                                                               ref))))
    html += ["<h3>full frames</h3>", report.full_frames_html(crops, reference=ref)]
    return [{"title": numbers["name"], "html": "\n".join(html), "figures": figs}]


def resolve_used_calibration(session: Session, numbers: dict):
    """The calibration the evaluation used (the sync's estimate, or the recording's), from
    ``numbers["sync"]["calibration"]``, as a :class:`~phonedeblur.model.Calibration`."""
    c = numbers["sync"]["calibration"]
    return replace(session.calibration, td_ns=int(round(c["td_ms"] * 1e6)), focal_px=float(c["focal_px"]),
                   readout_ns=int(round(c["readout_ms"] * 1e6)), bias_rad_s=np.asarray(c["bias_rad_s"], float),
                   source=c["source"])


__all__ = ["EvalConfig", "METHODS", "baseline_tiles", "evaluate_session", "overall", "report_sections",
           "resolve_used_calibration"]
