"""Non-maximum suppression of grasps: merge near-duplicates proposed from several virtual views.

Two grasps are duplicates when their fingertips (the centre moved ``depth`` along the approach: where the
gripper actually is, so a shallow pinch of a cork and a deep grasp of the neck below it are not one grasp)
are closer than ``translation_threshold`` and their
rotations differ by less than ``rotation_threshold``, where a parallel-jaw grasp and the same grasp
turned 180 deg about its approach axis count as the same rotation (the jaws are symmetric: ``y`` and
``z`` flip, the gripper does not change). Greedy, highest score first: a kept grasp suppresses its
duplicates of lower score. Candidate pairs come from a KD-tree on the centres, so the cost follows the
number of nearby pairs, not N^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from jaxtyping import Float, Int
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from robot.hardware.grasp_row import DEPTH, SCORE, rotations, translations

__all__ = ["NMSConfig", "grasp_nms", "nms_indices", "rotation_distance"]


@dataclass
class NMSConfig:
    translation_threshold: float = 0.02
    """Metres between the grasps' fingertip midpoints."""
    rotation_threshold_deg: float = 30.0
    """Geodesic angle between rotations, the smaller of the grasp's and its 180-deg-flipped twin's."""


def rotation_distance(Ra: Float[np.ndarray, "N 3 3"], Rb: Float[np.ndarray, "N 3 3"], symmetric: bool = True) -> Float[np.ndarray, "N"]:
    """Geodesic angle (radians) between paired rotations; with ``symmetric``, also against Rb turned
    180 deg about its x (approach) axis, i.e. Rb @ diag(1, -1, -1), keeping the smaller."""
    cx = np.einsum("nij,nij->n", Ra[:, :, 0:1], Rb[:, :, 0:1])  # x_a . x_b
    cyz = np.einsum("nij,nij->n", Ra[:, :, 1:], Rb[:, :, 1:])  # y_a . y_b + z_a . z_b
    trace = cx + cyz
    if symmetric:
        trace = np.maximum(trace, cx - cyz)
    return np.arccos(np.clip((trace - 1) / 2, -1, 1))


def nms_indices(
    grasps: Float[np.ndarray, "N 17"],
    config: Optional[NMSConfig] = None,
    priority: Optional[Int[np.ndarray, "N"]] = None,
) -> Int[np.ndarray, "M"]:
    """Indices of the kept grasps, by decreasing ``priority`` (default: all equal), then score (ties: lower index
    first). A grasp is suppressed only by a duplicate earlier in that order, so a class of grasps the caller
    trusts more (higher priority) is never merged away by a less trusted one of higher score."""
    cfg = config or NMSConfig()
    n = len(grasps)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    prio = np.zeros(n) if priority is None else np.asarray(priority, dtype=np.float64)
    order = np.lexsort((np.arange(n), -grasps[:, SCORE], -prio))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    R = rotations(grasps)
    tips = translations(grasps) + grasps[:, DEPTH, None] * R[:, :, 0]
    pairs = cKDTree(tips).query_pairs(cfg.translation_threshold, output_type="ndarray")
    if len(pairs):
        ang = rotation_distance(R[pairs[:, 0]], R[pairs[:, 1]])
        pairs = pairs[ang < math.radians(cfg.rotation_threshold_deg)]
    if len(pairs) == 0:
        return order
    # Directed edges from the better (lower rank) grasp to the worse one, in rank space.
    a, b = rank[pairs[:, 0]], rank[pairs[:, 1]]
    src, dst = np.minimum(a, b), np.maximum(a, b)
    graph = csr_matrix((np.ones(len(src), dtype=bool), (src, dst)), shape=(n, n))
    suppressed = np.zeros(n, dtype=bool)
    indptr, indices = graph.indptr, graph.indices
    has_edges = np.diff(indptr) > 0
    for r in range(n):  # greedy in rank order; only grasps with duplicates do any work
        if suppressed[r] or not has_edges[r]:
            continue
        suppressed[indices[indptr[r] : indptr[r + 1]]] = True
    return order[~suppressed]


def grasp_nms(grasps: Float[np.ndarray, "N 17"], config: Optional[NMSConfig] = None) -> Float[np.ndarray, "M 17"]:
    """The kept grasps, best first."""
    return grasps[nms_indices(grasps, config)]
