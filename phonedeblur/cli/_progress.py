"""A rich progress bar on stderr driven by a :class:`~phonedeblur.job.Job` (``import``, ``sync``).

The bar shows the job's current stage and its ``done/total``; it is off with ``--json``
and when stderr is not a terminal (a pipe, a log file: nothing but the result is
written), as for ``evaluate`` and ``batch``. The bar is transient: it disappears when the
work ends, leaving the command's own output.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

from ..job import Job
from ._common import err_console

__all__ = ["job_progress"]


@contextmanager
def job_progress(args, first_stage: str, *, width: int = 24) -> Iterator[Job]:
    """``with job_progress(args, "import") as job:`` — a Job whose progress draws the bar.

    ``first_stage`` is shown until the first report; ``width`` is the stage column's width.
    Off (a silent Job) with ``args.json`` or when stderr is not a terminal.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    quiet = bool(getattr(args, "json", False)) or not err_console.is_terminal
    with Progress(TextColumn(f"{{task.description:<{width}}}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=err_console, transient=True, disable=quiet) as bar:
        task = bar.add_task(first_stage[:width], total=None)

        def show(stage: str, done: int, total: int) -> None:
            bar.update(task, description=stage[:width], completed=done, total=total or None)

        yield Job(progress=None if quiet else show)
