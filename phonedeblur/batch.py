"""Batch processing of many recordings on Dask (``dask.distributed``), embedded by default.

:func:`run` deblurs, evaluates, synchronises or imports a list of inputs and returns one
table (a list of row dicts, also written as CSV) with an HTML summary beside it. The work
runs as Dask tasks, on an embedded :class:`distributed.LocalCluster` sized to the machine
(one single-threaded worker process per core) or on an existing cluster
(``scheduler="tcp://HOST:PORT"``); the code is the same.

Tasks
-----
``deblur`` / ``evaluate``
    One *plan* task per recording (read it, resolve the calibration — the sync runs there
    if needed, :func:`phonedeblur.prepare.prepare` — and choose the frames),
    then one task per (recording, frame). A frame task gets the plan (camera, gyro,
    calibration: a few hundred kB) and reads from the file only the frames it needs — the
    main frame and its helpers — through the MCAP chunk index
    (:func:`read_frame_window`); whole sessions are never shipped between processes.
``sync`` / ``import``
    One task per recording (the sync needs every frame; an import streams its source).

Resumable
    Every finished task leaves a record ``OUTDIR/.batch/<recording>/<task>.json`` holding
    its row, the *config hash* (what, frame choice, every pipeline setting, the phonedeblur
    version and a hash of its code) and the input's identity (path, size, mtime). A re-run skips every task whose
    record matches; it re-runs what changed or never finished. Images and records are
    written to a temporary name and renamed, so an interrupted run leaves no half-written
    output that a re-run would trust.
Failures
    An error of the data (any :class:`~phonedeblur.errors.PhonedeblurError`: a corrupt
    recording, a refused sync, a frame the gyro does not cover) is the task's answer: it is
    recorded at once (``status="error"``), retrying would give the same answer, and a
    re-run skips it while input and config are unchanged. Anything else (a crash, a lost
    worker, an out-of-memory kill) is retried once on the cluster and then recorded as
    ``status="failed"``; failed tasks are retried by the next run. No failure stops the
    other tasks.
Outputs
    ``OUTDIR/images/<recording>/frame_<sequence>.png`` (deblur, evaluate),
    ``OUTDIR/recordings/<recording>.mcap`` (import), ``OUTDIR/table.csv``,
    ``OUTDIR/summary.html``. No output path may be an input: :func:`run` refuses before
    any work starts. With ``scheduler=``, inputs and OUTDIR must be at the same paths on
    every worker (a shared file system): workers read the inputs and write the images.

Nothing here prints: progress goes to the ``progress(stage, done, total)`` callback.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
from distributed.diagnostics.plugin import WorkerPlugin

from . import __version__
from .errors import PhonedeblurError, ValidationError
from .evaluate import EvalConfig
from .job import Job, as_job
from .model import Calibration, Frame, GroundTruth, Session
from .pipeline import PipelineConfig
from .prepare import uses_recording

log = logging.getLogger(__name__)

WHAT = ("deblur", "evaluate", "sync", "import")
FRAMES = ("all", "sharpest", "middle")
#: Row columns, in this order first (stage-specific columns follow, then the timings).
COLUMNS = ["recording", "what", "frame", "sequence", "status", "error", "output",
           "calibration", "calibration_source", "sync_verdict", "td_ms", "focal_px", "readout_ms",
           "psnr", "psnr_input", "sharpness", "sharpness_input", "blur_px", "helpers",
           "read", "attempts", "worker", "config_hash", "input"]
#: Columns that depend on the run, not on the data (left out when comparing tables).
RUN_COLUMNS = ("worker", "attempts")
RECORD_DIR = ".batch"


@dataclass(frozen=True)
class BatchConfig:
    """What a batch does; everything here goes into the config hash.

    Attributes
    ----------
    what : {"deblur", "evaluate", "sync", "import"}
    frames : {"all", "sharpest", "middle"}
        Which frames of each recording (deblur, evaluate). ``middle``: the middle frame
        (evaluate: the frame with ground truth nearest the middle, as
        :func:`phonedeblur.evaluate.evaluate_session` chooses); ``sharpest``: least
        gyro-predicted blur (:func:`phonedeblur.pipeline.choose_frame`); ``all``: every
        frame (frames the gyro does not cover get a ``skipped`` row).
    pipeline : PipelineConfig
    evaluation : EvalConfig
        For ``evaluate`` (its ``pipeline`` and ``frame`` are replaced by the above).
    import_options : dict
        Keyword options of :func:`phonedeblur.importers.convert` (``import``).
    """

    what: str = "deblur"
    frames: str = "middle"
    pipeline: PipelineConfig = PipelineConfig()
    evaluation: EvalConfig = EvalConfig()
    import_options: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.what not in WHAT:
            raise ValidationError(f"batch: --what must be one of {', '.join(WHAT)}, got {self.what!r}")
        if self.frames not in FRAMES:
            raise ValidationError(f"batch: --frames must be one of {', '.join(FRAMES)}, got {self.frames!r}")

    def hash(self) -> str:
        """12 hex digits of SHA-256 over every setting, the phonedeblur version and its code
        (:func:`code_hash`: results depend on the code too, so an edited pipeline redoes them)."""
        text = repr((__version__, code_hash(), self.what,
                     self.frames if self.what in ("deblur", "evaluate") else None,
                     self.pipeline if self.what != "import" else None,
                     replace(self.evaluation, pipeline=None, frame=None) if self.what == "evaluate" else None,
                     sorted(self.import_options.items()) if self.what == "import" else None))
        return hashlib.sha256(text.encode()).hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """SHA-256 (16 hex digits) over the source of the phonedeblur and recorder_protocol packages."""
    import recorder_protocol

    h = hashlib.sha256()
    for pkg in (Path(__file__).resolve().parent, Path(recorder_protocol.__file__).resolve().parent):
        for p in sorted(pkg.rglob("*.py")):
            h.update(str(p.relative_to(pkg.parent)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


@dataclass
class BatchResult:
    """The table and where it was written.

    Attributes
    ----------
    rows : list of dict
        One row per (recording, frame) or per recording, inputs in the order given, frames
        in order; columns :data:`COLUMNS` first.
    table_path, report_path : Path
    dashboard : str or None
        The Dask dashboard's address (None when disabled or bokeh is missing).
    ran, reused : int
        Tasks run now, and rows taken from a previous run's records.
    elapsed_s : float
        Seconds from the first submission to the last result (cluster start excluded).
    workers : int
    """

    rows: list
    table_path: Path
    report_path: Path
    dashboard: str | None = None
    ran: int = 0
    reused: int = 0
    elapsed_s: float = 0.0
    workers: int = 0

    def counts(self) -> dict:
        out = {}
        for r in self.rows:
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out


@dataclass(frozen=True)
class _Input:
    """One input: its path, the name its outputs go under, and its identity (size, mtime)."""

    path: str
    name: str
    identity: tuple


# --------------------------------------------------------------------------- helpers
def default_workers() -> int:
    """Workers of the embedded cluster: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _identity(path: Path) -> tuple:
    """(resolved path, size, mtime ns) of a file; of a folder the sum of sizes and the newest mtime."""
    st = path.stat()
    if path.is_dir():
        size, mtime = 0, st.st_mtime_ns
        for p in path.rglob("*"):
            if p.is_file():
                s = p.stat()
                size, mtime = size + s.st_size, max(mtime, s.st_mtime_ns)
        return str(path.resolve()), size, mtime
    return str(path.resolve()), st.st_size, st.st_mtime_ns


def _names(paths: list[Path]) -> list[str]:
    """Output names: the file stem, made unique by a hash of the path where stems repeat."""
    stems = [re.sub(r"[^A-Za-z0-9._-]+", "_", p.stem if p.is_file() else p.name) or "input" for p in paths]
    out = []
    for p, s in zip(paths, stems):
        if stems.count(s) > 1:
            s = f"{s}-{hashlib.sha256(str(p.resolve()).encode()).hexdigest()[:6]}"
        out.append(s)
    return out


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_png(path: Path, image: np.ndarray) -> None:
    from .recording import encode_image

    _atomic_write(path, encode_image(image, "png"))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    return str(o)


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return "local"


def _cal_row(cal: Calibration) -> dict:
    return {"calibration_source": cal.source, "td_ms": cal.td_ns / 1e6, "focal_px": cal.focal_px,
            "readout_ms": cal.readout_ns / 1e6}


def _cal_to_json(cal: Calibration) -> dict:
    return {"td_ns": cal.td_ns, "focal_px": cal.focal_px, "readout_ns": cal.readout_ns,
            "bias_rad_s": [float(b) for b in cal.bias_rad_s], "source": cal.source,
            "std": {k: float(v) for k, v in cal.std.items()}}


def _cal_from_json(d: dict) -> Calibration:
    return Calibration(td_ns=d["td_ns"], focal_px=d["focal_px"], readout_ns=d["readout_ns"],
                       bias_rad_s=d["bias_rad_s"], source=d["source"], std=d.get("std", {}))


def _data_error(e: Exception) -> str:
    return f"{type(e).__name__}: {e}"


# --------------------------------------------------------------------------- reading frames
def read_frame_window(path: str | Path, timestamps_ns: list[int]) -> tuple[list[Frame], dict[int, np.ndarray], str]:
    """Decode only the frames with these timestamps (ns, camera clock) from a recording.

    Uses the MCAP summary's chunk index: only the chunks whose log-time range holds the
    window are read (the recording writer logs a frame at its timestamp), and only the
    frames asked for are decoded. A frame not found in the window is looked for in every
    chunk (other writers may log at another time); a file without a summary (truncated)
    or whose indexed read fails in any way is read whole by
    :func:`phonedeblur.recording.read_session`, the tolerant reader.

    Returns ``(frames, latent images by timestamp, how)`` with ``how`` ``"index"`` or
    ``"full"``. Raises :class:`~phonedeblur.errors.RecordingError` when a frame is missing.
    """
    from .errors import RecordingError
    from .recording import read_session

    want = sorted(int(t) for t in timestamps_ns)
    try:
        frames, latents = _indexed_frames(str(path), want)
        return frames, latents, "index"
    except Exception as e:  # noqa: BLE001 - any failure of the fast path falls back to the tolerant reader
        log.info("%s: indexed read failed (%s); reading the whole file", path, e)
    session, _ = read_session(path)
    by_ts = {f.timestamp_ns: f for f in session.frames}
    missing = [t for t in want if t not in by_ts]
    if missing:
        raise RecordingError(f"{path}: frame(s) at {missing[:3]} ns not in the recording (changed since planned?)")
    latent = {}
    if session.truth is not None:
        latent = {f.timestamp_ns: session.truth.latent[f.sequence] for f in session.frames
                  if f.sequence in session.truth.latent and f.timestamp_ns in want}
    return [by_ts[t] for t in want], latent, "full"


def _indexed_frames(path: str, want: list[int]) -> tuple[list[Frame], dict[int, np.ndarray]]:
    from mcap.reader import make_reader

    from recorder_protocol import CompressedImage, FrameInfo

    from .recording import TOPIC_FRAME_INFO, TOPIC_IMAGE, TOPIC_TRUTH_LATENT, decode_image, jpeg_quality

    topics = {TOPIC_IMAGE: CompressedImage, TOPIC_FRAME_INFO: FrameInfo, TOPIC_TRUTH_LATENT: CompressedImage}
    wanted = set(want)
    infos, images, latents = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None or not summary.chunk_indexes:
            raise ValueError("no summary/chunk index")

        def scan(**window):
            for schema, channel, message in reader.iter_messages(topics=list(topics), log_time_order=False,
                                                                 **window):
                cls = topics[channel.topic]
                if schema is None or schema.name != cls.DESCRIPTOR.full_name:
                    continue
                msg = cls.FromString(message.data)
                if channel.topic == TOPIC_FRAME_INFO:
                    if msg.timestamp_ns in wanted:
                        infos[msg.timestamp_ns] = msg
                else:
                    ts = msg.timestamp.ToNanoseconds()
                    if ts in wanted:
                        (images if channel.topic == TOPIC_IMAGE else latents)[ts] = msg.data

        scan(starting_at=want[0], ending_before=want[-1] + 1)
        if not all(t in infos and t in images for t in want):
            infos.clear(), images.clear(), latents.clear()
            scan()
    frames = []
    for ts in want:
        if ts not in infos or ts not in images:
            raise ValueError(f"frame at {ts} ns not found by the index")
        info, data = infos[ts], images[ts]
        img = decode_image(data, f"{path}: frame {info.sequence} (t={ts} ns)")
        if img.shape[:2] != (info.height, info.width):
            raise ValueError(f"frame {info.sequence}: size differs from its frame_info")
        frames.append(Frame(img, info.sequence, ts, info.exposure_ns, info.readout_ns, jpeg_quality(data)))
    return frames, {ts: decode_image(d, f"{path}: latent at t={ts} ns") for ts, d in latents.items()}


# --------------------------------------------------------------------------- tasks (run on workers)
def _guard(fn, *args):
    """Run a task body; a data error becomes the task's answer (no retry), anything else raises."""
    t0 = time.perf_counter()
    try:
        value = fn(*args)
        return {"ok": True, "value": value, "task_s": time.perf_counter() - t0, "worker": _worker_name()}
    except PhonedeblurError as e:
        return {"ok": False, "error": _data_error(e), "task_s": time.perf_counter() - t0, "worker": _worker_name()}


def _covered(session: Session, i: int, cal: Calibration, track) -> bool:
    f = session.frames[i]
    try:
        track.check_window(f.timestamp_ns, f.timestamp_ns + cal.readout_ns + f.exposure_ns)
        return True
    except PhonedeblurError:
        return False


def _needs_sync(session: Session, config: PipelineConfig) -> bool:
    """Whether :func:`phonedeblur.prepare.prepare` would run the sync on this session."""
    return not uses_recording(session, config)


def _placeholder_frames(report) -> tuple:
    """Frames with their timing and size but no pixels (a zero-stride view): for planning."""
    out = []
    for r in report.frames:
        h, w = r.header.height, r.header.width
        shape = (h, w) if r.header.channels == 1 else (h, w, 3)       # decode_image gives RGB or grey
        dtype = np.uint16 if r.header.bytes_per_sample == 2 else np.uint8
        out.append(Frame(np.broadcast_to(np.zeros((), dtype), shape), r.sequence, r.timestamp_ns,
                         r.exposure_ns, r.readout_ns, r.jpeg_quality))
    return tuple(out)


def _plan(path: str, config: BatchConfig, known: dict | None) -> dict:
    """Read a recording, decide its calibration (unless ``known``), choose its frames.

    The calibration is :func:`phonedeblur.prepare.prepare`'s decision (an evaluation goes on
    with the recording's calibration when the sync fails, as ``evaluate`` does). For
    ``deblur``, frames are decoded only when the sync must run (it tracks features through
    all of them); otherwise the recording is read without decoding
    (``read_session(decode=False)``: headers checked) and the frames are planned from their
    headers and timing, so a plan's memory does not grow with the frames' pixels.

    Returns what the frame tasks need (camera, device, gyro, truth without images) and the
    plan's own record (calibration, frames chosen or skipped with why)."""
    from .motion import orientation_track
    from .pipeline import choose_frame, choose_helpers
    from .prepare import prepare
    from .recording import read_session

    pc = config.pipeline
    t0 = time.perf_counter()
    session, report = read_session(path, decode=False)
    light = config.what == "deblur" and (known is not None or not _needs_sync(session, pc))
    if light:
        session = replace(session, frames=_placeholder_frames(report))
    else:
        session, report = read_session(path)
    t_read = time.perf_counter() - t0
    if not session.frames:
        raise ValidationError(f"{path}: no frames")
    t0 = time.perf_counter()
    if known is not None:
        cal, R = _cal_from_json(known["calibration"]), np.array(known["R_cam_imu"])
        how, verdict, sync_failed = known.get("calibration_how"), known["sync_verdict"], known.get("sync_failed")
    else:
        p = prepare(session, pc, allow_unsynced=config.what == "evaluate")
        cal, R, how, sync_failed = p.calibration, p.R_cam_imu, p.how, p.sync_failure
        verdict = None if p.sync is None else p.sync.verdict
    t_sync = time.perf_counter() - t0
    track = orientation_track(session.gyro, cal, R)
    n = len(session.frames)
    truth = session.truth
    with_truth = [] if truth is None or light else \
        [i for i, f in enumerate(session.frames) if f.sequence in truth.latent]
    skipped = {}
    if config.frames == "all":
        chosen = list(range(n))
    elif config.frames == "sharpest":
        chosen = [choose_frame(session, sharpest=True, calibration=cal, R_cam_imu=R)]
    elif config.what == "evaluate" and with_truth:
        chosen = [min(with_truth, key=lambda i: abs(i - (n - 1) / 2))]
    else:
        chosen = [n // 2]
    frames = {}
    for i in chosen:
        if not _covered(session, i, cal, track):
            skipped[i] = "the gyro does not cover this frame's exposure"
            continue
        if config.what == "evaluate" and with_truth and i not in with_truth:
            skipped[i] = "no ground-truth latent image for this frame"
            continue
        helpers = choose_helpers(session, i, pc.helpers, track, cal)
        lo, hi = min([i] + helpers), max([i] + helpers)
        frames[i] = {"sequence": session.frames[i].sequence, "first": lo,
                     "timestamps_ns": [session.frames[k].timestamp_ns for k in range(lo, hi + 1)]}
    record = {"calibration": _cal_to_json(cal), "R_cam_imu": np.asarray(R).tolist(), "calibration_how": how,
              "sync_verdict": verdict, "sync_failed": sync_failed, "n_frames": n,
              "frames": {str(k): v for k, v in frames.items()},
              "skipped": {str(k): [session.frames[k].sequence, v] for k, v in skipped.items()},
              "truncated": report.truncated, "decoded": not light, "t_read_s": t_read, "t_sync_s": t_sync}
    meta = {"camera": session.camera, "device": session.device, "calibration": session.calibration,
            "gyro": session.gyro, "metadata": session.metadata,
            "truth_calibration": None if truth is None else truth.calibration,
            "truth_gyro": None if truth is None else truth.gyro}
    return {"record": record, "meta": meta}


def _window_session(path: str, plan: dict, index: int) -> tuple[Session, int, str, float]:
    """The session of the frames one frame task needs (its main frame and helpers)."""
    plan = plan.get("value", plan)      # the plan task's answer (see _guard) or the plan itself
    meta, rec = plan["meta"], plan["record"]
    fr = rec["frames"][str(index)]
    t0 = time.perf_counter()
    frames, latents, how = read_frame_window(path, fr["timestamps_ns"])
    t_read = time.perf_counter() - t0
    truth = None
    if meta["truth_calibration"] is not None:
        truth = GroundTruth(calibration=meta["truth_calibration"],
                            latent={f.sequence: latents[f.timestamp_ns] for f in frames if f.timestamp_ns in latents},
                            gyro=meta["truth_gyro"])
    session = Session(camera=meta["camera"], device=meta["device"], calibration=meta["calibration"],
                      frames=tuple(frames), gyro=meta["gyro"], truth=truth, metadata=meta["metadata"])
    return session, index - fr["first"], how, t_read


def _task_pipeline(config: PipelineConfig) -> PipelineConfig:
    """The pipeline config with this worker's thread budget (same numbers, fewer threads)."""
    if not _TASK_THREADS:
        return config
    n = _TASK_THREADS
    helper = None if config.helper_deconv is None else replace(config.helper_deconv, workers=n, tile_threads=n)
    return replace(config, deconv=replace(config.deconv, workers=n, tile_threads=n), helper_deconv=helper)


def _deblur_task(path: str, plan: dict, index: int, config: BatchConfig, image_path: str) -> dict:
    from .metrics import psnr, sharpness
    from .pipeline import deblur_frame

    session, local, how, t_read = _window_session(path, plan, index)
    rec = plan.get("value", plan)["record"]
    cal, R = _cal_from_json(rec["calibration"]), np.array(rec["R_cam_imu"])
    r = deblur_frame(session, local, _task_pipeline(config.pipeline), calibration=cal, R_cam_imu=R)
    main = session.frames[local]
    _write_png(Path(image_path), r.image)
    ref = session.truth.latent.get(main.sequence) if session.truth is not None else None
    row = {"psnr": None if ref is None else psnr(r.image, ref),
           "psnr_input": None if ref is None else psnr(main.image, ref),
           "sharpness": sharpness(r.image), "sharpness_input": sharpness(main.image),
           "blur_px": float(r.kernels.blurriness.mean()), "helpers": len(r.helpers), "read": how,
           "t_read_frames_s": t_read}
    row.update({f"t_{k}_s": v for k, v in r.timings_s.items()})
    return row


def _evaluate_task(path: str, plan: dict, index: int, config: BatchConfig, image_path: str) -> dict:
    from .evaluate import evaluate_session

    session, local, how, t_read = _window_session(path, plan, index)
    rec = plan.get("value", plan)["record"]
    # the plan's calibration, used as the recording's (the sync ran once, in the plan)
    session = replace(session, calibration=_cal_from_json(rec["calibration"]),
                      device=replace(session.device, R_cam_imu=np.array(rec["R_cam_imu"])))
    ecfg = replace(config.evaluation, pipeline=replace(_task_pipeline(config.pipeline), sync_mode="recording"), frame=local)
    numbers, images = evaluate_session(session, ecfg, name=Path(path).name)
    _write_png(Path(image_path), images["multi"])
    methods = numbers["methods"]
    row = {"psnr": methods["multi"].get("psnr"), "psnr_input": methods["blurred"].get("psnr"),
           "sharpness": methods["multi"]["sharpness"], "sharpness_input": methods["blurred"]["sharpness"],
           "blur_px": float(images["_result"].kernels.blurriness.mean()), "helpers": len(numbers["helpers"]),
           "read": how, "t_read_frames_s": t_read}
    for m, s in methods.items():
        for k in ("psnr", "psnr_interior", "ssim", "sharpness"):
            if s.get(k) is not None and m != "blurred":
                row[f"{k}_{m}"] = s[k]
    if session.truth is not None:
        t = session.truth.calibration
        row.update(td_error_ms=(rec["calibration"]["td_ns"] - t.td_ns) / 1e6,
                   focal_error_pct=100.0 * (rec["calibration"]["focal_px"] - t.focal_px) / t.focal_px)
    row.update({f"t_{k}_s": v for k, v in numbers["timings_s"].items()})
    return row


def _sync_task(path: str, config: BatchConfig) -> dict:
    from .recording import read_session
    from .sync import SyncConfig, synchronise

    t0 = time.perf_counter()
    session, _ = read_session(path)
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = synchronise(session, config.pipeline.sync_config or SyncConfig())
    s = res.summary()
    row = {**_cal_row(res.calibration), "sync_verdict": res.verdict, "sync_reason": res.reason,
           "n_pairs": s.get("n_pairs"), "residual_before_px": s.get("residual_before_px"),
           "residual_after_px": s.get("residual_after_px"), "t_read_s": t_read, "t_sync_s": time.perf_counter() - t0}
    if session.truth is not None:
        t = session.truth.calibration
        row.update(td_error_ms=(res.calibration.td_ns - t.td_ns) / 1e6,
                   focal_error_pct=100.0 * (res.calibration.focal_px - t.focal_px) / t.focal_px,
                   readout_error_ms=(res.calibration.readout_ns - t.readout_ns) / 1e6)
    return row


def _import_task(path: str, config: BatchConfig, out_path: str) -> dict:
    from .importers import convert

    out = Path(out_path)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        counts = convert(path, tmp, **config.import_options)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"format": counts.get("format"), "frames_imported": counts.get("frames"),
            "gyro_samples": counts.get("gyro_samples")}


# --------------------------------------------------------------------------- the driver
def _check_outputs(inputs: list[_Input], outdir: Path) -> None:
    if outdir.exists() and not outdir.is_dir():
        raise ValidationError(f"{outdir}: the output folder is an existing file")
    out_r = outdir.resolve()
    for inp in inputs:
        p = Path(inp.identity[0])
        if p == out_r:
            raise ValidationError(f"{outdir}: the output folder is the input {inp.path}")
        if p.is_relative_to(out_r / RECORD_DIR) or p.is_relative_to(out_r / "images") \
                or p.is_relative_to(out_r / "recordings") or p in (out_r / "table.csv", out_r / "summary.html"):
            raise ValidationError(f"{inp.path}: this input lies where the batch writes its outputs in {outdir}; "
                                  f"choose another output folder")


def _prepare_inputs(paths, what: str) -> list[_Input]:
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValidationError("batch: no inputs given")
    for p in paths:
        if not p.exists():
            raise ValidationError(f"{p}: no such file or folder")
        if what != "import" and not p.is_file():
            raise ValidationError(f"{p}: not a file (a phonedeblur .mcap recording; folders only with --what import)")
    seen = {}
    for p in paths:
        r = p.resolve()
        if r in seen:
            raise ValidationError(f"{p}: given twice (also as {seen[r]})")
        seen[r] = p
    return [_Input(str(p), n, _identity(p)) for p, n in zip(paths, _names(paths))]


def _check_scheduler(scheduler: str) -> None:
    if not re.fullmatch(r"(tcp|tls|inproc|ws|wss|ucx)://[^\s/:]+(:\d+)?/?", scheduler):
        raise ValidationError(f"batch: --scheduler {scheduler!r} is not an address like tcp://HOST:PORT")


def start_cluster(workers: int | None = None, *, processes: bool = True, dashboard: bool = True):
    """``(client, cluster)``: the embedded LocalCluster :func:`run` starts by default.

    ``workers`` single-threaded workers (default :func:`default_workers`); with processes, each
    task may use ``cores // workers`` threads inside (the deconvolution's FFTs and tiles, BLAS;
    OpenCV keeps its own count, on which its warps' results depend). Close both after use.
    """
    return _start(None, workers or default_workers(), processes, dashboard)


def _start(scheduler, workers, processes, dashboard, connect_timeout_s=10.0):
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=f"{connect_timeout_s}s")
        except (OSError, TimeoutError) as e:
            raise PhonedeblurError(f"batch: cannot reach the Dask scheduler at {scheduler}: {e}") from None
        return client, None
    try:
        import bokeh  # noqa: F401 - the dashboard's pages need it
        dashboard = bool(dashboard)
    except ImportError:
        dashboard = False
    # the scheduler always serves HTTP (health, metrics): on a free port, so clusters never clash
    threads = max(1, default_workers() // max(1, workers)) if processes else None
    env = {k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")} if threads else {}
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes, dashboard_address=":0",
                           scheduler_kwargs={"dashboard": dashboard}, silence_logs=logging.ERROR,
                           **({"env": env} if env else {}))
    client = Client(cluster)
    client.register_plugin(_WorkerSetup(threads))
    return client, cluster


#: Threads one task may use inside (FFTs, tiles), set on the workers of an embedded cluster of
#: processes: the cores shared out between the workers, so that they do not oversubscribe them.
_TASK_THREADS: int | None = None


class _WorkerSetup(WorkerPlugin):
    """Worker plugin of the embedded cluster: a thread budget per task (cores / workers: the
    deconvolution's FFT workers and tile threads, BLAS; the numerical result does not depend
    on them — OpenCV's threads are not limited, its warps depend on them), and the GL
    rectifier's context released in the thread that made it (the task thread) when the worker
    closes, instead of by ``atexit`` from another thread."""

    name = "phonedeblur-worker-setup"

    def __init__(self, threads: int | None):
        self.threads = threads

    def setup(self, worker):
        # OpenCV's own thread count is left alone: cv2.warpPerspective's output depends on it
        # (docs/deconvolution.md), and a batch must give the results of a sequential run
        global _TASK_THREADS
        if self.threads:
            _TASK_THREADS = self.threads

    def teardown(self, worker):
        import asyncio

        from .rolling_shutter import release_default

        ex = getattr(worker, "executors", {}).get("default")
        try:
            return asyncio.wrap_future(ex.submit(release_default)) if ex is not None else None
        except RuntimeError:  # the executor is already shut down
            return None


class _Records:
    """Task records on disk: ``OUTDIR/.batch/<recording>/<task>.json``."""

    def __init__(self, outdir: Path, chash: str):
        self.root = outdir / RECORD_DIR
        self.chash = chash

    def path(self, inp: _Input, task: str) -> Path:
        return self.root / inp.name / f"{task}.json"

    def load(self, inp: _Input, task: str) -> dict | None:
        p = self.path(inp, task)
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError):
            return None
        if d.get("config_hash") != self.chash or d.get("input") != list(inp.identity):
            return None
        return d

    def save(self, inp: _Input, task: str, payload: dict) -> None:
        d = {"config_hash": self.chash, "input": list(inp.identity), **payload}
        _atomic_write(self.path(inp, task), json.dumps(d, default=_json_default, indent=1).encode())


def run(inputs, outdir, *, what: str = "deblur", frames: str = "middle", config: BatchConfig | None = None,
        scheduler: str | None = None, workers: int | None = None, client=None, processes: bool = True,
        dashboard: bool = True, job: Job | None = None, on_cluster: Callable | None = None,
        connect_timeout_s: float = 10.0) -> BatchResult:
    """Run a batch and return its table (also written to ``OUTDIR/table.csv``).

    Parameters
    ----------
    inputs : paths
        Recordings (``.mcap``), or for ``what="import"`` third-party sources.
    outdir : path
        Where outputs go (created). It is also where a re-run finds what is done.
    what, frames : str
        See :class:`BatchConfig` (ignored when ``config`` is given).
    config : BatchConfig, optional
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler; default: an embedded LocalCluster.
    workers : int, optional
        Workers of the embedded cluster (default :func:`default_workers`: one per core).
    client : distributed.Client, optional
        Use this client (its cluster stays up afterwards); excludes ``scheduler``/``workers``.
    processes : bool
        Embedded cluster of worker processes (default) or of threads in this process.
    dashboard : bool
        Start the embedded cluster's dashboard (needs bokeh) on a free port.
    job : phonedeblur.job.Job, optional
        ``job.progress(stage, done, total)`` as tasks finish (``stage`` names the task and
        its status; ``done`` of ``total`` rows); cancelling the job (from a callback or
        another thread) cancels the outstanding tasks and raises
        :class:`~phonedeblur.errors.Cancelled`: what finished is recorded, so a re-run goes on
        from there.
    on_cluster : callable(dashboard: str | None, workers: int), optional
        Called once the cluster is up (not at all when every row is already done).
    connect_timeout_s : float
        How long to try reaching ``scheduler``.

    Raises
    ------
    ValidationError
        Bad arguments (no inputs, a missing input, an output path that is an input, a bad
        scheduler address, workers < 1), before any work.
    PhonedeblurError
        The scheduler cannot be reached.
    Cancelled
        ``job`` was cancelled.
    """
    config = config or BatchConfig(what=what, frames=frames)
    if scheduler is not None and (workers is not None or client is not None):
        raise ValidationError("batch: --scheduler and --workers exclude each other (the cluster has its workers)")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValidationError(f"batch: --workers must be a whole number >= 1, got {workers!r}")
    if scheduler is not None:
        _check_scheduler(scheduler)
    items = _prepare_inputs(inputs, config.what)
    outdir = Path(outdir)
    _check_outputs(items, outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    chash = config.hash()
    records = _Records(outdir, chash)

    state = {"client": client, "cluster": None, "dashboard": None, "workers": 0}

    def get_client():
        """The client, the cluster started on first use (a re-run with nothing to do starts none)."""
        if state["client"] is None:
            state["client"], state["cluster"] = _start(
                scheduler, workers or (default_workers() if scheduler is None else None), processes, dashboard,
                connect_timeout_s)
            state["own"] = True
        if "info" not in state:
            c = state["client"]
            state["info"] = True
            state["dashboard"] = getattr(c, "dashboard_link", None) \
                if state["cluster"] is None or (dashboard and _has_dashboard()) else None
            state["workers"] = len(c.scheduler_info().get("workers", {}))
            if on_cluster is not None:
                on_cluster(state["dashboard"], state["workers"])
        return state["client"]

    try:
        rows, ran, reused, elapsed = _drive(get_client, items, outdir, config, records, as_job(job))
    finally:
        if state.get("own"):
            state["client"].close()
            if state["cluster"] is not None:
                state["cluster"].close()
    table_path = outdir / "table.csv"
    write_table(rows, table_path)
    report_path = outdir / "summary.html"
    _atomic_write(report_path, summary_html(rows, config, chash, items, elapsed).encode("utf-8"))
    return BatchResult(rows=rows, table_path=table_path, report_path=report_path, dashboard=state["dashboard"],
                       ran=ran, reused=reused, elapsed_s=elapsed, workers=state["workers"])


def _has_dashboard() -> bool:
    try:
        import bokeh  # noqa: F401 - the dashboard's pages need it
        return True
    except ImportError:
        return False


def _frame_task_name(index: int, seq: int) -> str:
    return f"frame_{index:05d}_seq{seq}"


def _drive(get_client, items: list[_Input], outdir: Path, config: BatchConfig, records: _Records, job: Job):
    """Submit the tasks, follow them to the end, retry crashes once; returns the rows."""
    import threading

    from distributed import as_completed

    chash = config.hash()
    rows: dict[tuple, dict] = {}            # (input order, frame index or -1) -> row
    pending = None                           # as_completed, made with the first submission
    meta: dict = {}                          # future key -> (kind, input idx, frame, attempt, fn, args)
    plans: dict[int, dict] = {}              # input idx -> plan record
    futs: dict = {}                          # future key -> the outstanding future
    counter = {"ran": 0, "reused": 0, "done": 0, "total": 0}
    t_start = time.perf_counter()

    def base(inp: _Input) -> dict:
        return {"recording": inp.name, "what": config.what, "config_hash": chash, "input": inp.path}

    def note(stage):
        job.progress(stage, counter["done"], counter["total"])      # raises Cancelled when cancelled

    def submit(kind, k, frame, attempt, fn, *args):
        nonlocal pending, t_start
        client = get_client()
        fut = client.submit(_guard, fn, *args, pure=False,
                            key=f"{kind}-{items[k].name}-{frame}-{chash}-{attempt}-{time.monotonic_ns()}")
        meta[fut.key] = (kind, k, frame, attempt, fn, args)
        futs[fut.key] = fut
        if pending is None:
            t_start = time.perf_counter()      # the cluster is up: time the work, not its start
            pending = as_completed([fut])
        else:
            pending.add(fut)

    def finish_row(k, frame, row, task):
        rows[(k, frame)] = row
        if row["status"] != "failed":          # crashes are retried by the next run
            records.save(items[k], task, {"row": row})
        counter["done"] += 1
        note(f"{items[k].name}{'' if frame < 0 else f' frame {frame}'}: {row['status']}")

    def cached(k, task) -> dict | None:
        d = records.load(items[k], task)
        if d is None or "row" not in d:
            return None
        out = d["row"].get("output")
        if d["row"]["status"] == "ok" and out and not (outdir / out).exists():
            return None                        # its output was deleted: do it again
        return d["row"]

    def take(k, frame, row):
        rows[(k, frame)] = row
        counter["reused"] += 1
        counter["done"] += 1
        counter["total"] += 1

    def frame_tasks(plan_rec):
        out = [(int(i), _frame_task_name(int(i), fr["sequence"])) for i, fr in plan_rec["frames"].items()]
        return out + [(int(i), _frame_task_name(int(i), s)) for i, (s, _) in plan_rec["skipped"].items()]

    for k, inp in enumerate(items):
        if config.what in ("sync", "import"):
            row = cached(k, config.what)
            if row is not None:
                take(k, -1, row)
            elif config.what == "sync":
                counter["total"] += 1
                submit("sync", k, -1, 1, _sync_task, inp.path, config)
            else:
                counter["total"] += 1
                out = outdir / "recordings" / f"{inp.name}.mcap"
                submit("import", k, -1, 1, _import_task, inp.path, config, str(out))
            continue
        row = cached(k, "plan_error")
        if row is not None:
            take(k, -1, row)
            continue
        d = records.load(inp, "plan")
        known = None if d is None else d["plan"]
        if known is not None:
            done = {i: cached(k, t) for i, t in frame_tasks(known)}
            if all(r is not None for r in done.values()):
                for i, r in done.items():
                    take(k, i, r)
                continue
        counter["total"] += 1
        submit("plan", k, -1, 1, _plan, inp.path, config, known)
    note("submitted")
    if pending is None:
        return [rows[key] for key in sorted(rows)], 0, counter["reused"], 0.0

    # a cancel from another thread (a GUI's button) while this one waits on the cluster
    stop = threading.Event()

    def watch():
        while not stop.wait(0.2):
            if job.cancelled:
                futures = list(futs.values())
                if futures:
                    get_client().cancel(futures)
                return

    watcher = threading.Thread(target=watch, name="batch-cancel-watch", daemon=True)
    watcher.start()
    try:
        for fut in pending:
            job.check("while the batch ran")
            kind, k, frame, attempt, fn, args = meta.pop(fut.key)
            futs.pop(fut.key, None)
            inp = items[k]
            if fut.status != "finished":
                try:
                    exc = fut.exception()
                    err = f"{type(exc).__name__}: {exc}"
                except Exception as e:  # noqa: BLE001 - a cancelled future, a lost connection
                    err = f"{type(e).__name__}: {e}"
                if attempt == 1:
                    log.warning("%s %s %s failed (%s); retrying once", inp.name, kind, frame, err)
                    submit(kind, k, frame, 2, fn, *args)
                    continue
                out = {"ok": False, "error": err, "crash": True, "task_s": None, "worker": None}
            else:
                out = fut.result()
            counter["ran"] += 1
            status = "ok" if out["ok"] else ("failed" if out.get("crash") else "error")
            common = {"attempts": attempt, "worker": out.get("worker")}
            if kind == "plan" and out["ok"]:
                plan_rec = out["value"]["record"]
                plans[k] = plan_rec
                records.save(inp, "plan", {"plan": plan_rec, "task_s": out["task_s"], "worker": out.get("worker")})
                counter["done"] += 1
                for idx_s, (seq, why) in plan_rec["skipped"].items():
                    counter["total"] += 1
                    row = _plan_row(base(inp), plan_rec, int(idx_s), seq)
                    row.update(status="skipped", error=why, attempts=0, worker=None)
                    finish_row(k, int(idx_s), row, _frame_task_name(int(idx_s), seq))
                task_fn = _evaluate_task if config.what == "evaluate" else _deblur_task
                for idx_s, fr in plan_rec["frames"].items():
                    idx = int(idx_s)
                    row = cached(k, _frame_task_name(idx, fr["sequence"]))
                    if row is not None:
                        take(k, idx, row)
                        continue
                    counter["total"] += 1
                    img = outdir / "images" / inp.name / f"frame_{fr['sequence']:06d}.png"
                    # the plan's future, not its value: the scheduler moves it worker to worker
                    submit("frame", k, idx, 1, task_fn, inp.path, fut, idx, config, str(img))
                note(f"{inp.name}: planned")
            elif kind == "frame":
                plan_rec = plans[k]
                fr = plan_rec["frames"][str(frame)]
                row = _plan_row(base(inp), plan_rec, frame, fr["sequence"])
                row.update(status=status, error=None if out["ok"] else out["error"], **common)
                if out["ok"]:
                    row.update(out["value"])
                    row["output"] = f"images/{inp.name}/frame_{fr['sequence']:06d}.png"
                row["t_task_s"] = out["task_s"]
                finish_row(k, frame, row, _frame_task_name(frame, fr["sequence"]))
            else:  # sync, import, or a plan that failed: one row for the recording
                row = {**base(inp), "frame": None, "sequence": None, "status": status,
                       "error": None if out["ok"] else out["error"], **common}
                if out["ok"]:
                    row.update(out["value"])
                    if kind == "import":
                        row["output"] = f"recordings/{inp.name}.mcap"
                row["t_task_s"] = out["task_s"]
                finish_row(k, -1, row, "plan_error" if kind == "plan" else kind)
    finally:
        stop.set()
        if job.cancelled and futs:
            get_client().cancel(list(futs.values()))
    elapsed = time.perf_counter() - t_start
    ordered = [rows[key] for key in sorted(rows)]
    return ordered, counter["ran"], counter["reused"], elapsed


def _plan_row(b: dict, plan_rec: dict, index: int, seq: int) -> dict:
    cal = _cal_from_json(plan_rec["calibration"])
    row = {**b, "frame": index, "sequence": seq, "calibration": plan_rec.get("calibration_how"), **_cal_row(cal),
           "sync_verdict": plan_rec["sync_verdict"]}
    if plan_rec.get("sync_failed"):
        row["sync_failed"] = plan_rec["sync_failed"]
    return row


# --------------------------------------------------------------------------- outputs
def columns(rows: list[dict]) -> list[str]:
    """The table's columns: :data:`COLUMNS`, then the others in first-seen order, timings (``t_*``) last."""
    extra, timing = [], []
    for r in rows:
        for c in r:
            if c not in COLUMNS and c not in extra and c not in timing:
                (timing if c.startswith("t_") else extra).append(c)
    return COLUMNS + extra + timing


def write_table(rows: list[dict], path: Path) -> None:
    """CSV of the rows (empty cells for missing values; floats as Python writes them, exact)."""
    import io

    cols = columns(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: ("" if r.get(c) is None else r[c]) for c in cols})
    _atomic_write(path, buf.getvalue().encode("utf-8"))


def read_table(path: str | Path) -> list[dict]:
    """Rows of a table written by :func:`write_table` (numbers parsed back, empty cells None)."""
    out = []
    with open(path, newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            row = {}
            for k, v in r.items():
                if v == "":
                    row[k] = None
                    continue
                try:
                    row[k] = int(v)
                except ValueError:
                    try:
                        row[k] = float(v)
                    except ValueError:
                        row[k] = v
            out.append(row)
    return out


def summary_html(rows: list[dict], config: BatchConfig, chash: str, items: list[_Input], elapsed: float) -> str:
    """One HTML page over all inputs: counts, a row per recording, every row, errors, thumbnails."""
    import html

    from .report import render_html, table

    counts = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    head = (f"<p>{len(items)} input(s), {len(rows)} row(s): "
            + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
            + f". what: <b>{html.escape(config.what)}</b>"
            + (f", frames: <b>{html.escape(config.frames)}</b>" if config.what in ("deblur", "evaluate") else "")
            + f"; config hash {chash}; phonedeblur {__version__}; this run {elapsed:.1f} s "
              f"(rows from earlier runs keep their own timings).</p>")
    per = []
    for inp in items:
        mine = [r for r in rows if r["recording"] == inp.name]
        ok = [r for r in mine if r["status"] == "ok"]
        gains = [r["psnr"] - r["psnr_input"] for r in ok if r.get("psnr") is not None and r.get("psnr_input") is not None]
        first = mine[0] if mine else {}
        per.append({"recording": inp.name, "rows": len(mine), "ok": len(ok),
                    "errors": sum(r["status"] in ("error", "failed") for r in mine),
                    "calibration_source": first.get("calibration_source"), "sync_verdict": first.get("sync_verdict"),
                    "td_ms": first.get("td_ms"), "focal_px": first.get("focal_px"),
                    "mean_psnr_gain_db": float(np.mean(gains)) if gains else None,
                    "mean_sharpness": float(np.mean([r["sharpness"] for r in ok if r.get("sharpness") is not None]))
                    if any(r.get("sharpness") is not None for r in ok) else None,
                    "input": inp.path})
    sections = [{"title": "overview", "html": head + table(per, list(per[0]) if per else [])}]
    cols = [c for c in columns(rows) if c not in ("input", "config_hash", "what")]
    sections.append({"title": "every row", "html": table(rows, cols)})
    bad = [r for r in rows if r["status"] in ("error", "failed")]
    if bad:
        sections.append({"title": "errors", "html": "<ul>" + "".join(
            f"<li><b>{html.escape(str(r['recording']))}</b>"
            f"{'' if r.get('frame') is None else ' frame ' + str(r['frame'])} ({r['status']}): "
            f"{html.escape(str(r.get('error')))}</li>" for r in bad) + "</ul>"})
    thumbs = [r for r in rows if r["status"] == "ok" and str(r.get("output", "")).endswith(".png")][:60]
    if thumbs:
        cells = "".join(
            f"<figure class='crop'><a href='{html.escape(r['output'])}'><img width='240' loading='lazy' "
            f"src='{html.escape(r['output'])}' alt='{html.escape(r['output'])}'></a><figcaption class='note'>"
            f"{html.escape(r['recording'])} frame {r['frame']}"
            + ("" if r.get("psnr") is None else f", {r['psnr']:.2f} dB") + "</figcaption></figure>"
            for r in thumbs)
        sections.append({"title": "outputs" + (" (first 60)" if len(thumbs) == 60 else ""),
                         "html": f"<div class='crops'>{cells}</div>"})
    return render_html("phonedeblur batch", sections)


def comparable(rows: list[dict]) -> list[dict]:
    """Rows without the columns that vary from run to run (timings, worker, attempts, read path)."""
    drop = set(RUN_COLUMNS) | {"read"}
    return [{k: v for k, v in r.items() if not k.startswith("t_") and k not in drop} for r in rows]



__all__ = [
    "BatchConfig", "BatchResult", "COLUMNS", "FRAMES", "RECORD_DIR", "RUN_COLUMNS", "WHAT", "columns",
    "code_hash", "comparable", "default_workers", "read_frame_window", "read_table", "run", "start_cluster",
    "summary_html", "write_table"
]
