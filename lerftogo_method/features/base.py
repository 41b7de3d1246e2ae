"""Interfaces of the CLIP and DINO feature extractors, and their config base.

Extractors are chosen by name (``openclip``, ``dino``, ``oracle-clip``, ``oracle-dino``; see
:mod:`lerftogo_method.features.registry`). Each has a config dataclass with ``_target`` and
``setup()`` (nerfstudio's idiom) that also knows the extractor's *identity* -- everything that changes
its output, used as the feature-cache key -- without loading any weights, so a fully cached dataset
never loads a model.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, List, Tuple

import numpy as np
from jaxtyping import Float, UInt8
from nerfstudio.configs.base_config import InstantiateConfig
from torch import Tensor

from lerftogo_method.feature_cache import image_content_key
from lerftogo_method.features.pyramid import PyramidConfig, PyramidGeometry
from lerftogo_method.mono_depth import MissingWeightsError

__all__ = ["ClipExtractor", "DinoExtractor", "ExtractorConfig", "FrameContext", "MissingWeightsError", "load_rgb"]


@dataclass(frozen=True)
class FrameContext:
    """Where an image came from: oracle extractors find the capture's ground truth from it."""

    index: int
    image_path: Path
    data_dir: Path


def load_rgb(path: Path) -> UInt8[np.ndarray, "H W 3"]:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


@dataclass
class ExtractorConfig(InstantiateConfig):
    """Base of every extractor config: ``setup(device=...)`` builds the extractor (loading weights)."""

    name: ClassVar[str] = ""

    def identity(self) -> dict:
        """Everything that changes the output (the cache key); never device or download settings."""
        raise NotImplementedError

    def frame_key(self, image: np.ndarray, frame: FrameContext) -> str:
        """Cache key of one frame's output: the image content (oracles add their ground truth)."""
        return image_content_key(image)


class ClipExtractor(ABC):
    """Image crops and text phrases into one embedding space (L2-normalised)."""

    config: ExtractorConfig
    name: str
    embed_dim: int

    def identity(self) -> dict:
        return self.config.identity()

    def frame_key(self, image: np.ndarray, frame: FrameContext) -> str:
        return self.config.frame_key(image, frame)

    @property
    def pyramid_config(self) -> PyramidConfig:
        return self.config.pyramid  # type: ignore[attr-defined]

    def geometry(self, height: int, width: int) -> PyramidGeometry:
        return PyramidGeometry.for_image(height, width, self.pyramid_config)

    @abstractmethod
    def encode_text(self, phrases: List[str]) -> Float[Tensor, "N D"]:
        """Text embeddings, L2-normalised float32 (on the extractor's device)."""

    @abstractmethod
    def pyramid(self, image: UInt8[np.ndarray, "H W 3"], frame: FrameContext) -> List[np.ndarray]:
        """Per level (R_l, C_l, D) float16 unit embeddings of the crops of :meth:`geometry`."""


class DinoExtractor(ABC):
    """Dense self-supervised features on a patch grid (unnormalised)."""

    config: ExtractorConfig
    name: str
    feature_dim: int

    def identity(self) -> dict:
        return self.config.identity()

    def frame_key(self, image: np.ndarray, frame: FrameContext) -> str:
        return self.config.frame_key(image, frame)

    @abstractmethod
    def raw_features(self, image: UInt8[np.ndarray, "H W 3"], frame: FrameContext) -> Float[np.ndarray, "h w C"]:
        """(h, w, C) float32 patch features; the grid spans the whole image."""


def patch_grid_size(height: int, width: int, max_size: int, patch: int) -> Tuple[int, int]:
    """Input size for a ViT with ``patch``-pixel patches: longer side capped at ``max_size`` (never
    upscaled), both sides rounded to a multiple of ``patch`` (the aspect may change by < patch/2 px)."""
    scale = min(1.0, max_size / max(height, width))
    h = max(patch, int(math.floor(height * scale / patch + 0.5)) * patch)
    w = max(patch, int(math.floor(width * scale / patch + 0.5)) * patch)
    return h, w
