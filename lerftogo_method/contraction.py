"""Nerfacto's scene contraction with its L-inf norm computed as ``abs().amax``: the same values, ~35x cheaper.

nerfstudio's :class:`~nerfstudio.field_components.spatial_distortions.SceneContraction` takes
``torch.linalg.norm(x, ord=inf, dim=-1)``, a generic reduction that is slow over a last dimension of 3 on the
CPU: 55 ms against 1.5 ms for ``x.abs().amax(-1)`` on 4096 rays x 96 samples (2 cores), bit-identical. Every
proposal network and the field contract their samples on every step and every render, so it was about a
seventh of a cpu-fast orbit render. Other orders and Gaussians fall through to nerfstudio's code.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from nerfstudio.field_components.spatial_distortions import SceneContraction
from torch import Tensor, nn

__all__ = ["LinfSceneContraction", "replace_scene_contractions"]


class LinfSceneContraction(SceneContraction):
    """``SceneContraction(order=inf)`` for plain tensors, with the norm as the largest absolute coordinate."""

    def forward(self, positions):
        if not isinstance(positions, Tensor) or self.order is None or not math.isinf(float(self.order)) or self.order < 0:
            return super().forward(positions)
        return _contract_linf(positions)


def _contract_linf(x: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3"]:
    mag = x.abs().amax(dim=-1, keepdim=True)
    return torch.where(mag < 1, x, (2 - (1 / mag)) * (x / mag))


def replace_scene_contractions(module: nn.Module) -> int:
    """Swap every ``SceneContraction`` submodule below ``module`` (the field and each proposal network register the
    shared one) for a :class:`LinfSceneContraction` of the same order; it has no state, so checkpoints are
    unchanged. Returns how many distinct contractions were replaced."""
    replacements = {}
    for parent in list(module.modules()):
        for name, value in list(parent.named_children()):
            if type(value) is SceneContraction:
                new = replacements.setdefault(id(value), LinfSceneContraction(order=value.order))
                setattr(parent, name, new)
    return len(replacements)
