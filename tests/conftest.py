"""Shared fixtures: small simulated captures are expensive enough to build once per session."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def mugs_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 24-frame 160x90 simulated capture of the shipped Mugs scene (blur filter on, seeded)."""
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    out = tmp_path_factory.mktemp("captures") / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=out, width=160, height=90, num_frames=24, seed=3, progress=False))
    return out
