"""Packaging: every module declares its public names, a wheel holds the licence, type
markers and schemas, and the generated protobuf code runs on the protobuf the project
declares."""

from __future__ import annotations

import importlib
import pkgutil
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import phonedeblur
import recorder_protocol

ROOT = Path(__file__).resolve().parents[1]


def _modules():
    for pkg in (phonedeblur, recorder_protocol):
        yield pkg.__name__
        for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if m.name.endswith(("_pb2", "__main__")) or ".cli" in m.name:
                continue
            yield m.name


@pytest.mark.parametrize("name", sorted(_modules()))
def test_module_declares_all_and_every_name_exists(name):
    if name.endswith(".rolling_shutter.gl"):
        pytest.importorskip("moderngl")
    mod = importlib.import_module(name)
    assert hasattr(mod, "__all__"), f"{name} has no __all__: list its public names (tests/test_packaging.py)"
    assert len(set(mod.__all__)) == len(mod.__all__)
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert missing == []


def test_license_file_and_metadata():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License")
    py = (ROOT / "pyproject.toml").read_text()
    assert 'license = "MIT"' in py and 'license-files = ["LICENSE"]' in py
    assert "Typing :: Typed" in py
    assert "[project.urls]" not in py  # no invented hosts


def test_wheel_holds_license_py_typed_and_schemas(tmp_path):
    import setuptools
    if tuple(int(x) for x in setuptools.__version__.split(".")[:2]) < (77, 0):
        pytest.skip(f"setuptools {setuptools.__version__} < 77 (the test extra asks for 77)")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    wheel = next(tmp_path.glob("phonedeblur-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "phonedeblur/py.typed" in names and "recorder_protocol/py.typed" in names
    assert "recorder_protocol/phonedeblur.proto" in names and "recorder_protocol/phonedeblur_pb2.pyi" in names
    assert any(re.search(r"\.dist-info/licenses/LICENSE$", n) for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta and "Classifier: Typing :: Typed" in meta


def test_generated_protobuf_code_needs_no_newer_runtime_than_declared():
    """The gencode's runtime check (``ValidateProtobufRuntimeVersion``) asks for at most
    the ``protobuf>=`` floor of pyproject.toml."""
    gen = (ROOT / "recorder_protocol" / "phonedeblur_pb2.py").read_text()
    m = re.search(r"ValidateProtobufRuntimeVersion\(\s*_runtime_version\.Domain\.PUBLIC,\s*(\d+),\s*(\d+),\s*(\d+),",
                  gen)
    assert m, "no runtime version check in the generated code"
    needs = tuple(int(x) for x in m.groups())
    floor = re.search(r'"protobuf>=([\d.]+)"', (ROOT / "pyproject.toml").read_text()).group(1)
    floor_t = tuple(int(x) for x in (floor.split(".") + ["0", "0"])[:3])
    assert needs <= floor_t, f"generated code needs protobuf {needs}, pyproject allows {floor}"
