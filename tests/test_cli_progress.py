"""Progress of ``import`` and ``sync`` on the command line: a rich bar on stderr when it is
a terminal (a real pty here), nothing with ``--json`` or in a pipe; stdout unchanged."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "TERM": "xterm-256color"}
ENV.pop("COLUMNS", None)
OPENCAMERA = ROOT / "tests" / "fixtures" / "importers" / "opencamera_sensors"


def run_tty_stderr(*args, timeout: float = 180) -> tuple[int, str, str]:
    """Run ``phonedeblur ARGS`` with stderr on a real pty and stdout on a pipe:
    ``(exit code, stdout, everything written to the pty)``."""
    master, slave = os.openpty()
    p = subprocess.Popen([sys.executable, "-m", "phonedeblur", *map(str, args)], stdout=subprocess.PIPE,
                         stderr=slave, stdin=subprocess.DEVNULL, env=ENV, cwd=ROOT)
    os.close(slave)
    tty = b""
    try:
        while True:
            ready, _, _ = select.select([master], [], [], timeout)
            if not ready:
                p.kill()
                raise AssertionError(f"no output for {timeout} s")
            try:
                chunk = os.read(master, 65536)
            except OSError:       # EIO: the child closed its side
                break
            if not chunk:
                break
            tty += chunk
    finally:
        os.close(master)
    out = p.stdout.read().decode()
    p.stdout.close()
    return p.wait(timeout=timeout), out, tty.decode(errors="replace")


def run_pipes(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phonedeblur", *map(str, args)], capture_output=True, text=True,
                          env=ENV, cwd=ROOT, timeout=180)


def test_import_shows_progress_on_a_terminal_only(tmp_path):
    code, out, tty = run_tty_stderr("import", OPENCAMERA, "-o", tmp_path / "b.mcap", "--json")
    n = json.loads(out)["frames"]
    assert code == 0 and n > 0
    assert "import" not in tty and "━" not in tty                      # --json: no bar
    code, out, tty = run_tty_stderr("import", OPENCAMERA, "-o", tmp_path / "a.mcap")
    assert code == 0, tty
    assert f"wrote {tmp_path / 'a.mcap'}: opencamera, {n} frames" in out  # stdout as in a pipe
    assert "import" in tty and f"{n}/{n}" in tty and "━" in tty          # the bar, drawn to its end
    p = run_pipes("import", OPENCAMERA, "-o", tmp_path / "c.mcap")
    assert p.returncode == 0 and "━" not in p.stderr and "\x1b[" not in p.stderr   # a pipe: no bar


def test_sync_shows_progress_on_a_terminal_only(small_recording):
    code, out, tty = run_tty_stderr("sync", small_recording, "--min-pairs", "2")
    assert code in (0, 1), tty
    assert "td " in out and "tracking" in tty and "\x1b[" in tty
    code, out, tty = run_tty_stderr("sync", small_recording, "--min-pairs", "2", "--json")
    assert "td_ms" in json.loads(out) and "tracking" not in tty and "━" not in tty
    p = run_pipes("sync", small_recording, "--min-pairs", "2")
    assert "tracking" not in p.stderr and "\x1b[" not in p.stderr
