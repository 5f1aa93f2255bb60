"""GL rolling-shutter warp: a moderngl mesh on a headless EGL context.

The source image is a texture; a grid of vertices covers the source image area
``[-0.5, W-0.5] × [-0.5, H-0.5]`` (every ``col_step_px`` columns and every
``row_step_px`` rows, plus the far edges). Each vertex knows its source row, hence its
time and its homography, and goes to its exact output position

.. math:: x_{out} \\sim M(v_{src})^{-1} x_{src}, \\qquad
          M(v) = K\\,R(t(v))^\\top R(t_{ref})\\,K^{-1}

(:mod:`.geometry`), with the source position as its texture coordinate. The rasteriser
interpolates texture coordinates linearly inside each triangle, i.e. it inverts the
warp piecewise linearly: no fixed-point iteration is needed on this path. With the
default grid (16 columns × 4 rows per cell) the interpolated source position differs from
the exact inverse (:func:`.cpu.inverse_map`) by < 0.01 px for hand-shake motion (measured
by ``tests/test_rolling_shutter.py::test_gl_mesh_is_exact``). Texture sampling is bilinear
on a float32 texture (``GL_LINEAR``, clamp to edge, no mipmaps: the warp is locally a
near-identity), into a
``RGBA32F`` framebuffer read back as float32; pixels no triangle covers (source outside
the image) have coverage 0 and are invalid.

The context, programs, meshes, textures and framebuffers are created lazily on first use
and reused across frames of the same size; :meth:`GLRectifier.release` frees them. A
context is bound to the thread that created it: use one :class:`GLRectifier` per thread.

Assumption: the warp does not fold over (the image moves by less than one row per row of
readout, true for hand shake by a factor of ~20); a fold-over would draw overlapping
triangles in submission order.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import PhonedeblurError, ValidationError
from ..model import Frame
from ..motion import OrientationTrack
from .geometry import RowWarp, row_warp

log = logging.getLogger(__name__)

#: Default vertex spacing of the mesh (columns, rows), pixels.
COL_STEP_PX = 16
ROW_STEP_PX = 4


class GLUnavailableError(PhonedeblurError):
    """No OpenGL context could be created (no EGL, no driver) or GL failed."""


_VERTEX = """
#version 330
in vec2 in_out;   // output pixel position (u, v)
in vec2 in_src;   // source pixel position (u, v)
uniform vec2 out_size;
out vec2 src;
void main() {
    // pixel centres at (u + 0.5, v + 0.5) in window coordinates; row 0 is read back first
    gl_Position = vec4((in_out + 0.5) / out_size * 2.0 - 1.0, 0.0, 1.0);
    src = in_src;
}
"""

_FRAGMENT = """
#version 330
uniform sampler2D tex;
uniform vec2 src_size;
uniform int mode;   // 0: RGB image, 1: grey image, 2: source coordinates
in vec2 src;
out vec4 color;
void main() {
    if (mode == 2) {
        color = vec4(src, 0.0, 1.0);
        return;
    }
    vec4 c = texture(tex, (src + 0.5) / src_size);
    color = (mode == 1) ? vec4(c.r, 1.0, 0.0, 0.0) : vec4(c.rgb, 1.0);
}
"""


def mesh_axis(n_px: int, step_px: int) -> np.ndarray:
    """Vertex coordinates along one axis: ``-0.5`` to ``n_px - 0.5`` at most ``step_px`` apart."""
    n = max(int(np.ceil(n_px / step_px)), 1) + 1
    return np.linspace(-0.5, n_px - 0.5, n)


@dataclass
class _Mesh:
    cols: np.ndarray
    rows: np.ndarray
    src: np.ndarray  # (nr, nc, 2) float32
    vbo_src: object
    vbo_out: object
    ibo: object
    vao: object
    fbo: object
    out_buf: np.ndarray


class GLRectifier:
    """Owner of a headless GL context that rectifies rolling-shutter frames.

    Parameters
    ----------
    backend : str
        glcontext backend for :func:`moderngl.create_standalone_context` (``"egl"``:
        headless, works with Mesa llvmpipe and with GPU drivers).
    col_step_px, row_step_px : int
        Vertex spacing of the mesh in source pixels.

    Examples
    --------
    >>> with GLRectifier() as gl:                                    # doctest: +SKIP
    ...     out, valid = gl.rectify(image, track, K, frame, readout_ns=30_000_000)
    """

    def __init__(self, *, backend: str = "egl", col_step_px: int = COL_STEP_PX,
                 row_step_px: int = ROW_STEP_PX):
        if col_step_px < 1 or row_step_px < 1:
            raise ValidationError(f"GLRectifier: mesh steps must be >= 1, got {col_step_px}, {row_step_px}")
        self.backend = backend
        self.col_step_px = int(col_step_px)
        self.row_step_px = int(row_step_px)
        self._ctx = None
        self._prog = None
        self._meshes: dict[tuple[int, int], _Mesh] = {}
        self._textures: dict[tuple, object] = {}

    # ------------------------------------------------------------------ lifecycle
    @property
    def ctx(self):
        """The moderngl context, created on first use (raises :class:`GLUnavailableError`)."""
        if self._ctx is None:
            try:
                import moderngl

                ctx = moderngl.create_standalone_context(backend=self.backend, require=330)
            except Exception as e:  # no libEGL, no driver, no display: all mean "no GL"
                raise GLUnavailableError(f"cannot create an OpenGL 3.3 context (backend={self.backend!r}): "
                                         f"{type(e).__name__}: {e}") from e
            try:
                self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
            except Exception as e:
                ctx.release()
                raise GLUnavailableError(f"GL shader compilation failed on {ctx.info.get('GL_RENDERER')}: {e}") from e
            self._ctx = ctx
            log.info("GL context: %s, OpenGL %s", ctx.info.get("GL_RENDERER"), ctx.info.get("GL_VERSION"))
        return self._ctx

    @property
    def renderer(self) -> str:
        """``GL_RENDERER`` of the context (creates it)."""
        return str(self.ctx.info.get("GL_RENDERER"))

    def release(self) -> None:
        """Free every GL object and the context; the rectifier can be used again afterwards."""
        for key in list(self._meshes):
            self._drop_mesh(key)
        for tex in self._textures.values():
            tex.release()
        self._meshes.clear()
        self._textures.clear()
        if self._prog is not None:
            self._prog.release()
            self._prog = None
        if self._ctx is not None:
            self._ctx.release()
            self._ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    # ------------------------------------------------------------------ resources
    def _mesh(self, width: int, height: int) -> _Mesh:
        key = (width, height)
        if key in self._meshes:
            return self._meshes[key]
        if len(self._meshes) >= 4:  # bound memory when sizes keep changing
            self._drop_mesh(next(iter(self._meshes)))
        ctx = self.ctx
        cols = mesh_axis(width, self.col_step_px)
        rows = mesh_axis(height, self.row_step_px)
        uu, vv = np.meshgrid(cols, rows)
        src = np.stack([uu, vv], axis=-1).astype(np.float32)
        nr, nc = rows.size, cols.size
        idx = np.arange(nr * nc, dtype=np.int32).reshape(nr, nc)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        tri = np.stack([a, b, c, b, d, c], axis=-1).astype(np.int32).ravel()
        vbo_src = ctx.buffer(src.tobytes())
        vbo_out = ctx.buffer(reserve=src.nbytes, dynamic=True)
        ibo = ctx.buffer(tri.tobytes())
        vao = ctx.vertex_array(self._prog, [(vbo_out, "2f", "in_out"), (vbo_src, "2f", "in_src")],
                               index_buffer=ibo, index_element_size=4)
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4, dtype="f4")])
        mesh = _Mesh(cols, rows, src, vbo_src, vbo_out, ibo, vao, fbo,
                     np.empty((height, width, 4), np.float32))
        self._meshes[key] = mesh
        return mesh

    def _drop_mesh(self, key) -> None:
        m = self._meshes.pop(key)
        for obj in (m.vao, m.vbo_src, m.vbo_out, m.ibo):
            obj.release()
        for rb in m.fbo.color_attachments:
            rb.release()
        m.fbo.release()
        for k in [k for k in self._textures if k[:2] == key]:
            self._textures.pop(k).release()

    def _texture(self, image: np.ndarray):
        """Upload ``image`` as a float32 texture (reused while the size stays the same).

        Always float32, also for uint8 input: Mesa's llvmpipe filters 8-bit normalised
        textures in 8-bit precision (a mean error of ~0.28/255 against exact bilinear,
        measured), float32 textures in float (~0.002/255); GPUs keep ≥ 8-bit weights.
        """
        import moderngl

        H, W = image.shape[:2]
        comps = 1 if image.ndim == 2 else 3
        key = (W, H, comps)
        tex = self._textures.get(key)
        if tex is None:
            tex = self.ctx.texture((W, H), comps, dtype="f4", alignment=1)
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = False  # clamp to edge
            tex.repeat_y = False
            self._textures[key] = tex
        tex.write(np.ascontiguousarray(image, dtype=np.float32), alignment=1)
        return tex

    # ------------------------------------------------------------------ warping
    def mesh_rows(self, height: int) -> np.ndarray:
        """Source rows of the mesh vertices (where :class:`RowWarp` must be exact)."""
        return mesh_axis(height, self.row_step_px)

    def _draw(self, warp: RowWarp, mode: int, tex=None) -> np.ndarray:
        W, H = warp.width, warp.height
        mesh = self._mesh(W, H)
        if warp.rows.shape != mesh.rows.shape or not np.allclose(warp.rows, mesh.rows):
            raise ValidationError("GLRectifier: the RowWarp must be built at mesh_rows(height)")
        Minv = np.linalg.inv(warp.M)  # (nr, 3, 3) source → output, per mesh row
        u, v = mesh.src[..., 0].astype(np.float64), mesh.src[..., 1].astype(np.float64)
        X = Minv[:, None, 0, 0] * u + Minv[:, None, 0, 1] * v + Minv[:, None, 0, 2]
        Y = Minv[:, None, 1, 0] * u + Minv[:, None, 1, 1] * v + Minv[:, None, 1, 2]
        Z = Minv[:, None, 2, 0] * u + Minv[:, None, 2, 1] * v + Minv[:, None, 2, 2]
        if np.any(Z <= 0):
            raise ValidationError("GLRectifier: the warp sends part of the image behind the camera")
        out = np.stack([X / Z, Y / Z], axis=-1).astype(np.float32)
        mesh.vbo_out.write(out.tobytes())
        prog = self._prog
        prog["out_size"].value = (float(W), float(H))
        prog["mode"].value = mode
        if "src_size" in prog:
            prog["src_size"].value = (float(W), float(H))
        if tex is not None:
            tex.use(location=0)
            if "tex" in prog:
                prog["tex"].value = 0
        mesh.fbo.use()
        self.ctx.viewport = (0, 0, W, H)
        mesh.fbo.clear(0.0, 0.0, 0.0, 0.0)
        mesh.vao.render()
        mesh.fbo.read_into(mesh.out_buf, components=4, dtype="f4", alignment=1)
        return mesh.out_buf

    def warp_for(self, track: OrientationTrack, K, frame: Frame, *, readout_ns: int,
                 t_ref_ns: int) -> RowWarp:
        """The :class:`RowWarp` of ``frame`` at this rectifier's mesh rows."""
        return row_warp(track, K, frame, self.mesh_rows(frame.height), readout_ns=readout_ns,
                        t_ref_ns=t_ref_ns)

    def rectify_warp(self, image: np.ndarray, warp: RowWarp) -> tuple[np.ndarray, np.ndarray]:
        """Warp ``image`` (H, W[, 3]) with a :class:`RowWarp` built at :meth:`mesh_rows`.

        Returns ``(float32 image in the input's units, valid (H, W) bool)``.
        """
        if image.shape[:2] != (warp.height, warp.width):
            raise ValidationError(f"GLRectifier: image {image.shape} does not match the warp "
                                  f"{warp.width}x{warp.height}")
        grey = image.ndim == 2
        tex = self._texture(image)
        buf = self._draw(warp, 1 if grey else 0, tex)
        if grey:
            out = buf[..., 0].copy()
            valid = buf[..., 1] > 0.5
        else:
            out = buf[..., :3].copy()
            valid = buf[..., 3] > 0.5
        out[~valid] = 0.0
        return out, valid

    def source_map(self, warp: RowWarp) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The interpolated source position of every output pixel, as the GL path samples it.

        Returns ``(map_u, map_v, valid)``, (H, W) float32, float32, bool; the counterpart
        of :func:`.cpu.inverse_map` (used to check that the mesh is exact).
        """
        buf = self._draw(warp, 2)
        valid = buf[..., 3] > 0.5
        return buf[..., 0].copy(), buf[..., 1].copy(), valid

    def rectify(self, image: np.ndarray, track: OrientationTrack, K, frame: Frame, *, readout_ns: int,
                t_ref_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rectify one frame (see :func:`phonedeblur.rolling_shutter.rectify_frame`)."""
        t_ref = frame.mid_exposure_ns(readout_ns) if t_ref_ns is None else int(t_ref_ns)
        return self.rectify_warp(image, self.warp_for(track, K, frame, readout_ns=readout_ns, t_ref_ns=t_ref))


__all__ = ["COL_STEP_PX", "GLRectifier", "GLUnavailableError", "ROW_STEP_PX", "mesh_axis"]
