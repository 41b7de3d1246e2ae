"""Judging a grasp against the ground truth: on the right object? on the right part?

The paper counts a grasp as on the correct *object* when it lies around that object, and on the correct
*part* when it lies around that object's part. Here that is decided from the simulated scene's meshes
(:meth:`grasping.ground_truth_scene.GroundTruthScene.grasp_contents`: the labelled surface samples inside
the box between the open jaws), whatever field produced the grasp (NeRF or oracle):

* ``correct_object``: the object with most surface between the jaws is the expected one;
* ``correct_part``: ``correct_object``, and at least ``part_share`` (50 %) of that object's surface
  between the jaws is on the expected part.

A grasp with no labelled surface between its jaws (it closes on air or only on the table) is on neither.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np
from jaxtyping import Float

from grasping.ground_truth_scene import GroundTruthScene

__all__ = ["GraspJudgement", "JudgingConfig", "judge_grasps"]


def _norm(name: str) -> str:
    return " ".join(name.lower().replace("_", " ").split())


@dataclass
class JudgingConfig:
    part_share: float = 0.5
    """Least share of the expected object's points between the jaws that must be on the expected part."""


@dataclass
class GraspJudgement:
    correct_object: Optional[bool]
    """None when the query names no expected object (nothing to judge against)."""
    correct_part: Optional[bool]
    dominant_object: Optional[str]
    dominant_part: Optional[str]
    part_share: Optional[float]
    """Share of the expected object's points between the jaws that lie on the expected part."""
    num_points: int
    object_fraction: Dict[str, float] = field(default_factory=dict)
    part_fraction: Dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def _part_names(gt: GroundTruthScene, object_id: str, part: str) -> set:
    """The expected part's canonical name and its aliases, as the manifest writes them."""
    names = {_norm(part)}
    for p in gt.manifest["parts"]:
        if p.get("object_id") == object_id:
            spellings = {_norm(p["name"])} | {_norm(a) for a in p.get("aliases", [])}
            if spellings & names:
                names |= spellings
    return names


def judge_grasps(gt: GroundTruthScene, grasps: Float[np.ndarray, "N 17"], expect_object: Optional[str],
                 expect_part: Optional[str], config: Optional[JudgingConfig] = None) -> List[GraspJudgement]:
    """One judgement per grasp row (world frame, graspnet layout)."""
    cfg = config or JudgingConfig()
    grasps = np.asarray(grasps, dtype=np.float64).reshape(-1, 17)
    wanted = _part_names(gt, expect_object, expect_part) if expect_object and expect_part else set()
    out = []
    for c in gt.grasp_contents(grasps):
        share = None
        if expect_object is None:
            on_object = on_part = None
        else:
            on_object = c.dominant_object == expect_object
            if on_object and wanted:
                share = float(sum(f for name, f in c.part_fraction.items() if _norm(name) in wanted))
            on_part = bool(on_object and share is not None and share >= cfg.part_share) if expect_part else None
        out.append(GraspJudgement(on_object, on_part, c.dominant_object, c.dominant_part, share, c.num_points,
                                  dict(c.object_fraction), dict(c.part_fraction)))
    return out
