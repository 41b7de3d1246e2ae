"""Point-cloud clean-up for grasping: outliers, voxel grid, workspace crop, normals (metres, numpy).

NeRF point clouds (depth deprojected from the training views) carry floaters and uneven density, so
before grasping they are cropped to the robot's workspace, cleaned of statistical/radius outliers,
voxel-downsampled to an even spacing (the antipodal sampler's ray radius and the flood fill's radius
assume one) and given normals. Everything takes and returns plain arrays; filters return boolean
*keep masks* so callers can apply them to any per-point attribute (colors, DINO features, relevancy).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Bool, Float
from scipy.spatial import cKDTree

__all__ = [
    "PointCloudConfig",
    "clean_point_cloud",
    "crop_box",
    "estimate_normals",
    "orient_normals",
    "radius_outlier_removal",
    "statistical_outlier_removal",
    "voxel_downsample",
]

Points = Float[np.ndarray, "N 3"]


def crop_box(points: Points, lower: Sequence[float], upper: Sequence[float]) -> Bool[np.ndarray, "N"]:
    """Keep mask of the points inside the axis-aligned box [lower, upper] (world metres, inclusive)."""
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    return np.all((points >= lo) & (points <= hi), axis=1)


def statistical_outlier_removal(points: Points, k: int = 20, std_ratio: float = 2.0) -> Bool[np.ndarray, "N"]:
    """Keep mask: a point's mean distance to its ``k`` nearest neighbours must not exceed the cloud's
    mean of that statistic by more than ``std_ratio`` standard deviations (PCL/open3d's rule)."""
    n = len(points)
    if n <= k:
        return np.ones(n, dtype=bool)
    d, _ = cKDTree(points).query(points, k=k + 1, workers=-1)
    mean_d = d[:, 1:].mean(axis=1)  # column 0 is the point itself
    return mean_d <= mean_d.mean() + std_ratio * mean_d.std()


def radius_outlier_removal(points: Points, radius: float = 0.01, min_neighbors: int = 5) -> Bool[np.ndarray, "N"]:
    """Keep mask: at least ``min_neighbors`` other points within ``radius`` metres.

    Asked as "is the ``min_neighbors``-th nearest other point within ``radius``" (one k-NN query) rather than by
    counting every point within ``radius``: the same answer, but a dense cloud (a NeRF's or a 62-view capture's,
    thousands of points per centimetre ball) no longer costs a count of all of them (7.3 s -> 1.1 s on the 62-view
    Tools ground-truth cloud).
    """
    if len(points) == 0:
        return np.ones(0, dtype=bool)
    if min_neighbors <= 0:
        return np.ones(len(points), dtype=bool)
    d, _ = cKDTree(points).query(points, k=[min_neighbors + 1], workers=-1)  # the point itself comes first
    return d[:, 0] <= radius


def voxel_downsample(
    points: Points,
    voxel_size: float,
    colors: Optional[Float[np.ndarray, "N 3"]] = None,
    normals: Optional[Float[np.ndarray, "N 3"]] = None,
) -> Tuple[Points, Optional[np.ndarray], Optional[np.ndarray]]:
    """One point per occupied voxel: the mean position, mean colour and renormalised mean normal."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if len(points) == 0:
        return points.copy(), None if colors is None else colors.copy(), None if normals is None else normals.copy()
    keys = np.floor((points - points.min(axis=0)) / voxel_size).astype(np.int64)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)

    def mean(values: np.ndarray) -> np.ndarray:
        out = np.zeros((len(counts), values.shape[1]), dtype=np.float64)
        np.add.at(out, inverse, values)
        return out / counts[:, None]

    p = mean(points)
    c = None if colors is None else mean(colors).astype(np.asarray(colors).dtype, copy=False)
    nrm = None
    if normals is not None:
        nrm = mean(normals)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return p, c, nrm


def orient_normals(
    points: Points,
    normals: Float[np.ndarray, "N 3"],
    viewpoint: Optional[Float[np.ndarray, "*N 3"]] = None,
    up: Optional[Float[np.ndarray, "3"]] = None,
    center: Optional[Float[np.ndarray, "3"]] = None,
) -> Float[np.ndarray, "N 3"]:
    """Flip normals to face ``viewpoint`` (one point, or one per point: the camera each point was
    deprojected from -- the right choice for NeRF clouds), else along ``up``, else away from ``center``."""
    if viewpoint is not None:
        ref = np.broadcast_to(np.asarray(viewpoint, dtype=np.float64), points.shape) - points
    elif up is not None:
        ref = np.broadcast_to(np.asarray(up, dtype=np.float64), points.shape)
    elif center is not None:
        ref = points - np.asarray(center, dtype=np.float64)
    else:
        return normals
    flip = np.einsum("ij,ij->i", normals, ref) < 0
    out = normals.copy()
    out[flip] *= -1
    return out


def estimate_normals(
    points: Points,
    k: int = 20,
    radius: Optional[float] = None,
    viewpoint: Optional[Float[np.ndarray, "*N 3"]] = None,
    up: Optional[Float[np.ndarray, "3"]] = None,
    center: Optional[Float[np.ndarray, "3"]] = None,
) -> Float[np.ndarray, "N 3"]:
    """PCA normals (smallest-eigenvalue direction of the k-neighbour covariance, optionally only the
    neighbours within ``radius``), oriented as :func:`orient_normals`. Vectorised: one batched eigh."""
    n = len(points)
    if n == 0:
        return np.zeros((0, 3))
    k = min(k, n)
    d, idx = cKDTree(points).query(points, k=k, workers=-1)
    d, idx = d.reshape(n, k), idx.reshape(n, k)
    nb = points[idx]  # (N, k, 3)
    w = np.ones((n, k)) if radius is None else (d <= radius).astype(np.float64)
    w[:, 0] = 1.0
    wsum = w.sum(axis=1, keepdims=True)
    mu = np.einsum("nk,nkc->nc", w, nb) / wsum
    diff = nb - mu[:, None, :]
    cov = np.einsum("nk,nki,nkj->nij", w, diff, diff) / wsum[:, :, None]
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return orient_normals(points, normals, viewpoint=viewpoint, up=up, center=center)


@dataclass
class PointCloudConfig:
    """The grasping stage's clean-up, in order: crop, statistical, radius, voxel grid, normals."""

    workspace_lower: Tuple[float, float, float] = (-0.5, -0.5, -0.02)
    """World box (metres) kept for grasping; the table top is z = 0, a little below is kept for the table."""
    workspace_upper: Tuple[float, float, float] = (0.5, 0.5, 0.5)
    sor_k: int = 20
    sor_std_ratio: float = 2.0
    """Statistical outlier removal; ``sor_k = 0`` skips it."""
    radius: float = 0.01
    radius_min_neighbors: int = 3
    """Radius outlier removal; ``radius_min_neighbors = 0`` skips it."""
    voxel_size: float = 0.003
    """Target spacing (metres); 0 skips downsampling."""
    normals_k: int = 20
    normal_orientation: Literal["viewpoint", "up", "keep"] = "viewpoint"
    """Orient estimated normals towards the per-point viewpoints when given, else up (+z)."""
    up: Tuple[float, float, float] = (0.0, 0.0, 1.0)


def clean_point_cloud(
    points: Points,
    colors: Optional[Float[np.ndarray, "N 3"]] = None,
    config: Optional[PointCloudConfig] = None,
    viewpoints: Optional[Float[np.ndarray, "N 3"]] = None,
) -> Tuple[Points, Optional[np.ndarray], Float[np.ndarray, "M 3"]]:
    """Crop, remove outliers, downsample and estimate normals: (points, colors, normals)."""
    cfg = config or PointCloudConfig()
    keep = crop_box(points, cfg.workspace_lower, cfg.workspace_upper)
    p = points[keep]
    c = None if colors is None else colors[keep]
    v = None if viewpoints is None else np.asarray(viewpoints)[keep]
    for mask_fn in (
        (lambda q: statistical_outlier_removal(q, cfg.sor_k, cfg.sor_std_ratio)) if cfg.sor_k > 0 else None,
        (lambda q: radius_outlier_removal(q, cfg.radius, cfg.radius_min_neighbors)) if cfg.radius_min_neighbors > 0 else None,
    ):
        if mask_fn is not None and len(p):
            m = mask_fn(p)
            p, c, v = p[m], None if c is None else c[m], None if v is None else v[m]
    # Normals before the voxel grid, so each can be oriented to the view its point came from.
    if cfg.normal_orientation == "viewpoint" and v is not None:
        nrm = estimate_normals(p, k=cfg.normals_k, viewpoint=v)
    elif cfg.normal_orientation == "keep":
        nrm = estimate_normals(p, k=cfg.normals_k)
    else:
        nrm = estimate_normals(p, k=cfg.normals_k, up=np.asarray(cfg.up))
    if cfg.voxel_size > 0 and len(p):
        p, c, nrm = voxel_downsample(p, cfg.voxel_size, c, nrm)
    return p, c, nrm
