"""Provenance: assumed values marked and shown, user overrides on import, focal sanity, gyro coverage."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from phonedeblur import provenance as P
from phonedeblur.cli import main
from phonedeblur.importers import load
from phonedeblur.recording import read_session
from phonedeblur.simulate import SimConfig, simulate_session

FIX = Path(__file__).resolve().parent / "fixtures" / "importers"
REAL = Path(__file__).resolve().parents[1] / "shared" / "data" / "real"
if not REAL.is_dir():
    REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
MARS = REAL / "mars_honorv10_vio_common"
needs_real = pytest.mark.skipif(not MARS.is_dir(), reason="real sample recordings not present")


def test_mark_parse_and_assumptions():
    meta = {}
    P.mark(meta, "exposure", "assumed", "10 ms (not logged)")
    P.mark(meta, "focal_px", "recorder", "intrinsics")
    meta["provenance.R_cam_imu"] = "measured from image motion vs gyro: -y,x,z"
    meta["other"] = "x"
    assert P.provenance(meta)["exposure"] == ("assumed", "10 ms (not logged)")
    assert P.provenance(meta)["R_cam_imu"][0] == "measured"
    assert P.assumptions(meta) == {"exposure": "10 ms (not logged)"}
    assert P.assumption_lines(meta) == ["exposure time: 10 ms (not logged)"]
    with pytest.raises(ValueError, match="source"):
        P.mark(meta, "td", "guessed", "0")


def test_opencamera_import_marks_assumed_values_and_overrides_them():
    imp = load(FIX / "opencamera_sensors")
    a = P.assumptions(imp.metadata)
    for name in ("exposure", "focal_px", "readout", "R_cam_imu", "td", "distortion"):
        assert name in a, name
    imp2 = load(FIX / "opencamera_sensors", exposure_ms=30, focal_px=412.5)
    assert {s.exposure_ns for s in imp2.frames} == {30_000_000}
    assert imp2.camera.focal_px == pytest.approx(412.5) and imp2.calibration.focal_px == pytest.approx(412.5)
    src = P.provenance(imp2.metadata)
    assert src["exposure"] == ("given", "30 ms (import option)")
    assert src["focal_px"][0] == "given" and "412.5 px" in src["focal_px"][1]
    assert "exposure" not in P.assumptions(imp2.metadata) and "focal_px" not in P.assumptions(imp2.metadata)
    # the timestamps stay the recorder's start-of-exposure times
    assert [s.timestamp_ns for s in imp2.frames] == [s.timestamp_ns for s in imp.frames]


@needs_real
def test_focal_override_beats_the_recorders_value(caplog):
    imp = load(MARS)
    assert P.provenance(imp.metadata)["focal_px"][0] == "recorder"
    with caplog.at_level("WARNING"):
        imp2 = load(MARS, focal_px=490.24)
    assert imp2.camera.focal_px == pytest.approx(490.24)
    assert imp2.calibration.focal_px == pytest.approx(490.24)
    detail = P.provenance(imp2.metadata)["focal_px"]
    assert detail[0] == "given" and "was 980.48" in detail[1] and "recorder" in detail[1]
    assert "overrides the recorder" in caplog.text


def test_focal_check_sensor_array_pixels_and_field_of_view():
    # VideoIMUCapture sample: 3128.57 px at the 4032x3024 array, 993.20 px at 960x1280 output
    assert P.focal_check(993.2, 1280, 960, reference_focal_px=3128.57, reference_size=(4032, 3024)) == []
    w = P.focal_check(2 * 993.2, 1280, 960, reference_focal_px=3128.57, reference_size=(4032, 3024))
    assert len(w) == 1 and "2.00x" in w[0] and "sensor-array pixels" in w[0]
    w = P.focal_check(0.7 * 993.2, 1280, 960, reference_focal_px=3128.57, reference_size=(4032, 3024))
    assert len(w) == 1 and "0.70x" in w[0]
    # cropped output (EIS): true focal above the full-array value
    assert "cropped" in P.focal_check(1.2 * 993.2, 1280, 960, reference_focal_px=3128.57,
                                      reference_size=(4032, 3024))[0]
    # physical: 4.7 mm lens on a 6.4 mm wide sensor, 1920 px output → 1410 px
    assert P.focal_check(1410, 1920, 1080, focal_mm=4.7, sensor_size_mm=(6.4, 4.8)) == []
    assert P.focal_check(2820, 1920, 1080, focal_mm=4.7, sensor_size_mm=(6.4, 4.8))
    # a focal that makes a 2° or a 170° field of view
    assert "field of view" in P.focal_check(20000, 720, 480)[0]
    assert "field of view" in P.focal_check(30, 720, 480)[0]
    assert P.focal_check(700, 720, 480) == []


def _short_session(n=8, **kw):
    s, _ = simulate_session("astronaut", SimConfig(width=160, height=120, n_frames=n, focal_px=150,
                                                   exposure_ns=8_000_000, **kw), rng=3)
    return s


def test_gyro_coverage_names_frame_indices():
    s = _short_session()
    assert P.gyro_coverage(s).complete
    cut = dataclasses.replace(s, gyro=s.gyro.slice_ns(0, s.frames[5].timestamp_ns))
    cov = P.gyro_coverage(cut)
    assert cov.n_covered == 4 and cov.ranges() == [(0, 3)] and cov.ranges(False) == [(4, 7)]
    assert "frames 0–3 of 8" in cov.describe() and "not 4–7" in cov.describe()
    # a td that moves the frames out of the gyro
    assert P.gyro_coverage(s, td_ns=-10**9).n_covered == 0


def test_cli_import_options_and_info_show_provenance(tmp_path, capsys):
    out = tmp_path / "oc.mcap"
    assert main(["import", str(FIX / "opencamera_sensors"), "-o", str(out), "--exposure-ms", "25"]) == 0
    text = capsys.readouterr().out
    assert "assumed:" in text and "focal length" in text          # still assumed, said so
    s, _ = read_session(out)
    assert s.frames[0].exposure_ns == 25_000_000
    assert P.provenance(s.metadata)["exposure"][0] == "given"
    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    lines = info["provenance"]
    assert lines[0].startswith("the gyro covers")
    assert any(x.startswith("assumed: focal length") for x in lines)
    assert not any(x.startswith("assumed: exposure") for x in lines)
    # --set focal_px works too, and reaches the recording
    out2 = tmp_path / "oc2.mcap"
    assert main(["import", str(FIX / "opencamera_sensors"), "-o", str(out2), "--set", "focal_px=321"]) == 0
    s2, _ = read_session(out2)
    assert s2.camera.focal_px == pytest.approx(321) and s2.calibration.focal_px == pytest.approx(321)
    assert np.isclose(s2.camera.K[0, 0], 321)
