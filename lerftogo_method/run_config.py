"""The ``lerftogo`` trainer config: nerfstudio's ``TrainerConfig``, checked before the run folder is written.

``ns-train`` writes ``config.yml`` first and only then builds the trainer, which is where nerfstudio
reads the dataset. :meth:`LerfTogoTrainerConfig.save_config` (the first of our code ``ns-train`` runs
with the final settings) therefore

* validates the dataset (:func:`lerftogo_method.dataset_validation.validate_dataset`) and that the
  output folder can be written, and on failure prints one sentence and exits 2 (bad input) without
  creating the run folder;
* stores the dataset and output paths absolute, so the saved ``config.yml`` loads from any directory.

Its trainer (:class:`LerfTogoTrainer`) runs nerfstudio's loop with the CPU's float32 products through oneDNN
where that keeps float32 accuracy (:mod:`lerftogo_method.cpu_matmul`).

:func:`prepare_run` does the same for callers that train from Python (they get the exception).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Type

from nerfstudio.engine.trainer import Trainer, TrainerConfig

from lerftogo_method.cpu_matmul import onednn_matmul
from lerftogo_method.dataset_validation import DatasetError, validate_dataset
from lerftogo_method.files import probe_writable

__all__ = ["LerfTogoTrainer", "LerfTogoTrainerConfig", "OutputFolderError", "prepare_run"]


class OutputFolderError(OSError):
    """The run's output folder cannot be written; the message names it."""


def _check_writable(folder: Path) -> None:
    """Create ``folder`` if needed and write a probe file in it (permission bits lie to root)."""
    try:
        probe_writable(folder)
    except OSError as err:
        raise OutputFolderError(f"the output folder {folder} cannot be written ({err.strerror or err}); "
                                f"pass a writable --output-dir") from None


def prepare_run(config: TrainerConfig) -> None:
    """Validate the dataset and the output folder, then make the config's paths absolute (in place)."""
    dm = config.pipeline.datamanager
    data = getattr(dm, "data", None) or config.data
    if data is None:
        raise DatasetError("no dataset given: pass --data DIR, a folder with transforms.json (e.g. from lerftogo-sim-capture)")
    mono = getattr(dm, "mono_depth", None)
    validate_dataset(Path(data), needs_depth_files=getattr(mono, "extractor", None) in ("dataset", "oracle-depth"))
    data = Path(data).resolve()
    if config.data is not None:
        config.data = data
    dm.data = data
    config.output_dir = Path(config.output_dir).resolve()
    _check_writable(config.output_dir)


class LerfTogoTrainer(Trainer):
    """nerfstudio's trainer, its loop run with CPU float32 products through oneDNN where that keeps float32
    accuracy (:func:`lerftogo_method.cpu_matmul.onednn_matmul`: a geometry step of ``lerftogo-cpu`` about 1.13x
    faster on AMD EPYC; nothing changes elsewhere)."""

    def train(self) -> None:
        with onednn_matmul():
            super().train()


@dataclass
class LerfTogoTrainerConfig(TrainerConfig):
    """``TrainerConfig`` whose ``save_config`` refuses a dataset or output folder that training would fail on."""

    _target: Type = field(default_factory=lambda: LerfTogoTrainer)

    def save_config(self) -> None:
        try:
            prepare_run(self)
        except (DatasetError, OutputFolderError) as err:
            from rich.console import Console
            from rich.markup import escape

            Console(stderr=True).print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
            sys.exit(2)
        super().save_config()
