"""The grasping stage end to end: ``"object; part"`` on a scene -> ranked grasps on that part.

scene cloud (training views) -> object extraction (top-down foreground, seed, orbit cloud, DINO flood
fill) -> conditional part relevancy on the object -> grasp proposals on the object's part of the scene
cloud (hemisphere of virtual cameras, NMS) -> ranking ``s = 0.95 sem + 0.05 geom``.

``semantics`` selects the paper's variant or one of its ablations:

* ``"part"`` (LERF-TOGO): grasps on the object mask, semantic score = median part relevancy in the jaws;
* ``"object-times-part"`` (no object mask): no flood fill; grasps anywhere in the scene, semantic score
  = median of object relevancy x part relevancy over the scene points in the jaws;
* ``"geometric"`` (geometric only): grasps on the object mask ranked by the planner's confidence alone.

``single_scale`` (metres) replaces every scale search with that one scale (the single-scale,
ConceptFusion-like baseline).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Dict, List, Literal, Optional, Tuple

import numpy as np
from jaxtyping import Bool, Float
from scipy.spatial import cKDTree

from grasping.object_extraction import ExtractedObject, ObjectExtractionConfig, extract_objects
from grasping.part_query import PartRelevancy, conditional_part_query
from grasping.planner import make_planner, plan_from_hemisphere
from grasping.nms import NMSConfig
from grasping.ranking import RankedGrasps, RankingConfig, rank_grasps
from grasping.scene import GraspScene
from grasping.scene_cloud import SceneCloud, SceneCloudConfig, cached_scene_cloud

__all__ = ["GraspQueryConfig", "GraspQueryResult", "NoGraspError", "run_grasp_query"]

Semantics = Literal["part", "object-times-part", "geometric"]


class NoGraspError(RuntimeError):
    """The planner found no grasp on the object."""


@dataclass
class GraspQueryConfig:
    extraction: ObjectExtractionConfig = field(default_factory=ObjectExtractionConfig)
    cloud: SceneCloudConfig = field(default_factory=SceneCloudConfig)
    planner: str = "antipodal"
    """Grasp planner by name (``antipodal``, or ``graspnet`` where installed)."""
    planner_options: Dict[str, Any] = field(default_factory=dict)
    hemisphere_radius: float = 0.45
    hemisphere_views: int = 6
    hemisphere_elevations_deg: Tuple[float, ...] = (30.0, 60.0)
    nms: NMSConfig = field(default_factory=NMSConfig)
    object_mask_radius: float = 0.004
    """Scene-cloud points within this distance (m) of an extracted object point are the object's."""
    ranking: RankingConfig = field(default_factory=RankingConfig)
    semantics: Semantics = "part"
    single_scale: Optional[float] = None


@dataclass
class GraspQueryResult:
    object_phrase: str
    part_phrase: str
    scene_name: str
    feature_source: str
    semantics: str
    cloud: SceneCloud
    object_mask: Bool[np.ndarray, "N"]
    """Over ``cloud``: the points grasps were sampled on."""
    extracted: Optional[ExtractedObject]
    part: Optional[PartRelevancy]
    """Part relevancy on ``extracted.points`` (``"part"`` and ``"geometric"`` semantics)."""
    scene_relevancy: Float[np.ndarray, "N"]
    """Semantic value per scene-cloud point (for colouring exports): part relevancy carried to the object's
    scene points (0 elsewhere), or object x part relevancy."""
    ranked: RankedGrasps
    timings: Dict[str, float] = field(default_factory=dict)
    instances: List[ExtractedObject] = field(default_factory=list)

    @property
    def grasps(self) -> np.ndarray:
        return self.ranked.grasps


def run_grasp_query(
    scene: GraspScene,
    object_phrase: str,
    part_phrase: str,
    config: Optional[GraspQueryConfig] = None,
    cloud: Optional[SceneCloud] = None,
    progress: Optional[Callable[[str], None]] = None,
) -> GraspQueryResult:
    """Ranked grasps (best first) for the part of the object. ``cloud`` reuses a scene cloud across queries
    (without it, the scene's cached cloud is loaded or built: :func:`grasping.scene_cloud.cached_scene_cloud`);
    ``progress(stage)`` is called as each stage starts."""
    cfg = config or GraspQueryConfig()
    say = progress or (lambda stage: None)
    scales = None if cfg.single_scale is None else (float(cfg.single_scale),)
    timings: Dict[str, float] = {}

    def timed(name: str, fn):
        say(name)
        t = time.perf_counter()
        out = fn()
        timings[f"{name}_s"] = time.perf_counter() - t
        return out

    if cloud is None:
        cloud = timed("scene_cloud", lambda: cached_scene_cloud(scene, cfg.cloud)[0])
    planner = make_planner(cfg.planner, **cfg.planner_options)
    lo, hi = scene.workspace()
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(lo[2], 0.0)])

    def plan(mask: Optional[np.ndarray]):
        return plan_from_hemisphere(planner, cloud.points, cloud.normals, cloud.colors, centre, radius=cfg.hemisphere_radius,
                                    num_views=cfg.hemisphere_views, elevations=cfg.hemisphere_elevations_deg, nms=cfg.nms,
                                    object_mask=mask)

    if cfg.semantics == "object-times-part":
        def relevancies():
            obj = scene.relevancy_at(cloud.points, object_phrase, scales=scales).relevancy
            part = scene.relevancy_at(cloud.points, part_phrase, scales=scales).relevancy
            return np.asarray(obj) * np.asarray(part)
        joint = timed("relevancy", relevancies)
        grasps = timed("grasp_planning", lambda: plan(None))
        if len(grasps) == 0:
            raise NoGraspError(f"the planner found no grasp anywhere in {scene.name!r}")
        ranked = timed("ranking", lambda: rank_grasps(grasps, cloud.points, joint, cfg.ranking))
        return GraspQueryResult(object_phrase, part_phrase, scene.name, scene.feature_source, cfg.semantics, cloud,
                                np.ones(len(cloud), bool), None, None, joint, ranked, timings)

    extraction = cfg.extraction if scales is None else replace(cfg.extraction, scales=scales)
    instances = timed("object_extraction", lambda: extract_objects(scene, object_phrase, extraction))
    obj = instances[0]
    for k, v in obj.timings.items():
        timings[f"extraction.{k}"] = v
    tree = cKDTree(obj.points)
    d, _ = tree.query(cloud.points, distance_upper_bound=cfg.object_mask_radius)
    object_mask = np.isfinite(d)
    if not object_mask.any():
        raise NoGraspError(f"no scene-cloud point lies within {cfg.object_mask_radius * 1000:.0f} mm of the extracted "
                           f"{object_phrase!r} ({len(obj.points)} points)")
    part = timed("part_query", lambda: conditional_part_query(scene, obj.points, part_phrase, scales=scales))
    grasps = timed("grasp_planning", lambda: plan(object_mask))
    if len(grasps) == 0:
        raise NoGraspError(f"the planner found no grasp on the {object_phrase!r} ({int(object_mask.sum())} scene points)")
    if cfg.semantics == "geometric":
        ranking = replace(cfg.ranking, semantic_weight=0.0, geometric_weight=1.0)
    elif cfg.semantics == "part":
        ranking = cfg.ranking
    else:
        raise ValueError(f"unknown semantics {cfg.semantics!r}; choose part, object-times-part or geometric")
    ranked = timed("ranking", lambda: rank_grasps(grasps, obj.points, part.relevancy, ranking))
    scene_rel = np.zeros(len(cloud))
    _, nearest = tree.query(cloud.points[object_mask])
    scene_rel[object_mask] = part.relevancy[nearest]
    return GraspQueryResult(object_phrase, part_phrase, scene.name, scene.feature_source, cfg.semantics, cloud, object_mask,
                            obj, part, scene_rel, ranked, timings, instances)
