"""A self-contained HTML report (images embedded) of evaluation results.

:func:`render_html` turns the plain-data result of :func:`phonedeblur.evaluate.evaluate`
plus PNG figures into one HTML file that opens offline. Figures are made with
matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import base64
import html
import io

import numpy as np

_CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #ddd;margin:4px 0}.note{color:#666;font-size:90%}
.crops{display:flex;flex-wrap:wrap;gap:6px}.crop{margin:0}img.native{max-width:none;image-rendering:pixelated}
h2{border-bottom:2px solid #444;padding-bottom:2px;margin-top:2em}
"""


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


def _img_tag(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return html.escape(str(v))


def table(rows: list[dict], columns: list[str], headers: list[str] | None = None) -> str:
    """An HTML table of ``rows`` (dicts) showing ``columns``."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in (headers or columns))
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


def gyro_figure(session):
    """Figure: the gyro's angular rate (IMU axes) against time, frame exposures shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = session.gyro
    t0 = g.timestamps_ns[0]
    fig, ax = plt.subplots(figsize=(10, 3))
    for k, name in enumerate("xyz"):
        ax.plot((g.timestamps_ns - t0) * 1e-9, g.omega_rad_s[:, k], lw=0.8, label=f"ω_{name}")
    td = session.calibration.td_ns
    for f in session.frames:
        a = (f.timestamp_ns + td - t0) * 1e-9
        ax.axvspan(a, a + (f.exposure_ns + session.calibration.readout_ns) * 1e-9, color="0.85", lw=0)
    ax.set_xlabel("gyro time since first sample (s)")
    ax.set_ylabel("rad/s")
    ax.legend(loc="upper right", ncol=3)
    ax.set_title("gyro angular rate (IMU frame); shaded: frame exposures (calibrated clock)")
    return fig


def crops_html(images: dict, centre_uv: tuple[int, int], size: int = 200) -> str:
    """The same crop of several images side by side, embedded at full resolution (1:1 pixels)."""
    u, v = centre_uv
    cells = []
    for name, img in images.items():
        h, w = img.shape[:2]
        y0 = int(np.clip(v - size // 2, 0, max(h - size, 0)))
        x0 = int(np.clip(u - size // 2, 0, max(w - size, 0)))
        crop = np.ascontiguousarray(img[y0:y0 + size, x0:x0 + size])
        png = base64.b64encode(image_png(crop)).decode()
        cells.append(f"<figure class='crop'><img class='native' width='{crop.shape[1]}' height='{crop.shape[0]}' "
                     f"alt='{html.escape(name)}' src='data:image/png;base64,{png}'>"
                     f"<figcaption class='note'>{html.escape(name)}</figcaption></figure>")
    return f"<div class='crops'>{''.join(cells)}</div>"


__all__ = ["crops_html", "figure_png", "gyro_figure", "image_png", "render_html", "table"]
