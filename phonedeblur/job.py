"""One progress + cancel pair for every long operation (Gyroflow's core does the same).

A :class:`Job` is passed, as the keyword ``job``, to every function that may run long:
:func:`~phonedeblur.sync.synchronise` and :func:`~phonedeblur.sync.tracks.track_frames`,
:func:`~phonedeblur.rolling_shutter.rectify_session`,
:func:`~phonedeblur.deconv.deconvolve_tiles`, :func:`~phonedeblur.pipeline.deblur_frame`,
:func:`~phonedeblur.evaluate.evaluate_session` and the importers' ``import_recording`` /
``convert``. ``job=None`` (the default everywhere) means a fresh :class:`Job` with no
callbacks: nothing is reported and nothing cancels.

Three things, one signature each:

* ``job.progress(stage, done, total)`` — work advances: ``done`` of ``total`` units of
  the named stage (frames, tiles, frame pairs...). The caller's ``progress`` callback is
  called with the same three arguments, then the job checks for cancellation, so a
  callback that cancels (``job.cancel()`` or its ``cancel`` predicate turning true)
  stops the work right there.
* ``job.check(where)`` — raises :class:`~phonedeblur.errors.Cancelled` (the one
  cancellation error of the package) when the job was cancelled; long loops call it (or
  ``progress``) once per unit of work. ``where`` says where in the message.
* ``with job.stage("kernels"):`` — times a stage: reports ``progress(name, 0, 1)`` on
  entry and ``progress(name, 1, 1)`` on a normal exit, and adds the seconds to
  ``job.timings_s[name]`` (a stage entered several times adds up).

A job may be cancelled from any thread: ``job.cancel()`` sets a flag that the worker's
next ``check`` sees; ``cancel=`` may also be a predicate ``() -> bool`` or a
``threading.Event`` polled at each check. :meth:`Job.child` gives a job that shares the
parent's callbacks and cancellation but keeps its own ``timings_s`` (also added to the
parent's), e.g. one per deblurred frame.

Example::

    job = Job(progress=lambda stage, done, total: print(stage, done, total))
    result = deblur_frame(session, job=job)   # job.cancel() from another thread stops it
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterator

from .errors import Cancelled

ProgressFn = Callable[[str, int, int], None]

__all__ = ["Job", "as_job", "Cancelled"]


class Job:
    """Progress reporting, cancellation and stage timing of one long operation.

    Parameters
    ----------
    progress : callable(stage: str, done: int, total: int), optional
        Called as work advances (see the module docstring).
    cancel : callable() -> bool or threading.Event, optional
        Polled at every :meth:`check`; true (or set) cancels the job.
    """

    def __init__(self, progress: ProgressFn | None = None, cancel=None, *, _parent: "Job | None" = None):
        if cancel is not None and not callable(cancel) and not hasattr(cancel, "is_set"):
            raise TypeError(f"Job(cancel=...) must be a callable or a threading.Event, got {type(cancel).__name__}")
        self._progress = progress
        self._cancel = cancel.is_set if hasattr(cancel, "is_set") else cancel
        self._flag = threading.Event()
        self._parent = _parent
        self.timings_s: dict[str, float] = {}

    # ------------------------------------------------------------------ cancellation
    def cancel(self) -> None:
        """Ask the job to stop (thread-safe); the worker raises at its next check."""
        self._root()._flag.set()

    @property
    def cancelled(self) -> bool:
        """True once :meth:`cancel` was called or the ``cancel`` predicate returned true."""
        root = self._root()
        return root._flag.is_set() or (root._cancel is not None and bool(root._cancel()))

    def check(self, where: str = "") -> None:
        """Raise :class:`~phonedeblur.errors.Cancelled` (naming ``where``) if the job was cancelled."""
        if self.cancelled:
            raise Cancelled("cancelled" + (f" {where}" if where else ""))

    # ------------------------------------------------------------------ progress
    def progress(self, stage: str, done: int, total: int) -> None:
        """Report ``done`` of ``total`` units of ``stage``, then :meth:`check`."""
        cb = self._root()._progress
        if cb is not None:
            cb(stage, int(done), int(total))
        self.check(f"during {stage} ({done} of {total})")

    @contextmanager
    def stage(self, name: str) -> Iterator["Job"]:
        """Time the block as stage ``name`` (seconds added to ``timings_s[name]``), reporting its start and end."""
        self.progress(name, 0, 1)
        t = time.perf_counter()
        try:
            yield self
        finally:
            self._add_time(name, time.perf_counter() - t)
        self.progress(name, 1, 1)

    def child(self) -> "Job":
        """A job with this one's callbacks and cancellation and its own ``timings_s``."""
        return Job(_parent=self)

    # ------------------------------------------------------------------ internals
    def _root(self) -> "Job":
        return self if self._parent is None else self._parent._root()

    def _add_time(self, name: str, seconds: float) -> None:
        job = self
        while job is not None:
            job.timings_s[name] = job.timings_s.get(name, 0.0) + seconds
            job = job._parent


def as_job(job: Job | None) -> Job:
    """``job``, or a fresh silent :class:`Job` when it is None (the default of every ``job=`` argument)."""
    return Job() if job is None else job
