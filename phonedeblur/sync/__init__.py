"""Gyro-camera synchronisation and calibration: coarse initialisation + EKF.

Estimates the clock offset ``td`` (``t_gyro = t_cam + td``), the focal length, the
rolling-shutter readout time and the gyro bias (and, when the recording's ``R_cam_imu``
is wrong, the axis mapping) from feature tracks and the gyro:

1. :mod:`.tracks` — KLT feature tracks between consecutive frames, each observation
   with its row time ``t_frame + v/(H-1)·readout + exposure/2``;
2. :mod:`.coarse` — pixel translation rates against gyro-predicted rates over
   ± ``search_ms`` to get td, a least-squares focal and bias, and the axis mapping
   among the 24 signed permutations (seed 001, "pixel translation rates for
   initialization");
3. :mod:`.ekf` — a filterpy ``ExtendedKalmanFilter`` on the rotation-only transfer of the
   tracked features at their row times, gated (Jia & Evans 2014);
   :mod:`.reblur` then re-tracks every feature between patches re-blurred by each
   other's gyro-predicted kernel at the first estimate (like with like: no
   blurred-centroid bias) and the EKF passes run again (offline);
4. a verdict (``good`` / ``weak_motion`` / ``failed``) with its reason, the covariance,
   and the feature-transfer RMS with the nominal and the estimated calibration.

:func:`synchronise` (:mod:`.offline`) does this offline for a session;
:class:`SyncFilter` (:mod:`.live_filter`) runs the same filter frame by frame for the live
link; :mod:`.config` holds the settings. This package is a thin, lazy front: each name of
``__all__`` is imported from its module on first use, so ``import phonedeblur.sync`` or
``from phonedeblur.sync import SyncConfig`` costs no OpenCV/filterpy/scipy import.
Write an estimate back with
``write_session(path, dataclasses.replace(session, calibration=result.calibration))``.
"""

from __future__ import annotations

import importlib

__all__ = ["SyncConfig", "SyncResult", "LiveEstimate", "SyncFilter", "offline", "TrackConfig", "EKFConfig",
           "ReblurConfig", "CoarseResult", "PairTracks", "STATE_NAMES", "signed_permutations", "feature_transfer_rms",
           "undistort_pairs"]

#: Where each public name lives (imported on first access, PEP 562).
_HOME = {"SyncConfig": "config", "TrackConfig": "config", "EKFConfig": "config", "ReblurConfig": "config",
         "SyncResult": "offline", "synchronise": "offline", "feature_transfer_rms": "offline",
         "undistort_pairs": "offline", "VERDICTS": "offline",
         "LiveEstimate": "live_filter", "SyncFilter": "live_filter",
         "CoarseResult": "coarse", "signed_permutations": "coarse",
         "PairTracks": "tracks", "STATE_NAMES": "ekf"}


def __getattr__(name: str):
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{home}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_HOME))
