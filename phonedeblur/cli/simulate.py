"""``phonedeblur simulate``: render a synthetic session with ground truth to MCAP."""

from __future__ import annotations

from dataclasses import replace

from ..recording import write_session
from ..simulate import SKIMAGE_SCENES, ShakeConfig, SimConfig, simulate_session
from ._common import (add_force_flag, add_json_flag, atomic_output, check_output, console, non_negative,
                      non_negative_int, number, positive, positive_int, print_json)


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="render a synthetic phone session with ground truth",
                       description="Render a synthetic phone session (hand shake, rolling shutter, "
                                   "gyro with noise and bias, clock offset, gamma, noise, JPEG) from a "
                                   "sharp image, with its ground truth, into an MCAP recording.")
    p.add_argument("-o", "--output", required=True, help="output .mcap")
    p.add_argument("--scene", default="astronaut",
                   help=f"scikit-image sample ({', '.join(SKIMAGE_SCENES)}), an image file, "
                        "or dots / checker / flat")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed of the shake, noise and scene crop")
    d = SimConfig()
    p.add_argument("--frames", type=positive_int, default=d.n_frames, help="number of video frames")
    p.add_argument("--width", type=number(8, 16384, integer=True), default=d.width, help="image width (px)")
    p.add_argument("--height", type=number(8, 16384, integer=True), default=d.height, help="image height (px)")
    p.add_argument("--fps", type=number(0, 10000, open_lo=True), default=d.fps, help="frame rate (frames/s)")
    p.add_argument("--exposure-ms", type=number(0, 10000), default=d.exposure_ns / 1e6, help="exposure time of each row (ms)")
    p.add_argument("--readout-ms", type=number(0, 10000), default=d.readout_ns / 1e6, help="rolling-shutter readout, top row to bottom row (ms)")
    p.add_argument("--td-ms", type=number(-1e6, 1e6), default=d.td_ns / 1e6, help="true clock offset t_gyro - t_cam")
    p.add_argument("--focal-px", type=positive, default=d.focal_px, help="true focal length (px)")
    p.add_argument("--nominal-focal-px", type=positive, default=None, help="focal the recording claims")
    p.add_argument("--shake-scale", type=non_negative, default=1.0, help="multiplies the hand-shake rates")
    p.add_argument("--noise", type=non_negative, default=d.noise_std, help="sensor noise std (linear)")
    p.add_argument("--gyro-noise", type=non_negative, default=d.gyro_noise_rad_s, help="rad/s")
    p.add_argument("--jpeg-quality", type=number(1, 100, integer=True), default=d.jpeg_quality, help="JPEG quality of the frames (1-100)")
    p.add_argument("--latent-frames", type=non_negative_int, default=0,
                   help="store sharp latent images for this many middle frames only (default 0: all)")
    p.add_argument("--dual", action="store_true",
                   help="a dual-lens phone instead (wide 26 mm-eq + tele 77 mm-eq, 1-2 cm apart, a scene of depth "
                        "layers, a centre of rotation in the hand: phonedeblur.dual.simulate.varied_config of "
                        "--seed; --scene sets the background); only --seed, --scene and --frames apply")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def _run_dual(args) -> int:
    from ..dual.simulate import simulate_dual_session, varied_config
    from ..errors import PhonedeblurError

    d = SimConfig()
    for opt, value, default in (("--width", args.width, d.width), ("--height", args.height, d.height),
                                ("--fps", args.fps, d.fps), ("--exposure-ms", args.exposure_ms, d.exposure_ns / 1e6),
                                ("--readout-ms", args.readout_ms, d.readout_ns / 1e6),
                                ("--focal-px", args.focal_px, d.focal_px), ("--shake-scale", args.shake_scale, 1.0),
                                ("--nominal-focal-px", args.nominal_focal_px, None)):
        if value != default:
            raise PhonedeblurError(f"{opt} does not apply with --dual (each lens has its own; see "
                                   f"phonedeblur.dual.simulate.DualSimConfig)")
    _, cfg = varied_config(args.seed)
    cfg = replace(cfg, n_frames=args.frames)
    session, encoded = simulate_dual_session(args.scene, cfg, rng=args.seed)
    with atomic_output(args.output) as tmp:
        write_session(tmp, session, encoded_frames=encoded[cfg.wide.name],
                      camera_encoded={cfg.tele.name: encoded[cfg.tele.name]})
    summary = {"output": args.output, "frames": len(session.frames), "gyro_samples": len(session.gyro),
               "scene": args.scene, "seed": args.seed, "cameras": ["main"] + [c.name for c in session.cameras]}
    if args.json:
        print_json(summary)
    else:
        console.print(f"wrote {args.output}: {len(session.frames)} frame pairs ({cfg.wide.name} "
                      f"{cfg.wide.width}x{cfg.wide.height}, {cfg.tele.name} {cfg.tele.width}x{cfg.tele.height}), "
                      f"{len(session.gyro)} gyro samples, scene {args.scene}, seed {args.seed}")
    return 0


def run(args) -> int:
    check_output(args.output, force=args.force, suffixes=(".mcap",))
    if args.dual:
        return _run_dual(args)
    cfg = replace(SimConfig(), width=args.width, height=args.height, fps=args.fps, n_frames=args.frames,
                  exposure_ns=int(args.exposure_ms * 1e6), readout_ns=int(args.readout_ms * 1e6),
                  td_ns=int(args.td_ms * 1e6), focal_px=args.focal_px,
                  nominal_focal_px=args.nominal_focal_px, noise_std=args.noise,
                  gyro_noise_rad_s=args.gyro_noise, jpeg_quality=args.jpeg_quality,
                  latent_frames=args.latent_frames,
                  shake=ShakeConfig(shake_scale=args.shake_scale))
    session, encoded = simulate_session(args.scene, cfg, rng=args.seed)
    with atomic_output(args.output) as tmp:
        write_session(tmp, session, encoded_frames=encoded)
    summary = {"output": args.output, "frames": len(session.frames), "gyro_samples": len(session.gyro),
               "scene": args.scene, "seed": args.seed}
    if args.json:
        print_json(summary)
    else:
        console.print(f"wrote {args.output}: {len(session.frames)} frames {cfg.width}x{cfg.height}, "
                      f"{len(session.gyro)} gyro samples, scene {args.scene}, seed {args.seed}")
    return 0
