#!/usr/bin/env bash
# Short, prepared check of the GL rolling-shutter path on a machine with a real GPU.
# Not used by the tests. Takes ~1 minute; needs the package importable by $PYTHON
# (default: python3) and an EGL-capable driver.
#
#   bash benchmarks/gpu_check.sh            # results on stdout, JSON in ${OUT:-.}/gpu_check
#
# It reports (1) which GL renderer the headless EGL context got, (2) GL == CPU on real-sized
# frames and the mesh exactness (the GL tests of tests/test_rolling_shutter.py), and (3) the
# GL vs CPU benchmark run side by side on this machine (bench_rectify.py).
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
DEST=${OUT:-.}/gpu_check
mkdir -p "$DEST"
status=0

echo "== machine"
(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null || echo "no nvidia-smi") | tee "$DEST/gpu.txt"
"$PY" -c "import moderngl, numpy, cv2, phonedeblur; print('moderngl', moderngl.__version__, 'opencv', cv2.__version__)" \
  || { echo "FAIL: python environment lacks phonedeblur/moderngl/opencv ($PY)"; exit 2; }

echo "== EGL context"
"$PY" - <<'PY' | tee "$DEST/renderer.txt"
import moderngl
ctx = moderngl.create_standalone_context(backend="egl", require=330)
info = ctx.info
print("GL_RENDERER:", info["GL_RENDERER"])
print("GL_VENDOR:  ", info["GL_VENDOR"])
print("GL_VERSION: ", info["GL_VERSION"])
if "llvmpipe" in info["GL_RENDERER"].lower():
    print("WARNING: EGL gave Mesa llvmpipe (software), not the GPU; set __EGL_VENDOR_LIBRARY_FILENAMES "
          "to the NVIDIA EGL ICD (e.g. /usr/share/glvnd/egl_vendor.d/10_nvidia.json)")
ctx.release()
PY
[ "${PIPESTATUS[0]}" -eq 0 ] || { echo "FAIL: no EGL context"; exit 3; }

echo "== GL tests (GL == CPU, mesh exactness, lifecycle)"
timeout 300 "$PY" -m pytest -q -p no:cacheprovider tests/test_rolling_shutter.py -k "test_gl or falls_back" 2>&1 | tail -n 15 | tee "$DEST/tests.txt"
[ "${PIPESTATUS[0]}" -eq 0 ] || status=1

echo "== benchmark (GL vs CPU, same machine, same run)"
timeout 300 "$PY" benchmarks/bench_rectify.py --reps 7 | tee "$DEST/bench.txt"
[ "${PIPESTATUS[0]}" -eq 0 ] || status=1
timeout 200 "$PY" benchmarks/bench_rectify.py --reps 5 --json > "$DEST/bench.json" || status=1

echo "== done (status $status); outputs in $DEST"
exit $status
