"""The scene point cloud for grasp planning: depth deprojected from the training views.

As ``ns-export pointcloud`` does for a NeRF, but through the :class:`~grasping.scene.GraspScene`
interface (so the ground-truth scene gives the same kind of cloud): render a subset of the training
cameras, keep pixels that hit geometry, and clean the union (workspace crop in metres, outlier
rejection, voxel grid, normals oriented towards the view each point came from).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np
from jaxtyping import Float

from grasping.point_cloud import PointCloudConfig, clean_point_cloud
from grasping.scene import GraspScene

__all__ = ["SceneCloud", "SceneCloudConfig", "scene_point_cloud"]


@dataclass
class SceneCloudConfig:
    max_views: int = 0
    """Training views rendered (evenly spaced over the capture); 0 = all: back faces seen by few views (a
    mug handle turned away from the robot) need every view for an antipodal pair."""
    resolution_scale: Optional[float] = None
    """Render each view at this fraction of its resolution; None: ``pixels_per_view`` decides."""
    pixels_per_view: int = 15_000
    """Views larger than this are rendered downscaled to about this many pixels (smaller ones as they are),
    so a NeRF cloud costs the same whatever the capture resolution..."""
    total_pixels: int = 1_000_000
    """...and to at most this many pixels over all views together (rays are what a NeRF render costs: about
    8 minutes for 1M rays of the 600-step CPU model on 2 cores; lower ``max_views`` on a CPU)."""
    cleanup: PointCloudConfig = field(default_factory=PointCloudConfig)
    use_scene_workspace: bool = True
    """Crop to the scene's own workspace box (the table and what stands on it) instead of ``cleanup``'s."""


@dataclass
class SceneCloud:
    points: Float[np.ndarray, "N 3"]
    colors: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]

    def __len__(self) -> int:
        return len(self.points)


def scene_point_cloud(scene: GraspScene, config: Optional[SceneCloudConfig] = None, progress=None) -> SceneCloud:
    """World-frame cloud of the scene with colours and normals. ``progress(i, n)`` is called per view."""
    cfg = config or SceneCloudConfig()
    cams = scene.training_cameras()
    if not cams:
        raise ValueError(f"scene {scene.name!r} has no training cameras to build a point cloud from")
    if cfg.max_views and len(cams) > cfg.max_views:
        cams = [cams[i] for i in np.linspace(0, len(cams) - 1, cfg.max_views).round().astype(int)]
    pts, cols, views = [], [], []
    for i, cam in enumerate(cams):
        budget = min(cfg.pixels_per_view, cfg.total_pixels / len(cams))
        factor = cfg.resolution_scale if cfg.resolution_scale is not None else min(1.0, (budget / (cam.width * cam.height)) ** 0.5)
        view = scene.render(cam.scaled(factor), with_dino=False)
        m = view.valid
        pts.append(view.points[m])
        cols.append(view.rgb[m])
        views.append(np.broadcast_to(cam.position, (int(m.sum()), 3)))
        if progress is not None:
            progress(i + 1, len(cams))
    points, colors, viewpoints = np.concatenate(pts), np.concatenate(cols), np.concatenate(views)
    cleanup = cfg.cleanup
    if cfg.use_scene_workspace:
        lo, hi = scene.workspace()
        cleanup = replace(cleanup, workspace_lower=tuple(map(float, lo)), workspace_upper=tuple(map(float, hi)))
    p, c, n = clean_point_cloud(points, colors, cleanup, viewpoints=viewpoints)
    if len(p) == 0:
        raise ValueError(f"scene {scene.name!r}: no points inside the workspace box {cleanup.workspace_lower}..{cleanup.workspace_upper}")
    return SceneCloud(p, np.zeros_like(p) if c is None else c, n)
