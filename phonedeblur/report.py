"""A self-contained HTML report (images embedded) of evaluation results.

:func:`render_html` turns the plain-data result of :func:`phonedeblur.evaluate.evaluate`
plus PNG figures into one HTML file that opens offline. Figures are made with
matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import platform
import shlex
import subprocess
import sys
from dataclasses import asdict, is_dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

_CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #ddd;margin:4px 0}.note{color:#666;font-size:90%}
.crops{display:flex;flex-wrap:wrap;gap:6px}.crop{margin:0}img.native{max-width:none;image-rendering:pixelated}
h2{border-bottom:2px solid #444;padding-bottom:2px;margin-top:2em}
.frames{display:grid;grid-template-columns:repeat(auto-fill,minmax(320px,1fr));gap:8px}
.frames figure{margin:0}pre{background:#f7f7f7;padding:6px;font-size:85%;overflow:auto}
"""

#: Unit of each number a report table shows (column name → unit), used in the headers.
UNITS = {
    "psnr": "dB", "psnr_interior": "dB", "psnr_aligned": "dB", "psnr_crop": "dB", "ssim": "", "ssim_interior": "",
    "sharpness": "% grey/px", "seconds": "s", "td_ms": "ms", "focal_px": "px", "readout_ms": "ms",
    "td_error_ms": "ms", "focal_error_pct": "%", "readout_error_ms": "ms", "bias_error_rad_s": "rad/s",
    "gyro_disagreement_px": "px", "blurriness_mean": "px", "weight_mean": "", "valid_fraction": "",
    "used_fraction": "", "n_inliers": "", "parameter": "",
}


def figure_png(fig) -> bytes:
    """PNG bytes of a matplotlib figure (closed afterwards)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def image_png(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB or grey uint8 image."""
    import cv2

    img = image[..., ::-1] if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    return buf.tobytes()


def image_jpeg(image: np.ndarray, quality: int = 92) -> bytes:
    """JPEG bytes of an RGB or grey uint8 image (for whole frames shown scaled down)."""
    import cv2

    img = image[..., ::-1] if image.ndim == 3 else image
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes()


def _img_tag(data: bytes, alt: str, mime: str = "image/png") -> str:
    return f'<img alt="{html.escape(alt)}" src="data:{mime};base64,{base64.b64encode(data).decode()}">'


def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return html.escape(str(v))


def header(column: str, units: dict | None = None) -> str:
    """``"psnr (dB)"``: a column name with its unit from :data:`UNITS` (a timing column of a
    stage, not listed, is in seconds when ``units`` says so)."""
    u = (units or UNITS).get(column, "")
    return f"{column} ({u})" if u else column


def table(rows: list[dict], columns: list[str], headers: list[str] | None = None,
          units: dict | None = None) -> str:
    """An HTML table of ``rows`` (dicts) showing ``columns``; headers carry the units of
    :data:`UNITS` (or ``units``) unless ``headers`` are given."""
    head = "".join(f"<th>{html.escape(h)}</th>"
                   for h in (headers or [header(c, {**UNITS, **(units or {})}) for c in columns]))
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in columns) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def render_html(title: str, sections: list[dict]) -> str:
    """One HTML page. Each section: ``{"title", "html" (trusted fragments), "figures": [(caption, png)]}``."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    for s in sections:
        parts.append(f"<h2>{html.escape(s['title'])}</h2>")
        parts.append(s.get("html", ""))
        for caption, png in s.get("figures", []):
            parts.append(f"<figure>{_img_tag(png, caption)}<figcaption class='note'>{html.escape(caption)}"
                         f"</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


def gyro_figure(session, main_index: int | None = None, calibration=None):
    """Figure: the gyro's angular rate (IMU axes, rad/s) against time since the first
    sample, each frame's exposure (first row's start to last row's end, on the gyro clock
    with the calibration's td and readout) shaded grey and the main frame's in orange."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = session.gyro
    cal = calibration or session.calibration
    t0 = g.timestamps_ns[0]
    fig, ax = plt.subplots(figsize=(10, 3))
    for k, name in enumerate("xyz"):
        ax.plot((g.timestamps_ns - t0) * 1e-9, g.omega_rad_s[:, k], lw=0.8, label=f"ω_{name}")
    td = cal.td_ns
    for i, f in enumerate(session.frames):
        a = (f.timestamp_ns + td - t0) * 1e-9
        b = a + (f.exposure_ns + cal.readout_ns) * 1e-9
        if i == main_index:
            ax.axvspan(a, b, color="tab:orange", alpha=0.35, lw=0, label=f"main frame {i} exposure")
        else:
            ax.axvspan(a, b, color="0.85", lw=0)
    ax.set_xlabel("gyro time since the first sample (s)")
    ax.set_ylabel("angular rate (rad/s)")
    ax.legend(loc="upper right", ncol=4, fontsize=8)
    ax.set_title(f"gyro angular rate (IMU frame); shaded: frame exposures, first row start to last row end "
                 f"(td {td / 1e6:.2f} ms, readout {cal.readout_ns / 1e6:.2f} ms, {cal.source} calibration)",
                 fontsize=9)
    return fig


def _crop(img: np.ndarray, centre_uv, size: int) -> np.ndarray:
    u, v = centre_uv
    h, w = img.shape[:2]
    y0 = int(np.clip(v - size // 2, 0, max(h - size, 0)))
    x0 = int(np.clip(u - size // 2, 0, max(w - size, 0)))
    return np.ascontiguousarray(img[y0:y0 + size, x0:x0 + size])


def crops_html(images: dict, centre_uv: tuple[int, int], size: int = 200,
               reference: np.ndarray | None = None) -> str:
    """The same crop of several images side by side, embedded at full resolution (1:1
    pixels); with ``reference`` each caption gives the crop's PSNR (dB) against the same
    crop of the reference."""
    from .metrics import psnr

    ref = None if reference is None else _crop(reference, centre_uv, size)
    cells = []
    for name, img in images.items():
        crop = _crop(img, centre_uv, size)
        label = name
        if ref is not None and crop.shape == ref.shape and img is not reference:
            label = f"{name}: {psnr(crop, ref):.2f} dB"
        png = base64.b64encode(image_png(crop)).decode()
        cells.append(f"<figure class='crop'><img class='native' width='{crop.shape[1]}' height='{crop.shape[0]}' "
                     f"alt='{html.escape(name)}' src='data:image/png;base64,{png}'>"
                     f"<figcaption class='note'>{html.escape(label)}</figcaption></figure>")
    return f"<div class='crops'>{''.join(cells)}</div>"


def full_frames_html(images: dict, reference: np.ndarray | None = None, *, jpeg_quality: int | None = 92) -> str:
    """Every image whole (scaled to the page), captioned with its PSNR (dB) against
    ``reference`` where given (computed on the images, not on their display copies).
    Shown as JPEG at ``jpeg_quality`` to keep the report small (None: PNG); the 1:1 crops
    are PNG."""
    from .metrics import psnr

    cells = []
    for name, img in images.items():
        label = name if reference is None or img is reference or img.shape != reference.shape else \
            f"{name}: {psnr(img, reference):.2f} dB"
        tag = _img_tag(image_png(img), name) if jpeg_quality is None else \
            _img_tag(image_jpeg(img, jpeg_quality), name, "image/jpeg")
        cells.append(f"<figure>{tag}<figcaption class='note'>{html.escape(label)}</figcaption></figure>")
    note = "" if jpeg_quality is None else \
        f"<p class='note'>Whole frames shown as JPEG (quality {jpeg_quality}); PSNR computed on the frames themselves.</p>"
    return f"<div class='frames'>{''.join(cells)}</div>{note}"


def error_map_figure(images: dict, reference: np.ndarray, *, vmax: float | None = None):
    """Figure: ``|image − reference|`` per method (mean over colour channels, 8-bit grey
    levels), one shared colour scale (``vmax``: default the 99th percentile of the largest
    map, so the maps compare), with each map's mean absolute error in its title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = reference.astype(np.float64)
    maps = {}
    for name, img in images.items():
        if img.shape != reference.shape:
            continue
        e = np.abs(img.astype(np.float64) - ref)
        maps[name] = e.mean(axis=2) if e.ndim == 3 else e
    if not maps:
        raise ValueError("error_map_figure: no image of the reference's size")
    top = vmax if vmax is not None else max(float(np.percentile(m, 99)) for m in maps.values()) or 1.0
    n = len(maps)
    cols = min(n, 3)
    rows = -(-n // cols)
    h, w = reference.shape[:2]
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows * h / w + 0.6), squeeze=False)
    im = None
    for ax, (name, m) in zip(axes.ravel(), maps.items()):
        im = ax.imshow(m, cmap="inferno", vmin=0, vmax=top, interpolation="nearest")
        ax.set_title(f"{name}: mean |error| {m.mean():.2f}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    cb = fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8)
    cb.set_label("|error| against the ground truth (8-bit grey levels)")
    return fig


def mean_std_table(per_session: list[dict], methods, columns: list[str]) -> str:
    """HTML table of each method's scores over sessions as ``mean ± std (n)`` (sample
    standard deviation; a single session shows its value)."""
    head = "".join(f"<th>{html.escape(header(c))}</th>" for c in ["method", "sessions"] + columns)
    body = []
    for m in methods:
        rows = [s["methods"][m] for s in per_session if m in s.get("methods", {})]
        if not rows:
            continue
        cells = [f"<td>{html.escape(m)}</td>", f"<td>{len(rows)}</td>"]
        for c in columns:
            v = np.array([r[c] for r in rows if isinstance(r.get(c), (int, float)) and r.get(c) is not None], float)
            v = v[np.isfinite(v)]
            if v.size == 0:
                cells.append("<td>—</td>")
            elif v.size == 1:
                cells.append(f"<td>{_fmt(float(v[0]))}</td>")
            else:
                cells.append(f"<td>{_fmt(float(v.mean()))} ± {_fmt(float(v.std(ddof=1)))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


# --------------------------------------------------------------------------- provenance
def git_commit(path: str | Path | None = None) -> str | None:
    """The git commit of the code (``+dirty`` with uncommitted changes), or None outside a
    git checkout (an installed package)."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def provenance(*, command: list[str] | None = None, config=None) -> dict:
    """Where a report came from: phonedeblur version and commit, the command line, the
    configuration (a dataclass or dict), the date (UTC, ISO 8601) and the machine (host,
    OS, CPU count, Python and the numerical libraries' versions). JSON-ready."""
    from . import __version__

    def version(mod):
        try:
            return __import__(mod).__version__
        except Exception:  # noqa: BLE001 - absent or without a version
            return None

    cfg = asdict(config) if is_dataclass(config) else (dict(config) if config is not None else None)
    return {
        "phonedeblur": __version__,
        "commit": git_commit(),
        "command": shlex.join(["phonedeblur", *(sys.argv[1:] if command is None else command)]),
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"host": platform.node(), "platform": platform.platform(), "processor": platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version(),
                    "numpy": version("numpy"), "opencv": version("cv2"), "scipy": version("scipy"),
                    "scikit-image": version("skimage")},
        "config": cfg,
    }


def provenance_html(prov: dict) -> str:
    """The provenance as a key/value table and the configuration as JSON."""
    m = prov.get("machine", {})
    rows = [("phonedeblur", prov.get("phonedeblur")), ("commit", prov.get("commit") or "unknown (not a git checkout)"),
            ("command", prov.get("command")), ("date (UTC)", prov.get("date_utc")),
            ("machine", f"{m.get('host')}: {m.get('platform')}, {m.get('cpu_count')} CPUs"),
            ("software", ", ".join(f"{k} {m.get(k)}" for k in ("python", "numpy", "opencv", "scipy", "scikit-image")))]
    body = "".join(f"<tr><td>{html.escape(k)}</td><td style='text-align:left'>{html.escape(str(v))}</td></tr>"
                   for k, v in rows)
    cfg = prov.get("config")
    cfg_html = "" if cfg is None else \
        f"<details><summary>configuration</summary><pre>{html.escape(json.dumps(cfg, indent=1, default=str))}</pre></details>"
    return f"<table>{body}</table>{cfg_html}"


__all__ = ["UNITS", "crops_html", "error_map_figure", "figure_png", "full_frames_html", "git_commit", "gyro_figure",
           "header", "image_jpeg", "image_png", "mean_std_table", "provenance", "provenance_html", "render_html", "table"]
