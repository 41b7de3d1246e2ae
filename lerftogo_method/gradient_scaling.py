"""Gradient scaling of Philip & Deschaintre (2023), "Floaters No More".

Samples close to a camera cover few pixels of it yet receive the same per-pixel gradient as far ones,
so near-camera density grows into floaters. Scaling each sample's gradient by ``min(1, (d / d0)^2)``,
``d`` its distance to the camera, cancels that bias. ``d0`` is a metric distance (beyond it nothing is
scaled), converted into nerfstudio's normalized scene units by the dataparser's scale, so the effect
does not depend on how a particular capture was normalized.
"""

from __future__ import annotations

from typing import Dict, TypeVar

import torch
from jaxtyping import Float
from nerfstudio.cameras.rays import RaySamples
from torch import Tensor

K = TypeVar("K")


class _ScaleGradient(torch.autograd.Function):
    """Identity forward; multiplies the incoming gradient by ``scale`` in backward."""

    @staticmethod
    def forward(ctx, value: Tensor, scale: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(scale)
        return value.view_as(value)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        (scale,) = ctx.saved_tensors
        return grad * scale, None


def distance_gradient_scale(distance: Float[Tensor, "*bs 1"], reference_distance: float) -> Float[Tensor, "*bs 1"]:
    """``min(1, (distance / reference_distance)^2)``."""
    if reference_distance <= 0:
        raise ValueError("reference_distance must be positive")
    return torch.square(distance / reference_distance).clamp(max=1.0)


def scale_gradients_by_distance(
    field_outputs: Dict[K, Tensor], ray_samples: RaySamples, reference_distance: float
) -> Dict[K, Tensor]:
    """Apply the near-camera gradient scaling to every field output of shape (*rays, samples, C).

    ``reference_distance`` is in the same (scene) units as the ray samples.
    """
    mid = (ray_samples.frustums.starts + ray_samples.frustums.ends) / 2
    scale = distance_gradient_scale(mid, reference_distance).detach()
    out = {}
    for key, value in field_outputs.items():
        if value is not None and value.requires_grad and value.shape[:-1] == scale.shape[:-1]:
            out[key] = _ScaleGradient.apply(value, scale)
        else:
            out[key] = value
    return out
