"""``phonedeblur info``: the summary/index read against the record-by-record scan.

    python benchmarks/bench_info.py [RECORDING ...] [--synthetic DIR --frames 300 --size 1920x1080]
                                    [--repeat 3]

For each recording (and, with ``--synthetic DIR``, a recording written there with
``--frames`` JPEG frames of ``--size`` — one noise image encoded once and repeated, gyro
at 400 Hz — so that the file is as large as a phone's), runs ``phonedeblur info --json``
and ``phonedeblur info --scan --json`` in fresh processes, ``--repeat`` times each,
alternating, and prints the best wall time and the peak resident memory (``VmHWM`` from
/proc: Linux) of each, the bytes the summary read read, and the ratios; then the read
alone in this process (imports done, best of ``--repeat``). The process times include
the interpreter start and imports (about 0.3 s on an idle machine), which bound the
ratio for small files. Timings on a shared machine are noisy: compare the ratios of runs
made back to back in the same invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def synthetic(path: Path, frames: int, width: int, height: int) -> Path:
    """A recording of ``frames`` identical noise JPEGs (quality 90) and 400 Hz gyro."""
    from phonedeblur.model import Calibration, CameraModel, DeviceInfo, Frame, GyroSeries
    from phonedeblur.recording import RecordingWriter, encode_image

    rng = np.random.default_rng(0)
    img = (rng.random((height, width, 3)) * 255).astype(np.uint8)
    img = np.ascontiguousarray(np.repeat(np.repeat(img[::4, ::4], 4, 0), 4, 1)[:height, :width])
    jpeg = encode_image(img, "jpeg", 90)
    period, exposure = 33_333_333, 10_000_000
    cam = CameraModel(K=np.array([[width * 0.9, 0, (width - 1) / 2], [0, width * 0.9, (height - 1) / 2], [0, 0, 1]]),
                      width=width, height=height)
    n_gyro = int(frames * period / 2_500_000) + 40
    t = np.arange(n_gyro, dtype=np.int64) * 2_500_000
    w = rng.normal(0, 0.1, (n_gyro, 3))
    with RecordingWriter(path) as wr:
        wr.start(DeviceInfo(model="bench_info synthetic"))
        wr.add_camera(cam, 0)
        wr.add_calibration(Calibration(focal_px=width * 0.9, readout_ns=20_000_000), 0)
        gi = 0
        for k in range(frames):
            ts = 50_000_000 + k * period
            while gi < n_gyro and t[gi] <= ts:
                wr.add_gyro(GyroSeries(t[gi:gi + 20], w[gi:gi + 20]))
                gi += 20
            wr.add_frame(Frame(img, k, ts, exposure, 20_000_000, 90), encoded=jpeg)
        if gi < n_gyro:
            wr.add_gyro(GyroSeries(t[gi:], w[gi:]))
    return path


#: Runs ``phonedeblur`` and writes its peak resident memory (``VmHWM`` of /proc/self/status:
#: this process's own, unlike ``ru_maxrss``, which Linux carries over from the forking
#: parent across exec) to stderr at exit.
_CHILD = ("import atexit, runpy, sys\n"
          "def peak():\n"
          "    with open('/proc/self/status') as f:\n"
          "        kb = next(ln.split()[1] for ln in f if ln.startswith('VmHWM:'))\n"
          "    sys.stderr.write(f'VmHWM {kb}\\n')\n"
          "atexit.register(peak)\n"
          "sys.argv = ['phonedeblur'] + sys.argv[1:]\n"
          "runpy.run_module('phonedeblur', run_name='__main__', alter_sys=True)\n")


def run_info(path: str, scan: bool) -> tuple[float, int, dict]:
    """(wall s, peak RSS bytes, JSON) of one ``phonedeblur info`` process (Linux: /proc)."""
    argv = [sys.executable, "-c", _CHILD, "info", path, "--json"] + (["--scan"] if scan else [])
    t = time.perf_counter()
    p = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"phonedeblur info {path} exited {p.returncode}: {p.stderr[-500:]}")
    kb = int(p.stderr.rsplit("VmHWM ", 1)[1].split()[0])
    return wall, kb * 1024, json.loads(p.stdout)


def read_alone(path: str, scan: bool) -> float:
    """Seconds of the read itself in this process (imports done): the scan
    (``read_session(decode=False)``) or the summary/index read."""
    import logging

    from phonedeblur.mcap_index import read_session_from_index
    from phonedeblur.recording import read_session

    logging.disable(logging.WARNING)
    t = time.perf_counter()
    if scan:
        read_session(path, decode=False)
    else:
        read_session_from_index(path)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="*")
    ap.add_argument("--synthetic", help="directory to write a large synthetic recording in")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    paths = list(args.recordings)
    if args.synthetic:
        w, h = map(int, args.size.split("x"))
        p = Path(args.synthetic) / f"bench_info_{args.frames}x{w}x{h}.mcap"
        if not p.exists():
            synthetic(p, args.frames, w, h)
        paths.append(str(p))
    print(f"{'recording':44s} {'MB':>7s} {'read MB':>8s} | process: {'scan s':>7s} {'index s':>7s} {'ratio':>6s} "
          f"{'scan MB':>8s} {'index MB':>8s} {'ratio':>6s} | read alone: {'scan s':>7s} {'index s':>7s} {'ratio':>6s}")
    for path in paths:
        alone = {True: 1e9, False: 1e9}
        for _ in range(args.repeat):
            for scan in (True, False):
                alone[scan] = min(alone[scan], read_alone(path, scan))
        best = {False: (1e9, 0), True: (1e9, 0)}
        for _ in range(args.repeat):
            for scan in (True, False):
                wall, rss, s = run_info(path, scan)
                best[scan] = (min(best[scan][0], wall), max(best[scan][1], rss))
                if not scan:
                    read = s["read"]
        (ts, ms), (ti, mi) = best[True], best[False]
        print(f"{path[-44:]:44s} {os.path.getsize(path) / 1e6:7.1f} {read['bytes_read'] / 1e6:8.3f} | "
              f"{'':9s}{ts:7.3f} {ti:7.3f} {ti / ts:6.2f} {ms / 1e6:8.1f} {mi / 1e6:8.1f} {mi / ms:6.2f} | "
              f"{'':12s}{alone[True]:7.3f} {alone[False]:7.3f} {alone[False] / alone[True]:6.3f}"
              + ("" if read["mode"] == "summary" else f"  (index not used: {read['summary_unusable']})"))


if __name__ == "__main__":
    main()
