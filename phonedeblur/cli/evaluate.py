"""``phonedeblur evaluate``: quality and speed against ground truth and baselines, as HTML + JSON."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from rich.table import Table

from ..evaluate import METHODS, EvalConfig, evaluate_session, overall, report_sections
from ..job import Job
from ..pipeline import PipelineConfig
from ..recording import read_session
from ..report import mean_std_table, provenance, provenance_html, render_html
from ._common import add_force_flag, check_output, non_negative_int, _default, add_json_flag, console, print_json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="score the pipeline against ground truth and baselines (HTML report)",
        description="Deblur the main frame of each recording with the pipeline (estimated calibration), the "
                    "oracle (true kernels and calibration), the Richardson-Lucy and Wiener baselines and the "
                    "blind (no-gyro) baseline; score "
                    "PSNR/SSIM against the ground truth where the recording has it (simulated sessions), a "
                    "no-reference sharpness otherwise; write one self-contained HTML report and a JSON file.")
    p.add_argument("recordings", nargs="+", help="phonedeblur .mcap recordings")
    p.add_argument("--report", default="report.html", help="HTML report to write (default report.html)")
    p.add_argument("--numbers", help="JSON of the numbers (default: the report's name with .json)")
    p.add_argument("--frame", type=non_negative_int, help="main frame index (default: the middle frame with ground truth)")
    p.add_argument("--helpers", type=non_negative_int, default=4, help="neighbouring frames used with the main frame")
    p.add_argument("--no-baselines", action="store_true", help="skip Richardson-Lucy, Wiener and blind")
    p.add_argument("--no-blind", action="store_true",
                   help="skip the blind (no-gyro) baseline, the slowest one (seconds to a minute per frame)")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args) -> int:
    check_output(args.report, option="--report", inputs=args.recordings, force=args.force, suffixes=(".html", ".htm"))
    check_output(args.numbers or str(Path(args.report).with_suffix(".json")), option="--numbers",
                 inputs=list(args.recordings) + [args.report], force=args.force, suffixes=(".json",))
    config = EvalConfig(pipeline=replace(PipelineConfig(), helpers=args.helpers), baselines=not args.no_baselines,
                        frame=args.frame, blind=not args.no_blind)
    per, sections = [], []
    for path in args.recordings:
        session, _ = read_session(path)
        with console.status(f"evaluating {path}") as status:
            def show(stage, done, total, name=Path(path).name):
                status.update(f"evaluating {name}: {stage} {done}/{total}")
            numbers, images = evaluate_session(session, config, name=Path(path).name, job=Job(progress=show))
        per.append(numbers)
        sections += report_sections(numbers, images, session)
    summary = overall(per)
    rows = [{"method": m, **summary[m]} for m in METHODS if m in summary]
    cols = ["method", "sessions", "psnr", "psnr_interior", "psnr_aligned", "ssim", "sharpness", "seconds"]
    prov = provenance(command=getattr(args, "argv", None), config=config)
    sections.insert(0, {"title": f"overall: mean ± standard deviation over {len(per)} session(s)",
                        "html": mean_std_table(per, METHODS, cols[2:])})
    sections.insert(0, {"title": "provenance", "html": provenance_html(prov)})
    Path(args.report).write_text(render_html("phonedeblur evaluation", sections), encoding="utf-8")
    numbers_path = args.numbers or str(Path(args.report).with_suffix(".json"))
    Path(numbers_path).write_text(json.dumps({"provenance": prov, "overall": summary, "sessions": per}, indent=2,
                                             default=_default))
    if args.json:
        print_json({"provenance": prov, "overall": summary, "sessions": per, "report": args.report,
                    "numbers": numbers_path})
        return 0
    t = Table(*cols, title="overall")
    for r in rows:
        t.add_row(*[r["method"]] + [("—" if r.get(c) is None else f"{r[c]:.3f}") for c in cols[1:]])
    console.print(t)
    console.print(f"wrote {args.report} and {numbers_path}")
    return 0
