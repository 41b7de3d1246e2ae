"""Local depth-ranking loss of SparseNeRF (Wang et al. 2023) and the pixel sampler it needs.

A monocular depth model gets the *order* of nearby pixels right far more often than their metric
depth, so only that order supervises the NeRF: for two pixels of one small patch whose monocular
depths say ``a`` is nearer than ``b``, the rendered depth is penalised by ``max(0, d_a - d_b + margin)``.

The sampler puts square patches of ``patch_size`` pixels first in the ray batch
(row-major inside each patch) and fills the rest with uniformly random pixels, so RGB supervision
keeps its usual coverage while the ranking loss sees local neighbourhoods.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Type, Union

import torch
from jaxtyping import Float, Int
from nerfstudio.data.pixel_samplers import PixelSampler, PixelSamplerConfig
from torch import Tensor


def patch_neighbour_pairs(num_patches: int, patch_size: int, device: Union[torch.device, str] = "cpu") -> Int[Tensor, "P 2"]:
    """Index pairs of horizontally and vertically adjacent pixels inside each patch of the batch layout."""
    p = patch_size
    idx = torch.arange(p * p, device=device).view(p, p)
    local = torch.cat([
        torch.stack([idx[:, :-1].reshape(-1), idx[:, 1:].reshape(-1)], dim=1),
        torch.stack([idx[:-1, :].reshape(-1), idx[1:, :].reshape(-1)], dim=1),
    ])
    offsets = (torch.arange(num_patches, device=device) * p * p).view(-1, 1, 1)
    return (local.unsqueeze(0) + offsets).reshape(-1, 2)


def depth_ranking_loss(
    rendered: Float[Tensor, "N"],
    mono: Float[Tensor, "N"],
    pairs: Int[Tensor, "P 2"],
    margin: float = 1e-4,
    min_mono_gap: float = 0.0,
) -> Float[Tensor, ""]:
    """Mean hinge loss over pairs whose monocular order is known.

    Args:
        rendered: rendered depth per ray (any monotone depth measure, e.g. z-depth in scene units).
        mono: monocular depth per ray (only its order is used; larger = farther).
        pairs: (i, j) ray indices to compare.
        margin: how much farther the farther pixel must render (same units as ``rendered``).
        min_mono_gap: pairs whose monocular depths differ by less than this are ignored (ties, noise).
    """
    a, b = rendered[pairs[:, 0]], rendered[pairs[:, 1]]
    ma, mb = mono[pairs[:, 0]], mono[pairs[:, 1]]
    valid = (ma - mb).abs() > min_mono_gap
    valid &= (ma > 0) & (mb > 0)  # 0 = no monocular depth at this pixel
    if not valid.any():
        return rendered.sum() * 0.0
    near_first = ma < mb
    near = torch.where(near_first, a, b)[valid]
    far = torch.where(near_first, b, a)[valid]
    return torch.relu(near - far + margin).mean()


@dataclass
class DepthRankingPixelSamplerConfig(PixelSamplerConfig):
    _target: Type = field(default_factory=lambda: DepthRankingPixelSampler)
    patch_size: int = 4
    """Side of the square patches the ranking loss compares within."""
    patch_fraction: float = 0.25
    """Fraction of each ray batch drawn as patches (rounded down to whole patches)."""


class DepthRankingPixelSampler(PixelSampler):
    """Uniform pixel sampling, except that the first rays of every batch come in square patches."""

    config: DepthRankingPixelSamplerConfig

    def __init__(self, config: DepthRankingPixelSamplerConfig, **kwargs) -> None:
        if config.patch_size < 2:
            raise ValueError("patch_size must be at least 2 for neighbouring pixels to exist")
        if not 0.0 <= config.patch_fraction <= 1.0:
            raise ValueError("patch_fraction must be in [0, 1]")
        super().__init__(config, **kwargs)

    @property
    def num_patches(self) -> int:
        return int(self.num_rays_per_batch * self.config.patch_fraction) // (self.config.patch_size**2)

    @property
    def num_patch_rays(self) -> int:
        return self.num_patches * self.config.patch_size**2

    def sample_method(
        self,
        batch_size: int,
        num_images: int,
        image_height: int,
        image_width: int,
        mask: Optional[Tensor] = None,
        device: Union[torch.device, str] = "cpu",
    ) -> Int[Tensor, "batch_size 3"]:
        p = self.config.patch_size
        n_patches = int(batch_size * self.config.patch_fraction) // (p * p)
        uniform = super().sample_method(batch_size - n_patches * p * p, num_images, image_height, image_width, mask=mask, device=device)
        if n_patches == 0:
            return uniform
        # Patch corners drawn so that the whole patch is inside the image (masks are not consulted for patches).
        corners = torch.stack([
            torch.randint(0, num_images, (n_patches,), device=device),
            torch.randint(0, image_height - p + 1, (n_patches,), device=device),
            torch.randint(0, image_width - p + 1, (n_patches,), device=device),
        ], dim=1)
        dy, dx = torch.meshgrid(torch.arange(p, device=device), torch.arange(p, device=device), indexing="ij")
        offsets = torch.stack([torch.zeros_like(dy), dy, dx], dim=-1).view(1, p * p, 3)
        patches = (corners.view(-1, 1, 3) + offsets).view(-1, 3)
        return torch.cat([patches.to(uniform.dtype), uniform], dim=0)

    def sample(self, image_batch: Dict) -> Dict:
        """A ray batch plus ``depth_ranking_pairs``: the neighbour pairs inside its patches.

        Variable-resolution datasets (images as a list) are sampled per image by nerfstudio, which breaks
        the patch layout; they get no pairs, and the ranking loss is skipped for them.
        """
        batch = super().sample(image_batch)
        if isinstance(image_batch["image"], torch.Tensor):
            n_patches = int(batch["indices"].shape[0] * self.config.patch_fraction) // (self.config.patch_size**2)
            batch["depth_ranking_pairs"] = patch_neighbour_pairs(n_patches, self.config.patch_size)
        return batch
