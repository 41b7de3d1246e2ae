"""3D object extraction: from an object phrase to the object's 3D points (paper: "3D Object Extraction").

1. Render a top-down view; the foreground is a threshold on the first principal component of its DINO
   features, oriented so that the table is background (:func:`grasping.foreground.foreground_mask`).
2. Query the object phrase at the surface points of the foreground pixels (so the scale search sees the
   foreground only); the most relevant one is the 3D seed point.
3. Render an object-centric point cloud from ``orbit_views`` cameras spaced over +-``orbit_half_span_deg``
   about the vertical axis through the seed (colour, depth and DINO per point).
4. Flood-fill from the seed over that cloud, adding neighbours within ``flood_fill.radius`` whose
   DINO, projected on the top-down view's first ``fill_components`` principal components, is close to
   the seed's.

All distances are metres in the world frame. When the phrase is not relevant anywhere (best activation
below ``min_relevancy``) extraction fails with :class:`ObjectNotFoundError`. Several instances (separate
foreground regions whose best relevancy is within ``instance_margin`` of the best) can all be returned
(``all_instances``); by default only the best one is (the paper's stated behaviour).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy import ndimage

from grasping.flood_fill import FloodFillConfig
from grasping.foreground import ForegroundConfig, ForegroundProjection, foreground_mask
from grasping.planner import look_at_opencv
from grasping.point_cloud import voxel_downsample
from grasping.scene import GraspScene, PointRelevancy, SceneView, VirtualCamera

__all__ = ["ExtractedObject", "ObjectExtractionConfig", "ObjectNotFoundError", "extract_objects", "orbit_cameras",
           "top_down_camera"]


class ObjectNotFoundError(RuntimeError):
    """The object phrase is not relevant enough anywhere in the scene's foreground."""


@dataclass
class ObjectExtractionConfig:
    top_down_height: float = 0.45
    """Camera height (m) above the workspace centre for the top-down view: the capture's radius, so the NeRF
    is rendered from a distance it was trained at (from 0.65 m a 600-step model shows the unobserved floor
    around the table and the DINO foreground breaks down)."""
    top_down_size: Tuple[int, int] = (160, 120)
    """(width, height) in pixels."""
    top_down_fov_deg: float = 60.0
    """Vertical field of view of the top-down camera."""
    foreground: ForegroundConfig = field(default_factory=lambda: ForegroundConfig(num_components=3))
    fill_components: int = 3
    """Principal components of the top-down DINO the flood fill compares. The paper uses the first only;
    on the simulated Kitchen scene one component put a dust brush's bristles level with the table (the
    fill from a bristle seed took the table top), three keep them apart."""
    min_relevancy: Optional[float] = None
    """Below this best foreground relevancy the object counts as absent; None: the scene's
    ``relevancy_floor`` (it depends on the features)."""
    instance_margin: float = 0.02
    """Other foreground regions whose best relevancy is within this of the best one are further instances."""
    all_instances: bool = False
    """Return every instance (best first) instead of only the best."""
    max_instances: int = 5
    orbit_views: int = 6
    orbit_half_span_deg: float = 90.0
    orbit_center_azimuth_deg: float = 180.0
    """Azimuth (about world z, from +x) the orbit is centred on: 180 = the robot's side of the table (-x)."""
    orbit_elevation_deg: float = 50.0
    orbit_radius: float = 0.32
    orbit_size: Tuple[int, int] = (128, 96)
    orbit_fov_deg: float = 55.0
    object_crop_radius: float = 0.18
    """Only orbit points within this distance (m) of the seed are kept for the fill."""
    voxel_size: float = 0.002
    scales: Optional[Tuple[float, ...]] = None
    """Scales (m) the object query searches (None: the scene's own grid)."""
    flood_fill: FloodFillConfig = field(default_factory=FloodFillConfig)


@dataclass
class ExtractedObject:
    """One object instance: its 3D points and how they were found."""

    phrase: str
    points: Float[np.ndarray, "M 3"]
    colors: Float[np.ndarray, "M 3"]
    dino: Float[np.ndarray, "M C"]
    seed: Float[np.ndarray, "3"]
    seed_relevancy: float
    scale: float
    """Scale (m) the object query chose on the foreground."""
    instance_rank: int
    cloud_points: Float[np.ndarray, "K 3"]
    """The whole object-centric cloud the fill ran on (the object is ``cloud_points[mask]``)."""
    cloud_colors: Float[np.ndarray, "K 3"]
    mask: Bool[np.ndarray, "K"]
    top_down: SceneView
    foreground: Bool[np.ndarray, "H W"]
    object_relevancy: Float[np.ndarray, "H W"]
    """The object phrase's relevancy on the top-down view at the chosen scale."""
    projection: ForegroundProjection
    timings: Dict[str, float] = field(default_factory=dict)


def top_down_camera(scene: GraspScene, config: ObjectExtractionConfig) -> VirtualCamera:
    lo, hi = scene.workspace()
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(lo[2], 0.0)])
    eye = centre + np.array([0.0, 0.0, config.top_down_height])
    w, h = config.top_down_size
    # image x along world +x, image y along world -y (a plan view with the robot on the left)
    return VirtualCamera.from_fov(look_at_opencv(eye, centre, up=(0.0, 1.0, 0.0)), w, h, config.top_down_fov_deg)


def orbit_cameras(seed: Float[np.ndarray, "3"], config: ObjectExtractionConfig) -> List[VirtualCamera]:
    """``orbit_views`` cameras over +-half span about the vertical through ``seed``, looking at it."""
    n = config.orbit_views
    offsets = np.linspace(-config.orbit_half_span_deg, config.orbit_half_span_deg, n) if n > 1 else np.zeros(1)
    el = math.radians(config.orbit_elevation_deg)
    w, h = config.orbit_size
    cams = []
    for off in offsets:
        az = math.radians(config.orbit_center_azimuth_deg + off)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(VirtualCamera.from_fov(look_at_opencv(seed + config.orbit_radius * d, seed), w, h, config.orbit_fov_deg))
    return cams


def _instance_seeds(relevancy: np.ndarray, fg: np.ndarray, config: ObjectExtractionConfig) -> List[Tuple[int, float]]:
    """(flat pixel index, relevancy) of the best pixel of each foreground region, best first, within the margin."""
    regions, n = ndimage.label(fg)
    flat_rel, flat_reg = relevancy.ravel(), regions.ravel()
    seeds = []
    for r in range(1, n + 1):
        idx = np.flatnonzero(flat_reg == r)
        j = idx[int(np.argmax(flat_rel[idx]))]
        seeds.append((int(j), float(flat_rel[j])))
    seeds.sort(key=lambda s: -s[1])
    if not seeds:
        return []
    best = seeds[0][1]
    keep = [s for s in seeds if s[1] >= best - config.instance_margin] if config.all_instances else seeds[:1]
    return keep[: config.max_instances]


def _seed_dino(dino: np.ndarray, fg: np.ndarray, pix: int) -> np.ndarray:
    """Median DINO of the foreground pixels in the 3x3 window around flat pixel ``pix``."""
    h, w = fg.shape
    y, x = divmod(int(pix), w)
    ys, xs = slice(max(0, y - 1), min(h, y + 2)), slice(max(0, x - 1), min(w, x + 2))
    win = dino[ys, xs][fg[ys, xs]]
    return np.median(win, axis=0)[None] if len(win) else dino[y, x][None]


def object_centric_cloud(scene: GraspScene, seed: np.ndarray, config: ObjectExtractionConfig,
                         top_down: Optional[SceneView] = None):
    """Points, colours and DINO seen by the orbit cameras (and the top-down view, when given) within
    ``object_crop_radius`` of ``seed``. The top-down view is where the seed was found: without it a seed
    on a part the side views cannot see (a brush's bristles under its back) has no cloud around it."""
    pts, cols, feats = [], [], []
    views = [scene.render(cam, with_dino=True) for cam in orbit_cameras(seed, config)] + ([top_down] if top_down is not None else [])
    for view in views:
        m = view.valid & (np.linalg.norm(view.points - seed, axis=-1) <= config.object_crop_radius)
        if view.dino is None:
            raise ValueError(f"scene {scene.name!r} renders no DINO features; object extraction needs them")
        pts.append(view.points[m])
        cols.append(view.rgb[m])
        feats.append(view.dino[m])
    points, colors, dino = np.concatenate(pts), np.concatenate(cols), np.concatenate(feats)
    if config.voxel_size > 0 and len(points):
        c = dino.shape[1]
        p, merged, _ = voxel_downsample(points, config.voxel_size, np.concatenate([colors, dino], axis=1))
        colors, dino, points = merged[:, :3], merged[:, 3:3 + c], p
    return points, colors.astype(np.float32), dino.astype(np.float32)


def _render_top_down(scene: GraspScene, camera: VirtualCamera) -> SceneView:
    """The top-down view does not depend on the query: a scene that keeps such views beside its model (a
    trained NeRF: :meth:`grasping.nerf_scene.NerfScene.render_cached`) renders it once for all queries."""
    render = getattr(scene, "render_cached", None)
    return render(camera, with_dino=True) if render is not None else scene.render(camera, with_dino=True)


def extract_objects(scene: GraspScene, phrase: str, config: Optional[ObjectExtractionConfig] = None) -> List[ExtractedObject]:
    """The instance(s) of ``phrase`` in ``scene``, best first (one unless ``config.all_instances``)."""
    cfg = config or ObjectExtractionConfig()
    if not phrase or not phrase.strip():
        raise ValueError("the object phrase is empty")
    t0 = time.perf_counter()
    view = _render_top_down(scene, top_down_camera(scene, cfg))
    if view.dino is None:
        raise ValueError(f"scene {scene.name!r} renders no DINO features; object extraction needs them")
    t_render = time.perf_counter() - t0
    fg, projection = foreground_mask(view.dino, cfg.foreground, valid=view.valid)
    if not fg.any():
        raise ObjectNotFoundError(f"the top-down view of {scene.name!r} has no foreground (nothing stands out from the table)")
    # The phrase is queried at the surface points of the foreground pixels only: the same restriction as
    # a masked search over a rendered relevancy image, at a fifth of the cost.
    search: PointRelevancy = scene.relevancy_at(view.points[fg], phrase, scales=cfg.scales)
    rel_img = np.zeros(fg.shape)
    rel_img[fg] = search.relevancy
    floor = cfg.min_relevancy if cfg.min_relevancy is not None else float(getattr(scene, "relevancy_floor", 0.5))
    if search.activation < floor:
        raise ObjectNotFoundError(f"nothing in {scene.name!r} is relevant to {phrase!r} (best foreground relevancy "
                                  f"{search.activation:.2f} < {floor:.2f})")
    t_fg = time.perf_counter() - t0 - t_render
    results = []
    for rank, (pix, value) in enumerate(_instance_seeds(np.where(fg, rel_img, -np.inf), fg, cfg)):
        t1 = time.perf_counter()
        seed = view.points.reshape(-1, 3)[pix].copy()
        points, colors, dino = object_centric_cloud(scene, seed, cfg, top_down=view)
        if len(points) == 0:
            raise ObjectNotFoundError(f"the orbit views around the seed {seed.round(3).tolist()} for {phrase!r} saw nothing")
        t_orbit = time.perf_counter() - t1
        fill = cfg.flood_fill.setup(points, dino, projection=lambda f: projection.project(f, num_components=cfg.fill_components))
        # The reference is the seed pixel's own DINO in the top-down render (median of its foreground 3x3
        # neighbourhood): the cloud point nearest the seed may be an off-surface rim point of a NeRF, or the
        # table beside a thin, low part.
        idx = fill.fill(seed, reference=projection.project(_seed_dino(view.dino, fg, pix), num_components=cfg.fill_components))
        mask = np.zeros(len(points), dtype=bool)
        mask[idx] = True
        t_fill = time.perf_counter() - t1 - t_orbit
        results.append(ExtractedObject(
            phrase=phrase, points=points[mask], colors=colors[mask], dino=dino[mask], seed=seed, seed_relevancy=value,
            scale=search.scale, instance_rank=rank, cloud_points=points, cloud_colors=colors, mask=mask, top_down=view,
            foreground=fg, object_relevancy=rel_img, projection=projection,
            timings={"top_down_render_s": t_render, "foreground_and_seed_s": t_fg, "orbit_render_s": t_orbit,
                     "flood_fill_s": t_fill}))
    return results
