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

    def clip_trunk(self, features: Float[Tensor, "*bs F"], scale_m: Float[Tensor, "*bs 1"]) -> Float[Tensor, "*bs H"]:
        """The CLIP head up to (not including) its last layer, each row at its own scale (a one-layer head: its
        input). :meth:`render_clip` applies the last layer per ray instead of per sample."""
        features = self._clip_features(features)
        x = torch.cat([features, scale_m * SCALE_INPUT_PER_METRE], dim=-1)
        return self._hidden_layers(self.clip_net, x.view(-1, x.shape[-1])).view(*features.shape[:-1], -1)

    def render_clip(self, weights: Float[Tensor, "*rays S 1"], features: Float[Tensor, "*rays S F"],
                    scale_m: Float[Tensor, "*rays S 1"]) -> Float[Tensor, "*rays D"]:
        """Each ray's rendered CLIP embedding (LERF's renderer: the weighted mean of the samples' normalised
        embeddings, renormalised), equal to ``render_clip_head(weights, clip_head(...))`` up to float rounding
        but with the head's last, widest layer applied once per ray (:func:`render_clip_through_last_layer`)."""
        net = self.clip_net
        assert net.out_activation is None and not net.skip_connections, "the fold needs a plain MLP with a linear last layer"
        last = net.layers[-1]
        return render_clip_through_last_layer(weights, self.clip_trunk(features, scale_m), last.weight, last.bias)

    def clip(self, features: Float[Tensor, "*bs F"], scale_m: Float[Tensor, "*bs 1"]) -> Float[Tensor, "*bs D"]:
        return torch.nn.functional.normalize(self.clip_head(features, scale_m), dim=-1)

    def dino(self, features: Float[Tensor, "*bs F"]) -> Float[Tensor, "*bs 128"]:
        features = self._dino_features(features)
        return self.dino_net(features.view(-1, features.shape[-1])).view(*features.shape[:-1], -1)

    def render_dino(self, weights: Float[Tensor, "*rays S 1"], features: Float[Tensor, "*rays S F"]) -> Float[Tensor, "*rays 128"]:
        """Each ray's rendered DINO feature, ``render_features(weights, dino(features))`` with the head's last
        layer applied once per ray: the render is a weighted sum and the layer is linear, so the samples' hidden
        activations are summed first (equal up to float rounding)."""
        net = self.dino_net
        assert net.out_activation is None and not net.skip_connections, "the fold needs a plain MLP with a linear last layer"
        x = self._dino_features(features)
        shape = x.shape[:-1]
        x = self._hidden_layers(net, x.reshape(-1, x.shape[-1]))
        summed = (weights.transpose(-1, -2) @ x.view(*shape, -1)).squeeze(-2)
        last = net.layers[-1]
        return torch.nn.functional.linear(summed, last.weight) + weights.sum(dim=-2) * last.bias

    def clip_hidden(self, features: Float[Tensor, "*bs F"], scale_m: float) -> Float[Tensor, "*bs H"]:
        """The CLIP head up to its last layer, every row at the one physical scale ``scale_m`` (a query's case): the
        scale enters the first layer as a bias, so no scale column is concatenated. :meth:`clip_readout` takes it on.
        (A one-layer head has no hidden layer: its input is returned.)"""
        features = self._clip_features(features)
        num_grid = features.shape[-1]
        layers = self.clip_net.layers
        first = layers[0]
        if first.in_features != num_grid + 1:
            raise ValueError(f"the CLIP head takes {first.in_features - 1} grid features, got {num_grid}")
        flat = features.reshape(-1, num_grid)
        scale_input = float(scale_m) * SCALE_INPUT_PER_METRE
        if len(layers) == 1:
            return torch.cat([flat, flat.new_full((len(flat), 1), scale_input)], dim=-1).view(*features.shape[:-1], -1)
        act = self._inplace_activation(self.clip_net)
        x = act(torch.nn.functional.linear(flat, first.weight[:, :num_grid], first.bias + first.weight[:, num_grid] * scale_input))
        return self._hidden_layers(self.clip_net, x, first=1).view(*features.shape[:-1], -1)

    @classmethod
    def _hidden_layers(cls, net: MLP, x: Float[Tensor, "N I"], first: int = 0) -> Float[Tensor, "N H"]:
        """``net``'s layers from ``first`` up to (not including) its last, each followed by the activation: the
        per-sample part of a head whose linear last layer is applied per ray (one owner for the three heads' loops)."""
        act = cls._inplace_activation(net)
        for layer in net.layers[first:-1]:
            x = act(layer(x))
        return x

    @staticmethod
    def _inplace_activation(net: MLP):
        """The head's activation, in place where nothing records it for a gradient (inference renders: a ReLU over
        a 65 536 x 128 block then writes no new block)."""
        if not torch.is_grad_enabled() and isinstance(net.activation, nn.ReLU):
            return torch.relu_
        return net.activation

    def clip_readout(self, directions: Float[Tensor, "M D"]) -> "ClipReadout":
        """The CLIP head's last layer and unit ``directions`` (a query's positives and negatives) in the few
        dimensions the head's output spans (:class:`ClipReadout`; inference only: no gradient reaches the head)."""
        net = self.clip_net
        assert net.out_activation is None and not net.skip_connections and net.activation is not None, \
            "the readout needs a plain MLP with a linear last layer"
        last = net.layers[-1]
        return ClipReadout.fold(last.weight, last.bias, directions)


@dataclass
class ClipReadout:
    """The CLIP head's last layer and a query's directions, in the subspace the head's output lies in.

    A relevancy needs only the cosines of a rendered embedding with the positive and the canonical negatives. The
    head's output ``W h + b`` (``D`` = 384-512 wide, the head's costliest layer) lies in the span of ``W``'s ``H``
    columns and ``b``: ``H + 1`` dimensions. In an orthonormal basis ``U`` of that span (QR of ``W``, then ``b``'s
    remainder), ``U^T (W h + b)`` has the embedding's norm, and its dot product with ``U^T q`` is the embedding's
    with any direction ``q``. So each sample's embedding, its normalisation and the weighted mean LERF renders are
    computed ``H + 1`` wide instead of ``D``, and the dot products with the directions come out of the same layer
    (they are linear in ``h`` too): one ``H x (H + 1 + M)`` product per sample. Equal up to float rounding (about
    1e-7 on a cosine; the basis is computed in float64). A head whose output is no wider than ``H + 1`` keeps its
    own basis."""

    weight: Float[Tensor, "E+M H"]
    """The embedding's ``E`` coordinates, then its dot products with the ``M`` unit directions."""
    bias: Float[Tensor, "E+M"]
    width: int
    """``E``: ``H + 1`` when the head's output is wider than that, else the output's own width ``D``."""

    @classmethod
    def fold(cls, weight: Float[Tensor, "D H"], bias: Float[Tensor, "D"], directions: Float[Tensor, "M D"]) -> "ClipReadout":
        """The readout of the layer ``weight h + bias`` for these directions (normalised here). The basis is computed
        on the CPU in float64 (a QR of a 512 x 256 matrix: about a millisecond) and the result moved to the layer's
        device and dtype."""
        device, dtype = weight.device, weight.dtype
        w, b = weight.detach().cpu().double(), bias.detach().cpu().double()
        q = torch.nn.functional.normalize(directions.detach().cpu().double(), dim=-1)
        d, h = w.shape
        if h + 1 < d:
            basis, r = torch.linalg.qr(w)  # (D, H) orthonormal, (H, H): W = basis @ r
            along = basis.T @ b
            rest = b - basis @ along
            rest_norm = rest.norm()
            extra = rest / rest_norm if float(rest_norm) > 0 else torch.zeros_like(rest)
            w = torch.cat([r, r.new_zeros(1, h)])
            b = torch.cat([along, rest_norm[None]])
            q = torch.cat([q @ basis, (q @ extra)[:, None]], dim=1)
        return cls(weight=torch.cat([w, q @ w]).to(device, dtype), bias=torch.cat([b, q @ b]).to(device, dtype),
                   width=int(w.shape[0]))

    def cosines(self, hidden: Float[Tensor, "*bs H"], weights: Optional[Float[Tensor, "*rays S 1"]] = None
                ) -> Float[Tensor, "*out M"]:
        """Cosines with the directions: of the embedding at each point (``weights`` None; out = bs), or, with
        ``weights``, of each ray's rendered embedding (:func:`render_clip_head`; ``hidden`` (*rays, S, H), out = rays)."""
        out = torch.nn.functional.linear(hidden, self.weight, self.bias)
        norm = torch.linalg.vector_norm(out[..., : self.width], dim=-1, keepdim=True).clamp_min(1e-12)
        if weights is None:
            return out[..., self.width:] / norm
        summed = ((weights / norm).transpose(-1, -2) @ out).squeeze(-2)  # the weighted sum of unit embeddings
        return summed[..., self.width:] / torch.linalg.vector_norm(summed[..., : self.width], dim=-1, keepdim=True).clamp_min(1e-12)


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


def render_clip_through_last_layer(weights: Float[Tensor, "*rays S 1"], hidden: Float[Tensor, "*rays S H"],
                                   weight: Float[Tensor, "D H"], bias: Float[Tensor, "D"]) -> Float[Tensor, "*rays D"]:
    """``render_clip_head(weights, hidden @ weight.T + bias)`` without forming any sample's ``D``-wide output.

    The rendered embedding is linear in the samples' outputs once each sample's weight is divided by its output's
    norm, so ``sum_i c_i (W h_i + b) = W (sum_i c_i h_i) + b sum_i c_i``: the last layer runs on the rays. The norms
    come from the ``H x H`` Gram matrix, ``|W h + b|^2 = h.(W^T W h + 2 W^T b) + |b|^2``, so the per-sample work is
    ``H x H`` instead of ``H x D`` (384-512 wide), forward and backward; autograd differentiates it as written.
    Equal to the per-sample form up to float rounding (about 1e-6; the two are tested against each other). The
    norms are computed in float32 even under CUDA autocast: a sum of squares that nearly cancels (``W h`` close to
    ``-b``) would lose its digits in half precision."""
    with torch.autocast(device_type=hidden.device.type, enabled=False):
        w32, b32, h32 = weight.float(), bias.float(), hidden.float()
        squared = (h32 * (h32 @ (w32.T @ w32) + 2.0 * (w32.T @ b32))).sum(dim=-1, keepdim=True) + b32 @ b32
    coef = weights / squared.clamp_min(1e-24).sqrt().to(hidden.dtype)  # [*rays, S, 1]
    summed = (coef.transpose(-1, -2) @ hidden).squeeze(-2)  # [*rays, H]
    rendered = summed @ weight.T + coef.sum(dim=-2) * bias
    return torch.nn.functional.normalize(rendered, dim=-1)


def render_features(weights: Float[Tensor, "*rays S 1"], values: Float[Tensor, "*rays S C"]) -> Float[Tensor, "*rays C"]:
    """Weighted sum (for DINO: no normalisation, as supervised)."""
    return torch.sum(weights * values, dim=-2)
