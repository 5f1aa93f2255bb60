"""``phonedeblur info``: what a recording holds."""

from __future__ import annotations

from rich.table import Table

from ..provenance import describe
from ..recording import read_session
from ..summary import summarize
from ._common import add_json_flag, console, print_json


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="show topics, counts, rates, durations and calibration of a recording",
                       description="Read a recording (also a truncated or damaged one) and show what it holds. "
                                   "Images are checked from their headers, not decoded.")
    p.add_argument("recording", help="a phonedeblur .mcap recording")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    # frames are checked from their image headers, not decoded: info reads one chunk at a time
    session, report = read_session(args.recording, decode=False)
    s = summarize(session, report)
    s["provenance"] = describe(session)   # gyro coverage, assumed values, warnings
    if args.json:
        print_json(s)
        return 0
    console.print(f"[bold]{s['path']}[/]  format {s['format_version']}  written by {s['writer']}")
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
