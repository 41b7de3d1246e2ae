"""Foreground mask from a top-down DINO render: threshold on the first principal component.

The paper ("3D Object Extraction"): "We produce a foreground mask by thresholding the first principal
component of the top-down rendered DINO embeddings". On a tabletop the first component separates the
table from everything on it, but a principal component's sign is arbitrary, so which side is the
foreground must be decided. The rule used here:

1. Threshold the projection ``p = (f - mean) . c`` (Otsu's method on the valid pixels, or a fixed value
   given in the config, measured on the *oriented* projection).
2. The side holding the majority of the **image border** pixels is the background: a top-down view is
   framed on the workspace, so the table fills the border. If the border is undecided (between
   ``1 - border_majority`` and ``border_majority`` of its pixels on either side, or too few valid border
   pixels), the **larger** side is the background (the table covers most of the view).
3. The component (and threshold) are negated if needed so that foreground is always ``p > threshold``.

The returned :class:`ForegroundProjection` carries the mean, the oriented components and the threshold,
because the flood fill measures DINO distances on the same projection (paper appendix).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Optional, Tuple, Union

import numpy as np
from jaxtyping import Bool, Float

if TYPE_CHECKING:
    import torch

__all__ = ["ForegroundConfig", "ForegroundProjection", "foreground_mask", "otsu_threshold"]


def otsu_threshold(values: Float[np.ndarray, "N"], bins: int = 256) -> float:
    """Otsu's threshold: the histogram split maximising the between-class variance."""
    v = np.asarray(values, dtype=np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return lo
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    centers = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist).astype(np.float64)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centers)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = (w0 * w1 * (mu0 - mu1) ** 2)[:-1]
    best = between >= between.max() * (1 - 1e-12)
    # Empty bins between two classes give a plateau of equal splits: take the middle of the first one.
    i = int(np.argmax(best))
    j = i + int(np.argmin(best[i:])) if not best[i:].all() else len(best)
    return float(0.5 * (edges[i + 1] + edges[j]))


@dataclass
class ForegroundProjection:
    """DINO -> PCA projection fitted on the top-down view, oriented so that foreground is ``> threshold``."""

    mean: Float[np.ndarray, "C"]
    components: Float[np.ndarray, "K C"]
    """Row 0 is the oriented first principal component; rows 1.. the next ones (for ``project``)."""
    threshold: float
    sign_rule: str
    """Which rule fixed the sign: ``"border"`` or ``"largest-region"``."""

    @property
    def component(self) -> Float[np.ndarray, "C"]:
        return self.components[0]

    def first(self, features: Float[np.ndarray, "*B C"]) -> Float[np.ndarray, "*B"]:
        """Projection on the oriented first component (what the mask thresholds)."""
        return np.asarray(features, dtype=np.float32) @ self.components[0] - float(self.mean @ self.components[0])

    def project(self, features: Union[Float[np.ndarray, "N C"], torch.Tensor], num_components: Optional[int] = None):
        """(N, C) -> (N, K) centred projection on the first ``num_components`` components (all by default).

        This is the flood fill's feature map: with K = 1 (the paper) the DINO distance between two points
        is the difference of their first-component projections. Numpy in, numpy out; a torch tensor in,
        a tensor out on its device.
        """
        comps = self.components[: num_components or len(self.components)]
        offset = self.mean @ comps.T  # (f - mean) @ c == f @ c - mean @ c, without an (N, C) temporary
        if type(features).__module__.startswith("torch"):  # a rendered torch tensor: stay on its device
            import torch

            c = torch.as_tensor(comps, device=features.device)
            return features.float() @ c.T - torch.as_tensor(offset, device=features.device)
        return np.asarray(features, dtype=np.float32) @ comps.T - offset

    def mask(self, features: Float[np.ndarray, "*B C"]) -> Bool[np.ndarray, "*B"]:
        return self.first(features) > self.threshold


@dataclass
class ForegroundConfig:
    threshold: Union[Literal["otsu"], float] = "otsu"
    """Otsu on the projection, or a fixed value of the oriented first-component projection."""
    num_components: int = 1
    """Components kept in the returned projection (the paper's flood fill uses the first only)."""
    border_fraction: float = 0.05
    """Width of the border band, as a fraction of the image's shorter side (at least one pixel)."""
    border_majority: float = 0.6
    """The border decides the sign only if at least this fraction of it falls on one side."""
    min_border_pixels: int = 16
    max_fit_pixels: int = 200_000
    """PCA is fitted on at most this many (evenly strided) valid pixels."""


def _pca(x: np.ndarray, k: int) -> Tuple[np.ndarray, np.ndarray]:
    mean = x.mean(axis=0)
    xc = x - mean
    cov = (xc.T @ xc) / max(len(x) - 1, 1)
    vals, vecs = np.linalg.eigh(cov.astype(np.float64))
    order = np.argsort(vals)[::-1][:k]
    return mean.astype(np.float32), vecs[:, order].T.astype(np.float32)


def _border(h: int, w: int, fraction: float) -> np.ndarray:
    b = max(1, int(round(fraction * min(h, w))))
    m = np.zeros((h, w), dtype=bool)
    m[:b], m[-b:], m[:, :b], m[:, -b:] = True, True, True, True
    return m


def foreground_mask(
    features: Float[np.ndarray, "H W C"],
    config: Optional[ForegroundConfig] = None,
    valid: Optional[Bool[np.ndarray, "H W"]] = None,
) -> Tuple[Bool[np.ndarray, "H W"], ForegroundProjection]:
    """Foreground pixels of a top-down DINO render and the projection that produced them.

    ``valid`` marks pixels that hit geometry (e.g. accumulation > 0.5); the others are background and are
    ignored when fitting, thresholding and deciding the sign.
    """
    cfg = config or ForegroundConfig()
    f = np.asarray(features, dtype=np.float32)
    if f.ndim != 3:
        raise ValueError(f"features must be (H, W, C), got {f.shape}")
    h, w, c = f.shape
    valid = np.ones((h, w), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    flat = f.reshape(-1, c)
    vidx = np.flatnonzero(valid.ravel())
    if len(vidx) < 2:
        raise ValueError("the top-down render has fewer than two valid pixels")
    fit = vidx[:: max(1, len(vidx) // cfg.max_fit_pixels)]
    mean, comps = _pca(flat[fit], min(max(1, cfg.num_components), c))
    p = (flat - mean) @ comps[0]

    otsu = otsu_threshold(p[vidx])
    # The sign is decided on Otsu's split (also when a fixed threshold is configured: the threshold is a
    # value of the *oriented* projection, so orientation must come first).
    high = p > otsu
    border = _border(h, w, cfg.border_fraction).ravel() & valid.ravel()
    nb = int(border.sum())
    frac_high_border = float(high[border].mean()) if nb else 0.5
    if nb >= cfg.min_border_pixels and max(frac_high_border, 1 - frac_high_border) >= cfg.border_majority:
        rule, background_is_high = "border", frac_high_border > 0.5
    else:
        rule, background_is_high = "largest-region", float(high[vidx].mean()) > 0.5
    sign = -1.0 if background_is_high else 1.0
    comps = comps * sign
    thr = otsu * sign if cfg.threshold == "otsu" else float(cfg.threshold)
    mask = ((sign * p) > thr) & valid.ravel()
    return mask.reshape(h, w), ForegroundProjection(mean=mean, components=comps, threshold=float(thr), sign_rule=rule)
