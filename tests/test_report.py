"""The evaluation report's parts (provenance, tables with units, mean ± std, figures with
labels, crops and full frames with PSNR, error maps), tuned baselines, and the kernels CLI."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from datetime import datetime

import numpy as np
import pytest

from phonedeblur import report
from phonedeblur.cli import main
from phonedeblur.evaluate import EvalConfig, evaluate_session
from phonedeblur.kernels import frame_kernels
from phonedeblur.metrics import psnr
from phonedeblur.pipeline import PipelineConfig
from phonedeblur.plots import plot_kernel_grid
from phonedeblur.recording import read_session, write_session
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session

CFG = replace(SimConfig(), width=160, height=112, focal_px=170.0, n_frames=12, latent_frames=1,
              shake=ShakeConfig(shake_scale=4.0))


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    session, enc = simulate_session("astronaut", CFG, rng=3)
    path = tmp_path_factory.mktemp("rep") / "a.mcap"
    write_session(path, session, encoded_frames=enc)
    return read_session(path)[0], path


def test_provenance_names_version_commit_command_date_machine_config():
    p = report.provenance(command=["evaluate", "x.mcap"], config=EvalConfig())
    assert p["phonedeblur"] and p["command"] == "phonedeblur evaluate x.mcap"
    assert p["commit"] is None or re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", p["commit"])
    assert datetime.fromisoformat(p["date_utc"]).tzinfo is not None
    assert p["machine"]["cpu_count"] >= 1 and p["machine"]["numpy"] == np.__version__
    assert p["config"]["border_px"] == 24 and p["config"]["pipeline"]["helpers"] == PipelineConfig().helpers
    html = report.provenance_html(p)
    assert "phonedeblur evaluate x.mcap" in html and "configuration" in html
    json.dumps(p)  # JSON-ready


def test_tables_carry_units_and_mean_std():
    t = report.table([{"method": "a", "psnr": 30.0, "seconds": 1.5}], ["method", "psnr", "seconds"])
    assert "<th>psnr (dB)</th>" in t and "<th>seconds (s)</th>" in t
    per = [{"methods": {"multi": {"psnr": 30.0}}}, {"methods": {"multi": {"psnr": 32.0}}},
           {"methods": {"blurred": {"psnr": 20.0}}}]
    html = report.mean_std_table(per, ["blurred", "multi"], ["psnr", "ssim"])
    assert "<td>multi</td><td>2</td><td>31.000 ± 1.414</td><td>—</td>" in html
    assert "<td>blurred</td><td>1</td><td>20.000</td>" in html


def test_gyro_figure_marks_the_main_frame(sim):
    session, _ = sim
    fig = report.gyro_figure(session, main_index=5)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "main frame 5 exposure" in labels
    orange = [p for p in ax.patches if p.get_label() == "main frame 5 exposure"]
    assert len(orange) == 1
    f = session.frames[5]
    x = orange[0].get_x() if hasattr(orange[0], "get_x") else orange[0].get_xy()[0][0]
    t0 = session.gyro.timestamps_ns[0]
    assert x == pytest.approx((f.timestamp_ns + session.calibration.td_ns - t0) * 1e-9)
    assert "rad/s" in ax.get_ylabel()


def test_kernel_figure_is_labelled(sim):
    session, _ = sim
    tk = frame_kernels(session, 5)
    fig = plot_kernel_grid(session.frames[5].image, tk)
    ax = fig.axes[0]
    assert "ns" not in ax.get_title() and "tiles" in ax.get_title() and "magnified" in ax.get_title()
    assert "blurriness 1/Σk² (px" in ax.get_xlabel()


def test_crops_full_frames_and_error_maps_give_psnr(sim):
    session, _ = sim
    ref = session.truth.latent[session.frames[5].sequence]
    blurred = session.frames[5].image
    html = report.crops_html({"blurred": blurred, "truth": ref}, (80, 56), 64, reference=ref)
    y0, x0 = 56 - 32, 80 - 32
    want = psnr(blurred[y0:y0 + 64, x0:x0 + 64], ref[y0:y0 + 64, x0:x0 + 64])
    assert f"blurred: {want:.2f} dB" in html and ">truth<" in html
    full = report.full_frames_html({"blurred": blurred, "truth": ref}, reference=ref)
    assert f"blurred: {psnr(blurred, ref):.2f} dB" in full
    fig = report.error_map_figure({"blurred": blurred, "same": ref}, ref)
    titles = [a.get_title() for a in fig.axes if a.get_title()]
    mae = np.abs(blurred.astype(float) - ref.astype(float)).mean()
    assert f"blurred: mean |error| {mae:.2f}" in titles and "same: mean |error| 0.00" in titles
    assert any("8-bit grey levels" in a.get_ylabel() for a in fig.axes)


def test_baselines_report_their_best_parameter(sim):
    session, _ = sim
    cfg = EvalConfig(pipeline=replace(PipelineConfig(), helpers=0), rl_iters_grid=(2, 10, 30),
                     wiener_balance_grid=(0.01, 0.1, 1.0), blind=False)
    numbers, _ = evaluate_session(session, cfg)
    assert "blind" not in numbers["methods"]
    for m, name in (("richardson_lucy", "iterations"), ("wiener", "balance")):
        r = numbers["methods"][m]
        best = max(r["grid"], key=lambda g: g["psnr_interior"])
        assert r["parameter_name"] == name and r["parameter"] == best["parameter"]
        assert r["psnr_interior"] == pytest.approx(best["psnr_interior"])
        assert r["tuning"] == "best of grid on the ground truth" and len(r["grid"]) == 3
    fixed, _ = evaluate_session(session, replace(cfg, tune_baselines=False))
    assert fixed["methods"]["wiener"]["tuning"] == "fixed" and fixed["methods"]["wiener"]["parameter"] == 0.05
    print(f"\nbaseline interior PSNR, tuned vs fixed: RL {numbers['methods']['richardson_lucy']['psnr_interior']:.2f} "
          f"vs {fixed['methods']['richardson_lucy']['psnr_interior']:.2f} dB, Wiener "
          f"{numbers['methods']['wiener']['psnr_interior']:.2f} vs {fixed['methods']['wiener']['psnr_interior']:.2f} "
          f"dB; blurred {numbers['methods']['blurred']['psnr_interior']:.2f} dB")


def test_evaluate_report_has_provenance_mean_std_error_maps_and_full_frames(sim, tmp_path, capsys):
    _, path = sim
    out = tmp_path / "r.html"
    assert main(["evaluate", str(path), "--report", str(out), "--helpers", "0", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["provenance"]["command"].startswith("phonedeblur evaluate ")
    html = out.read_text()
    for part in ("<h2>provenance</h2>", "mean ± standard deviation", "psnr (dB)", "error maps", "full frames",
                 "the main frame in orange", "best of grid on the ground truth"):
        assert part in html, part
    assert re.search(r"multi: \d+\.\d\d dB", html)  # crops and full frames with their PSNR
    # the blind (no-gyro) baseline: its own labelled row with PSNR, its assumed values named, its crop
    blind = data["sessions"][0]["methods"]["blind"]
    assert np.isfinite(blind["psnr"]) and np.isfinite(blind["psnr_aligned"]) and blind["seconds"] > 0
    assert set(blind["assumed"]) >= {"focal_px", "readout_ms", "gamma"}
    assert "<td>blind (no gyro)</td>" in html and "psnr_aligned (dB)" in html and "Assumed: " in html
    assert re.search(r"blind: \d+\.\d\d dB", html)
    assert data["overall"]["blind"]["sessions"] == 1
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["provenance"]["config"]["tune_baselines"] is True


def test_kernels_cli_plots_and_dumps(sim, tmp_path, capsys):
    session, path = sim
    png, npz = tmp_path / "k.png", tmp_path / "k.npz"
    assert main(["kernels", str(path), "--frame", "5", "--plot", str(png), "--dump", str(npz), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert png.read_bytes()[:4] == b"\x89PNG"
    d = np.load(npz)
    tk = frame_kernels(session, 5)
    ny, nx = tk.grid.shape
    assert summary["tiles"] == [ny, nx] and int(d["frame_index"]) == 5
    for i in range(ny):
        for j in range(nx):
            np.testing.assert_array_equal(d[f"kernel_{i}_{j}"], tk.kernels[i][j])
    np.testing.assert_array_equal(d["row_edges"], tk.grid.row_edges)
    assert int(d["t_ref_ns"]) == tk.t_ref_ns
    assert main(["kernels", str(path), "--calibration", "truth", "--true-scale", "--plot", str(png)]) == 0
    assert "truth calibration" in capsys.readouterr().out
    # a bad output is refused before any work, as a data error
    assert main(["kernels", str(path), "--plot", str(tmp_path / "k.bmpx")]) == 2
    assert "extension must be one of .png, .pdf, .svg" in capsys.readouterr().err
    assert main(["kernels", str(path), "--frame", "99"]) == 2
