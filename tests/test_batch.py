"""``phonedeblur batch`` on a real Dask LocalCluster: same table as the sequential library calls,
failures reported without stopping the rest, re-runs that do nothing, clear argument errors."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from phonedeblur import batch
from phonedeblur.cli import EXIT_USAGE, main
from phonedeblur.errors import PhonedeblurError, ValidationError
from phonedeblur.evaluate import EvalConfig, evaluate_session
from phonedeblur.metrics import psnr, sharpness
from phonedeblur.pipeline import PipelineConfig, deblur_frame
from phonedeblur.prepare import prepare
from phonedeblur.recording import read_session, write_session
from phonedeblur.simulate import ShakeConfig, SimConfig, simulate_session
from phonedeblur.sync import SyncConfig, synchronise

distributed = pytest.importorskip("distributed")

# 12 frames: the fewest the sync accepts (it needs 10 frame pairs); 160x120 keeps a frame task ~0.2 s
TINY = replace(SimConfig(), width=160, height=120, n_frames=12, focal_px=160.0,
               exposure_ns=20_000_000, readout_ns=20_000_000)
# the recording the plan syncs: at 160x120 its 12 frames synced `good` 2.7 % off in focal until the
# sync's cross-validation refused that (sync: 2σ within 1 %); at 240x180 they pin it down. Since the
# sync's one-sigmas are never below the EKF's (issue 15), the default shake left 2σ focal at 3 %
# (> the 2 % a good verdict allows) on these 12 frames; twice the shake pins it (error 0.3 %)
SYNCED = replace(TINY, width=240, height=180, focal_px=240.0, shake=ShakeConfig(shake_scale=2.0))
FIX = Path(__file__).resolve().parent / "fixtures" / "importers"


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    """Two good simulated recordings and a corrupt one. The first has the nominal calibration (the
    plan runs the sync: 12 frames, the fewest it accepts); the second holds its true calibration
    (no sync: 6 frames)."""
    d = tmp_path_factory.mktemp("batch_in")
    paths = []
    for seed, scene, n in ((3, "astronaut", 12), (4, "coffee", 6)):
        s, enc = simulate_session(scene, SYNCED if n == 12 else replace(TINY, n_frames=n), rng=seed)
        if n < 12:
            s = replace(s, calibration=s.truth.calibration)
        p = d / f"{scene}.mcap"
        write_session(p, s, encoded_frames=enc)
        paths.append(p)
    corrupt = d / "corrupt.mcap"
    corrupt.write_bytes(paths[0].read_bytes()[:3000])   # cut before any frame: unreadable
    return {"good": paths, "corrupt": corrupt}


@pytest.fixture(scope="module")
def client():
    """The embedded LocalCluster `batch --workers 2` starts (2 single-threaded worker processes, a
    thread budget of cores/2 per task), shared by the tests here."""
    cl, cluster = batch.start_cluster(2, dashboard=False)
    with cluster, cl:
        yield cl


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_table_equals_sequential_results_exactly(recs, client, tmp_path):
    out = tmp_path / "out"
    cfg = replace(PipelineConfig(), helpers=2)
    res = batch.run(recs["good"], out, config=batch.BatchConfig(frames="all", pipeline=cfg), client=client)
    assert res.counts() == {"ok": 18} and res.ran == 2 + 18
    assert {r["read"] for r in res.rows} == {"index"}        # frames came from the MCAP index
    for path, how in zip(recs["good"], ("estimated", "recording")):
        session, _ = read_session(path)
        p = prepare(session, cfg)                       # as `deblur --all` does: once, then each frame
        cal = p.calibration
        assert p.how == how
        rows = [r for r in res.rows if r["input"] == str(path)]
        assert [r["frame"] for r in rows] == list(range(len(session.frames)))
        # the plan decoded the frames only where the sync had to track them
        plan = json.loads((out / ".batch" / path.stem / "plan.json").read_text())["plan"]
        assert plan["decoded"] == (how == "estimated")
        for r in rows:
            assert r["calibration"] == how
            d = deblur_frame(session, r["frame"], cfg, prepared=p)
            ref = session.truth.latent[d.sequence]
            assert (r["td_ms"], r["focal_px"], r["readout_ms"]) == (cal.td_ns / 1e6, cal.focal_px, cal.readout_ns / 1e6)
            assert r["sequence"] == d.sequence and r["helpers"] == len(d.helpers)
            assert r["psnr"] == psnr(d.image, ref) and r["psnr_input"] == psnr(session.frames[r["frame"]].image, ref)
            assert r["sharpness"] == sharpness(d.image) and r["blur_px"] == float(d.kernels.blurriness.mean())
            img = cv2.imread(str(out / r["output"]), cv2.IMREAD_UNCHANGED)[..., ::-1]
            np.testing.assert_array_equal(img, d.image)
    # the CSV holds the same table, every float to the last bit
    assert batch.comparable(batch.read_table(res.table_path)) == batch.comparable(res.rows)
    html = res.report_path.read_text()
    assert "astronaut" in html and "coffee" in html and "images/coffee/frame_000003.png" in html


def test_a_corrupt_recording_is_reported_and_the_rest_finish(recs, client, tmp_path):
    inputs = [recs["good"][0], recs["corrupt"], recs["good"][1]]
    res = batch.run(inputs, tmp_path / "out", frames="sharpest", client=client)
    by = {r["recording"]: r for r in res.rows}
    assert [r["recording"] for r in res.rows] == ["astronaut", "corrupt", "coffee"]
    assert by["corrupt"]["status"] == "error" and "corrupt.mcap" in by["corrupt"]["error"]
    assert by["corrupt"]["error"].startswith("RecordingError")
    assert by["astronaut"]["status"] == by["coffee"]["status"] == "ok"
    assert (tmp_path / "out" / by["coffee"]["output"]).is_file()
    assert "corrupt.mcap" in res.report_path.read_text()


def test_rerun_does_nothing_and_redoes_only_what_changed(recs, client, tmp_path):
    out = tmp_path / "out"
    inputs = [recs["good"][0], recs["corrupt"]]
    first = batch.run(inputs, out, frames="middle", client=client)
    assert first.ran == 3
    img = out / first.rows[0]["output"]
    mtime = img.stat().st_mtime_ns
    started = []
    # no client given: a re-run with nothing to do must not even start a cluster
    again = batch.run(inputs, out, frames="middle", workers=1, on_cluster=lambda *a: started.append(a))
    assert again.ran == 0 and again.reused == 2 and not started
    assert again.rows == first.rows and img.stat().st_mtime_ns == mtime
    img.unlink()                                          # a lost output is made again, nothing else
    third = batch.run(inputs, out, frames="middle", client=client)
    assert third.ran == 2 and img.is_file()               # the plan (no sync: its calibration is recorded) + the frame
    changed = batch.run(inputs, out, config=batch.BatchConfig(pipeline=replace(PipelineConfig(), helpers=2)),
                        client=client)
    assert changed.ran == 3 and changed.rows[0]["helpers"] == 2 and changed.rows[0]["config_hash"] != \
        first.rows[0]["config_hash"]


def test_crash_is_retried_once_then_recorded_and_retried_next_run(recs, tmp_path, monkeypatch):
    """A crash (not a data error) is retried once on the cluster; a twice-crashed task is recorded
    as failed with its error while the others finish, and the next run tries it again. Runs on a
    thread LocalCluster so that the patched pipeline is the one the workers call."""
    import phonedeblur.pipeline as pl

    real = pl.deblur_frame
    calls = {}

    def flaky(session, index, *a, **k):
        seq = session.frames[index].sequence
        calls[seq] = calls.get(seq, 0) + 1
        if seq == 5 or (seq == 3 and calls[seq] == 1):
            raise RuntimeError(f"worker crashed on frame {seq}")
        return real(session, index, *a, **k)

    monkeypatch.setattr(pl, "deblur_frame", flaky)
    cfg = batch.BatchConfig(frames="all", pipeline=replace(PipelineConfig(), helpers=1))
    out = tmp_path / "out"
    cl, cluster = batch.start_cluster(2, processes=False, dashboard=False)
    with cluster, cl:
        res = batch.run([recs["good"][1]], out, config=cfg, client=cl)
        rows = {r["sequence"]: r for r in res.rows}
        assert rows[5]["status"] == "failed" and rows[5]["attempts"] == 2
        assert rows[5]["error"] == "RuntimeError: worker crashed on frame 5"
        assert calls[5] == 2
        assert rows[3]["status"] == "ok" and rows[3]["attempts"] == 2
        assert sum(r["status"] == "ok" for r in res.rows) == 5
        monkeypatch.setattr(pl, "deblur_frame", real)
        again = batch.run([recs["good"][1]], out, config=cfg, client=cl)
    assert again.ran == 2 and again.counts() == {"ok": 6}           # the plan and frame 5


def test_cancel_stops_the_batch_and_a_rerun_goes_on(recs, client, tmp_path):
    from phonedeblur.errors import Cancelled
    from phonedeblur.job import Job

    out = tmp_path / "out"
    seen = []

    def progress(stage, done, total):
        seen.append(stage)
        if stage.endswith(": ok"):
            job.cancel()          # at the first finished frame: progress raises Cancelled there

    job = Job(progress=progress)
    cfg = batch.BatchConfig(frames="all", pipeline=replace(PipelineConfig(), helpers=1))
    with pytest.raises(Cancelled):
        batch.run([recs["good"][1]], out, config=cfg, client=client, job=job)
    assert "coffee: planned" in seen and not (out / "table.csv").exists()
    done = len(list((out / ".batch" / "coffee").glob("frame_*.json")))
    assert done == 1                      # records are written as results arrive: that one is kept
    again = batch.run([recs["good"][1]], out, config=cfg, client=client)
    assert again.counts() == {"ok": 6} and again.reused == done and again.ran == 1 + 6 - done


def test_sync_and_evaluate_rows_equal_the_library(recs, client, tmp_path):
    path = recs["good"][0]
    session, _ = read_session(path)
    res = batch.run([path, recs["corrupt"]], tmp_path / "sync", what="sync", client=client)
    s = synchronise(session, SyncConfig())
    row = res.rows[0]
    assert row["status"] == "ok" and row["sync_verdict"] == s.verdict == "good"
    assert (row["td_ms"], row["focal_px"]) == (s.calibration.td_ns / 1e6, s.calibration.focal_px)
    assert row["td_error_ms"] == (s.calibration.td_ns - session.truth.calibration.td_ns) / 1e6
    assert res.rows[1]["status"] == "error"

    ev = batch.run([path], tmp_path / "ev", what="evaluate", client=client,
                   config=batch.BatchConfig(what="evaluate", evaluation=EvalConfig(baselines=False)))
    numbers, _ = evaluate_session(session, EvalConfig(baselines=False))
    row = ev.rows[0]
    assert row["frame"] == numbers["frame_index"]
    for m in ("single", "multi", "oracle_single", "oracle_multi"):
        assert row[f"psnr_{m}"] == numbers["methods"][m]["psnr"]
        assert row[f"ssim_{m}"] == numbers["methods"][m]["ssim"]
    assert row["psnr_input"] == numbers["methods"]["blurred"]["psnr"]


def test_import_batch_writes_recordings(client, tmp_path):
    srcs = [FIX / "gcsv", FIX / "opencamera_sensors"]
    res = batch.run(srcs, tmp_path / "out", what="import", client=client)
    assert [r["status"] for r in res.rows] == ["ok", "ok"]
    from phonedeblur.importers import convert

    for src, r in zip(srcs, res.rows):
        direct = tmp_path / f"{src.name}.mcap"
        convert(src, direct)
        a, _ = read_session(tmp_path / "out" / r["output"])
        b, _ = read_session(direct)
        assert r["frames_imported"] == len(b.frames) == len(a.frames)
        np.testing.assert_array_equal(a.frames[0].image, b.frames[0].image)
        np.testing.assert_array_equal(a.gyro.omega_rad_s, b.gyro.omega_rad_s)


def test_frame_window_reads_only_what_is_asked_and_falls_back(recs, tmp_path):
    path = recs["good"][0]
    session, _ = read_session(path)
    want = [f.timestamp_ns for f in session.frames[4:7]]
    frames, latents, how = batch.read_frame_window(path, want)
    assert how == "index" and [f.sequence for f in frames] == [4, 5, 6]
    for f, g in zip(frames, session.frames[4:7]):
        np.testing.assert_array_equal(f.image, g.image)
        assert (f.timestamp_ns, f.exposure_ns, f.readout_ns, f.jpeg_quality) == \
               (g.timestamp_ns, g.exposure_ns, g.readout_ns, g.jpeg_quality)
    np.testing.assert_array_equal(latents[want[1]], session.truth.latent[5])
    # a truncated file has no summary: the tolerant reader reads what is there
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 3 // 4])
    cs, _ = read_session(cut)
    frames, _, how = batch.read_frame_window(cut, [cs.frames[1].timestamp_ns])
    assert how == "full" and frames[0].sequence == cs.frames[1].sequence


def test_outputs_never_overwrite_inputs(recs, client, tmp_path):
    good = recs["good"][0]
    with pytest.raises(ValidationError, match="output folder is an existing file"):
        batch.run([good], good, client=client)
    # an input where the batch writes its outputs is refused before any work
    out = tmp_path / "out"
    (out / "images").mkdir(parents=True)
    inside = out / "images" / "x.mcap"
    inside.write_bytes(good.read_bytes())
    with pytest.raises(ValidationError, match="lies where the batch writes"):
        batch.run([inside], out, client=client)
    # outputs beside the inputs, in their own folder: every input byte is kept
    before = {p: _sha(p) for p in recs["good"]}
    res = batch.run(recs["good"], good.parent, client=client)
    assert res.counts() == {"ok": 2}
    assert {p: _sha(p) for p in recs["good"]} == before


@pytest.mark.parametrize("argv, message", [
    (["batch", "missing.mcap", "-o", "OUT"], "missing.mcap: no such file"),
    (["batch", "REC", "-o", "OUT", "--scheduler", "localhost:8786"], "not an address like tcp://HOST:PORT"),
    (["batch", "REC", "REC", "-o", "OUT"], "given twice"),
    (["batch", "REC", "-o", "REC"], "output folder is an existing file"),
    (["batch", "REC", "-o", "OUT", "--helpers", "-1"], "--helpers must be >= 0"),
])
def test_bad_arguments_exit_2_with_a_message(recs, tmp_path, capsys, argv, message):
    rec = str(recs["good"][0])
    argv = [rec if a == "REC" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())      # the console may wrap long lines
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv", [["--workers", "0"], ["--what", "nothing"], ["--frames", "first"],
                                  ["--workers", "2", "--scheduler", "tcp://h:1"]])
def test_bad_options_are_usage_errors(recs, tmp_path, capsys, argv):
    with pytest.raises(SystemExit) as e:
        main(["batch", str(recs["good"][0]), "-o", str(tmp_path / "o")] + argv)
    assert e.value.code == EXIT_USAGE
    assert "Traceback" not in capsys.readouterr().err


def test_scheduler_address_runs_on_that_cluster(recs, client, tmp_path):
    """--scheduler tcp://HOST:PORT: the same code on an existing cluster (here the module's)."""
    address = client.scheduler.address
    assert address.startswith("tcp://")
    seen = []
    res = batch.run([recs["good"][1]], tmp_path / "out", scheduler=address, on_cluster=lambda d, n: seen.append(n))
    assert res.counts() == {"ok": 1} and seen == [2]
    assert {r["worker"] for r in res.rows} <= set(client.scheduler_info()["workers"])
    assert client.status == "running"          # the existing cluster is left running


def test_unreachable_scheduler_is_a_clear_error(recs, tmp_path):
    with pytest.raises(PhonedeblurError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        batch.run([recs["good"][0]], tmp_path / "out", scheduler="tcp://127.0.0.1:9", connect_timeout_s=1)


def test_cli_end_to_end_on_its_own_cluster(recs, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["batch", str(recs["good"][0]), str(recs["corrupt"]), "-o", str(out), "--workers", "1", "--no-dashboard"]
    assert main(argv) == 1                      # a row is an error: exit 1, the rest done
    text = capsys.readouterr()
    assert "1 error, 1 ok" in text.out and "corrupt.mcap" in text.out
    assert "dask: embedded local cluster, 1 worker(s)" in text.err
    rows = batch.read_table(out / "table.csv")
    assert [r["status"] for r in rows] == ["ok", "error"]
    assert main(argv) == 1
    assert "0 task(s) run, 2 row(s) from earlier runs" in capsys.readouterr().out
