"""The failure funnel: for one query, the first stage of the pipeline at which the right part was lost.

Judged on the scene's meshes (:class:`grasping.ground_truth_scene.GroundTruthScene`), whatever field produced
the result, in the order the pipeline runs:

* ``coverage`` -- the expected part is (almost) absent from the cloud the grasp proposals saw (the scene cloud
  joined with the object-centric cloud): fewer than ``min_part_points`` of its points within
  ``label_distance`` of the part's surface;
* ``semantics`` -- the object query missed (no object found, or the seed is not on the expected object), or
  the part relevancy's best points on the extracted object are not mostly on the expected part (the top
  ``k`` points, ``k`` = the part's own share of the object's points, at least ``min_top_points`` and at most
  ``top_fraction`` of them, fewer than ``part_share`` on the part);
* ``mask`` -- less than ``mask_share`` of the expected part's points in the proposal cloud are in the object
  mask;
* ``proposals`` -- no proposal's jaws hold mostly the expected part (the benchmark's judge);
* ``ranking`` -- on-part proposals that the arm can execute exist, but an off-part grasp was ranked above
  them and chosen;
* ``feasibility`` -- on-part proposals exist and the arm can execute none of them (the reasons are kept);
* ``execution`` -- an on-part grasp was executed and did not lift the expected object;
* ``none`` -- the query succeeded.

Stages a variant does not have (no object mask in the ``no-object-mask`` ablation) are passed over.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Bool, Float

from lerftogo_eval.judging import JudgingConfig, judge_grasps

__all__ = ["FUNNEL_STAGES", "FunnelConfig", "FunnelRecord", "QueryEvidence", "failure_stage"]

FUNNEL_STAGES = ("coverage", "semantics", "mask", "proposals", "ranking", "feasibility", "execution", "none")


@dataclass
class FunnelConfig:
    label_distance: float = 0.004
    """A cloud point is on a part when the nearest labelled surface sample within this distance is that part's."""
    min_part_points: int = 5
    mask_share: float = 0.5
    part_share: float = 0.5
    min_top_points: int = 5
    top_fraction: float = 0.1
    max_feasibility_checks: int = 60
    """On-part proposals planned when deciding between ``ranking`` and ``feasibility`` (best-ranked first)."""


@dataclass
class QueryEvidence:
    """What one query produced, as the funnel needs it (None where the run stopped before that stage)."""

    expect_object: str
    expect_part: str
    cloud_points: Float[np.ndarray, "N 3"]
    """The cloud the proposals saw (or the scene cloud, if the run stopped before them)."""
    object_mask: Optional[Bool[np.ndarray, "N"]] = None
    """The object mask over ``cloud_points`` (None: the variant has no mask)."""
    object_found: bool = True
    seed: Optional[Float[np.ndarray, "3"]] = None
    object_points: Optional[Float[np.ndarray, "M 3"]] = None
    part_relevancy: Optional[Float[np.ndarray, "M"]] = None
    grasps: Optional[Float[np.ndarray, "G 17"]] = None
    """Ranked proposals, best first."""
    selected: Optional[int] = None
    """Index (into ``grasps``) of the executed grasp; None when none was feasible."""
    tried_reasons: Dict[int, str] = field(default_factory=dict)
    """Why grasps tried before the selected one were refused, by index."""
    success: bool = False


@dataclass
class FunnelRecord:
    stage: str
    detail: str
    measures: Dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def _on_part(gt: Any, points: np.ndarray, expect_object: str, expect_part: str, distance: float) -> np.ndarray:
    """Boolean per point: its nearest labelled surface (within ``distance``) is the expected object's part."""
    labels = gt.label_of_points(points, max_distance=distance)
    names = {expect_part.lower().replace("_", " ")}
    for p in gt.manifest["parts"]:
        if p.get("object_id") == expect_object and p["name"].lower().replace("_", " ") in names:
            names |= {a.lower().replace("_", " ") for a in p.get("aliases", [])}
    ok = np.array([gt.labels.object_ids[k] == expect_object and gt.labels.part_names[k].lower().replace("_", " ") in names
                   for k in range(gt.labels.num_labels)])
    return ok[labels]


def failure_stage(gt: Any, ev: QueryEvidence, plan: Optional[Callable[[Sequence[int]], List[Tuple[bool, str]]]] = None,
                  config: Optional[FunnelConfig] = None, judging: Optional[JudgingConfig] = None) -> FunnelRecord:
    """The first stage at which ``ev``'s query lost the expected part (see the module docstring).

    ``plan(indices)`` says, for ranked grasps not yet tried, whether the arm can execute each and why not; without
    it ``ranking`` and ``feasibility`` are told apart only by the grasps actually tried.
    """
    cfg = config or FunnelConfig()
    m: Dict[str, Any] = {}
    part_in_cloud = _on_part(gt, ev.cloud_points, ev.expect_object, ev.expect_part, cfg.label_distance)
    m["part_points_in_cloud"] = int(part_in_cloud.sum())
    if ev.success:
        return FunnelRecord("none", "lifted the expected object by the expected part", m)
    if part_in_cloud.sum() < cfg.min_part_points:
        return FunnelRecord("coverage", f"the {ev.expect_part} has {int(part_in_cloud.sum())} points in the cloud the "
                                        "proposals saw", m)
    if not ev.object_found:
        return FunnelRecord("semantics", "the object query found no object", m)
    if ev.seed is not None:
        seed_label = int(gt.label_of_points(np.asarray(ev.seed, float)[None], max_distance=cfg.label_distance * 2)[0])
        m["seed_object"] = gt.labels.object_ids[seed_label]
        if m["seed_object"] != ev.expect_object:
            return FunnelRecord("semantics", f"the object query's seed is on {m['seed_object'] or 'no object'}", m)
    if ev.object_mask is not None:
        share = float(ev.object_mask[part_in_cloud].mean())
        m["mask_part_share"] = share
        if share < cfg.mask_share:
            return FunnelRecord("mask", f"the object mask holds {share:.0%} of the {ev.expect_part}'s points", m)
    if ev.object_points is not None and ev.part_relevancy is not None and len(ev.object_points):
        on = _on_part(gt, ev.object_points, ev.expect_object, ev.expect_part, cfg.label_distance)
        k = int(np.clip(on.sum(), cfg.min_top_points, max(cfg.min_top_points, cfg.top_fraction * len(on))))
        top = np.argsort(-np.asarray(ev.part_relevancy), kind="stable")[:k]
        share = float(on[top].mean())
        m["top_relevancy_part_share"] = share
        if share < cfg.part_share:
            return FunnelRecord("semantics", f"{share:.0%} of the part relevancy's top {k} object points are on the "
                                             f"{ev.expect_part}", m)
    grasps = np.zeros((0, 17)) if ev.grasps is None else np.asarray(ev.grasps)
    verdicts = judge_grasps(gt, grasps, ev.expect_object, ev.expect_part, judging) if len(grasps) else []
    on_part = [i for i, v in enumerate(verdicts) if v.correct_part]
    m["proposals"] = len(grasps)
    m["on_part_proposals"] = len(on_part)
    if not on_part:
        return FunnelRecord("proposals", f"none of {len(grasps)} proposals holds mostly the {ev.expect_part}", m)
    if ev.selected is not None and ev.selected in on_part:
        return FunnelRecord("execution", "an on-part grasp was executed and did not lift the expected object", m)
    # The part was proposed but not executed: was a feasible on-part grasp passed over, or none feasible?
    tried = {i: r for i, r in ev.tried_reasons.items() if i in on_part}
    untried = [i for i in on_part if i not in tried and (ev.selected is None or i > ev.selected)]
    feasible: List[int] = []
    reasons: Counter = Counter(r.split(" at ")[0].split(" on ")[0] for r in tried.values())
    if plan is not None and untried:
        checks = untried[: cfg.max_feasibility_checks]
        for i, (ok, why) in zip(checks, plan(checks)):
            if ok:
                feasible.append(i)
                break
            reasons[why.split(" at ")[0].split(" on ")[0]] += 1
    m["infeasible_on_part_reasons"] = [[r, n] for r, n in reasons.most_common(4)]
    if feasible:
        m["first_feasible_on_part"] = feasible[0]
        return FunnelRecord("ranking", f"on-part grasp {feasible[0]} is feasible but grasp {ev.selected} was ranked above it", m)
    return FunnelRecord("feasibility", f"the arm can execute none of the {len(on_part)} on-part proposals", m)
