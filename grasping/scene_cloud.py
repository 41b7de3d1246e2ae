"""The scene point cloud for grasp planning: depth deprojected from the training views, cleaned, cached.

As ``ns-export pointcloud`` does for a NeRF, but through the :class:`~grasping.scene.GraspScene`
interface (so the ground-truth scene gives the same kind of cloud): render the training cameras
(geometry only), keep the pixels whose depth can be trusted, and clean the union.

Which pixels are trusted, in order (each a generic rule, no scene-specific value):

1. **hit something** (the scene's ``valid``: for a NeRF, accumulated opacity > 0.5) with a **single
   depth**: the ray's weight is concentrated (the 25-75 % quantiles of its weight distribution within
   ``max_depth_spread``; the depth itself is the median of that distribution). A ray through the haze a
   briefly trained NeRF leaves over flat objects and around object bases spreads its weight over
   centimetres and has no single depth (measured on the cpu-fast Tools model: a quarter of its pixels
   land more than 1 cm from every surface, almost all of them rays with a spread above 2 cm; those between 1 and
   2 cm are most of the rest: :data:`grasping.scene.MAX_DEPTH_SPREAD`).
2. **not grazing**: the normal from the depth image's gradients (see below) makes less than
   ``max_view_angle_deg`` with the view ray. Pixels across a depth discontinuity (silhouettes: the
   "flying pixels" between an object and what lies behind it) have such a normal, as have surfaces seen
   edge-on, whose depth is the least accurate.
3. **multi-view consistency**: projected into every other view that sees that spot, a point must lie on
   that view's own depth (within ``consistency_tolerance``) in at least ``min_confirming_views`` of them,
   and in no fewer views than those that see *through* it (their surface lies beyond the point, so the
   point is empty space for them).

then the grasping stage's clean-up (:class:`~grasping.point_cloud.PointCloudConfig`: workspace crop in
metres, statistical and radius outliers, voxel grid).

Each point's **normal** comes from the rendered depth of the view it was seen in: the cross product of
the depth image's horizontal and vertical gradients (central differences of the deprojected points),
oriented towards that view's camera, then averaged per voxel. A depth image is a surface
parametrisation, so its gradients give the tangent plane without the neighbour search that mixes the
two sides of a thin part (a handle, a blade) or a floater into a PCA normal.

**Caching**: the cloud is a product of the trained model. :func:`cached_scene_cloud` writes it beside
the checkpoint (``<run>/scene_cloud.npz``) the first time a query, the grasp viewer or the benchmark
needs it, and every later one loads it (a NeRF's takes minutes on a CPU); the file is keyed by the
checkpoint (path, size, modification time) and these settings, and rebuilt when either changes. It is
built on first use by the grasping stage rather than at the end of ``ns-train`` because it is defined
in the grasping stage's terms (world metres, the workspace box, the clean-up the planner expects) and
the ground-truth scene builds it the same way; ``lerftogo_method`` imports nothing of ``grasping``.
"""

from __future__ import annotations

import dataclasses
import math
import io
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Tuple, Union

import numpy as np
from jaxtyping import Bool, Float
from rich.console import Console

from grasping.point_cloud import PointCloudConfig, crop_box, radius_outlier_removal, statistical_outlier_removal, voxel_downsample
from grasping.scene import MAX_DEPTH_SPREAD, GraspScene, SceneView, VirtualCamera
from grasping.view_normals import view_normals
from robot.files import file_digest, write_atomic

__all__ = ["SceneCloud", "SceneCloudConfig", "cached_scene_cloud", "cloud_from_views", "consistent_points",
           "render_cloud_views", "scene_point_cloud"]

CACHE_FILE = "scene_cloud.npz"
CACHE_FORMAT = 2
"""Bumped when the cloud's construction changes, so older caches are rebuilt."""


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
    max_depth_spread: float = MAX_DEPTH_SPREAD
    """Metres: a ray whose 25-75 % weight quantiles lie farther apart has no single depth (NeRF scenes; see
    :data:`grasping.scene.MAX_DEPTH_SPREAD`): twice ``consistency_tolerance``, so a kept median depth is within the
    tolerance of the middle half of its weight."""
    max_view_angle_deg: float = 80.0
    """Pixels whose depth-gradient normal is farther than this from facing the camera are dropped."""
    consistency_tolerance: float = MAX_DEPTH_SPREAD / 2
    """Metres: a point confirms (or is seen through by) another view when it lies within this of (or this
    far in front of) that view's depth."""
    min_confirming_views: int = 1
    """Other views that must confirm a point (0 turns the multi-view check off)."""
    cleanup: PointCloudConfig = field(default_factory=PointCloudConfig)
    use_scene_workspace: bool = True
    """Crop to the scene's own workspace box (the table and what stands on it) instead of ``cleanup``'s."""


@dataclass
class SceneCloud:
    points: Float[np.ndarray, "N 3"]
    colors: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    """Unit normals from the depth of the view each point came from, facing that view."""

    def __len__(self) -> int:
        return len(self.points)


# -- per view --------------------------------------------------------------------------------------
def _view_angle_ok(view: SceneView, normals: np.ndarray, has: np.ndarray, max_angle_deg: float) -> np.ndarray:
    to_camera = view.camera.position - view.points
    dist = np.maximum(np.linalg.norm(to_camera, axis=-1), 1e-12)
    cos = np.einsum("hwc,hwc->hw", normals, to_camera) / dist
    return has & (cos >= np.cos(np.radians(max_angle_deg)))


# -- across views ----------------------------------------------------------------------------------
def _project(points: np.ndarray, cam: VirtualCamera) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v) pixel indices (the pixel each point falls in: its continuous coordinate floored) and camera z of
    world points in ``cam``; indices are garbage where ``z <= 0``, which the caller masks."""
    uv, z = cam.project_world(points)
    with np.errstate(invalid="ignore"):  # inf/nan behind the camera
        u = np.floor(uv[:, 0]).astype(np.int64, copy=False)
        v = np.floor(uv[:, 1]).astype(np.int64, copy=False)
    return u, v, z


def consistent_points(points: Float[np.ndarray, "N 3"], source_view: np.ndarray, views: List[SceneView],
                      tolerance: float, min_confirming: int) -> Bool[np.ndarray, "N"]:
    """Keep mask: each point (seen in ``views[source_view[i]]``) lies on the depth of at least
    ``min_confirming`` other views that see its spot, and of no fewer than the views that see past it."""
    n = len(points)
    confirm = np.zeros(n, np.int32)
    contradict = np.zeros(n, np.int32)
    for j, view in enumerate(views):
        cam = view.camera
        u, v, z = _project(points, cam)
        inside = (z > 1e-6) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (source_view != j)
        idx = np.flatnonzero(inside)
        if len(idx) == 0:
            continue
        d = view.depth[v[idx], u[idx]]
        seen = view.valid[v[idx], u[idx]] & (d > 0)
        idx, d = idx[seen], d[seen]
        gap = z[idx] - d  # > 0: behind the view's surface (occluded from it, no evidence)
        confirm[idx[np.abs(gap) <= tolerance]] += 1
        contradict[idx[gap < -tolerance]] += 1
    return (confirm >= min_confirming) & (confirm >= contradict)


# -- the cloud -------------------------------------------------------------------------------------
def render_cloud_views(scene: GraspScene, config: Optional[SceneCloudConfig] = None, progress=None) -> List[SceneView]:
    """The views a cloud is made from (geometry only): the training cameras, sized by ``config``."""
    cfg = config or SceneCloudConfig()
    cams = scene.training_cameras()
    if not cams:
        raise ValueError(f"scene {scene.name!r} has no training cameras to build a point cloud from")
    if cfg.max_views and len(cams) > cfg.max_views:
        cams = [cams[i] for i in np.linspace(0, len(cams) - 1, cfg.max_views).round().astype(int)]
    views = []
    for i, cam in enumerate(cams):
        budget = min(cfg.pixels_per_view, cfg.total_pixels / len(cams))
        factor = cfg.resolution_scale if cfg.resolution_scale is not None else min(1.0, (budget / (cam.width * cam.height)) ** 0.5)
        views.append(scene.render(cam.scaled(factor), with_dino=False))
        if progress is not None:
            progress(i + 1, len(cams))
    return views


def scene_point_cloud(scene: GraspScene, config: Optional[SceneCloudConfig] = None, progress=None) -> SceneCloud:
    """World-frame cloud of the scene with colours and depth normals. ``progress(i, n)`` is called per view."""
    cfg = config or SceneCloudConfig()
    return cloud_from_views(scene, render_cloud_views(scene, cfg, progress), cfg)


class EmptySceneCloudError(ValueError):
    """The rendered views leave no point in the workspace: there is nothing of the scene to grasp."""


def cloud_from_views(scene: GraspScene, views: List[SceneView], config: Optional[SceneCloudConfig] = None) -> SceneCloud:
    """The cleaned cloud of rendered ``views`` (the module docstring's rules, in order)."""
    cfg = config or SceneCloudConfig()
    trusted: List[np.ndarray] = []
    normals: List[np.ndarray] = []
    for view in views:
        # every neighbour counts (no discontinuity test): the grazing rule below drops silhouette pixels
        nrm, has = view_normals(view, max_slope=math.inf)
        ok = _view_angle_ok(view, nrm, has, cfg.max_view_angle_deg)
        spread = getattr(view, "depth_spread", None)
        if spread is not None:
            ok &= spread <= cfg.max_depth_spread
        trusted.append(ok)
        normals.append(nrm)
        # a view's depth is only evidence where it is trusted: the consistency check reads ``valid``
    checked = [dataclasses.replace(v, valid=m) for v, m in zip(views, trusted)]
    pts = np.concatenate([v.points[m] for v, m in zip(views, trusted)])
    cols = np.concatenate([v.rgb[m] for v, m in zip(views, trusted)])
    nrms = np.concatenate([n[m] for n, m in zip(normals, trusted)])
    source = np.concatenate([np.full(int(m.sum()), i) for i, m in enumerate(trusted)])
    if cfg.min_confirming_views > 0 and len(views) > 1:
        keep = consistent_points(pts, source, checked, cfg.consistency_tolerance, cfg.min_confirming_views)
        pts, cols, nrms = pts[keep], cols[keep], nrms[keep]
    cleanup = cfg.cleanup
    if cfg.use_scene_workspace:
        lo, hi = scene.workspace()
        cleanup = replace(cleanup, workspace_lower=tuple(map(float, lo)), workspace_upper=tuple(map(float, hi)))
    p, c, n = _clean(pts, cols, nrms, cleanup)
    if len(p) == 0:
        raise EmptySceneCloudError(f"scene {scene.name!r}: no points inside the workspace box {cleanup.workspace_lower}.."
                                   f"{cleanup.workspace_upper}{_in_front_of_the_cameras(views)}")
    return SceneCloud(p, c.astype(np.float32), n)


def _in_front_of_the_cameras(views: List[SceneView]) -> str:
    """Why a cloud can be empty, where the views say so: each view's surfaces lie nearer its camera than the next
    camera stands (a trained model whose density sits at its cameras: a collapsed training)."""
    cams = np.array([v.camera.position for v in views])
    if len(cams) < 2:
        return ""
    ratios, seen = [], []
    for i, v in enumerate(views):
        if not v.valid.any():
            continue
        gap = np.delete(np.linalg.norm(cams - cams[i], axis=1), i).min()
        d = float(np.median(np.linalg.norm(v.points[v.valid] - v.camera.position, axis=-1)))
        if gap > 0:
            ratios.append(d / gap)
            seen.append(d)
    if not ratios or np.median(ratios) >= 1.0:
        return ""
    return (f": every view's surfaces lie nearer its camera than the next camera stands (median {np.median(seen):.4f} m), "
            f"so the model's density sits at its cameras (a collapsed training); retrain it")


def _clean(points: np.ndarray, colors: np.ndarray, normals: np.ndarray, cfg: PointCloudConfig):
    """:class:`PointCloudConfig`'s crop, outlier filters and voxel grid, carrying the given normals."""
    keep = crop_box(points, cfg.workspace_lower, cfg.workspace_upper)
    p, c, n = points[keep], colors[keep], normals[keep]
    for mask_fn in (
        (lambda q: statistical_outlier_removal(q, cfg.sor_k, cfg.sor_std_ratio)) if cfg.sor_k > 0 else None,
        (lambda q: radius_outlier_removal(q, cfg.radius, cfg.radius_min_neighbors)) if cfg.radius_min_neighbors > 0 else None,
    ):
        if mask_fn is not None and len(p):
            m = mask_fn(p)
            p, c, n = p[m], c[m], n[m]
    if cfg.voxel_size > 0 and len(p):
        p, c, n = voxel_downsample(p, cfg.voxel_size, c, n)
    return p, c, n


# -- cache -----------------------------------------------------------------------------------------
def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


CloudSource = Union[Path, Sequence[Path]]
"""What a scene's cloud is made from: one file (a checkpoint) or several (a capture's cameras, manifest and meshes)."""


def _sources(source: CloudSource) -> List[Path]:
    return [Path(source)] if isinstance(source, (str, Path)) else [Path(s) for s in source]


def cloud_stamp(source: CloudSource, config: SceneCloudConfig, render: Optional[dict] = None) -> str:
    """What a cached cloud was made from: the source file's content (not its path: a moved or copied run keeps its
    cloud), the settings and the scene's own render settings (``render``: a NeRF's samples per ray, its opacity
    threshold)."""
    stamp = {"format": CACHE_FORMAT, "source_sha256": [file_digest(p) for p in _sources(source)], "config": _jsonable(config)}
    if render is not None:
        stamp["render"] = _jsonable(render)
    return json.dumps(stamp, sort_keys=True)


def _read(cache: Path, stamp: str) -> Optional[SceneCloud]:
    try:
        with np.load(cache, allow_pickle=False) as z:
            if str(z["stamp"]) != stamp:
                return None
            return SceneCloud(z["points"], z["colors"], z["normals"])
    except (OSError, KeyError, ValueError):
        return None


def write_npz_atomic(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez`` through :func:`robot.files.write_atomic` (a reader never sees half a file), into an existing
    folder only: a cache whose folder is gone is not kept, rather than a folder made for it."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue(), make_parents=False)


def _write(cache: Path, cloud: SceneCloud, stamp: str) -> None:
    write_npz_atomic(cache, points=cloud.points, colors=cloud.colors, normals=cloud.normals, stamp=np.array(stamp))


def cached_scene_cloud(scene: GraspScene, config: Optional[SceneCloudConfig] = None, cache: Optional[Path] = None,
                       source: Optional[CloudSource] = None, progress: Optional[Callable[[int, int], None]] = None,
                       console: Optional[Console] = None) -> Tuple[SceneCloud, bool]:
    """The scene cloud and whether it was loaded: read from ``cache`` when it was built from ``source`` (its
    content) with the same settings, else built and written there (atomically).

    ``cache``/``source`` default to the scene's own (``scene.cloud_cache_path`` / ``scene.cloud_source_path``:
    a trained model's run folder and checkpoint, a capture's ground truth and the files it is made from); a scene
    without them is built every time. An unwritable
    cache folder only costs the rebuild next time (a warning on ``console``).
    """
    cfg = config or SceneCloudConfig()
    cache = cache if cache is not None else getattr(scene, "cloud_cache_path", None)
    source = source if source is not None else getattr(scene, "cloud_source_path", None)
    stamp = cloud_stamp(source, cfg, getattr(scene, "render_settings", None)) \
        if cache is not None and source is not None and all(p.is_file() for p in _sources(source)) else None
    if stamp is not None and Path(cache).is_file():
        cloud = _read(Path(cache), stamp)
        if cloud is not None:
            return cloud, True
    cloud = scene_point_cloud(scene, cfg, progress=progress)
    if stamp is not None:
        try:
            _write(Path(cache), cloud, stamp)
        except OSError as err:
            if console is not None:
                console.print(f"[yellow]scene cloud not cached ({err}); it is rebuilt next time[/yellow]")
    return cloud, False
