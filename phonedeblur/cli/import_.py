"""``phonedeblur import``: convert a phone-logger recording or a ROS 2 bag to a recording."""

from __future__ import annotations

from ..importers import FORMATS, convert
from ._progress import job_progress
from ._common import (add_force_flag, add_json_flag, atomic_output, check_output, console, non_negative,
                      non_negative_int, number, positive_int, print_json)


def _kv(text: str):
    if "=" not in text:
        raise ValueError(f"{text!r} is not KEY=VALUE")
    k, v = text.split("=", 1)
    for conv in (int, float):
        try:
            return k.strip(), conv(v)
        except ValueError:
            pass
    return k.strip(), v


def add_parser(sub) -> None:
    p = sub.add_parser(
        "import", help="convert a phone-logger recording or ROS 2 bag into a phonedeblur recording",
        description="Import VideoIMUCapture, MARS, OpenCamera-Sensors, Gyroflow gcsv, a frames folder + CSV "
                    "(CC9 preset) or a ROS 2 MCAP bag. The format is detected unless --format is given. "
                    "Where each value came from (recorder or assumed) is written into the recording's metadata.")
    p.add_argument("src", help="the recording (file or folder)")
    p.add_argument("-o", "--output", required=True, help="output .mcap")
    p.add_argument("--format", choices=sorted(FORMATS), default=None, help="input format (default: detect)")
    p.add_argument("--first", type=non_negative_int, default=None, help="first frame to keep (index into the imported frames)")
    p.add_argument("--stop", type=non_negative_int, default=None, help="stop before this frame index")
    p.add_argument("--step", type=positive_int, default=1, help="keep every STEP-th frame")
    p.add_argument("--gyro-margin-s", type=non_negative, default=None,
                   help="keep only the gyro within this many seconds of the kept frames")
    p.add_argument("--license", default=None, help="licence notice of the source, stored in the metadata")
    p.add_argument("--quality", type=number(1, 100, integer=True), default=95, help="JPEG quality where frames are re-encoded")
    p.add_argument("--lossless", action="store_true",
                   help="frames that are not JPEG already (raw ROS images, PNG frames, decoded video) are written "
                        "as PNG instead of JPEG")
    p.add_argument("--imu-topic", default=None, help="ros2: the sensor_msgs/msg/Imu topic")
    p.add_argument("--image-topic", default=None, help="ros2: the Image or CompressedImage topic")
    p.add_argument("--camera-info-topic", default=None, help="ros2: the CameraInfo topic")
    p.add_argument("--video-offset", type=number(-10**9, 10**9, integer=True), default=None,
                   help="videoimucapture: video frame index = metadata record + OFFSET")
    p.add_argument("--rotate", default=None, choices=["auto", "none", "cw", "ccw", "180"],
                   help="video formats: image rotation (auto: make the readout run along rows)")
    p.add_argument("--td-ms", type=number(-1e6, 1e6), default=None, help="assumed clock offset t_gyro - t_cam")
    p.add_argument("--readout-ms", type=number(0, 10000), default=None, help="assumed readout where the source has none")
    p.add_argument("--exposure-ms", type=number(0, 100000, open_lo=True), default=None,
                   help="exposure time of every frame (ms), over whatever the source says (marked 'given')")
    p.add_argument("--focal-px", type=number(0, 1e6, open_lo=True), default=None,
                   help="focal length in pixels of the imported images, over whatever the source says "
                        "(marked 'given'; same as --set focal_px=...)")
    p.add_argument("--axis-map", default=None, help="R_cam_imu as signed IMU axes of camera x,y,z, e.g. -y,-x,-z")
    p.add_argument("--set", dest="options", action="append", type=_kv, default=[], metavar="KEY=VALUE",
                   help="any other option of the format's importer (repeatable), e.g. --set timestamp_unit=ms")
    add_json_flag(p)
    add_force_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    check_output(args.output, inputs=(args.src,), force=args.force, suffixes=(".mcap",))
    fmt = args.format
    opts = dict(args.options)
    named = {"imu_topic": args.imu_topic, "image_topic": args.image_topic,
             "camera_info_topic": args.camera_info_topic, "video_offset": args.video_offset,
             "rotate": args.rotate, "td_ms": args.td_ms, "readout_ms": args.readout_ms, "axis_map": args.axis_map,
             "exposure_ms": args.exposure_ms, "focal_px": args.focal_px}
    opts.update({k: v for k, v in named.items() if v is not None})
    # progress per written frame on stderr (a terminal only; not with --json)
    with atomic_output(args.output) as tmp, job_progress(args, "reading the source") as job:
        counts = convert(args.src, tmp, fmt, quality=args.quality, lossless=args.lossless, first=args.first,
                         stop=args.stop, step=args.step, gyro_margin_s=args.gyro_margin_s, license=args.license,
                         job=job, **opts)
    counts["output"] = args.output
    if args.json:
        print_json(counts)
    else:
        console.print(f"wrote {args.output}: {counts['format']}, {counts['frames']} frames "
                      f"({counts['frames_original_jpeg']} with their original JPEG bytes), "
                      f"{counts['gyro_samples']} gyro samples")
        for line in counts.get("assumed", []):
            console.print(f"[yellow]assumed:[/] {line}")
        for line in counts.get("warnings", []):
            console.print(f"[yellow]warning:[/] {line}")
    return 0
