"""The grasping stage end to end: ``"object; part"`` on a scene -> ranked grasps on that part.

scene cloud (training views) -> object extraction (top-down foreground, seed, orbit cloud, DINO flood
fill) -> conditional part relevancy on the object -> grasp proposals on the object (:mod:`grasping.proposals`)
over the scene cloud joined with the object-centric cloud (so a part the training views barely saw, a
bottle's cork, is still there) -> ranking ``s = 0.95 sem + 0.05 geom``.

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

from grasping.object_extraction import SAME_SURFACE_RADIUS, ExtractedObject, ObjectExtractionConfig, extract_objects
from grasping.part_query import PartRelevancy, conditional_part_query
from grasping.proposals import proposer_config
from grasping.ranking import RankedGrasps, RankingConfig, rank_grasps
from grasping.scene import GraspScene
from grasping.scene_cloud import SceneCloud, SceneCloudConfig, cached_scene_cloud

__all__ = ["GraspQueryConfig", "GraspQueryResult", "NoGraspError", "run_grasp_query"]

Semantics = Literal["part", "object-times-part", "geometric"]


class NoGraspError(RuntimeError):
    """The planner found no grasp on the object. ``partial`` holds what the stages before it produced."""

    def __init__(self, message: str, partial: Optional["GraspQueryResult"] = None) -> None:
        super().__init__(message)
        self.partial = partial


@dataclass
class GraspQueryConfig:
    extraction: ObjectExtractionConfig = field(default_factory=ObjectExtractionConfig)
    cloud: SceneCloudConfig = field(default_factory=SceneCloudConfig)
    planner: str = "antipodal"
    """Grasp proposer by name (``antipodal``, or ``graspnet`` where installed): :mod:`grasping.proposals`."""
    planner_options: Dict[str, Any] = field(default_factory=dict)
    object_mask_radius: float = SAME_SURFACE_RADIUS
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
    """Over ``cloud``: the object's points (the grasps were proposed on these and the object-centric cloud's)."""
    extracted: Optional[ExtractedObject]
    part: Optional[PartRelevancy]
    """Part relevancy on ``extracted.points`` (``"part"`` and ``"geometric"`` semantics)."""
    scene_relevancy: Float[np.ndarray, "N"]
    """Semantic value per scene-cloud point (for colouring exports): part relevancy carried to the object's
    scene points (0 elsewhere), or object x part relevancy."""
    ranked: RankedGrasps
    timings: Dict[str, float] = field(default_factory=dict)
    instances: List[ExtractedObject] = field(default_factory=list)
    proposal_cloud: Optional[SceneCloud] = None
    """The cloud the proposals saw: ``cloud`` joined with the object-centric cloud's points it lacked."""
    proposal_mask: Optional[Bool[np.ndarray, "P"]] = None
    """Over ``proposal_cloud``: the object."""

    @property
    def grasps(self) -> np.ndarray:
        return self.ranked.grasps


def proposal_cloud(cloud: SceneCloud, obj: ExtractedObject, object_mask: Bool[np.ndarray, "N"],
                   radius: float) -> Tuple[SceneCloud, Bool[np.ndarray, "P"]]:
    """The scene cloud joined with the object-centric cloud's points that lie farther than ``radius`` from every
    scene point (what the training views missed), and the object's mask over the result. On the object, the normals
    are the object-centric views' (from their rendered depth, :func:`grasping.view_normals.view_normals`) wherever
    one lies within ``radius``: a neighbourhood's normal tilts on every part thinner than the neighbourhood (a
    joystick's cap, a stick), which is exactly where the grasps' contact normals matter."""
    d, _ = cKDTree(cloud.points).query(obj.cloud_points, distance_upper_bound=radius)
    new = ~np.isfinite(d)
    normals = cloud.normals.copy()
    has_normal = np.linalg.norm(obj.cloud_normals, axis=1) > 0.5
    if has_normal.any() and object_mask.any():
        on = np.flatnonzero(object_mask)
        d_n, j = cKDTree(obj.cloud_points[has_normal]).query(cloud.points[on], distance_upper_bound=radius)
        found = np.isfinite(d_n)
        normals[on[found]] = obj.cloud_normals[has_normal][j[found]]
    points = np.concatenate([cloud.points, obj.cloud_points[new]])
    colors = np.concatenate([cloud.colors, np.asarray(obj.cloud_colors, dtype=cloud.colors.dtype)[new]])
    normals = np.concatenate([normals, obj.cloud_normals[new]])
    return SceneCloud(points, colors, normals), np.concatenate([object_mask, obj.mask[new]])


def run_grasp_query(
    scene: GraspScene,
    object_phrase: str,
    part_phrase: str,
    config: Optional[GraspQueryConfig] = None,
    cloud: Optional[SceneCloud] = None,
    progress: Optional[Callable[[str], None]] = None,
    part_relevancy_override: Optional[Callable[[Float[np.ndarray, "M 3"]], Float[np.ndarray, "M"]]] = None,
) -> GraspQueryResult:
    """Ranked grasps (best first) for the part of the object. ``cloud`` reuses a scene cloud across queries
    (without it, the scene's cached cloud is loaded or built: :func:`grasping.scene_cloud.cached_scene_cloud`);
    ``progress(stage)`` is called as each stage starts. ``part_relevancy_override(points)`` replaces the part
    relevancy on the object's points (the benchmark's ground-truth-part variant measures geometry alone)."""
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
    proposer_cfg = proposer_config(cfg.planner, **cfg.planner_options)
    lo, hi = scene.workspace()
    if hasattr(proposer_cfg, "hemisphere"):  # view-based planners look at the workspace centre
        proposer_cfg.hemisphere.center = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(float(lo[2]), 0.0))
    proposer = proposer_cfg.setup()

    if cfg.semantics == "object-times-part":
        def relevancies():
            obj = scene.relevancy_at(cloud.points, object_phrase, scales=scales).relevancy
            part = scene.relevancy_at(cloud.points, part_phrase, scales=scales).relevancy
            return np.asarray(obj) * np.asarray(part)
        joint = timed("relevancy", relevancies)
        grasps = timed("grasp_planning", lambda: proposer.propose(cloud.points, cloud.normals, cloud.colors, None))
        everything = np.ones(len(cloud), bool)
        if len(grasps) == 0:
            raise NoGraspError(f"the planner found no grasp anywhere in {scene.name!r}")
        ranked = timed("ranking", lambda: rank_grasps(grasps, cloud.points, joint, cfg.ranking))
        return GraspQueryResult(object_phrase, part_phrase, scene.name, scene.feature_source, cfg.semantics, cloud,
                                everything, None, None, joint, ranked, timings, proposal_cloud=cloud, proposal_mask=everything)

    extraction = cfg.extraction if scales is None else replace(cfg.extraction, scales=scales)
    instances = timed("object_extraction", lambda: extract_objects(scene, object_phrase, extraction, scene_cloud=cloud))
    obj = instances[0]
    for k, v in obj.timings.items():
        timings[f"extraction.{k}"] = v
    tree = cKDTree(obj.points)
    d, _ = tree.query(cloud.points, distance_upper_bound=cfg.object_mask_radius)
    object_mask = np.isfinite(d)
    part = timed("part_query", lambda: conditional_part_query(scene, obj.points, part_phrase, scales=scales))
    if part_relevancy_override is not None:
        part = replace(part, relevancy=np.asarray(part_relevancy_override(obj.points), dtype=np.float64))
    p_cloud, p_mask = proposal_cloud(cloud, obj, object_mask, cfg.object_mask_radius)
    scene_rel = np.zeros(len(cloud))
    if object_mask.any():
        _, nearest = tree.query(cloud.points[object_mask])
        scene_rel[object_mask] = part.relevancy[nearest]

    def result(ranked: RankedGrasps) -> GraspQueryResult:
        return GraspQueryResult(object_phrase, part_phrase, scene.name, scene.feature_source, cfg.semantics, cloud,
                                object_mask, obj, part, scene_rel, ranked, timings, instances, p_cloud, p_mask)

    grasps = timed("grasp_planning", lambda: proposer.propose(p_cloud.points, p_cloud.normals, p_cloud.colors, p_mask))
    if len(grasps) == 0:
        raise NoGraspError(f"the planner found no grasp on the {object_phrase!r} ({int(p_mask.sum())} object points)",
                           partial=result(rank_grasps(np.zeros((0, 17)), obj.points, part.relevancy, cfg.ranking)))
    if cfg.semantics == "geometric":
        ranking = replace(cfg.ranking, semantic_weight=0.0, geometric_weight=1.0)
    elif cfg.semantics == "part":
        ranking = cfg.ranking
    else:
        raise ValueError(f"unknown semantics {cfg.semantics!r}; choose part, object-times-part or geometric")
    ranked = timed("ranking", lambda: rank_grasps(grasps, obj.points, part.relevancy, ranking))
    return result(ranked)
