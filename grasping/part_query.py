"""Conditional part query: a part phrase's relevancy over one object's points (paper: "the part query is
conditioned on the object").

The scale search considers the object's points only, so the chosen scale is the one at which the part
stands out *on this object*, not wherever else in the scene the phrase fits best; the relevancy is then
normalised over the object (min -> 0, max -> 1), a distribution over the object's geometry that the
grasp ranking reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from jaxtyping import Float

from grasping.scene import GraspScene

__all__ = ["PartRelevancy", "conditional_part_query"]


@dataclass
class PartRelevancy:
    phrase: str
    relevancy: Float[np.ndarray, "M"]
    """Normalised to [0, 1] over the object's points."""
    raw: Float[np.ndarray, "M"]
    """LERF relevancy at the chosen scale, before normalisation."""
    scale: float
    activation: float


def conditional_part_query(scene: GraspScene, object_points: Float[np.ndarray, "M 3"], phrase: str,
                           scales: Optional[Sequence[float]] = None) -> PartRelevancy:
    if not phrase or not phrase.strip():
        raise ValueError("the part phrase is empty")
    pts = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("the object has no points to query a part on")
    res = scene.relevancy_at(pts, phrase, mask=None, scales=scales)
    raw = np.asarray(res.relevancy, dtype=np.float64)
    lo, hi = float(raw.min()), float(raw.max())
    norm = (raw - lo) / (hi - lo) if hi > lo else np.zeros_like(raw)
    return PartRelevancy(phrase=phrase, relevancy=norm, raw=raw, scale=res.scale, activation=res.activation)
