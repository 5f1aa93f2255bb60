"""Plot of gyro-predicted against measured image motion, before and after sync."""

from __future__ import annotations

import numpy as np

from ..model import Calibration, Session
from .coarse import pair_motion
from .transfer import RawGyroTrack


def _predicted_rates(track: RawGyroTrack, m, td_ns: float, focal_px: float, bias, C) -> np.ndarray:
    th = track.integral(m.tau1 + td_ns) - track.integral(m.tau0 + td_ns)
    th = -(th - np.asarray(bias)[None, :] * ((m.tau1 - m.tau0) * 1e-9)[:, None]) @ np.asarray(C).T
    dt = (m.tau1 - m.tau0) * 1e-9
    return np.stack([focal_px * th[:, 1], -focal_px * th[:, 0]], axis=1) / dt[:, None]


def plot_sync(session: Session, result, path: str) -> None:
    """Save a PNG: image translation rates (px/s) measured by tracking vs predicted by the gyro.

    Top: with the session's nominal calibration and ``R_cam_imu``; bottom: with the
    estimate. Uses the tracks kept in ``result.pairs``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = session.camera
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    track = RawGyroTrack.from_gyro(session.gyro)
    fig, axes = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    for ax, (title, cal, C) in zip(axes, (("nominal", session.calibration, session.device.R_cam_imu),
                                          ("estimated", result.calibration, result.R_cam_imu))):
        cal: Calibration
        m = pair_motion(list(result.pairs), cx, cy, cal.readout_ns)
        if m.abc.shape[0] == 0:
            continue
        t = 0.5 * (m.tau0 + m.tau1) * 1e-9
        t = t - t[0]
        dt = (m.tau1 - m.tau0) * 1e-9
        meas = m.abc[:, :2] / dt[:, None]
        with np.errstate(invalid="ignore"):
            pred = _predicted_rates(track, m, cal.td_ns, cal.focal_px, cal.bias_rad_s, C)
        for k, (name, col) in enumerate((("u rate", "tab:blue"), ("v rate", "tab:orange"))):
            ax.plot(t, meas[:, k], color=col, lw=1.2, label=f"measured {name}")
            ax.plot(t, pred[:, k], color=col, lw=0.9, ls="--", label=f"gyro {name}")
        ax.set_title(f"{title}: td {cal.td_ns / 1e6:.2f} ms, focal {cal.focal_px:.1f} px, readout "
                     f"{cal.readout_ns / 1e6:.2f} ms", fontsize=10)
        ax.set_ylabel("px/s")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4, loc="upper right")
    axes[-1].set_xlabel("time from first frame pair (s)")
    fig.suptitle(f"sync verdict: {result.verdict} — transfer RMS {result.residual_before_px:.2f} → "
                 f"{result.residual_after_px:.2f} px", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["plot_sync"]
