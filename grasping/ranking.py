"""Rank grasps by task semantics: s = w_sem * part relevancy in the grasp volume + w_geom * confidence.

The paper ("Grasping"): "The semantic score s_sem for a given grasp is computed as the median LERF
relevancy of points within the grasp volume. The geometric score s_geom is the confidence output from
GraspNet ... we combine the grasp score s = 0.95 s_sem + 0.05 s_geom".

Fixed here: the grasp volume is the space between the gripper's pads in the grasp frame
(:meth:`robot.hardware.gripper.ParallelGripper.jaw_box`: ``|y| <= width/2``, ``depth - pad_length <= x <=
depth``, ``|z| <= finger_width/2``, each grasp's own width and depth), the volume the closing fingers hold and
the benchmark's judge reads; the points are the *object's* points (the flood-fill mask) with their
conditional part relevancy; a grasp with no object point in its volume scores 0
semantically; the median of an even count is the mean of the two middle values. The geometric score
is the planner's confidence (column 0 of the input rows).

One change to the paper's s_sem: ``(1 - semantic_mean_weight) * median + semantic_mean_weight * mean`` of the
relevancy in the grasp volume (``semantic_mean_weight = 0`` is the paper's). The median saturates: every grasp
whose jaws hold more of the part than not scores the part's relevancy, so a cork grasp whose jaws are half neck
ties with one wholly on the cork and the 5 % geometric term picks between them. The mean keeps the share of the
jaws on the part in the score; the median keeps its robustness to a few off-part points. The returned rows carry the combined score
``s`` in column 0, best first; the parts are returned alongside.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from robot.hardware.grasp_row import DEPTH, SCORE, WIDTH, check_grasps, rotations, translations, with_scores
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper

__all__ = ["RankedGrasps", "RankingConfig", "grasp_volume_median", "grasp_volume_stats", "points_in_grasp_volumes",
           "rank_grasps"]


@dataclass
class RankingConfig:
    semantic_weight: float = 0.95
    geometric_weight: float = 0.05
    semantic_mean_weight: float = 0.25
    """Share of the mean (the rest is the median) in the semantic score; 0 is the paper's median alone."""
    gripper: ParallelGripper = field(default_factory=lambda: DEFAULT_GRIPPER)
    """Whose pads define the grasp volume."""


@dataclass
class RankedGrasps:
    grasps: Float[np.ndarray, "N 17"]
    """Sorted best first; column 0 holds the combined score."""
    order: Int[np.ndarray, "N"]
    """``grasps[i]`` is input row ``order[i]``."""
    score: Float[np.ndarray, "N"]
    semantic: Float[np.ndarray, "N"]
    geometric: Float[np.ndarray, "N"]
    num_points: Int[np.ndarray, "N"]
    """Object points inside each grasp volume."""
    semantic_median: Optional[Float[np.ndarray, "N"]] = None
    """The paper's s_sem: the median part relevancy in the grasp volume."""
    semantic_mean: Optional[Float[np.ndarray, "N"]] = None

    def parts(self) -> dict:
        """Score parts as lists, for ``grasps.json``."""
        return {
            "score": self.score.tolist(),
            "semantic": self.semantic.tolist(),
            "geometric": self.geometric.tolist(),
            "semantic_median": None if self.semantic_median is None else self.semantic_median.tolist(),
            "semantic_mean": None if self.semantic_mean is None else self.semantic_mean.tolist(),
            "num_points_in_volume": self.num_points.tolist(),
            "input_index": self.order.tolist(),
        }


def _volume_hits(
    grasps: np.ndarray, points: np.ndarray, gripper: ParallelGripper, tree: Optional[cKDTree]
) -> tuple[np.ndarray, np.ndarray]:
    """(grasp row, point index) pairs with the point inside that grasp's jaw box."""
    g = check_grasps(grasps)
    n = len(g)
    if n == 0 or len(points) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    R, t = rotations(g), translations(g)
    lo, hi = gripper.jaw_boxes(g[:, WIDTH], g[:, DEPTH])
    # Ball around each box's centre with the box's half-diagonal: a superset, then the exact box test.
    centres = t + np.einsum("nij,nj->ni", R, 0.5 * (lo + hi))
    radius = np.linalg.norm(0.5 * (hi - lo), axis=1) + 1e-9
    tree = tree if tree is not None else cKDTree(points)
    hits = tree.query_ball_point(centres, r=radius)
    lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=n)
    idx = np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64, count=int(lengths.sum()))
    row = np.repeat(np.arange(n), lengths)
    local = np.einsum("kij,ki->kj", R[row], points[idx] - t[row])  # R^T (p - t)
    eps = 1e-9
    inside = np.all((local >= lo[row] - eps) & (local <= hi[row] + eps), axis=1)
    return row[inside], idx[inside]


def points_in_grasp_volumes(
    grasps: Float[np.ndarray, "N 17"],
    points: Float[np.ndarray, "M 3"],
    gripper: ParallelGripper = DEFAULT_GRIPPER,
    tree: Optional[cKDTree] = None,
) -> list[Int[np.ndarray, "K"]]:
    """For each grasp, the indices of ``points`` inside its jaw box (sorted)."""
    n = len(check_grasps(grasps))
    row, idx = _volume_hits(grasps, np.asarray(points, dtype=np.float64), gripper, tree)
    order = np.lexsort((idx, row))
    row, idx = row[order], idx[order]
    bounds = np.searchsorted(row, np.arange(n + 1))
    return [idx[bounds[i]: bounds[i + 1]] for i in range(n)]


def grasp_volume_median(
    grasps: Float[np.ndarray, "N 17"],
    points: Float[np.ndarray, "M 3"],
    values: Float[np.ndarray, "M"],
    gripper: ParallelGripper = DEFAULT_GRIPPER,
    tree: Optional[cKDTree] = None,
) -> tuple[Float[np.ndarray, "N"], Int[np.ndarray, "N"]]:
    """Median of ``values`` over the points inside each grasp's jaw box (0 where none), and the counts."""
    med, cnt, _ = grasp_volume_stats(grasps, points, values, gripper, tree)
    return med, cnt


def grasp_volume_stats(
    grasps: Float[np.ndarray, "N 17"],
    points: Float[np.ndarray, "M 3"],
    values: Float[np.ndarray, "M"],
    gripper: ParallelGripper = DEFAULT_GRIPPER,
    tree: Optional[cKDTree] = None,
) -> tuple[Float[np.ndarray, "N"], Int[np.ndarray, "N"], Float[np.ndarray, "N"]]:
    """Median, count and mean of ``values`` over the points inside each grasp's jaw box (0 where none)."""
    n = len(check_grasps(grasps))
    med, cnt, mean = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n)
    if n == 0 or len(points) == 0:
        return med, cnt, mean
    row, idx = _volume_hits(grasps, np.asarray(points, dtype=np.float64), gripper, tree)
    v = np.asarray(values, dtype=np.float64)[idx]
    cnt = np.bincount(row, minlength=n)
    order = np.lexsort((v, row))
    v = v[order]
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    has = cnt > 0
    lo = start[has] + (cnt[has] - 1) // 2
    hi = start[has] + cnt[has] // 2
    med[has] = 0.5 * (v[lo] + v[hi])
    mean[has] = np.bincount(row, weights=np.asarray(values, dtype=np.float64)[idx], minlength=n)[has] / cnt[has]
    return med, cnt, mean


def rank_grasps(
    grasps: Float[np.ndarray, "N 17"],
    object_points: Float[np.ndarray, "M 3"],
    relevancy: Float[np.ndarray, "M"],
    config: Optional[RankingConfig] = None,
) -> RankedGrasps:
    """Combined scores and the grasps sorted by them (stable: ties keep the input order)."""
    cfg = config or RankingConfig()
    g = check_grasps(grasps)
    if len(object_points) != len(relevancy):
        raise ValueError(f"{len(object_points)} object points but {len(relevancy)} relevancy values")
    if not np.all(np.isfinite(relevancy)):
        raise ValueError("relevancy contains NaN or infinite values")
    median, count, mean = grasp_volume_stats(g, np.asarray(object_points, dtype=np.float64), relevancy, cfg.gripper)
    semantic = (1.0 - cfg.semantic_mean_weight) * median + cfg.semantic_mean_weight * mean
    geometric = g[:, SCORE].copy()
    score = cfg.semantic_weight * semantic + cfg.geometric_weight * geometric
    order = np.argsort(-score, kind="stable")
    return RankedGrasps(
        grasps=with_scores(g, score)[order],
        order=order,
        score=score[order],
        semantic=semantic[order],
        geometric=geometric[order],
        semantic_median=median[order],
        semantic_mean=mean[order],
        num_points=count[order],
    )
