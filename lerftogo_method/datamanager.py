"""Data manager for ``lerftogo``: nerfstudio's vanilla ray batches plus a monocular depth prior per pixel.

The depth prior (see :mod:`lerftogo_method.mono_depth`) is computed, or read from the cache, once when
training starts; it is never computed when a trained model is only loaded (viewer, export), since it
only supervises. Each batch then carries ``mono_depth`` for its rays, and the pixel sampler puts
square patches at the head of the batch for the local depth-ranking loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Type

import numpy as np
import torch
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from torch import Tensor

from lerftogo_method.dataparser import LerfTogoDataParserConfig
from lerftogo_method.depth_ranking import DepthRankingPixelSamplerConfig
from lerftogo_method.mono_depth import MonoDepthConfig, compute_mono_depths


class LerfTogoDataset(InputDataset):
    """An image dataset whose items can carry a monocular depth prior (``mono_depth``, H x W x 1)."""

    def __init__(self, dataparser_outputs, scale_factor: float = 1.0) -> None:
        super().__init__(dataparser_outputs, scale_factor)
        self.mono_depths: Optional[List[Tensor]] = None

    def set_mono_depths(self, depths: Optional[List[np.ndarray]]) -> None:
        self.mono_depths = None if depths is None else [torch.from_numpy(np.asarray(d, np.float32)) for d in depths]

    def get_metadata(self, data: Dict) -> Dict:
        if self.mono_depths is None:
            return {}
        depth = self.mono_depths[data["image_idx"]]
        h, w = data["image"].shape[:2]
        if depth.shape != (h, w):
            depth = torch.nn.functional.interpolate(depth[None, None], size=(h, w), mode="nearest")[0, 0]
        return {"mono_depth": depth[..., None]}


@dataclass
class LerfTogoDataManagerConfig(VanillaDataManagerConfig):
    _target: Type = field(default_factory=lambda: LerfTogoDataManager)
    dataparser: LerfTogoDataParserConfig = field(default_factory=LerfTogoDataParserConfig)
    pixel_sampler: DepthRankingPixelSamplerConfig = field(default_factory=DepthRankingPixelSamplerConfig)
    mono_depth: MonoDepthConfig = field(default_factory=MonoDepthConfig)
    """Monocular depth prior for the depth-ranking loss."""


class LerfTogoDataManager(VanillaDataManager[LerfTogoDataset]):
    config: LerfTogoDataManagerConfig

    def data_dir(self) -> Path:
        data = Path(self.config.dataparser.data)
        return data.parent if data.suffix == ".json" else data

    def setup_train(self) -> None:
        dataset = self.train_dataset
        assert isinstance(dataset, LerfTogoDataset)
        meta = self.train_dataparser_outputs.metadata
        depths = compute_mono_depths(
            self.config.mono_depth,
            images=[(lambda i=i: dataset.get_numpy_image(i)[..., :3]) for i in range(len(dataset))],
            data_dir=self.data_dir(),
            depth_filenames=meta.get("depth_filenames"),
            depth_unit_scale=float(meta.get("depth_unit_scale_factor", 1e-3)),
            device=str(self.device),
        )
        dataset.set_mono_depths(depths)
        super().setup_train()
