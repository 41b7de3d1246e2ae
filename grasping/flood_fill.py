"""DINO flood fill: grow an object mask from a seed point over a metric radius neighbourhood.

The paper ("3D Object Extraction" and appendix): starting at the most relevant 3D point, "iteratively
grow the object mask by including neighboring points to the frontier which lie within a threshold DINO
similarity", the similarity being "the L2 norm of the difference between the current embedding and the
DINO embedding at the initial 3D point", both first projected onto the first PCA component of the
top-down image (:meth:`grasping.foreground.ForegroundProjection.project`).

Because every candidate is compared with the **seed's** feature (not with the neighbour that reached
it), the frontier-wise fill has a closed form: the result is the connected component containing the
seed of the graph whose nodes are the *eligible* points (feature distance to the seed below the
threshold, and -- when the caller knows what else is in the scene -- nearer to the seed's feature than to any of
those ``competitors``) and whose edges join eligible points at most ``radius`` apart. Two exact implementations:

* ``"graph"`` (default): all radius pairs among the eligible points at once (``cKDTree.query_pairs``,
  C code, ndarray output) and ``scipy.sparse.csgraph.connected_components``. Its cost grows with the
  number of eligible points, which on a tabletop is the object plus look-alikes -- never the table.
* ``"frontier"``: the literal frontier-wise fill, one ``query_ball_point`` call on the whole frontier per
  iteration, on a KD-tree of the eligible points; it touches only the seed's component, so it wins when
  many far-away points are eligible (e.g. a huge threshold, or the seed on the table).

The radius is metric (the cloud is in world metres). The default 1 cm: at 6 mm the fill from a dust
brush's bristles never reached its handle across the seam of the simulated mesh, and on a 600-step CPU
NeRF of the Mugs scene it stopped after 10 points of the mug's rim; the DINO threshold, not the radius,
keeps neighbouring objects apart.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, List, Literal, Optional, Sequence, Union

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["FloodFill", "FloodFillConfig", "flood_fill", "flood_fill_instances", "radius_components",
           "seeded_components"]

Projection = Callable[[np.ndarray], np.ndarray]
Seed = Union[int, np.integer, Sequence[float], np.ndarray]


@dataclass
class FloodFillConfig:
    """Flood-fill thresholds; ``setup(points, features, projection)`` builds a :class:`FloodFill`."""

    _target: type = field(default_factory=lambda: FloodFill)
    radius: float = 0.01
    """Neighbourhood radius in metres (world frame)."""
    threshold: float = 0.75
    """Maximum feature distance to the seed. Absolute, or times the projected features' standard
    deviation over the cloud when ``relative_threshold`` (the DINO scale depends on the model). 0.75: on a
    600-step CPU NeRF of the Mugs scene 0.25 reached only the seed's neighbourhood (the object's rendered
    DINO spreads about 0.5 of the cloud's deviation), 0.75 half the mug and 1 % table points."""
    relative_threshold: bool = True
    max_distance: Optional[float] = None
    """Optional cap (metres) on the distance from the seed, against leaks along look-alike surfaces."""
    method: Literal["graph", "frontier"] = "graph"
    seed_feature_radius: float = 0.01
    """The seed's reference feature is the median of the projected features within this radius (m) of the
    seed point (0: the seed point's own feature). A NeRF renders a few off-surface points at an object's
    rim with outlying DINO; one of them as the reference would stop the fill at its first step."""

    def setup(
        self,
        points: Float[np.ndarray, "N 3"],
        features: Float[np.ndarray, "N C"],
        projection: Optional[Projection] = None,
    ) -> "FloodFill":
        return self._target(self, points, features, projection)


class FloodFill:
    """A cloud with its projected features, ready to fill from any number of seeds."""

    def __init__(
        self,
        config: FloodFillConfig,
        points: Float[np.ndarray, "N 3"],
        features: Float[np.ndarray, "N C"],
        projection: Optional[Projection] = None,
    ) -> None:
        if config.radius <= 0:
            raise ValueError(f"flood-fill radius must be positive, got {config.radius}")
        self.config = config
        self.points = np.asarray(points, dtype=np.float64)
        f = np.asarray(features)
        if f.ndim == 1:
            f = f[:, None]
        if len(f) != len(self.points):
            raise ValueError(f"{len(self.points)} points but {len(f)} feature vectors")
        proj = np.asarray(projection(f) if projection is not None else f, dtype=np.float32)
        self.features: Float[np.ndarray, "N K"] = proj.reshape(len(self.points), -1)
        if config.relative_threshold:
            scale = float(np.sqrt(self.features.var(axis=0).sum())) if len(self.features) else 1.0
            self.threshold = config.threshold * (scale if scale > 0 else 1.0)
        else:
            self.threshold = float(config.threshold)
        self._tree: Optional[cKDTree] = None

    @property
    def tree(self) -> cKDTree:
        """KD-tree over the whole cloud (built on first use: only seeds given as positions need it)."""
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def seed_index(self, seed: Seed) -> int:
        s = np.asarray(seed)
        if s.ndim == 0:
            i = int(s)
            if not 0 <= i < len(self.points):
                raise IndexError(f"seed index {i} outside a cloud of {len(self.points)} points")
            return i
        return int(self.tree.query(s.reshape(3))[1])

    def reference_feature(self, seed: int) -> np.ndarray:
        """The feature the fill compares against: the seed's, or the median around it."""
        r = self.config.seed_feature_radius
        if r <= 0:
            return self.features[seed]
        near = self.tree.query_ball_point(self.points[seed], r)
        return np.median(self.features[near], axis=0) if len(near) else self.features[seed]

    def matches(self, features: Float[np.ndarray, "N K"], reference: np.ndarray,
                competitors: Optional[np.ndarray] = None) -> Bool[np.ndarray, "N"]:
        """The fill's feature test on any projected ``features`` (the cloud's, or another view's pixels): distance to
        ``reference`` below the threshold and, given ``competitors``, nearer to it than to every competitor."""
        features = np.asarray(features, dtype=np.float32).reshape(len(features), -1)
        d = features - np.asarray(reference, dtype=np.float32).reshape(-1)
        dist2 = np.einsum("nk,nk->n", d, d) if d.shape[1] > 1 else d[:, 0] ** 2
        ok = dist2 < self.threshold**2
        if competitors is not None and len(competitors):
            comp = np.asarray(competitors, dtype=np.float32).reshape(len(competitors), -1)
            d_comp = ((features[:, None, :] - comp[None]) ** 2).sum(axis=2).min(axis=1)
            ok &= dist2 < d_comp
        return ok

    def eligible(self, seed: int, reference: Optional[np.ndarray] = None,
                 competitors: Optional[np.ndarray] = None) -> np.ndarray:
        """Indices whose feature distance to the reference (default :meth:`reference_feature`) is below the
        threshold (and within max_distance), and, given ``competitors`` (K, projected features of what else is in
        the scene: the table, other objects), nearer to the reference than to every competitor."""
        ref = self.reference_feature(seed) if reference is None else reference
        ok = self.matches(self.features, ref, competitors)
        if self.config.max_distance is not None:
            r = self.points - self.points[seed]
            ok &= np.einsum("nk,nk->n", r, r) <= self.config.max_distance**2
        ok[seed] = True
        return np.flatnonzero(ok)

    def fill(self, seed: Seed, reference: Optional[np.ndarray] = None,
             competitors: Optional[np.ndarray] = None,
             starts: Optional[Int[np.ndarray, "T"]] = None) -> Int[np.ndarray, "M"]:
        """Sorted indices of the points reached from ``seed`` (an index or a 3D position).

        ``reference`` is the *projected* feature to compare with (default: the median around the seed);
        ``competitors`` are features a point must be farther from (see :meth:`eligible`). The fill starts from
        every eligible point within ``seed_feature_radius`` of the seed, not from the single nearest point: on a
        noisy cloud that one may be an isolated rim point. ``starts`` (cloud indices) are further points to fill from,
        those of them that pass the test (:func:`grasping.object_extraction.plan_fill` gives them)."""
        s = self.seed_index(seed)
        cand = self.eligible(s, reference, competitors)
        begin = {s}
        if self.config.seed_feature_radius > 0:
            begin.update(self.tree.query_ball_point(self.points[s], self.config.seed_feature_radius))
        if starts is not None:
            begin.update(int(i) for i in np.asarray(starts).reshape(-1))
        starts_arr = np.array(sorted(begin), dtype=np.int64)
        local = np.searchsorted(cand, starts_arr)
        local = local[(local < len(cand)) & (cand[np.minimum(local, len(cand) - 1)] == starts_arr)]
        sub = self.points[cand]
        if self.config.method == "graph":
            reached = seeded_components(sub, local, self.config.radius)
        elif self.config.method == "frontier":
            reached = _component_frontier(sub, local, self.config.radius)
        else:
            raise ValueError(f"unknown flood-fill method {self.config.method!r}")
        return cand[reached]

    def fill_many(self, seeds: Sequence[Seed]) -> List[Int[np.ndarray, "M"]]:
        return [self.fill(s) for s in seeds]


def seeded_components(points: Float[np.ndarray, "N 3"], seeds: Int[np.ndarray, "S"], radius: float) -> Int[np.ndarray, "M"]:
    """Indices (sorted) of the points in the ``radius``-graph components that hold any of ``seeds``: what a flood
    fill without a feature test reaches (the fill's connectivity, shared with :mod:`grasping.thin_parts`)."""
    n = len(points)
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    labels = radius_components(points, radius)
    return np.flatnonzero(np.isin(labels, labels[seeds]))


def radius_components(points: Float[np.ndarray, "N 3"], radius: float) -> Int[np.ndarray, "N"]:
    """Component label (0, 1, ...) of each point in the graph joining points at most ``radius`` apart."""
    n = len(points)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray") if n > 1 else np.zeros((0, 2), np.int64)
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
    return connected_components(graph, directed=False)[1]


def _component_frontier(points: np.ndarray, seeds: np.ndarray, radius: float) -> np.ndarray:
    tree = cKDTree(points)
    visited = np.zeros(len(points), dtype=bool)
    frontier = np.unique(np.atleast_1d(np.asarray(seeds, dtype=np.int64)))
    visited[frontier] = True
    while len(frontier):
        hits = tree.query_ball_point(points[frontier], r=radius, return_sorted=False)
        nb = np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64)
        nb = np.unique(nb[~visited[nb]])
        visited[nb] = True
        frontier = nb
    return np.flatnonzero(visited)


def flood_fill(
    points: Float[np.ndarray, "N 3"],
    features: Float[np.ndarray, "N C"],
    seed: Seed,
    config: Optional[FloodFillConfig] = None,
    projection: Optional[Projection] = None,
) -> Int[np.ndarray, "M"]:
    """Indices of the object grown from ``seed``; see the module docstring for the rule."""
    return (config or FloodFillConfig()).setup(points, features, projection).fill(seed)


def flood_fill_instances(
    points: Float[np.ndarray, "N 3"],
    features: Float[np.ndarray, "N C"],
    seeds: Sequence[Seed],
    config: Optional[FloodFillConfig] = None,
    projection: Optional[Projection] = None,
) -> List[Int[np.ndarray, "M"]]:
    """One region per seed (projection computed once); regions may overlap if seeds look alike."""
    return (config or FloodFillConfig()).setup(points, features, projection).fill_many(seeds)
