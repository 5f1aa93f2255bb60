"""Shared fixtures: small simulated sessions and recordings, made by our own simulator."""

from __future__ import annotations

from dataclasses import replace

import pytest

from phonedeblur.recording import write_session
from phonedeblur.simulate import SimConfig, simulate_session

SMALL = replace(SimConfig(), width=160, height=120, n_frames=6, focal_px=160.0,
                exposure_ns=20_000_000, readout_ns=20_000_000)


@pytest.fixture(scope="session")
def small_sim():
    """(session, encoded JPEGs) of a 160×120, 6-frame simulated session with ground truth."""
    return simulate_session("astronaut", SMALL, rng=7)


@pytest.fixture(scope="session")
def small_session(small_sim):
    return small_sim[0]


@pytest.fixture(scope="session")
def small_recording(small_sim, tmp_path_factory):
    """Path of the small session written as an MCAP recording."""
    path = tmp_path_factory.mktemp("rec") / "small.mcap"
    session, encoded = small_sim
    write_session(path, session, encoded_frames=encoded)
    return path
