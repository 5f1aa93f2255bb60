"""Live ingest: record, accumulate, synchronise frame by frame, deblur on request.

One streaming pipeline for a live link and for a replayed file alike: it consumes the
events of a :class:`~phonedeblur.source.MessageSource` (:mod:`phonedeblur.source`).

* :class:`IncrementalRecorder` is a source tap: it writes every message through
  :meth:`RecordingWriter.write_raw` (bytes and log times as received, so the recording
  equals what the device sent, message for message) and flushes the file every
  ``flush_interval_s``, so a crash or ``kill -9`` loses at most the messages of the last
  flush interval (plus whatever the OS had not yet delivered from the port).
* :class:`LiveState` accumulates the session: device (hello), camera, calibration, gyro,
  and frames (JPEG bytes kept for the last ``keep_frames``, decoded on demand).
* :class:`LivePipeline` runs per-frame hooks (:class:`FrameHook`; :class:`SyncHook`
  wraps the EKF of :mod:`phonedeblur.sync` when it is installed) once the gyro covers a
  frame's exposure, reports a status every ``status_interval_s``, and deblurs a frame
  on request (a ``Shutter`` from the device, :meth:`LivePipeline.request_deblur` from a
  key press) or at the end, with :func:`phonedeblur.pipeline.deblur_frame` on the
  session accumulated so far (a window of frames around the requested one).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from .errors import PhonedeblurError
from .model import Calibration, DeviceInfo, GyroSeries, Session
from .ingest import IngestLimits, SessionAssembler
from .recording import DEFAULT_CHUNK_SIZE, RecordingWriter
from .source import MessageSource, SourceEvent, hello_device, hello_device_metadata, hello_metadata

if TYPE_CHECKING:
    from .sync.config import SyncConfig

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- recording
class IncrementalRecorder:
    """A source tap that writes a recording as messages arrive.

    Parameters
    ----------
    path : str or Path
        Output ``.mcap``.
    flush_interval_s : float
        Flush (end the chunk, flush the file) at most this long after a message arrived.
    chunk_size : int
        Chunk size of the writer (a chunk also ends at each flush).
    extra_metadata : dict, optional
        Added to the recording metadata (after the hello's).
    max_early_messages : int
        Messages that arrive before a hello (a lost hello) are held, up to this many; then
        the recording starts with an unknown device.

    Thread safety: calls may come from the link's reader thread while the pipeline calls
    :meth:`maybe_flush`; a lock serialises them.
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.2, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 extra_metadata: dict | None = None, max_early_messages: int = 512, fsync: bool = False):
        self.path = str(path)
        self.flush_interval_s = float(flush_interval_s)
        self.extra_metadata = dict(extra_metadata or {})
        self.max_early_messages = max_early_messages
        self.fsync = fsync
        self._writer = RecordingWriter(self.path, chunk_size=chunk_size)
        self._lock = threading.Lock()
        self._early: list[SourceEvent] = []
        self._started = False
        self._closed = False
        self._dirty_since: float | None = None
        self.messages = 0
        self.flushes = 0
        self.last_log_time_ns: int | None = None
        self.error: str | None = None

    def _start(self, device: DeviceInfo, metadata: dict) -> None:
        meta = dict(metadata)
        meta.update(self.extra_metadata)
        self._writer.start(device, extra_metadata=meta)
        self._started = True
        for ev in self._early:
            self._write(ev)
        self._early.clear()
        self._flush()

    @property
    def negative_times(self) -> int:
        """Messages with a negative time, recorded with log time 0 (MCAP times are unsigned)."""
        return self._writer.negative_times

    def __call__(self, event: SourceEvent) -> None:
        """Record one event. Never raises (it runs in the link's reader thread): a write
        that fails (disk full, ...) stops the recording and is kept in :attr:`error`."""
        with self._lock:
            if self._closed or self.error is not None:
                return
            try:
                self._record(event)
            except Exception as e:  # noqa: BLE001  (reported in the summary, the ingest goes on)
                self.error = f"{type(e).__name__}: {e}"
                log.error("%s: recording stopped: %s", self.path, self.error)

    def _record(self, event: SourceEvent) -> None:
        if event.kind == "hello":
            if not self._started:
                hello = event.decode()
                self._start(hello_device(hello), hello_metadata(hello))
            return
        if event.kind != "message":
            return
        if not self._started:
            self._early.append(event)
            if len(self._early) >= self.max_early_messages:
                log.warning("%s: no hello after %d messages; recording with an unknown device",
                            self.path, len(self._early))
                self._start(DeviceInfo(), {"device_unknown": "no hello received"})
            return
        self._write(event)
        now = time.monotonic()
        if self._dirty_since is None:
            self._dirty_since = now
        elif now - self._dirty_since >= self.flush_interval_s:
            self._flush()

    def _write(self, ev: SourceEvent) -> None:
        self._writer.write_raw(ev.topic, ev.data, ev.log_time_ns)
        self.messages += 1
        self.last_log_time_ns = ev.log_time_ns
        if self._dirty_since is None:
            self._dirty_since = time.monotonic()

    def _flush(self) -> None:
        self._writer.flush(fsync=self.fsync)
        self.flushes += 1
        self._dirty_since = None

    def maybe_flush(self) -> None:
        """Flush if something has waited for ``flush_interval_s`` (call this periodically)."""
        with self._lock:
            if (self._started and not self._closed and self.error is None and self._dirty_since is not None
                    and time.monotonic() - self._dirty_since >= self.flush_interval_s):
                try:
                    self._flush()
                except Exception as e:  # noqa: BLE001
                    self.error = f"{type(e).__name__}: {e}"

    def close(self) -> None:
        """Finish the file (summary and footer). Safe to call twice; a failure is kept in
        :attr:`error`."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if not self._started:
                    self._start(DeviceInfo(), {"device_unknown": "no hello received"})
                self._writer.finish()
            except Exception as e:  # noqa: BLE001
                self.error = self.error or f"{type(e).__name__}: {e}"


# --------------------------------------------------------------------------- state
class LiveState(SessionAssembler):
    """The session accumulated from the events so far: the one ingest
    (:class:`phonedeblur.ingest.SessionAssembler`, the same checks as reading a file)
    fed by a source's events, keeping the newest ``keep_frames`` encoded images.

    Parameters
    ----------
    keep_frames : int
        Encoded images kept (older frames keep their metadata only).
    decoded_cache : int
        Decoded images kept.
    limits : IngestLimits, optional
        Other bounds (``keep_images`` is set from ``keep_frames``; truth is not kept).
    """

    def __init__(self, *, keep_frames: int = 300, decoded_cache: int = 8, limits: IngestLimits | None = None,
                 where: str = "live"):
        base = limits or IngestLimits()
        super().__init__(where, replace(base, keep_images=keep_frames, keep_truth=False))
        self.keep_frames = keep_frames
        self.decoded_cache = decoded_cache
        self.hello = None
        self.events = collections.Counter()

    # -- feeding
    def add_hello(self, hello) -> None:
        """A device's hello: its device info (a rotation off by rounding is
        re-orthonormalised, noted) and metadata (nominal intrinsics among them)."""
        self.hello = hello
        self.metadata = hello_metadata(hello)
        self.set_device(hello_device_metadata(hello), f"{self.where}: hello")

    def add_message(self, ev: SourceEvent):
        """Take one message event; returns a :class:`GyroSeries` for new gyro, the index of a
        completed frame, or ``None``."""
        self.events[ev.topic] += 1
        return self.add(ev.topic, ev.data, ev.log_time_ns)

    # -- views
    def current_calibration(self) -> Calibration:
        return self.calibration()

    def frame_end_gyro_ns(self, index: int, calibration: Calibration | None = None) -> int:
        """Gyro-clock time at which the last row of frame ``index`` ends its exposure."""
        info = self.frames[index].info
        cal = calibration or self.current_calibration()
        return int(info.timestamp_ns + cal.td_ns + max(cal.readout_ns, info.readout_ns) + info.exposure_ns)

    def index_of_sequence(self, sequence: int) -> int | None:
        for i in range(len(self.frames) - 1, -1, -1):
            if self.frames[i].info.sequence == sequence:
                return i
        return None

    def session(self, index: int | None = None, *, frames: int = 17,
                calibration: Calibration | None = None) -> tuple[Session, int]:
        """A :class:`Session` of ``frames`` consecutive frames holding ``index`` (default:
        the newest), centred on it where the stream allows and shifted at its ends so that
        a frame near the start or the newest one still gets ``frames`` frames (frames
        whose image was released or refused are left out), with all gyro so far; returns
        it and ``index``'s position in it."""
        if not self.frames:
            raise PhonedeblurError(f"{self.where}: no complete frame received yet")
        index = len(self.frames) - 1 if index is None else index
        n = max(int(frames), 1)
        lo = max(0, min(index - (n - 1) // 2, len(self.frames) - n))
        hi = min(len(self.frames), lo + n)
        kept = [i for i in range(lo, hi) if self.frames[i].data is not None]
        s = self.window_session(kept, calibration)
        seq = self.frames[index].info.sequence
        pos = next((k for k, f in enumerate(s.frames) if f.sequence == seq), None)
        if pos is None:
            raise PhonedeblurError(f"{self.where}: frame {seq} is not available (image released or refused)")
        return s, pos


# --------------------------------------------------------------------------- hooks
class FrameHook:
    """A per-frame stage of the live pipeline (subclass and override what you need).

    ``on_gyro`` gets every new gyro piece, ``on_frame`` every complete frame once the
    gyro covers its exposure (in order; frames may be skipped if the pipeline fell
    behind). ``status`` returns short fields for the status line; ``calibration`` the
    hook's best calibration, if it estimates one (used for deblurring).
    """

    name = "hook"

    def on_gyro(self, state: LiveState, gyro: GyroSeries) -> None:
        pass

    def on_frame(self, state: LiveState, index: int) -> None:
        pass

    def status(self) -> dict:
        return {}

    def calibration(self) -> Calibration | None:
        return None

    def R_cam_imu(self) -> np.ndarray | None:
        """The hook's estimate of ``R_cam_imu`` with :meth:`calibration` (``None``: the device's)."""
        return None

    def close(self, state: LiveState) -> dict:
        return {}


class SyncHook(FrameHook):
    """Continuous gyro-camera synchronisation with ``phonedeblur.sync.SyncFilter`` (the EKF).

    The filter is created at the first frame (camera and nominal calibration known by
    then) and fed all gyro so far; from then on every gyro piece and every frame.
    """

    name = "sync"

    def __init__(self, config=None):
        from . import sync  # noqa: F401  (ImportError: sync is not installed)

        self._sync = sync
        self.config = config if config is not None else sync.SyncConfig()
        self.filter = None
        self.estimate = None
        self.failures = 0
        self.seconds = 0.0
        #: (frames received, newest frame's timestamp ns) when the filter first initialised
        self.initialised_at: tuple[int, int] | None = None

    def _note(self, state) -> None:
        self.estimate = self.filter.estimate()
        if self.initialised_at is None and self.estimate.initialised and state.frames:
            self.initialised_at = (state.n_frames, state.frames[-1].info.timestamp_ns)
            log.info("live sync: initialised with %d frames received", state.n_frames)

    def on_gyro(self, state, gyro):
        if self.filter is not None:
            t = time.perf_counter()
            try:
                was = self.filter.initialised
                self.filter.add_gyro(gyro)   # may initialise: the pairs waited for this gyro
                if not was and self.filter.initialised:
                    self._note(state)
            except PhonedeblurError as e:
                self.failures += 1
                log.warning("live sync: gyro: %s", e)
            finally:
                self.seconds += time.perf_counter() - t

    def on_frame(self, state, index):
        t = time.perf_counter()
        try:
            if self.filter is None:
                if state.camera is None:
                    return
                self.filter = self._sync.SyncFilter(state.camera, state.current_calibration(),
                                                    state.device.R_cam_imu, self.config)
                g = state.gyro()
                if len(g):
                    self.filter.add_gyro(g)
            # a converged filter tracks one frame in a few: skip the JPEG decode of the others
            if self.filter.wants_frame():
                self.filter.add_frame(state.frame(index))
            else:
                self.filter.skip_frame()
            self._note(state)
        except PhonedeblurError as e:
            self.failures += 1
            log.warning("live sync: frame %d: %s", index, e)
        finally:
            self.seconds += time.perf_counter() - t

    def status(self) -> dict:
        e = self.estimate
        if e is None:
            return {"sync": "waiting"}
        if not e.initialised:
            return {"sync": f"initialising ({e.frames} frames, {e.pending} pairs)"}
        c = e.calibration
        std = c.std or {}
        td_std = std.get("td_ns")
        return {"sync": f"td {c.td_ns / 1e6:.2f}" + (f"±{td_std / 1e6:.2f}" if td_std else "")
                + f" ms f {c.focal_px:.0f} px ro {c.readout_ns / 1e6:.1f} ms ({e.pairs_used} updates)"}

    def calibration(self):
        e = self.estimate
        return e.calibration if e is not None and e.initialised else None

    def R_cam_imu(self):
        e = self.estimate
        return e.R_cam_imu if e is not None and e.initialised else None

    def close(self, state):
        out = {"sync_seconds": self.seconds, "sync_failures": self.failures,
               "sync_initialised_at_frame": None if self.initialised_at is None else self.initialised_at[0]}
        if self.filter is not None:
            try:
                r = self.filter.result()
                out["sync"] = self._honest_std(r) if hasattr(r, "summary") else str(r)
            except PhonedeblurError as e:
                out["sync"] = f"failed: {e}"
        return out

    def _honest_std(self, result) -> dict:
        """The result's summary with one-sigmas no smaller than the filter's own.

        The sync scales the EKF covariance by the a-posteriori variance factor (mean
        squared residual / ``pixel_sigma_px²``). On the live link's sessions the residuals
        are far below the assumed 0.5 px (0.05–0.33 px RMS), so the factor shrank the
        one-sigmas 3–13×, while the errors are dominated by what per-feature noise does not
        describe (errors shared by the features of a pair and by neighbouring pairs, model
        approximations): over 12 simulated sessions only 67 % (td), 17 % (focal) and 42 %
        (readout) of the errors were within the stated 2σ
        (``benchmarks/live_sync_coverage.py``). The factor is therefore applied only when
        it inflates: ``P = P_ekf · max(1, factor)`` (the status line already showed
        ``P_ekf``). The verdict is re-checked against ``max_std`` with these one-sigmas."""
        from .sync.ekf import calibration_from_state

        out = result.summary()
        ekf = self.filter.ekf
        P = np.asarray(result.covariance, float)
        if ekf is None or not np.all(np.isfinite(P)) or not P[0, 0] > 0 or not ekf.P[0, 0] > 0:
            return out
        factor = float(P[0, 0] / ekf.P[0, 0])
        cal = calibration_from_state(ekf.x, ekf.P * max(1.0, factor))
        s = cal.std
        # never below what the result states (it holds the cross-validation's widening too)
        out.update(td_std_ms=max(s["td_ns"] / 1e6, out["td_std_ms"]),
                   focal_std_px=max(s["focal_px"], out["focal_std_px"]),
                   readout_std_ms=max(s["readout_ns"] / 1e6, out["readout_std_ms"]),
                   bias_std_rad_s=[max(s[f"bias_{a}_rad_s"], b) for a, b in zip("xyz", out["bias_std_rad_s"])],
                   variance_factor=factor,
                   std_note=("one-sigmas of the EKF (pixel_sigma_px noise model); the residual variance factor "
                             f"{factor:.3g} is applied only when > 1"))
        ms = self.config.max_std
        wide = []
        if out["td_std_ms"] > ms["td_ms"]:
            wide.append(f"td std {out['td_std_ms']:.2f} ms > {ms['td_ms']} ms")
        if out["focal_std_px"] / max(cal.focal_px, 1e-9) > ms["focal_rel"]:
            wide.append(f"focal std {100 * out['focal_std_px'] / cal.focal_px:.1f} % > {100 * ms['focal_rel']:.0f} %")
        if self.config.estimate_readout and out["readout_std_ms"] > ms["readout_ms"]:
            wide.append(f"readout std {out['readout_std_ms']:.2f} ms > {ms['readout_ms']} ms")
        if wide and out["verdict"] == "good":
            out["verdict"], out["reason"] = "weak_motion", "; ".join(wide)
        return out


def default_hooks(*, sync: bool = True) -> list[FrameHook]:
    """The hooks the CLI uses: :class:`SyncHook` if ``phonedeblur.sync`` is importable."""
    hooks: list[FrameHook] = []
    if sync:
        try:
            hooks.append(SyncHook())
        except ImportError as e:
            log.warning("live: phonedeblur.sync is not available (%s); running without sync", e)
    return hooks


# --------------------------------------------------------------------------- pipeline
@dataclass(frozen=True)
class LiveConfig:
    """Live pipeline settings.

    Attributes
    ----------
    status_interval_s : float
        How often ``on_status`` is called (wall time).
    gyro_margin_ns : int
        A frame goes to the hooks once the gyro reaches this far past its last row.
    max_pending_frames : int
        Frames waiting for gyro coverage; beyond this the oldest go on uncovered.
    deblur_at_end : bool
        Deblur the newest frame when the source ends (if nothing was deblurred).
    deblur_window : int
        Frames each side of the requested one in the session given to the deblurrer
        (``2·deblur_window + 1`` frames, shifted at the stream's ends to keep that many).
        The window never holds fewer than ``sync_config.min_pairs + 1`` frames, the
        fewest with which the offline sync on the window can have its minimum of frame
        pairs: :meth:`LivePipeline.window_frames` decides, from both.
    sync_config : SyncConfig or None
        Settings of the offline sync that the deblur runs on the window when the live
        sync has no estimate (``None``: ``SyncConfig()``); its ``min_pairs`` sizes the window.
    keep_frames : int
        Encoded frames kept in memory.
    allow_unsynced : bool
        When neither the live sync nor the pipeline's own sync (on the deblur window) has a
        good calibration: deblur with the session's nominal calibration anyway (True), or
        refuse and record why (False, the default, as ``phonedeblur deblur`` does).
    """

    status_interval_s: float = 0.5
    gyro_margin_ns: int = 50_000_000
    max_pending_frames: int = 60
    deblur_at_end: bool = False
    deblur_window: int = 8
    keep_frames: int = 300
    allow_unsynced: bool = False
    sync_config: SyncConfig | None = None


@dataclass
class LiveStatus:
    """What the status line shows (rates over the last status interval)."""

    elapsed_s: float
    frames: int
    gyro_samples: int
    frame_rate_hz: float
    gyro_rate_hz: float
    link: dict = field(default_factory=dict)
    hooks: dict = field(default_factory=dict)
    deblurs: int = 0
    skipped_frames: int = 0
    recorded: int = 0


@dataclass
class LiveSummary:
    """What a run did: counts, the source's statistics, hook results, deblurs, CPU time."""

    source: str
    ended_by: str
    wall_s: float
    cpu_s: float
    frames: int
    gyro_samples: int
    events: dict
    source_stats: dict
    hooks: dict
    deblurred: list
    problems: dict
    recorded_messages: int = 0
    recording: str | None = None


class LivePipeline:
    """Consumes a source: hooks per frame, status, deblur on request (see the module doc).

    Parameters
    ----------
    hooks : list of FrameHook
    config : LiveConfig
    on_status : callable, optional
        ``on_status(LiveStatus)`` every ``config.status_interval_s``.
    on_deblur : callable, optional
        ``on_deblur(result, frame)`` for each deblurred frame
        (``result`` a :class:`phonedeblur.pipeline.DeblurResult`).
    deblur : callable, optional
        ``deblur(session, index) -> DeblurResult``; default
        :func:`phonedeblur.pipeline.deblur_frame`.
    recorder : IncrementalRecorder, optional
        Flushed periodically by the pipeline (it records through a source tap).
    job : phonedeblur.job.Job, optional
        Progress and cancellation passed to the calibration policy and the deblurs.
    """

    def __init__(self, *, hooks=(), config: LiveConfig = LiveConfig(), on_status: Callable | None = None,
                 on_deblur: Callable | None = None, deblur: Callable | None = None,
                 recorder: IncrementalRecorder | None = None, job=None):
        from .job import as_job

        #: progress and cancellation of the deblurs (:class:`phonedeblur.job.Job`)
        self.job = as_job(job)
        self.hooks = list(hooks)
        self.config = config
        self.on_status = on_status
        self.on_deblur = on_deblur
        self._deblur = deblur
        self.recorder = recorder
        self.state = LiveState(keep_frames=config.keep_frames)
        self._requests: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._pending: collections.deque = collections.deque()
        self.deblurred: list[dict] = []
        self.skipped_frames = 0
        self._last_status = None
        self.hook_errors: dict[str, str] = {}

    def _call(self, hook: FrameHook, method: str, *args) -> None:
        """Call a hook; a hook that raises is reported and switched off (the ingest goes on)."""
        if hook.name in self.hook_errors:
            return
        try:
            getattr(hook, method)(*args)
        except Exception as e:  # a failing stage must not stop the recording
            log.exception("live: hook %s failed in %s; it is switched off", hook.name, method)
            self.hook_errors[hook.name] = f"{type(e).__name__}: {e}"

    def request_deblur(self, sequence: int | None = None) -> None:
        """Ask for a deblur of the frame with this sequence (``None``: the newest). Thread-safe."""
        with self._lock:
            self._requests.append(sequence)

    def _sync_config(self):
        from .sync.config import SyncConfig

        return self.config.sync_config if self.config.sync_config is not None else SyncConfig()

    def window_frames(self) -> int:
        """Frames in the session given to the deblurrer: ``2·deblur_window + 1``, and at
        least ``min_pairs + 1`` of the offline sync's settings (``LiveConfig.sync_config``)
        so that a sync on the window is never refused for too few pairs by construction
        (was: a deblur of the newest frame got 8 pairs against ``min_pairs`` 10)."""
        return max(2 * int(self.config.deblur_window) + 1, int(self._sync_config().min_pairs) + 1)

    def _calibration(self) -> Calibration:
        for h in self.hooks:
            if h.name not in self.hook_errors:
                c = h.calibration()
                if c is not None:
                    return c
        return self.state.current_calibration()

    def _run_hooks(self, *, force: bool = False) -> None:
        st = self.state
        cal = self._calibration()
        while self._pending:
            idx = self._pending[0]
            covered = st.gyro_end_ns is not None and st.gyro_end_ns >= st.frame_end_gyro_ns(idx, cal) + \
                self.config.gyro_margin_ns
            if not (covered or force or len(self._pending) > self.config.max_pending_frames):
                return
            self._pending.popleft()
            for h in self.hooks:
                self._call(h, "on_frame", st, idx)

    def _serve_requests(self, *, final: bool = False) -> None:
        st = self.state
        while True:
            with self._lock:
                if not self._requests:
                    return
                seq = self._requests[0]
            if not st.frames:
                if final:
                    with self._lock:
                        self._requests.popleft()
                    continue
                return
            idx = len(st.frames) - 1 if seq is None else st.index_of_sequence(seq)
            if idx is None:
                if final or (st.frames and st.frames[-1].info.sequence > seq):
                    log.warning("live: no frame with sequence %s to deblur", seq)
                    with self._lock:
                        self._requests.popleft()
                    continue
                return  # not arrived yet
            cal = self._calibration()
            covered = st.gyro_end_ns is not None and st.gyro_end_ns >= st.frame_end_gyro_ns(idx, cal) + \
                self.config.gyro_margin_ns
            if not covered and not final:
                return
            with self._lock:
                self._requests.popleft()
            self._do_deblur(idx, cal)

    def _do_deblur(self, idx: int, cal: Calibration) -> None:
        st = self.state
        try:
            session, pos = st.session(idx, frames=self.window_frames(), calibration=cal)
            t = time.perf_counter()
            if self._deblur is not None:
                result, how = self._deblur(session, pos), cal.source
            else:
                result, how = self._default_deblur(session, pos)
            rec = {"sequence": session.frames[pos].sequence, "timestamp_ns": session.frames[pos].timestamp_ns,
                   "seconds": time.perf_counter() - t, "calibration": how}
            self.deblurred.append(rec)
            if self.on_deblur is not None:
                self.on_deblur(result, session.frames[pos])
        except PhonedeblurError as e:
            log.warning("live: deblur of frame index %d failed: %s", idx, e)
            self.deblurred.append({"index": idx, "error": str(e)})

    def _default_deblur(self, session: Session, pos: int):
        """:func:`phonedeblur.pipeline.deblur_frame` on the calibration that the one policy
        (:func:`phonedeblur.prepare.prepare`) decides: the live sync's estimate when a hook
        has one (``"estimated"``); else the offline sync on the window, refused
        (:class:`SyncError`) when it fails unless ``allow_unsynced`` (``"forced"``: the
        session's nominal or recorded calibration). Returns (result, label)."""
        from .errors import SyncError
        from .pipeline import PipelineConfig, deblur_frame
        from .prepare import prepare

        est = R = name = None
        for h in self.hooks:
            if h.name not in self.hook_errors and h.calibration() is not None:
                est, R, name = h.calibration(), h.R_cam_imu(), h.name
                break
        try:
            p = prepare(session, PipelineConfig(sync_config=self._sync_config()), self.job, calibration=est, R_cam_imu=R,
                        allow_unsynced=self.config.allow_unsynced)
        except SyncError as e:
            # the policy's own hint names `deblur`'s option; live and replay have --allow-unsynced
            msg = str(e).replace("use --sync recording to force the recording's calibration",
                                 "live/replay: --allow-unsynced deblurs with the nominal calibration")
            raise SyncError(msg) from None
        if p.how == "forced":
            log.warning("live: %s", p.decision)
        label = f"{name} estimate" if est is not None else p.decision
        return deblur_frame(session, pos, prepared=p, job=self.job), label

    def _status(self, source: MessageSource, t0: float) -> LiveStatus:
        st = self.state
        now = time.monotonic()
        prev = self._last_status or (t0, 0, 0)
        dt = max(now - prev[0], 1e-9)
        hooks = {}
        for h in self.hooks:
            hooks.update({h.name: "off (failed)"} if h.name in self.hook_errors else h.status())
        s = LiveStatus(elapsed_s=now - t0, frames=st.n_frames, gyro_samples=st.gyro_samples,
                       frame_rate_hz=(st.n_frames - prev[1]) / dt, gyro_rate_hz=(st.gyro_samples - prev[2]) / dt,
                       link=source.stats(), hooks=hooks, deblurs=len(self.deblurred),
                       skipped_frames=self.skipped_frames,
                       recorded=self.recorder.messages if self.recorder is not None else 0)
        self._last_status = (now, st.n_frames, st.gyro_samples)
        return s

    def run(self, source: MessageSource) -> LiveSummary:
        """Consume ``source`` until it ends; returns a :class:`LiveSummary`."""
        st = self.state
        t0 = time.monotonic()
        cpu0 = time.process_time()
        next_status = t0 + self.config.status_interval_s
        kinds: collections.Counter = collections.Counter()
        try:
            for ev in source:
                kinds[ev.kind] += 1
                if ev.kind == "message":
                    r = st.add_message(ev)
                    if isinstance(r, GyroSeries):
                        for h in self.hooks:
                            self._call(h, "on_gyro", st, r)
                    elif r is not None:
                        self._pending.append(r)
                elif ev.kind in ("hello", "shutter"):
                    try:
                        msg = ev.decode()
                    except Exception as e:  # protobuf DecodeError: a device's malformed payload
                        st.problem(f"undecodable {ev.kind}", f"{source.name}: {ev.kind} at {ev.log_time_ns} ns "
                                                             f"undecodable ({e}); ignored")
                        msg = None
                    if msg is not None and ev.kind == "hello":
                        st.add_hello(msg)
                    elif msg is not None:
                        self.request_deblur(msg.frame_sequence if msg.HasField("frame_sequence") else None)
                self._run_hooks()
                self._serve_requests()
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + self.config.status_interval_s
                    if self.recorder is not None:
                        self.recorder.maybe_flush()
                    if self.on_status is not None:
                        self.on_status(self._status(source, t0))
        finally:
            self._run_hooks(force=True)
            if self.config.deblur_at_end and not self.deblurred and st.frames:
                self.request_deblur(None)
            self._serve_requests(final=True)
        hooks = {}
        for h in self.hooks:
            if h.name in self.hook_errors:
                hooks[f"{h.name}_error"] = self.hook_errors[h.name]
                continue
            try:
                hooks.update(h.close(st))
            except Exception as e:  # noqa: BLE001  (reported, not raised)
                hooks[f"{h.name}_error"] = f"{type(e).__name__}: {e}"
        return LiveSummary(source=source.name, ended_by=getattr(source, "ended_by", "") or "end of file",
                           wall_s=time.monotonic() - t0, cpu_s=time.process_time() - cpu0,
                           frames=st.n_frames, gyro_samples=st.gyro_samples, events=dict(kinds),
                           source_stats=source.stats(), hooks=hooks, deblurred=list(self.deblurred),
                           problems=dict(st.problems),
                           recorded_messages=self.recorder.messages if self.recorder is not None else 0,
                           recording=self.recorder.path if self.recorder is not None else None)


def run_live(source: MessageSource, *, record: str | Path | None = None, hooks=None,
             config: LiveConfig = LiveConfig(), flush_interval_s: float = 0.2, on_status=None,
             on_deblur=None, pipeline_cb=None) -> LiveSummary:
    """Record (optionally) and run the live pipeline on ``source``; the recording is finished
    even if the pipeline fails. ``pipeline_cb(pipeline)`` is called before the run (to
    wire a key press to :meth:`LivePipeline.request_deblur`)."""
    recorder = None
    if record is not None:
        recorder = IncrementalRecorder(record, flush_interval_s=flush_interval_s,
                                       extra_metadata={"live_source": source.name})
        source.subscribe(recorder)
    pipe = LivePipeline(hooks=default_hooks() if hooks is None else hooks, config=config,
                        on_status=on_status, on_deblur=on_deblur, recorder=recorder)
    if pipeline_cb is not None:
        pipeline_cb(pipe)
    try:
        summary = pipe.run(source)
    finally:
        source.close()
        if recorder is not None:
            recorder.close()
    if recorder is not None:  # counted after close: messages held for a lost hello are written then
        summary.recorded_messages = recorder.messages
        if recorder.error:
            summary.problems[f"recording failed: {recorder.error}"] = 1
        if recorder.negative_times:
            summary.problems["negative message time recorded as log time 0 (MCAP times are unsigned)"] = \
                recorder.negative_times
    return summary


__all__ = ["IncrementalRecorder", "LiveState", "FrameHook", "SyncHook", "LiveConfig", "LiveStatus",
           "LiveSummary", "LivePipeline", "default_hooks", "run_live"]
