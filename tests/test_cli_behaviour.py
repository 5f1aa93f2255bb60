"""How the command line behaves: lazy imports, help text, pipes, JSON errors, exit codes,
verbosity, completion. Real subprocesses where the behaviour is the process's."""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from phonedeblur.cli import COMMANDS, EXIT_ERROR, EXIT_USAGE, build_parser, main
from phonedeblur.cli._common import json_safe, print_json

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
ENV.pop("COLUMNS", None)
HEAVY = ("numpy", "cv2", "scipy", "matplotlib", "rich", "mcap", "skimage", "moderngl")


def run_cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phonedeblur", *map(str, args)], capture_output=True, text=True,
                          env=ENV, timeout=120, cwd=kw.pop("cwd", ROOT), **kw)


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_top_level_help_imports_no_heavy_module():
    """`phonedeblur --help` imports none of the numerical stack (its time is measured in
    benchmarks/bench_cli_startup.py): only the named subcommand's module is imported."""
    code = ("import sys, runpy; sys.argv=['phonedeblur','--help']\n"
            "try:\n runpy.run_module('phonedeblur', run_name='__main__')\nexcept SystemExit as e:\n code=e.code\n"
            f"print('HEAVY', sorted(m for m in {HEAVY!r} if m in sys.modules), code)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert "HEAVY [] 0" in p.stdout, p.stdout + p.stderr
    for name in COMMANDS:
        assert name in p.stdout
    code2 = ("import sys; from phonedeblur.cli import build_parser; build_parser(['info', 'x'])\n"
             "print(sorted(m for m in sys.modules if m.startswith('phonedeblur.cli.')))")
    p = subprocess.run([sys.executable, "-c", code2], capture_output=True, text=True, env=ENV, timeout=60)
    assert p.stdout.strip() == "['phonedeblur.cli._common', 'phonedeblur.cli.info']", p.stdout + p.stderr


def test_every_option_has_help_and_defaults_are_shown():
    parser = build_parser(full=True)
    missing = [(name, a.option_strings or a.dest) for name, sp in _subparsers(parser).items()
               for a in sp._actions if not a.help and not isinstance(a, argparse._HelpAction)]
    assert missing == []
    assert set(COMMANDS) <= set(_subparsers(parser))
    text = _subparsers(parser)["simulate"].format_help()
    assert "random seed of the shake, noise and scene crop (default: 0)" in " ".join(text.split())
    assert "(default: astronaut)" in text
    assert "(default: None)" not in text and "(default: False)" not in text
    top = build_parser(["--help"]).format_help()
    assert "exit status: 0 success, 2 data or operation error, 64 usage error" in " ".join(top.split())


def test_usage_and_data_errors_have_distinct_exit_codes(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    assert main(["info", str(bad)]) == EXIT_ERROR == 2
    err = capsys.readouterr().err
    assert "not an MCAP" in err and "Traceback" not in err
    for argv in (["info"], ["nosuchcommand"], ["info", str(bad), "--bogus"], ["simulate", "-o", "x.mcap",
                                                                             "--frames", "many"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == EXIT_USAGE == 64, argv
        assert "usage:" in capsys.readouterr().err
    p = run_cli("info", bad)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = run_cli("info", bad, "--nope")
    assert p.returncode == 64 and "unrecognized arguments: --nope" in p.stderr


def test_json_errors_are_json(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    assert main(["info", str(bad), "--json"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["error"]["exit_code"] == 2 and "not an MCAP" in out["error"]["message"]
    assert out["error"]["kind"].endswith("Error")
    p = run_cli("info", bad, "--json", "--bogus")
    assert p.returncode == 64
    err = json.loads(p.stdout)["error"]
    assert err["kind"] == "usage" and "--bogus" in err["message"]


def _strict(text):
    def no_constants(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=no_constants)


def test_json_output_has_null_for_nan_and_infinity(capsys):
    import numpy as np
    obj = {"a": float("nan"), "b": [1.5, float("inf"), -np.inf], "c": np.float32("nan"), "d": np.arange(3),
           "e": (np.int64(4), True, None, "x"), "f": {"g": np.array([np.nan, 2.0])}}
    print_json(obj)
    back = _strict(capsys.readouterr().out)
    assert back == {"a": None, "b": [1.5, None, None], "c": None, "d": [0, 1, 2], "e": [4, True, None, "x"],
                    "f": {"g": [None, 2.0]}}
    assert json_safe(math.pi) == math.pi


def test_verbose_accepted_after_the_subcommand():
    bag = ROOT / "tests" / "fixtures" / "importers" / "ros2" / "bag.mcap"
    args = build_parser(["info", "x", "-vv"]).parse_args(["info", "x", "-vv"])
    assert args.verbose_sub == 2
    args = build_parser(["-v", "info", "x"]).parse_args(["-v", "info", "x"])
    assert args.verbose == 1 and args.command == "info"
    # a real run, -v after the subcommand: the importer's INFO log line appears
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = run_cli("import", bag, "-o", Path(d) / "o.mcap", "--axis-map=-y,-z,x", "-v")
        assert p.returncode == 0, p.stderr
        assert "INFO phonedeblur.importers: " in p.stderr and "detected format ros2" in p.stderr
        p = run_cli("import", bag, "-o", Path(d) / "o2.mcap", "--axis-map=-y,-z,x")
        assert p.returncode == 0 and "INFO" not in p.stderr


def test_rich_does_not_wrap_in_pipes(small_recording, tmp_path):
    deep = tmp_path / ("a-rather-long-folder-name-" * 4) / "and-another-long-one"
    deep.mkdir(parents=True)
    rec = deep / "recording-with-a-long-name.mcap"
    shutil.copy(small_recording, rec)
    p = run_cli("info", rec)
    assert p.returncode == 0, p.stderr
    first = p.stdout.splitlines()[0]
    assert len(first) > 120 and str(rec) in first and "written by" in first  # one line, not wrapped at 80
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("frames"))
    assert "JPEG quality" in line


def test_bash_completion_completes_commands_and_options(tmp_path):
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("no bash")
    p = run_cli("completion", "bash")
    assert p.returncode == 0, p.stderr
    script = tmp_path / "c.bash"
    script.write_text(p.stdout)

    def complete(*words):
        line = " ".join(words)
        test = (f"source {script}\nCOMP_WORDS=(phonedeblur {line})\nCOMP_CWORD={len(words)}\n"
                f"_phonedeblur\necho \"${{COMPREPLY[*]}}\"\n")
        r = subprocess.run([bash, "-c", test], capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        return r.stdout.split()

    assert complete("im") == ["import"]
    assert "--imu-topic" in complete("import", "--im")
    assert complete("import", "--format", "ro") == ["ros2"]
