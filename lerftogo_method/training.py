"""Train ``lerftogo`` from Python (what ``ns-train`` does, without its 10 s of CLI start-up).

The benchmark, the demo and the end-to-end tests train many small models in one process, so they
need nerfstudio's trainer as a function: set up, train, save ``config.yml`` and the final checkpoint,
and leave nerfstudio's global event writers clean for the next run.

Profiles:

* ``cpu-fast`` — ``lerftogo-cpu`` (oracle depth prior; ``oracle-clip`` + ``oracle-dino`` unless told
  otherwise) with 2 400 steps of 1024 rays, the last 1 800 training the language field alone on the frozen
  geometry: what this project's 2-core machines can afford.
* ``paper`` — ``lerftogo`` (OpenCLIP ViT-B/16 + DINO ViT-S/8, ZoeDepth, 2k steps of 4096 rays): a GPU
  job that needs the pretrained weights.
"""

from __future__ import annotations

import hashlib
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

from lerftogo_method.lerftogo_config import lerftogo_cpu_config, lerftogo_paper_config  # before nerfstudio.utils.writer
from lerftogo_method.run_config import prepare_run

from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.utils import writer

Profile = Literal["cpu-fast", "paper"]


@dataclass
class TrainingRequest:
    data: Path
    """A nerfstudio dataset (e.g. the output of ``lerftogo-sim-capture``)."""
    output_dir: Path
    """nerfstudio's ``--output-dir``: the run lands in ``output_dir/<experiment>/<method>/<timestamp>``."""
    profile: Profile = "cpu-fast"
    max_steps: Optional[int] = None
    """Overrides the profile's step count."""
    rays_per_batch: Optional[int] = None
    clip_extractor: Optional[str] = "profile"
    """``"profile"`` keeps the profile's choice; ``None`` trains geometry only; else an extractor name."""
    dino_extractor: Optional[str] = "profile"
    language_start: Optional[int] = None
    """Step at which the language field starts (the profile's schedule otherwise)."""
    geometry_steps: Optional[int] = None
    """Steps that train geometry before the language-only tail (the profile's otherwise; ``cpu-fast``: 600 of
    2 400). A value at or past the step count trains geometry to the end."""
    device: Optional[str] = None
    """``cpu`` or ``cuda`` (nerfstudio's ``--machine.device-type``); the profile's default otherwise."""
    experiment_name: Optional[str] = None
    timestamp: Optional[str] = None
    """A fixed run name (nerfstudio's timestamp); a fresh timestamp otherwise."""
    seed: Optional[int] = None
    """Seed of Python's, numpy's and torch's generators (nerfstudio's ``--machine.seed``, 42, otherwise)."""


def trainer_config(request: TrainingRequest, check_data: bool = True) -> TrainerConfig:
    """The nerfstudio ``TrainerConfig`` for a request (not yet run); ``check_data=False`` builds it for a dataset
    that does not exist yet."""
    if request.profile == "cpu-fast":
        config = lerftogo_cpu_config()
    elif request.profile == "paper":
        config = lerftogo_paper_config()
    else:
        raise ValueError(f"unknown training profile {request.profile!r}; choose 'cpu-fast' or 'paper'")
    data = Path(request.data)
    if check_data and not (data / "transforms.json").is_file():
        raise FileNotFoundError(f"{data} is not a nerfstudio dataset (no transforms.json)")
    config.data = data
    config.pipeline.datamanager.data = data
    config.output_dir = Path(request.output_dir)
    config.vis = "tensorboard"
    if request.experiment_name:
        config.experiment_name = request.experiment_name
    if request.max_steps is not None:
        config.max_num_iterations = int(request.max_steps)
    if request.rays_per_batch is not None:
        config.pipeline.datamanager.train_num_rays_per_batch = int(request.rays_per_batch)
    dm = config.pipeline.datamanager
    if request.clip_extractor != "profile":
        dm.clip_extractor = request.clip_extractor
    if request.dino_extractor != "profile":
        dm.dino_extractor = request.dino_extractor
    if request.language_start is not None:
        config.pipeline.model.schedule.language_start = int(request.language_start)
    if request.geometry_steps is not None:
        config.pipeline.model.schedule.geometry_steps = int(request.geometry_steps)
    if request.device is not None:
        config.machine.device_type = request.device  # type: ignore[assignment]
    if request.seed is not None:
        config.machine.seed = int(request.seed)
    # One checkpoint, at the end; no evaluation passes (they cost whole-image renders on a CPU).
    config.steps_per_save = config.max_num_iterations
    config.steps_per_eval_batch = 10**9
    config.steps_per_eval_image = 10**9
    config.steps_per_eval_all_images = 10**9
    if request.timestamp:
        config.timestamp = request.timestamp
    else:
        config.set_timestamp()
    return config


def training_identity(request: TrainingRequest) -> str:
    """SHA-256 of the trainer configuration ``request`` builds, its paths and run name aside: what decides the
    model a run trains, so a model kept from an earlier run is reused only if its profile has not changed since
    (a profile's step count, grids or loss weights edited in the code train another model)."""
    import yaml

    config = trainer_config(request, check_data=False)
    config.data = config.pipeline.datamanager.data = Path("data")
    config.output_dir = Path("outputs")
    config.experiment_name = "run"
    config.timestamp = "run"
    return hashlib.sha256(yaml.dump(config).encode()).hexdigest()


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's generators, as ``ns-train`` does before it builds the trainer: the
    pixel sampler and the datamanager draw from all three, so an unseeded run trains a different model."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def train(request: TrainingRequest) -> Path:
    """Train and return the run's ``config.yml`` (the checkpoint is saved beside it). Seeded with
    ``machine.seed``, so the same request trains the same model."""
    config = trainer_config(request)
    prepare_run(config)  # a damaged dataset or unwritable output raises here, before the run folder exists
    config.save_config()
    seed_everything(config.machine.seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    try:
        trainer.train()
    finally:
        writer.EVENT_WRITERS.clear()
        writer.EVENT_STORAGE.clear()
    return config.get_base_dir() / "config.yml"


def find_checkpoint(config_path: Path) -> Optional[Path]:
    """The newest ``step-*.ckpt`` beside a ``config.yml`` (None if training never finished a save)."""
    ckpts = sorted((Path(config_path).parent / "nerfstudio_models").glob("step-*.ckpt"))
    return ckpts[-1] if ckpts else None
