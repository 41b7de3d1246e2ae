"""Data manager for ``lerftogo``: nerfstudio's vanilla ray batches plus a monocular depth prior per pixel.

The depth prior (see :mod:`lerftogo_method.mono_depth`) is computed, or read from the cache, once when
training starts; it is never computed when a trained model is only loaded (viewer, export), since it
only supervises. Each batch then carries ``mono_depth`` for its rays, and the pixel sampler puts
square patches at the head of the batch for the local depth-ranking loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Type, Union, get_args

import numpy as np
import torch
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from torch import Tensor

from lerftogo_method.dataparser import LerfTogoDataParserConfig
from lerftogo_method.depth_ranking import DepthRankingPixelSamplerConfig
from lerftogo_method.language_tail import PIXEL_ID, TRAIN_PIXELS, pixel_ids
from lerftogo_method.lerftogo_model import CLIP_EMBED_DIM, CLIP_TEXT_ENCODER, LANGUAGE_RAY
from lerftogo_method.features import (DatasetFeatures, FeatureExtractionOptions, extract_dataset_features, make_clip_extractor,
                                      pixel_centers, sample_patch_grid)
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


CropSizeSampling = Literal["uniform", "log-uniform", "mixed"]
"""How language rays draw their crop sizes (:attr:`LerfTogoDataManagerConfig.crop_size_sampling`)."""


@dataclass
class LerfTogoDataManagerConfig(VanillaDataManagerConfig):
    _target: Type = field(default_factory=lambda: LerfTogoDataManager)
    dataparser: LerfTogoDataParserConfig = field(default_factory=LerfTogoDataParserConfig)
    pixel_sampler: DepthRankingPixelSamplerConfig = field(default_factory=DepthRankingPixelSamplerConfig)
    mono_depth: MonoDepthConfig = field(default_factory=MonoDepthConfig)
    """Monocular depth prior for the depth-ranking loss."""
    clip_extractor: Optional[str] = "openclip"
    """CLIP extractor supervising the language field (``openclip``, ``oracle-clip``); None = no language field."""
    dino_extractor: Optional[str] = "dino"
    """DINO extractor (``dino``, ``oracle-dino``); used only with a CLIP extractor."""
    feature_options: FeatureExtractionOptions = field(default_factory=lambda: FeatureExtractionOptions(progress=False))
    """Options of both extractors and of the DINO PCA."""
    crop_size_sampling: CropSizeSampling = "uniform"
    """How each language ray's CLIP crop side is drawn between the pyramid's smallest and largest crops:
    ``uniform`` in pixels (LERF), ``log-uniform``, as many rays per doubling of the crop side, or ``mixed``, every
    other ray of a batch one way and the rest the other. Scale is multiplicative, and the small crops are where
    parts are told apart: with LERF's draw 17 % of the cpu-fast profile's rays get a crop under twice the smallest
    (4.5-9 px of 4.5-31.5 px), with the log-uniform one 36 %, mixed 26 %; the large crops, where whole objects
    are told apart, lose less to ``mixed`` (the largest third of the range: 33 %, 17 %, 25 %)."""
    language_rays_per_batch: Optional[int] = None
    """Rays of each training batch that get CLIP/DINO targets (the batch's last ones, uniformly drawn pixels
    after the depth-ranking patches); None = every ray. Language never moves geometry, so this only trades
    language supervision per step for speed."""


class LerfTogoDataManager(VanillaDataManager[LerfTogoDataset]):
    config: LerfTogoDataManagerConfig

    def __init__(self, config: LerfTogoDataManagerConfig, device: Union[torch.device, str] = "cpu",
                 test_mode: Literal["test", "val", "inference"] = "val", world_size: int = 1, local_rank: int = 0, **kwargs) -> None:
        self.features: Optional[DatasetFeatures] = None
        self._crop_generator: Optional[torch.Generator] = None
        if config.crop_size_sampling not in get_args(CropSizeSampling):
            raise ValueError(f"crop_size_sampling must be one of {', '.join(get_args(CropSizeSampling))}, "
                             f"not {config.crop_size_sampling!r}")
        if config.language_rays_per_batch is not None and config.language_rays_per_batch < 1:
            raise ValueError(f"language_rays_per_batch must be at least 1 (or None for every ray), not {config.language_rays_per_batch}")
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs)
        if self.language_enabled:
            meta = self.train_dataset.metadata
            meta[CLIP_TEXT_ENCODER] = self.encode_text
            if CLIP_EMBED_DIM not in meta:  # a loaded model (no extraction): the encoder tells its width
                meta[CLIP_EMBED_DIM] = int(self.encode_text(["object"]).shape[-1])
            cameras = self.train_dataset.cameras
            # (H, W) of the largest training image: the grid of the rays' pixel ids (language_tail.pixel_ids)
            self.pixel_grid = (int(cameras.height.max()), int(cameras.width.max()))
            meta[TRAIN_PIXELS] = len(self.train_dataset) * self.pixel_grid[0] * self.pixel_grid[1]

    @property
    def language_enabled(self) -> bool:
        return self.config.clip_extractor is not None

    @property
    def clip_embed_dim(self) -> Optional[int]:
        return self.train_dataset.metadata.get(CLIP_EMBED_DIM)

    @cached_property
    def text_encoder(self):
        """The CLIP extractor (same name and options as the supervising one), built on first use. A
        ``cached_property``: nerfstudio's viewer reads every plain property of the pipeline's objects when it
        starts (it skips cached ones), which would build the extractor, or fail without one."""
        if self.config.clip_extractor is None:
            raise RuntimeError("this datamanager has no CLIP extractor")
        return make_clip_extractor(self.config.clip_extractor, device=str(self.device), **dict(self.config.feature_options.clip))

    def encode_text(self, phrases: List[str]) -> Tensor:
        return self.text_encoder.encode_text(list(phrases)).float()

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
        if self.language_enabled:
            self._setup_language()
        super().setup_train()

    def _setup_language(self) -> None:
        """Extract (or read cached) CLIP pyramids and DINO maps of the train images, ready on the device."""
        self.features = extract_dataset_features(
            self.config.clip_extractor, self.config.dino_extractor,
            image_paths=list(self.train_dataparser_outputs.image_filenames), data_dir=self.data_dir(),
            options=self.config.feature_options, device=str(self.device))
        self.clip_geometry = self.features.geometry
        self.clip_packed = self.features.pack_clip(self.device)
        self.dino_maps = self.features.dino_stack(self.device) if self.features.dino else None
        sizes = self.clip_geometry.crop_sizes
        self.crop_range_px = (float(sizes.min()), float(sizes.max()))
        # Crop sizes come from their own generator (seeded from the global one), so how many rays get language
        # targets never changes the random stream that draws the geometry's ray batches.
        self._crop_generator = torch.Generator(device=self.clip_packed.table.device)
        self._crop_generator.manual_seed(int(torch.randint(0, 2**62, (1,))))
        self.train_dataset.metadata[CLIP_EMBED_DIM] = int(self.features.embed_dim)

    def language_targets(self, indices: Tensor) -> Dict[str, Tensor]:
        """For rays (camera, y, x): a random crop size each, its CLIP target, the DINO target, and the
        crop's angular size ``crop_px / fy`` (radians, small-angle) for the model's metric scale."""
        assert self.features is not None
        cams, ys, xs = indices[:, 0].long(), indices[:, 1], indices[:, 2]
        n = indices.shape[0]
        lo, hi = self.crop_range_px
        u = torch.rand(n, device=self.clip_packed.table.device, generator=self._crop_generator)
        uniform, log_uniform = lo + (hi - lo) * u, lo * (hi / lo) ** u
        if self.config.crop_size_sampling == "log-uniform":
            crop_px = log_uniform
        elif self.config.crop_size_sampling == "mixed":  # odd rays log-uniform: the same stream, no extra draw
            crop_px = torch.where(torch.arange(n, device=u.device) % 2 == 1, log_uniform, uniform)
        else:
            crop_px = uniform
        pixels = pixel_centers(ys.to(crop_px.device), xs.to(crop_px.device))
        out = {"clip": self.clip_geometry.interpolate(self.clip_packed, pixels, crop_px, image_indices=cams)}
        if self.dino_maps is not None:
            out["dino"] = sample_patch_grid(self.dino_maps, pixels, (self.clip_geometry.height, self.clip_geometry.width), cams)
        fy = self.train_dataset.cameras.fy[cams.cpu(), 0].to(crop_px.device).float()
        out["clip_crop_angle"] = (crop_px / fy)[:, None]
        return out

    def next_train(self, step: int):
        ray_bundle, batch = super().next_train(step)
        if self.features is not None:
            n = batch["indices"].shape[0]
            k = self.config.language_rays_per_batch
            subset = k is not None and k < n
            first = n - k if subset else 0
            targets = self.language_targets(batch["indices"][first:])
            device = ray_bundle.origins.device
            angle = torch.zeros((n, 1), device=device)
            angle[first:] = targets.pop("clip_crop_angle").to(device)
            if ray_bundle.metadata is None:
                ray_bundle.metadata = {}
            ray_bundle.metadata["clip_crop_angle"] = angle
            ray_bundle.metadata[PIXEL_ID] = pixel_ids(batch["indices"], self.pixel_grid).to(device)  # the tail's cache key
            if subset:
                chosen = torch.zeros((n, 1), dtype=torch.bool, device=device)
                chosen[first:] = True
                ray_bundle.metadata[LANGUAGE_RAY] = chosen
            batch.update(targets)
        return ray_bundle, batch
