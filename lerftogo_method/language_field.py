"""The LERF language field: its own hash grid, a scale-conditioned CLIP head and a 128-d DINO head.

Positions are the geometry's ray samples (contracted into [0, 1]^3 the same way as the Nerfacto
field), so the language field lives in the same space; it is rendered with the geometry's weights,
detached, so language supervision never moves geometry (LERF).

* CLIP head: input = grid features ++ the sample's physical scale (the size, in metres, that the
  supervising image crop spans at that sample's distance); output normalised, dimension of the
  extractor (512 for ViT-B/16, 384 for the oracle's sentence encoder).
* DINO head: grid features only (DINO features do not depend on a crop size); 128-d, unnormalised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from jaxtyping import Float
from nerfstudio.field_components.mlp import MLP
from nerfstudio.field_components.spatial_distortions import SpatialDistortion
from nerfstudio.data.scene_box import SceneBox
from torch import Tensor, nn

from lerftogo_method.hash_encoding import HashEncoding

SCALE_INPUT_PER_METRE = 10.0
"""The CLIP head sees scale in decimetres, which keeps its input near 1 for tabletop crops."""


@dataclass
class LanguageFieldConfig:
    num_levels: int = 16
    """Paper: 16 levels."""
    min_res: int = 16
    max_res: int = 256
    """Paper: maximum resolution 256."""
    log2_hashmap_size: int = 19
    features_per_level: int = 2
    clip_hidden_dim: int = 256
    clip_num_layers: int = 3
    dino_hidden_dim: int = 256
    dino_num_layers: int = 2
    dino_dim: int = 128
    dino_grid: bool = False
    """Give the DINO head a hash grid of its own (same sizes) instead of sharing the CLIP head's (LERF shares one).
    Shared, the two losses pull the same table rows: a heavier CLIP loss fits the small crops and costs the DINO
    detail the object masks are cut from."""


class LanguageField(nn.Module):
    def __init__(self, config: LanguageFieldConfig, clip_dim: int, aabb: Tensor,
                 spatial_distortion: Optional[SpatialDistortion] = None) -> None:
        super().__init__()
        self.config = config
        self.clip_dim = clip_dim
        self.register_buffer("aabb", aabb.clone())
        self.spatial_distortion = spatial_distortion
        self.encoding = HashEncoding(config.num_levels, config.min_res, config.max_res, config.log2_hashmap_size, config.features_per_level)
        self.dino_encoding = HashEncoding(config.num_levels, config.min_res, config.max_res, config.log2_hashmap_size,
                                          config.features_per_level) if config.dino_grid else None
        grid_dim = self.encoding.get_out_dim()
        self.clip_net = MLP(grid_dim + 1, config.clip_num_layers, config.clip_hidden_dim, out_dim=clip_dim,
                            activation=nn.ReLU(), implementation="torch")
        self.dino_net = MLP(grid_dim, config.dino_num_layers, config.dino_hidden_dim, out_dim=config.dino_dim,
                            activation=nn.ReLU(), implementation="torch")

    @property
    def grid_dim(self) -> int:
        """Width of :meth:`grid_features` (both grids' features side by side with ``dino_grid``)."""
        return self.encoding.get_out_dim() * (2 if self.dino_encoding is not None else 1)

    def grid_features(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs F"]:
        """Hash-grid features at scene-space positions (contracted like the Nerfacto field): the CLIP head's
        grid, then the DINO head's where it has its own."""
        if self.spatial_distortion is not None:
            x = (self.spatial_distortion(positions) + 2.0) / 4.0
        else:
            x = SceneBox.get_normalized_positions(positions, self.aabb)
        x = x.view(-1, 3)
        feats = self.encoding(x)
        if self.dino_encoding is not None:
            feats = torch.cat([feats, self.dino_encoding(x)], dim=-1)
        return feats.view(*positions.shape[:-1], -1)

    def _clip_features(self, features: Float[Tensor, "*bs F"]) -> Float[Tensor, "*bs G"]:
        return features if self.dino_encoding is None else features[..., : self.encoding.get_out_dim()]

    def _dino_features(self, features: Float[Tensor, "*bs F"]) -> Float[Tensor, "*bs G"]:
        return features if self.dino_encoding is None else features[..., self.encoding.get_out_dim():]

    def clip_head(self, features: Float[Tensor, "*bs F"], scale_m: Float[Tensor, "*bs 1"]) -> Float[Tensor, "*bs D"]:
        """The CLIP head's raw output; :meth:`clip` normalises it, :func:`render_clip_head` renders it."""
        features = self._clip_features(features)
        inp = torch.cat([features, scale_m * SCALE_INPUT_PER_METRE], dim=-1)
        return self.clip_net(inp.view(-1, inp.shape[-1])).view(*features.shape[:-1], -1)

    def clip(self, features: Float[Tensor, "*bs F"], scale_m: Float[Tensor, "*bs 1"]) -> Float[Tensor, "*bs D"]:
        return torch.nn.functional.normalize(self.clip_head(features, scale_m), dim=-1)

    def dino(self, features: Float[Tensor, "*bs F"]) -> Float[Tensor, "*bs 128"]:
        features = self._dino_features(features)
        return self.dino_net(features.view(-1, features.shape[-1])).view(*features.shape[:-1], -1)


def top_weight_samples(k: int, weights: Float[Tensor, "*rays S 1"], *per_sample: Tensor,
                       keep_total: bool = False) -> Tuple[Tensor, ...]:
    """Each ray's ``k`` highest-weight samples: ``weights`` and every ``[*rays, S, C]`` tensor gathered alike.

    The language field only ever renders weighted sums along a ray, and a ray's weight concentrates on a
    few samples near its surface, so the rest contribute little; ``k = 0`` (or ``k >= S``) keeps all.
    With ``keep_total`` the kept weights are rescaled to the ray's whole weight, so that an unnormalised
    render (DINO) keeps its magnitude where the weight is spread (thin parts, edges) and the field is not
    pushed to inflate its features there to make up for the dropped samples.
    """
    if not k or k >= weights.shape[-2]:
        return (weights, *per_sample)
    top = torch.topk(weights[..., 0], k, dim=-1).indices[..., None]  # [*rays, k, 1]
    kept = tuple(torch.gather(t, -2, top.expand(*top.shape[:-1], t.shape[-1])) for t in (weights, *per_sample))
    if keep_total:
        total, part = weights.sum(dim=-2, keepdim=True), kept[0].sum(dim=-2, keepdim=True)
        kept = (kept[0] * (total / part.clamp_min(1e-10)), *kept[1:])
    return kept


def render_clip(weights: Float[Tensor, "*rays S 1"], clip: Float[Tensor, "*rays S D"]) -> Float[Tensor, "*rays D"]:
    """Weighted mean of the normalised sample embeddings, renormalised (LERF's CLIP renderer)."""
    return torch.nn.functional.normalize(torch.sum(weights * clip, dim=-2), dim=-1)


def render_clip_head(weights: Float[Tensor, "*rays S 1"], raw: Float[Tensor, "*rays S D"]) -> Float[Tensor, "*rays D"]:
    """``render_clip(weights, normalize(raw))`` in one pass over ``raw``: each sample's weight is divided by its
    embedding's norm and the weighted sum is one batched matrix product, so no normalised copy of every
    sample's embedding is made (5.6x faster on 4096 rays x 8 samples x 384 dims; equal to 1e-7)."""
    coef = weights / torch.linalg.vector_norm(raw, dim=-1, keepdim=True).clamp_min(1e-12)
    summed = (coef.transpose(-1, -2) @ raw).squeeze(-2)
    return torch.nn.functional.normalize(summed, dim=-1)


def render_features(weights: Float[Tensor, "*rays S 1"], values: Float[Tensor, "*rays S C"]) -> Float[Tensor, "*rays C"]:
    """Weighted sum (for DINO: no normalisation, as supervised)."""
    return torch.sum(weights * values, dim=-2)
