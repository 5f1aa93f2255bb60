"""``phonedeblur batch``: deblur, evaluate, sync or import many recordings on Dask."""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace

from ._common import add_json_flag, console, err_console, print_json


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} must be at least 1")
    return v


def _kv(text: str):
    from .import_ import _kv as kv

    return kv(text)


def add_parser(sub) -> None:
    # names only: the batch machinery (dask) is imported when the command runs
    what = ("deblur", "evaluate", "sync", "import")
    frames = ("all", "sharpest", "middle")
    p = sub.add_parser(
        "batch", help="process many recordings on Dask (embedded local cluster or an existing one)",
        description="Run deblur, evaluate, sync or import over many inputs as Dask tasks: one task per\n"
                    "(recording, frame) for deblur/evaluate, after one planning task per recording that\n"
                    "decides its calibration; one per recording for sync/import. Writes the images,\n"
                    "OUTDIR/table.csv and OUTDIR/summary.html. A re-run skips what is done with the same\n"
                    "settings; a task that crashes is retried once, a data error is recorded at once;\n"
                    "neither stops the others. Exit 0: every row ok or skipped; 1: some rows are errors;\n"
                    "2: bad input or an unreachable scheduler (nothing run); 64: a usage error.\n"
                    "  phonedeblur batch recs/*.mcap -o out/                       # this machine, all cores\n"
                    "  phonedeblur batch recs/*.mcap -o out/ --frames all --workers 2\n"
                    "  phonedeblur batch recs/*.mcap -o out/ --scheduler tcp://10.0.0.5:8786\n"
                    "With --scheduler, the inputs and OUTDIR must be at the same paths on every worker.")
    p.add_argument("inputs", nargs="+", help="phonedeblur .mcap recordings (with --what import: sources to import)")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (also the resume state)")
    p.add_argument("--what", choices=what, default="deblur", help="what to do with each input")
    p.add_argument("--frames", choices=frames, default="middle",
                   help="which frames of each recording (deblur, evaluate)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    where.add_argument("--workers", type=_positive_int, metavar="N",
                       help="workers of the embedded local cluster (default: one per core)")
    p.add_argument("--helpers", type=int, default=4, help="neighbouring frames to use")
    p.add_argument("--sync", choices=("auto", "estimate", "recording"), default="auto",
                   help="calibration: auto (estimate unless the recording holds one), estimate, recording")
    p.add_argument("--rectify", choices=("auto", "gl", "cpu", "none"), default="auto",
                   help="rolling-shutter rectification backend")
    p.add_argument("--no-baselines", action="store_true", help="evaluate: skip Richardson-Lucy and Wiener")
    p.add_argument("--format", dest="import_format", default=None, help="import: the input format (default: detect)")
    p.add_argument("--set", dest="options", action="append", type=_kv, default=[], metavar="KEY=VALUE",
                   help="import: an option of the format's importer (repeatable)")
    p.add_argument("--no-dashboard", action="store_true", help="do not start the Dask dashboard")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .. import batch
    from ..errors import ValidationError
    from ..evaluate import EvalConfig
    from ..job import Job
    from ..pipeline import PipelineConfig

    # dask's loggers say INFO about every worker; show them only with -v (set after importing
    # distributed, which configures its loggers when imported)
    import distributed  # noqa: F401

    verbose = int(getattr(args, "verbose", 0) or 0) + int(getattr(args, "verbose_sub", 0) or 0)
    logging.getLogger("distributed").setLevel(logging.WARNING - 10 * min(verbose, 2) if verbose else logging.ERROR)
    if args.helpers < 0:
        raise ValidationError(f"--helpers must be >= 0, got {args.helpers}")
    pipeline = replace(PipelineConfig(), helpers=args.helpers, sync_mode=args.sync, rectify=args.rectify)
    options = dict(args.options)
    if args.import_format:
        options["fmt"] = args.import_format
    config = batch.BatchConfig(what=args.what, frames=args.frames, pipeline=pipeline,
                               evaluation=EvalConfig(baselines=not args.no_baselines), import_options=options)

    with Progress(TextColumn("{task.description:<36}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=err_console, transient=True, disable=args.json) as bar:
        task = bar.add_task("starting", total=None)

        def on_cluster(dashboard, workers):
            if not args.json:
                where = args.scheduler or "embedded local cluster"
                err_console.print(f"dask: {where}, {workers} worker(s)"
                                  + (f"; dashboard {dashboard}" if dashboard else ""), soft_wrap=True)

        def progress(stage, done, total):
            bar.update(task, description=stage[:36], completed=done, total=total or None)

        result = batch.run(args.inputs, args.output, config=config, scheduler=args.scheduler, workers=args.workers,
                           dashboard=not args.no_dashboard, job=Job(progress=progress), on_cluster=on_cluster)
    counts = result.counts()
    bad = [r for r in result.rows if r["status"] in ("error", "failed")]
    if args.json:
        print_json({"table": str(result.table_path), "report": str(result.report_path), "counts": counts,
                    "ran": result.ran, "reused": result.reused, "elapsed_s": result.elapsed_s,
                    "dashboard": result.dashboard, "rows": result.rows})
        return 1 if bad else 0
    console.print(f"{len(result.rows)} row(s): " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
                  + f"; {result.ran} task(s) run, {result.reused} row(s) from earlier runs"
                  + (f", {result.elapsed_s:.1f} s" if result.ran else ""))
    for r in bad[:10]:
        where = r["recording"] + ("" if r.get("frame") is None else f" frame {r['frame']}")
        console.print(f"[red]{r['status']}[/] {where}: {r['error']}")
    if len(bad) > 10:
        console.print(f"... {len(bad)} errors in all (see the table)")
    console.print(f"wrote {result.table_path} and {result.report_path}")
    return 1 if bad else 0
