"""``phonedeblur info``: what a recording holds."""

from __future__ import annotations

import os
from types import SimpleNamespace

from ._common import add_json_flag, console, print_json


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="show topics, counts, rates, durations and calibration of a recording",
                       description="Show what a recording holds (also a truncated or damaged one). Like "
                                   "`mcap info`, a complete file is read from its summary section and message "
                                   "indexes: the small messages and the first bytes of each image (its header), "
                                   "not the images; chunk CRCs are then not checked. A file without a usable "
                                   "summary (cut, damaged, compressed chunks) is read record by record. Images "
                                   "are checked from their headers, never decoded.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    p.add_argument("--scan", action="store_true",
                   help="read every record and check every chunk's CRC instead of using the summary and indexes "
                        "(reports damage inside chunks; reads the whole file)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    # imported here, not at the top: `info --help` then imports none of the numerical stack
    from rich.table import Table

    from ..mcap_index import read_session_from_index
    from ..provenance import describe, gyro_coverage
    from ..recording import read_session
    from ..summary import summarize

    # frames are checked from their image headers, not decoded: info reads one chunk at a time
    if args.scan:
        session, report = read_session(args.recording, decode=False)
    else:
        session, report = read_session_from_index(args.recording)
    s = summarize(session, report)
    # gyro coverage (of the frames' records: nothing is decoded), assumed values, warnings
    frames = SimpleNamespace(calibration=session.calibration, gyro=session.gyro, frames=report.frames)
    s["provenance"] = [gyro_coverage(frames).describe()] + describe(session)[1:]
    s["read"] = {"mode": report.read_mode, "bytes_read": report.bytes_read,
                 "file_bytes": os.path.getsize(args.recording), "chunk_crcs_checked": report.read_mode == "scan",
                 "summary_unusable": report.summary_unusable or None}
    if args.json:
        print_json(s)
        return 0
    console.print(f"[bold]{s['path']}[/]  format {s['format_version']}  written by {s['writer']}")
    r = s["read"]
    if r["mode"] == "summary":
        console.print(f"read from the summary and message indexes: {r['bytes_read'] / 1e6:.3f} of "
                      f"{r['file_bytes'] / 1e6:.3f} MB; chunk CRCs not checked (--scan checks them)")
    elif r["summary_unusable"]:
        console.print(f"read record by record (summary not used: {r['summary_unusable']})")
    if s["truncated"]:
        console.print("[yellow]truncated: the file ends before its footer; everything before the cut was read[/]")
    t = Table("topic", "messages", title="topics")
    for topic, n in s["topics"].items():
        t.add_row(topic, str(n))
    for topic, n in s["ignored_topics"].items():
        t.add_row(f"{topic} (not read)", str(n))
    console.print(t)
    f, g, cam, c = s["frames"], s["gyro"], s["camera"], s["calibration"]
    console.print(f"device    {s['device']['model']}  clock {s['device']['clock_source']}")
    console.print(f"camera    {cam['width']}x{cam['height']}  fx={cam['K'][0][0]:.2f} fy={cam['K'][1][1]:.2f} "
                  f"cx={cam['K'][0][2]:.2f} cy={cam['K'][1][2]:.2f}")
    console.print(f"frames    {f['count']} at {f['rate_hz']:.2f} Hz over {f['duration_s']:.3f} s, "
                  f"{f['dropped']} dropped, exposure {f['exposure_ms']} ms, readout {f['readout_ms']} ms, "
                  f"JPEG quality {f['jpeg_quality'] or 'n/a (not JPEG)'}")
    console.print(f"gyro      {g['count']} samples at {g['rate_hz']:.1f} Hz over {g['duration_s']:.3f} s, "
                  f"{len(g['gaps'])} gap(s)")
    console.print(f"calib     {c['source']}: td {c['td_ms']:.3f} ms, focal {c['focal_px']:.2f} px, "
                  f"readout {c['readout_ms']:.3f} ms, bias {[round(b, 5) for b in c['bias_rad_s']]} rad/s")
    for cam2 in s["cameras"]:
        ff, cc, K = cam2["frames"], cam2["calibration"], cam2["K"]
        console.print(f"camera    {cam2['name']}: {cam2['width']}x{cam2['height']}  fx={K[0][0]:.2f} fy={K[1][1]:.2f} "
                      f"cx={K[0][2]:.2f} cy={K[1][2]:.2f}, at {[round(v, 4) for v in cam2['t_main_cam_m']]} m from "
                      f"the main camera{'' if cam2['R_main_cam'] == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] else ' (rotated)'}")
        console.print(f"          {ff['count']} frames at {ff['rate_hz']:.2f} Hz, exposure {ff['exposure_ms']} ms, "
                      f"readout {ff['readout_ms']} ms; calib {cc['source']}: td {cc['td_ms']:.3f} ms, focal "
                      f"{cc['focal_px']:.2f} px, readout {cc['readout_ms']:.3f} ms")
    if s["ground_truth"]:
        gt = s["ground_truth"]
        console.print(f"truth     td {gt['td_ms']:.3f} ms, focal {gt['focal_px']:.2f} px, readout "
                      f"{gt['readout_ms']:.3f} ms, bias {[round(b, 5) for b in gt['bias_rad_s']]} rad/s, "
                      f"{gt['latent_images']} latent images")
    for line in s["provenance"]:
        console.print(f"[yellow]{line}[/]" if line.startswith(("assumed", "warning")) or "not" in line else line)
    for p in s["problems"]:
        console.print(f"[yellow]problem:[/] {p}")
    return 0
