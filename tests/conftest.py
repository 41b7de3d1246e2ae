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


@pytest.fixture(scope="session")
def trained_mugs(tmp_path_factory: pytest.TempPathFactory):
    """``lerftogo-cpu`` (oracle features) trained 600 steps of 1024 rays on a 25-frame 160x90 Mugs capture,
    language from step 100; 4-8 min on 2 cores, once per session (the language, viewer and grasping
    end-to-end tests and the preset's train-and-reload test share it). At 250 steps of 512 rays the relevancy
    queries were not reliable.
    Returns (config.yml path, capture directory)."""
    import torch

    from lerftogo_method.training import TrainingRequest, train
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("trained")
    capture = root / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=160, height=90, num_frames=25, seed=0, progress=False))
    config_path = train(TrainingRequest(data=capture, output_dir=root / "outputs", max_steps=600, rays_per_batch=1024,
                                        language_start=100, timestamp="run"))
    return config_path, capture
