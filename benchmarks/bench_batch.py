"""Throughput of ``phonedeblur batch`` with 1 vs N Dask workers, and the scheduler's overhead per task.

Simulates R recordings of F frames (nominal calibration, so each plan task runs the sync), then
runs ``batch.run(..., frames="all")`` on embedded LocalClusters of 1 and of N single-threaded
worker processes (``batch.start_cluster``, as ``phonedeblur batch --workers N`` starts them;
started and warmed up before the clock starts; a fresh output folder
each, so nothing is reused). Reports, all measured in this run:

* throughput (frames/s) per worker count and its ratio to 1 worker;
* scheduler overhead per task on 1 worker: (wall time − the tasks' own time measured inside
  them) / tasks, against the mean task time; and, as a floor, the wall time per no-op Dask task
  on the same cluster (200 of them, one after another).

The machine is shared: `load` (1-minute load average before/after) says how busy it was.

    PYTHONPATH=$PWD python benchmarks/bench_batch.py                       # 2 × 24 frames, 1 vs 2 workers
    PYTHONPATH=$PWD python benchmarks/bench_batch.py --size 720x480 --workers 1,2 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def _noop():
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recordings", type=int, default=2)
    ap.add_argument("--frames", type=int, default=24, help="frames per recording (>= 12 for the sync)")
    ap.add_argument("--size", default="320x240", help="WxH of the simulated frames")
    ap.add_argument("--helpers", type=int, default=4)
    ap.add_argument("--workers", default="1,2", help="worker counts to compare (the first is the baseline)")
    ap.add_argument("--json", help="also write the numbers here")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        _run(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _run(args, tmp: Path) -> None:
    from phonedeblur import batch
    from phonedeblur.pipeline import PipelineConfig
    from phonedeblur.recording import write_session
    from phonedeblur.simulate import SimConfig, simulate_session

    w, h = (int(v) for v in args.size.split("x"))
    sim = replace(SimConfig(), width=w, height=h, n_frames=args.frames, focal_px=w * 0.9,
                  exposure_ns=20_000_000, readout_ns=20_000_000)
    recs = []
    for i in range(args.recordings):
        s, enc = simulate_session(("astronaut", "coffee", "rocket", "chelsea")[i % 4], sim, rng=100 + i)
        p = tmp / f"rec{i}.mcap"
        write_session(p, s, encoded_frames=enc)
        recs.append(p)
    config = batch.BatchConfig(frames="all", pipeline=replace(PipelineConfig(), helpers=args.helpers))
    counts = [int(v) for v in args.workers.split(",")]
    load0 = os.getloadavg()[0]
    results = {}
    for n in counts:
        client, cluster = batch.start_cluster(n, dashboard=False)      # what `batch --workers N` starts
        with cluster, client:
            client.run(lambda: __import__("phonedeblur.pipeline"))           # imports before the clock
            res = batch.run(recs, tmp / f"out{n}", config=config, client=client)
            assert res.counts().get("ok") == args.recordings * args.frames, res.counts()
            task_s = [r["t_task_s"] for r in res.rows]
            plan_s = _plan_seconds(tmp / f"out{n}")
            entry = {"workers": n, "wall_s": res.elapsed_s, "frames": len(res.rows),
                     "frames_per_s": len(res.rows) / res.elapsed_s, "tasks": res.ran,
                     "task_s_mean": sum(task_s) / len(task_s), "task_s_sum": sum(task_s) + plan_s,
                     "plan_s_sum": plan_s}
            if n == counts[0]:
                entry["overhead_per_task_s"] = (res.elapsed_s - entry["task_s_sum"]) / res.ran
                t0 = time.perf_counter()
                for _ in range(200):
                    client.submit(_noop, pure=False).result()
                entry["noop_task_s"] = (time.perf_counter() - t0) / 200
            results[n] = entry
    base = results[counts[0]]
    for e in results.values():
        e["throughput_ratio"] = e["frames_per_s"] / base["frames_per_s"]
    load1 = os.getloadavg()[0]
    print(f"{args.recordings} recordings × {args.frames} frames, {w}x{h}, {args.helpers} helpers; "
          f"load {load0:.1f} → {load1:.1f} on {os.cpu_count()} cores")
    for n, e in results.items():
        print(f"  {n} worker(s): {e['wall_s']:.2f} s, {e['frames_per_s']:.2f} frames/s, "
              f"×{e['throughput_ratio']:.2f} vs {counts[0]}; mean frame task {e['task_s_mean']:.3f} s")
    print(f"  scheduler overhead per task ({counts[0]} worker): {base['overhead_per_task_s'] * 1e3:.1f} ms "
          f"= {100 * base['overhead_per_task_s'] / base['task_s_mean']:.1f} % of the mean frame task; "
          f"no-op task round trip {base['noop_task_s'] * 1e3:.1f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps({"config": vars(args), "load": [load0, load1],
                                               "results": results}, indent=2))


def _plan_seconds(outdir: Path) -> float:
    """The plan tasks' own seconds (read + sync + frame choice), from their records."""
    return sum(json.loads(p.read_text())["task_s"] for p in (outdir / ".batch").glob("*/plan.json"))


if __name__ == "__main__":
    main()
