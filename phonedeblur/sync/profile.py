"""Device calibration profiles: one phone's calibration, made from its recordings, for bursts.

A 5-frame photo burst holds too little motion to calibrate itself; a previous recording of
the same phone (same model, camera and video mode) does not change its td, focal, readout,
distortion or axes. ``phonedeblur calibrate REC… --save-profile P.json`` syncs each
recording, combines the ``good`` ones, and writes a small JSON file (like Gyroflow's lens
profiles); ``phonedeblur sync BURST --profile P.json`` starts from it and, where the burst
cannot be synced on its own, writes the profile's calibration (marked so in the provenance).

File format ``phonedeblur-profile/1`` (JSON object)::

    {"format": "phonedeblur-profile/1", "device_model": "...", "width": W, "height": H,
     "td_ms": ..., "td_std_ms": ..., "focal_px": ..., "focal_std_px": ...,
     "readout_ms": ..., "readout_std_ms": ..., "distortion": [k1, k2, p1, p2, k3] or null,
     "R_cam_imu": [[...], [...], [...]], "bias_rad_s": [bx, by, bz],
     "bias_spread_rad_s": [...], "recordings": [{"source": ..., "verdict": ..., "td_ms": ...,
     "focal_px": ..., "readout_ms": ...}, ...], "writer": "phonedeblur X.Y"}

Units: ms, px at ``width x height``, rad/s (IMU frame). td, focal and readout are the
inverse-variance weighted means of the ``good`` recordings, their ``*_std`` the larger of
the combined one-sigma and the spread between recordings (a phone whose td changes between
recordings shows it there); the bias is a per-recording quantity (it drifts with
temperature), so the profile keeps its mean and spread as statistics only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import PhonedeblurError, ValidationError
from ..model import Calibration, Session
from ..provenance import mark

FORMAT = "phonedeblur-profile/1"

__all__ = ["FORMAT", "PROFILE_DIR_ENV", "DeviceProfile", "profile_from_results", "save_profile", "load_profile",
           "check_profile", "apply_profile", "default_profile_dir", "find_profile"]

#: Environment variable naming the folder of device profiles (see :func:`default_profile_dir`).
PROFILE_DIR_ENV = "PHONEDEBLUR_PROFILES"


@dataclass(frozen=True)
class DeviceProfile:
    """One phone's calibration (see the module docstring for the fields and units)."""

    device_model: str
    width: int
    height: int
    td_ms: float
    td_std_ms: float
    focal_px: float
    focal_std_px: float
    readout_ms: float
    readout_std_ms: float
    R_cam_imu: np.ndarray
    distortion: tuple | None = None
    bias_rad_s: tuple = (0.0, 0.0, 0.0)
    bias_spread_rad_s: tuple = (0.0, 0.0, 0.0)
    recordings: tuple = field(default=())

    def to_json(self) -> dict:
        return {"format": FORMAT, "device_model": self.device_model, "width": self.width, "height": self.height,
                "td_ms": self.td_ms, "td_std_ms": self.td_std_ms, "focal_px": self.focal_px,
                "focal_std_px": self.focal_std_px, "readout_ms": self.readout_ms,
                "readout_std_ms": self.readout_std_ms,
                "distortion": None if self.distortion is None else [float(x) for x in self.distortion],
                "R_cam_imu": np.asarray(self.R_cam_imu).tolist(), "bias_rad_s": [float(b) for b in self.bias_rad_s],
                "bias_spread_rad_s": [float(b) for b in self.bias_spread_rad_s],
                "recordings": list(self.recordings), "writer": f"phonedeblur {__version__}"}


def profile_from_results(sessions, results, sources=None) -> DeviceProfile:
    """Combine the ``good`` sync results of recordings of one phone into a profile.

    Raises :class:`~phonedeblur.errors.PhonedeblurError` if no result is good, or if the
    good ones disagree on device model, image size or axis mapping.
    """
    sources = list(sources) if sources is not None else [s.metadata.get("import.source", "?") for s in sessions]
    rec = [{"source": str(src), "verdict": r.verdict, "reason": r.reason, "td_ms": r.calibration.td_ns / 1e6,
            "focal_px": r.calibration.focal_px, "readout_ms": r.calibration.readout_ns / 1e6,
            "bias_observable": bool(getattr(r, "bias_observable", False))}
           for src, r in zip(sources, results)]
    good = [(s, r) for s, r in zip(sessions, results) if r.verdict == "good"]
    if not good:
        raise PhonedeblurError("no recording synced good, no profile: " + "; ".join(
            f"{x['source']}: {x['verdict']} ({x['reason'][:120]})" for x in rec))
    s0 = good[0][0]
    for s, r in good[1:]:
        if (s.camera.width, s.camera.height) != (s0.camera.width, s0.camera.height):
            raise PhonedeblurError(f"recordings of different image sizes ({s.camera.width}x{s.camera.height} vs "
                                   f"{s0.camera.width}x{s0.camera.height}): one profile per video mode")
        if s.device.model != s0.device.model:
            raise PhonedeblurError(f"recordings of different devices ({s.device.model!r} vs {s0.device.model!r})")
        if not np.allclose(r.R_cam_imu, good[0][1].R_cam_imu, atol=1e-6):
            raise PhonedeblurError("the good recordings disagree on the axis mapping R_cam_imu")

    def combine(get, get_sd):
        v = np.array([get(r) for _, r in good], float)
        sd = np.array([get_sd(r) for _, r in good], float)
        sd = np.where(np.isfinite(sd) & (sd > 0), sd, np.nanmax(np.r_[sd[np.isfinite(sd)], 1e-9]))
        w = 1.0 / sd ** 2
        m = float(np.sum(w * v) / np.sum(w))
        s_comb = float(1.0 / np.sqrt(np.sum(w)))
        spread = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
        return m, max(s_comb, spread)

    td, td_sd = combine(lambda r: r.calibration.td_ns / 1e6, lambda r: r.calibration.std.get("td_ns", np.nan) / 1e6)
    f, f_sd = combine(lambda r: r.calibration.focal_px, lambda r: r.calibration.std.get("focal_px", np.nan))
    ro, ro_sd = combine(lambda r: r.calibration.readout_ns / 1e6,
                        lambda r: r.calibration.std.get("readout_ns", np.nan) / 1e6)
    # the bias only from the recordings where it was observable (walking makes a steady translation look
    # like one); with none, zero, and the spread says how large the unobservable estimates were
    obs = [r for _, r in good if getattr(r, "bias_observable", False)]
    b = np.array([r.calibration.bias_rad_s for r in obs]) if obs else np.zeros((1, 3))
    unobs = np.array([np.abs(r.calibration.bias_rad_s) for _, r in good]).max(axis=0)
    dist = s0.camera.distortion
    return DeviceProfile(device_model=s0.device.model, width=s0.camera.width, height=s0.camera.height,
                         td_ms=td, td_std_ms=td_sd, focal_px=f, focal_std_px=f_sd, readout_ms=ro,
                         readout_std_ms=ro_sd, R_cam_imu=np.asarray(good[0][1].R_cam_imu, float),
                         distortion=None if dist is None else tuple(float(x) for x in dist),
                         bias_rad_s=tuple(b.mean(axis=0)),
                         bias_spread_rad_s=tuple(b.std(axis=0, ddof=1) if len(b) > 1 else
                                                 (np.zeros(3) if obs else unobs)),
                         recordings=tuple(rec))


def save_profile(path, profile: DeviceProfile) -> None:
    Path(path).write_text(json.dumps(profile.to_json(), indent=1) + "\n", encoding="utf-8")


def load_profile(path) -> DeviceProfile:
    """Read and validate a profile file (errors name the file and the field)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PhonedeblurError(f"{p}: profile not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PhonedeblurError(f"{p}: not a JSON profile ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise PhonedeblurError(f"{p}: not a {FORMAT} file (format {d.get('format') if isinstance(d, dict) else '?'!r})")
    try:
        R = np.asarray(d["R_cam_imu"], float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise ValidationError(f"R_cam_imu is not a rotation: {d['R_cam_imu']}")
        num = {k: float(d[k]) for k in ("td_ms", "td_std_ms", "focal_px", "focal_std_px", "readout_ms",
                                        "readout_std_ms")}
        if not all(np.isfinite(v) for v in num.values()) or num["focal_px"] <= 0 or num["readout_ms"] < 0:
            raise ValidationError(f"implausible values {num}")
        return DeviceProfile(device_model=str(d["device_model"]), width=int(d["width"]), height=int(d["height"]),
                             R_cam_imu=R, distortion=None if d.get("distortion") is None else
                             tuple(float(x) for x in d["distortion"]),
                             bias_rad_s=tuple(float(x) for x in d.get("bias_rad_s", (0, 0, 0))),
                             bias_spread_rad_s=tuple(float(x) for x in d.get("bias_spread_rad_s", (0, 0, 0))),
                             recordings=tuple(d.get("recordings", ())), **num)
    except (KeyError, TypeError, ValueError) as e:
        raise PhonedeblurError(f"{p}: bad profile field: {e}") from None


def check_profile(session: Session, profile: DeviceProfile) -> list[str]:
    """Why ``profile`` may not fit ``session`` (empty: it fits): device model, image size."""
    out = []
    if session.device.model != profile.device_model:
        out.append(f"device model {session.device.model!r} is not the profile's {profile.device_model!r}")
    if (session.camera.width, session.camera.height) != (profile.width, profile.height):
        out.append(f"image size {session.camera.width}x{session.camera.height} is not the profile's "
                   f"{profile.width}x{profile.height} (another video mode: calibrate it separately)")
    return out


def apply_profile(session: Session, profile: DeviceProfile, source: str = "profile") -> Session:
    """The session with the profile's calibration, focal, distortion and axes (bias: its mean).

    Raises :class:`~phonedeblur.errors.PhonedeblurError` when :func:`check_profile` objects.
    The provenance of td, focal, readout, bias, axes and distortion says ``estimated:
    profile …`` (with the number of recordings it was made from).
    """
    bad = check_profile(session, profile)
    if bad:
        raise PhonedeblurError(f"profile {source} does not fit this recording: " + "; ".join(bad))
    cal = Calibration(td_ns=int(round(profile.td_ms * 1e6)), focal_px=profile.focal_px,
                      readout_ns=int(round(profile.readout_ms * 1e6)), bias_rad_s=np.asarray(profile.bias_rad_s),
                      source="estimated", std={"td_ns": profile.td_std_ms * 1e6, "focal_px": profile.focal_std_px,
                                               "readout_ns": profile.readout_std_ms * 1e6})
    cam = session.camera.with_focal(profile.focal_px)
    cam = replace(cam, distortion=None if profile.distortion is None else np.asarray(profile.distortion, float))
    meta = dict(session.metadata)
    how = f"profile {source} ({sum(1 for r in profile.recordings if r.get('verdict') == 'good')} good recordings)"
    mark(meta, "td", "estimated", f"{profile.td_ms:.3f} ± {profile.td_std_ms:.3f} ms ({how})")
    mark(meta, "focal_px", "estimated", f"{profile.focal_px:.2f} ± {profile.focal_std_px:.2f} px ({how})")
    mark(meta, "readout", "estimated", f"{profile.readout_ms:.3f} ± {profile.readout_std_ms:.3f} ms ({how})")
    mark(meta, "bias", "estimated", f"mean of the profile's recordings {np.round(profile.bias_rad_s, 5).tolist()} "
                                    f"rad/s, spread {np.round(profile.bias_spread_rad_s, 5).tolist()} ({how})")
    mark(meta, "R_cam_imu", "estimated", how)
    if profile.distortion is not None:
        mark(meta, "distortion", "recorder", f"{list(profile.distortion)} ({how})")
    return replace(session, calibration=cal, camera=cam, metadata=meta,
                   device=replace(session.device, R_cam_imu=np.asarray(profile.R_cam_imu, float)))


def default_profile_dir() -> Path | None:
    """The folder searched for device profiles when none is named: ``$PHONEDEBLUR_PROFILES``
    if set, else ``$XDG_CONFIG_HOME/phonedeblur/profiles`` (``~/.config/phonedeblur/profiles``)
    if it exists; None otherwise."""
    import os

    env = os.environ.get(PROFILE_DIR_ENV)
    if env:
        return Path(env)
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    d = base / "phonedeblur" / "profiles"
    return d if d.is_dir() else None


def find_profile(session: Session, where) -> tuple[Path | None, DeviceProfile | None, list[str]]:
    """The profile in folder ``where`` that fits ``session`` by its device metadata.

    Every ``*.json`` of the folder is read (:func:`load_profile`); those that
    :func:`check_profile` accepts (same device model, same image size: the camera's video
    mode) are candidates, and the one made from the most ``good`` recordings is chosen (ties:
    the smallest focal one-sigma, then the file name). Returns ``(path, profile, notes)``;
    ``notes`` says why each other file was not taken (unreadable, another device or mode).
    ``(None, None, notes)`` when none fits.
    """
    d = Path(where)
    if not d.is_dir():
        raise PhonedeblurError(f"{d}: not a folder of device profiles")
    fits, notes = [], []
    for f in sorted(d.glob("*.json")):
        try:
            prof = load_profile(f)
        except PhonedeblurError as e:
            notes.append(str(e))
            continue
        why = check_profile(session, prof)
        if why:
            notes.append(f"{f.name}: " + "; ".join(why))
            continue
        n_good = sum(1 for r in prof.recordings if isinstance(r, dict) and r.get("verdict") == "good")
        fits.append((-n_good, prof.focal_std_px, f.name, f, prof))
    if not fits:
        return None, None, notes
    fits.sort(key=lambda t: t[:3])
    return fits[0][3], fits[0][4], notes
