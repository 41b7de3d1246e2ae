"""Blur rejection by the variance of the image Laplacian (paper: "We discard blurry images by
analyzing the variance of the image Laplacian").

A sharp image has strong second derivatives at edges; motion blur smears them, so the variance of the
Laplacian drops. The absolute value depends on scene texture and resolution, so besides an absolute
threshold we offer one relative to the capture's median, which needs no tuning per scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import numpy as np
from jaxtyping import Float, UInt8
from scipy import ndimage


def laplacian_variance(image: UInt8[np.ndarray, "H W *C"] | Float[np.ndarray, "H W *C"]) -> float:
    """Variance of the 4-neighbour Laplacian of the grey image, on a 0–255 intensity scale."""
    img = np.asarray(image)
    grey = img.astype(np.float64)
    if img.dtype != np.uint8:
        grey = grey * 255.0
    if grey.ndim == 3:
        grey = grey[..., :3] @ np.array([0.299, 0.587, 0.114])
    if grey.ndim != 2:
        raise ValueError(f"expected an HxW or HxWxC image, got shape {img.shape}")
    return float(ndimage.laplace(grey, mode="reflect")[1:-1, 1:-1].var())


@dataclass
class BlurReport:
    """Which frames were kept, with each frame's sharpness score."""

    scores: List[float]
    kept: List[int]
    rejected: List[int]
    threshold: float

    def summary(self) -> str:
        if not self.rejected:
            return f"blur filter: kept all {len(self.kept)} frames (threshold {self.threshold:.1f})"
        return (
            f"blur filter: rejected {len(self.rejected)} of {len(self.scores)} frames "
            f"(threshold {self.threshold:.1f}): {', '.join(str(i) for i in self.rejected)}"
        )


@dataclass
class BlurFilterConfig:
    """Reject frames whose Laplacian variance is below a threshold."""

    _target: type = field(default_factory=lambda: BlurFilter)
    min_variance: Optional[float] = None
    """Absolute threshold (0–255 intensity units). If None, use ``relative_threshold``."""
    relative_threshold: float = 0.35
    """Reject frames scoring below this fraction of the capture's median. On the simulated scenes sharp
    frames score >= 0.42 x median and shaken ones <= 0.28 x median, hence 0.35."""
    enabled: bool = True

    def setup(self) -> "BlurFilter":
        return self._target(self)


class BlurFilter:
    def __init__(self, config: BlurFilterConfig) -> None:
        if config.min_variance is None and not (0.0 <= config.relative_threshold <= 1.0):
            raise ValueError("relative_threshold must be in [0, 1]")
        self.config = config

    def threshold_for(self, scores: Sequence[float]) -> float:
        if self.config.min_variance is not None:
            return float(self.config.min_variance)
        return float(self.config.relative_threshold * np.median(scores)) if len(scores) else 0.0

    def __call__(self, images: Sequence[np.ndarray]) -> BlurReport:
        scores = [laplacian_variance(im) for im in images]
        return self.filter_scores(scores)

    def filter_scores(self, scores: Sequence[float]) -> BlurReport:
        scores = list(map(float, scores))
        if not self.config.enabled:
            return BlurReport(scores, list(range(len(scores))), [], 0.0)
        threshold = self.threshold_for(scores)
        kept = [i for i, s in enumerate(scores) if s >= threshold]
        rejected = [i for i, s in enumerate(scores) if s < threshold]
        return BlurReport(scores, kept, rejected, threshold)
