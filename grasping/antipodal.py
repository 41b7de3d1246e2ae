"""Antipodal parallel-jaw grasp sampler on a point cloud with outward normals (our own, CPU, numpy).

Why: the paper ranks grasps from GraspNet, whose network and CUDA extensions are not always at hand;
this sampler proposes the same kind of 6-DOF grasps (graspnetAPI rows, see :mod:`grasping.grasp_array`)
from geometry alone, so the pipeline runs anywhere. The steps, all vectorised over the samples:

1. **Contacts.** Sample points ``p1`` (optionally only from ``subset``, e.g. the object mask; never table
   points) and cast a ray along ``-n1`` (into the object).
2. **Opposite contact.** The first point ``p2`` of the subset near that ray (within ``ray_radius``, at a
   distance in ``(min_contact_distance, max_width - width_margin]``) whose normal leaves the object along
   the ray (``n2 . d > exit_cos``). The closing axis is the contact line ``y = (p2 - p1)/|p2 - p1|``; both
   contacts must lie in the friction cone about it: the angle between the finger force (``+y`` at
   ``p1``, ``-y`` at ``p2``) and the inward normal is at most ``atan(mu)``.
3. **Pose.** Centre ``t`` = the contact midpoint, width = contact distance + ``width_margin`` (at most
   the gripper's opening). Approach directions ``x`` are ``num_approaches`` rotations about ``y``,
   starting from the most downward one (world ``-up`` projected on the plane normal to ``y``) and
   sorted by how much they point down; those pointing up by more than ``min_approach_down`` allows are
   dropped. ``z = x X y``.
4. **Collisions** against the whole scene cloud (points within ``table_band`` of the table are the table
   and are handled by the plane instead): no point may lie in the palm box or in a finger's slab,
   where the slab starts ``contact_tolerance`` outside the contact on each side (``|y| > w_c/2 + tol``
   up to the finger's outer face): a point between the jaws but further out than a contact would be
   touched first, so the pair would not be the real contacts. No corner of the fingers or palm may be
   below ``table_height + table_margin``. The depth (how far the fingertips reach beyond the centre) is
   the deepest of ``depths`` that passes. Only if no depth passes with the centre at the contact
   midpoint, the centre is backed off along the approach by the smallest of ``standoffs`` that works
   (``t = midpoint - standoff * x``, the contacts then sit ``standoff`` deeper between the fingers, never
   beyond the fingertips): this is what lets a flat spoon or knife handle be pinched from above. A
   pair/approach with no working (standoff, depth) is dropped.
5. **Selection.** Per contact pair the first ``max_approaches_per_pair`` collision-free approaches in
   the order of step 3 are kept (so grasps from above are preferred when they exist, side grasps kept
   otherwise).

Geometric confidence (in [0, 1]), with ``theta1, theta2`` the two contacts' friction-cone angles,
``alpha = atan(mu)``, ``w_c`` the contact distance and ``y_bar`` the mean ``y`` (grasp frame) of the
scene points between the jaws (inside the fingers' span, no further out than the contacts)::

    alignment = 1 - max(theta1, theta2) / alpha          # 1 = normals exactly along the contact line
    centred   = clip(1 - |y_bar| / (w_c / 2), 0, 1)      # 1 = the material between the jaws is centred
    deep      = (depth - standoff) / finger_depth        # finger length beyond the contacts; 1 = all of it
    confidence = w_align * alignment + w_centre * centred + w_depth * deep     (weights sum to 1)

Frames: everything is in the caller's frame; ``up`` and ``table_height`` describe the table plane
``up . p = table_height`` in that frame (world: up = +z, table top z = 0).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from grasping.grasp_array import empty_grasps, make_grasps

__all__ = ["AntipodalConfig", "AntipodalGrasps", "AntipodalSampler", "GripperConfig", "sample_antipodal_grasps"]


@dataclass
class GripperConfig:
    """Robotiq 2F-85-like parallel jaw in graspnetAPI's frame (metres)."""

    max_width: float = 0.085
    finger_depth: float = 0.04
    """Longest reach of the fingertips beyond the grasp centre (graspnetAPI's largest depth)."""
    finger_height: float = 0.02
    """Finger size along z, written as the grasp's ``height``."""
    finger_base: float = 0.02
    """The fingers start this far behind the centre; the palm is behind that."""
    finger_thickness: float = 0.01
    palm_thickness: float = 0.02
    palm_height: float = 0.02
    """Palm size along z (graspnetAPI draws it as high as the fingers)."""

    def boxes(self, width: float, depth: float) -> Tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners (3, 3) in the grasp frame of the left finger, right finger and palm."""
        w, ft, fb, h, ph = width / 2, self.finger_thickness, self.finger_base, self.finger_height / 2, self.palm_height / 2
        lo = np.array([[-fb, w, -h], [-fb, -w - ft, -h], [-fb - self.palm_thickness, -w - ft, -ph]])
        hi = np.array([[depth, w + ft, h], [depth, -w, h], [-fb, w + ft, ph]])
        return lo, hi


@dataclass
class AntipodalConfig:
    """Sampler thresholds; ``setup()`` builds an :class:`AntipodalSampler`."""

    _target: type = field(default_factory=lambda: AntipodalSampler)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    num_samples: int = 1500
    """Contact points sampled (the number of grasps is at most this times ``max_approaches_per_pair``)."""
    friction_coef: float = 0.4
    width_margin: float = 0.01
    """Opening beyond the contact distance (half on each side)."""
    min_contact_distance: float = 0.003
    ray_radius: float = 0.003
    """How far (metres) an opposite contact may lie from the ray; about the cloud's spacing."""
    exit_cos: float = 0.25
    """A point is an exit (far-side) surface if its normal's cosine with the ray exceeds this."""
    num_approaches: int = 8
    max_approaches_per_pair: int = 2
    min_approach_down: float = -0.2
    """Lowest allowed ``x . (-up)``: approaches pointing up by more than ~11.5 deg are not tried."""
    depths: Tuple[float, ...] = (0.01, 0.02, 0.03, 0.04)
    standoffs: Tuple[float, ...] = (0.0, 0.01, 0.02)
    """Back-offs of the centre from the contact midpoint along the approach, tried only when the midpoint
    pose collides (smallest first). They let flat objects be pinched near the fingertips from above
    (spoons, knife handles: a 1.5 cm tall handle cannot be grasped at mid-height with 1-4 cm deep fingers
    and a table margin). ``(0.0,)`` keeps every centre at the contact midpoint."""
    contact_tolerance: float = 0.003
    table_height: float = 0.0
    table_margin: float = 0.005
    """Every finger and palm corner must stay this far above the table plane."""
    table_band: float = 0.003
    """Scene points closer than this to the table plane are the table (not contacts, not obstacles)."""
    confidence_weights: Tuple[float, float, float] = (0.6, 0.2, 0.2)
    """(alignment, centred, deep); they should sum to 1."""
    chunk_points: int = 400_000
    """Collision tests run on chunks of about this many (pair, neighbour) rows, to bound memory."""
    seed: int = 0

    def setup(self) -> "AntipodalSampler":
        return self._target(self)


@dataclass
class AntipodalGrasps:
    grasps: Float[np.ndarray, "G 17"]
    contacts: Int[np.ndarray, "G 2"]
    """Indices (into the scene cloud) of the contacts at ``-y`` and ``+y``."""
    alignment: Float[np.ndarray, "G"]
    centred: Float[np.ndarray, "G"]
    deep: Float[np.ndarray, "G"]
    standoff: Float[np.ndarray, "G"]
    """How far the centre is backed off from the contact midpoint along the approach (0 = midpoint)."""


def _flatten(hits: Sequence[list]) -> Tuple[np.ndarray, np.ndarray]:
    """query_ball_point output -> (owner row, point index) flat arrays."""
    lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
    idx = np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64, count=int(lengths.sum()))
    return np.repeat(np.arange(len(hits)), lengths), idx


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


class AntipodalSampler:
    def __init__(self, config: AntipodalConfig) -> None:
        if config.friction_coef <= 0:
            raise ValueError("friction_coef must be positive")
        if not config.depths or min(config.depths) <= 0:
            raise ValueError("depths must be positive")
        if not config.standoffs or min(config.standoffs) < 0:
            raise ValueError("standoffs must be non-negative (include 0.0 for the contact midpoint)")
        self.config = config

    # -- 1 + 2: contact pairs -------------------------------------------------------------------------
    def _first_contacts(self, points, pool, rng, up, h_table) -> np.ndarray:
        """Up to ``num_samples`` pool points above the table band, sorted (seeded, without replacement)."""
        pool = pool[points[pool] @ up > h_table + self.config.table_band]
        return np.sort(pool[rng.permutation(len(pool))[: self.config.num_samples]])

    def _pairs(self, points, normals, first, sub):
        """Opposite contacts in ``sub`` for the ``first`` contacts; friction-cone and width filtered."""
        cfg, g = self.config, self.config.gripper
        p1 = points[first]
        d = -_unit(normals[first])
        reach = g.max_width - cfg.width_margin
        # The tube of radius ray_radius around [p1, p1 + reach * d], covered by small balls along the ray
        # (far fewer points than one ball around the whole segment); duplicates are harmless.
        n_seg = max(1, math.ceil(reach / (2 * cfg.ray_radius)))
        half_seg = reach / (2 * n_seg)
        offsets = (2 * np.arange(n_seg) + 1) * half_seg
        centres = (p1[:, None, :] + d[:, None, :] * offsets[None, :, None]).reshape(-1, 3)
        hits = cKDTree(points[sub]).query_ball_point(centres, r=math.hypot(half_seg, cfg.ray_radius), workers=-1)
        row, loc = _flatten(hits)
        row //= n_seg
        cand = sub[loc]
        rel = points[cand] - p1[row]
        s = np.einsum("ij,ij->i", rel, d[row])
        perp2 = np.einsum("ij,ij->i", rel, rel) - s * s
        exit_ = np.einsum("ij,ij->i", _unit(normals[cand]), d[row]) > cfg.exit_cos
        ok = (s > cfg.min_contact_distance) & (s <= reach) & (perp2 <= cfg.ray_radius**2) & exit_
        row, cand, s = row[ok], cand[ok], s[ok]
        if len(row) == 0:
            return None
        order = np.lexsort((s, row))  # per ray, the nearest exit point first
        row, cand = row[order], cand[order]
        firsts = np.r_[True, row[1:] != row[:-1]]
        i1, i2 = first[row[firsts]], cand[firsts]
        line = points[i2] - points[i1]
        dist = np.linalg.norm(line, axis=1)
        y = line / dist[:, None]
        cos1 = np.einsum("ij,ij->i", -_unit(normals[i1]), y)  # finger 1 pushes along +y
        cos2 = np.einsum("ij,ij->i", _unit(normals[i2]), y)  # finger 2 pushes along -y: (-n2) . (-y)
        cone = math.cos(math.atan(cfg.friction_coef))
        keep = (cos1 >= cone) & (cos2 >= cone) & (dist + cfg.width_margin <= g.max_width)
        if not keep.any():
            return None
        theta = np.arccos(np.clip(np.minimum(cos1, cos2)[keep], -1, 1))
        alignment = np.clip(1 - theta / math.atan(cfg.friction_coef), 0, 1)
        return i1[keep], i2[keep], y[keep], dist[keep], alignment

    # -- 3: approach frames ---------------------------------------------------------------------------
    def _approach_basis(self, y: np.ndarray, up: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """a0 (most downward approach), c0 = a0 x y, angles (K,) sorted by downwardness, their cos(x, -up)."""
        down = -up
        a0 = down[None, :] - (y @ down)[:, None] * y
        weak = np.linalg.norm(a0, axis=1) < 1e-6  # closing axis vertical: every approach is horizontal
        if weak.any():
            helper = np.where(np.abs(y[weak, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
            a0[weak] = np.cross(y[weak], helper)
        a0 = _unit(a0)
        c0 = np.cross(a0, y)
        k = self.config.num_approaches
        angles = 2 * np.pi * np.arange(k) / k
        angles = np.where(angles > np.pi, angles - 2 * np.pi, angles)
        angles = angles[np.argsort(np.abs(angles), kind="stable")]
        downness = np.cos(angles)[None, :] * (a0 @ down)[:, None]  # c0 . down = 0 by construction
        return a0, c0, angles, downness

    # -- everything -----------------------------------------------------------------------------------
    def sample(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Float[np.ndarray, "N 3"],
        subset: Optional[Int[np.ndarray, "M"]] = None,
        up: Sequence[float] = (0.0, 0.0, 1.0),
        table_height: Optional[float] = None,
        contact_pool: Optional[Int[np.ndarray, "K"]] = None,
    ) -> AntipodalGrasps:
        """Grasps on ``subset`` (indices; default all points), collision-checked against all ``points``.

        ``contact_pool`` (indices, within ``subset``) restricts only where the *first* contact is sampled
        (e.g. points a virtual camera sees); opposite contacts may be anywhere in ``subset``.
        """
        cfg, g = self.config, self.config.gripper
        points = np.asarray(points, dtype=np.float64)
        normals = np.asarray(normals, dtype=np.float64)
        up_v = _unit(np.asarray(up, dtype=np.float64))
        h_table = cfg.table_height if table_height is None else float(table_height)
        rng = np.random.default_rng(cfg.seed)
        empty = AntipodalGrasps(empty_grasps(), np.zeros((0, 2), np.int64), *(np.zeros(0),) * 4)
        sub = np.arange(len(points)) if subset is None else np.unique(np.asarray(subset, dtype=np.int64))
        if len(sub) == 0:
            return empty
        pool = sub if contact_pool is None else np.intersect1d(np.asarray(contact_pool, dtype=np.int64), sub)
        first = self._first_contacts(points, pool, rng, up_v, h_table)
        pairs = self._pairs(points, normals, first, sub) if len(first) else None
        if pairs is None:
            return empty
        i1, i2, y, dist, alignment = pairs
        centre = 0.5 * (points[i1] + points[i2])
        width = dist + cfg.width_margin
        a0, c0, angles, downness = self._approach_basis(y, up_v)
        allowed = downness >= cfg.min_approach_down - 1e-9  # (P, K)

        # Scene obstacles: everything but the table band (the plane stands in for the table).
        obst_pts = points[points @ up_v > h_table + cfg.table_band]
        ft, fb, pt = g.finger_thickness, g.finger_base, g.palm_thickness
        depths = np.sort(np.asarray(cfg.depths, dtype=np.float64))
        offs = np.sort(np.asarray(cfg.standoffs, dtype=np.float64))
        # (standoff, depth) candidates in order of preference: the contact midpoint as centre first, the
        # deepest fingers first; contacts must stay within the fingers (depth >= standoff).
        combos = [(si, di) for si in range(len(offs)) for di in range(len(depths))[::-1] if depths[di] >= offs[si] - 1e-12]
        c_s = np.array([c[0] for c in combos])
        c_d = np.array([c[1] for c in combos])
        # Relative to the contact midpoint, the gripper spans x in [-fb - pt - s, d - s]: points farther
        # than r_plane from the jaw axis (in the plane normal to y) miss every box at every approach.
        r_plane = math.hypot(max(fb + pt + offs[-1], depths[-1]), max(g.finger_height, g.palm_height) / 2)
        half_span = width / 2 + ft
        hits = (cKDTree(obst_pts).query_ball_point(centre, r=np.hypot(r_plane, half_span), workers=-1)
                if len(obst_pts) else [[] for _ in centre])

        table_ok = self._table_ok(centre, y, a0, c0, angles, width, depths, offs, up_v, h_table)  # (P, K, S, D)
        free = allowed[:, :, None] & table_ok[:, :, c_s, c_d]  # (P, K, C), refined by the point tests below
        cosa, sina = np.cos(angles), np.sin(angles)
        cos32, sin32 = cosa.astype(np.float32), sina.astype(np.float32)
        lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        best = np.full(allowed.shape, -1, dtype=np.int64)  # chosen combo per (pair, approach); -1: none
        jaw_sum = np.zeros(allowed.shape)
        jaw_cnt = np.zeros(allowed.shape)
        seen = np.zeros(len(i1), dtype=bool)
        for lo, hi in self._chunks(lengths):
            row, loc = _flatten(hits[lo:hi])
            row += lo
            rel = obst_pts[loc] - centre[row]
            pa = np.einsum("ij,ij->i", rel, a0[row])
            py = np.einsum("ij,ij->i", rel, y[row])
            pc = np.einsum("ij,ij->i", rel, c0[row])
            near = (pa * pa + pc * pc <= r_plane**2) & (np.abs(py) <= half_span[row])
            # float32 from here on: sub-micrometre precision, half the memory traffic of the (R, K) arrays.
            row = row[near]
            pa, py, pc = pa[near, None].astype(np.float32), py[near].astype(np.float32), pc[near, None].astype(np.float32)
            owners, starts = np.unique(row, return_index=True)
            if len(owners) == 0:
                continue
            px = pa * cos32 + pc * sin32  # (R, K): approach coordinate relative to the contact midpoint
            in_h = np.abs(pc * cos32 - pa * sin32) <= g.finger_height / 2  # |z| within the fingers
            in_ph = np.abs(pc * cos32 - pa * sin32) <= g.palm_height / 2
            ay = np.abs(py)
            half_c = ((dist / 2)[row] + cfg.contact_tolerance).astype(np.float32)
            outside = (ay > half_c)[:, None]
            ok = free[owners].copy()
            for si, off in enumerate(offs):
                xs = px + np.float32(off)  # approach coordinate in the frame of a centre backed off by ``off``
                # Shallowest obstacle in a finger slab: every depth at or beyond it collides.
                first_hit = np.minimum.reduceat(np.where(in_h & outside & (xs >= -fb), xs, np.inf), starts, axis=0)
                palm_hit = np.logical_or.reduceat(in_ph & (xs >= -fb - pt) & (xs < -fb), starts, axis=0)
                cols = np.flatnonzero(c_s == si)
                ok[:, :, cols] &= ~palm_hit[:, :, None] & (depths[c_d[cols]][None, None, :] < first_hit[:, :, None])
            choice = np.where(ok.any(axis=2), np.argmax(ok, axis=2), -1)
            best[owners] = choice
            seen[owners] = True
            pos = np.searchsorted(owners, row)
            ch = np.maximum(choice[pos], 0)  # (R, K)
            xs = px + offs[c_s[ch]].astype(np.float32)
            inside = in_h & ~outside & (xs >= -fb) & (xs <= depths[c_d[ch]].astype(np.float32))
            jaw_sum[owners] = np.add.reduceat(np.where(inside, py[:, None], 0.0), starts, axis=0)
            jaw_cnt[owners] = np.add.reduceat(inside.astype(np.float64), starts, axis=0)
        # Pairs with no obstacle near (impossible for real contacts, which are obstacles themselves unless
        # in the table band) are decided by the table alone.
        for p in np.flatnonzero(~seen):
            best[p] = np.where(free[p].any(axis=1), np.argmax(free[p], axis=1), -1)

        # 5: keep the first ``max_approaches_per_pair`` valid approaches of each pair.
        valid = best >= 0
        chosen = valid & (np.cumsum(valid, axis=1) <= cfg.max_approaches_per_pair)
        pi, ki = np.nonzero(chosen)
        if len(pi) == 0:
            return empty
        combo = best[pi, ki]
        dep, off = depths[c_d[combo]], offs[c_s[combo]]
        x = cosa[ki, None] * a0[pi] + sina[ki, None] * c0[pi]
        z = np.cross(x, y[pi])
        R = np.stack([x, y[pi], z], axis=2)
        cnt = jaw_cnt[pi, ki]
        ybar = np.where(cnt > 0, jaw_sum[pi, ki] / np.maximum(cnt, 1), 0.0)
        centred = np.clip(1 - np.abs(ybar) / (dist[pi] / 2), 0, 1)
        deep = np.clip((dep - off) / g.finger_depth, 0, 1)
        wa, wc, wd = cfg.confidence_weights
        conf = np.clip(wa * alignment[pi] + wc * centred + wd * deep, 0, 1)
        t = centre[pi] - off[:, None] * x
        grasps = make_grasps(conf, width[pi], g.finger_height, dep, R, t, -1)
        return AntipodalGrasps(grasps, np.stack([i1[pi], i2[pi]], axis=1), alignment[pi], centred, deep, off)

    def _chunks(self, lengths: np.ndarray):
        out, lo, acc = [], 0, 0
        for i, n in enumerate(lengths):
            acc += int(n)
            if acc >= self.config.chunk_points:
                out.append((lo, i + 1))
                lo, acc = i + 1, 0
        if lo < len(lengths):
            out.append((lo, len(lengths)))
        return [(a, b) for a, b in out if lengths[a:b].sum() > 0]

    def _table_ok(self, centre, y, a0, c0, angles, width, depths, offs, up, h_table) -> np.ndarray:
        """(P, K, S, D): every finger and palm corner at least ``table_margin`` above the table."""
        g, cfg = self.config.gripper, self.config
        cosa, sina = np.cos(angles), np.sin(angles)
        ua, uy, uc = a0 @ up, y @ up, c0 @ up  # (P,)
        ux = ua[:, None] * cosa + uc[:, None] * sina  # (P, K): up . x
        uz = uc[:, None] * cosa - ua[:, None] * sina  # up . z
        ft, fb = g.finger_thickness, g.finger_base
        w = width / 2

        def low(u, lo, hi):  # lowest value of u * s over s in [lo, hi]
            return np.minimum(u * lo, u * hi)

        # Fingers and palm share the y span; the centre backs off by ``off`` along x.
        common = (centre @ up)[:, None] + low(uy[:, None], -(w + ft)[:, None], (w + ft)[:, None])  # (P, 1)
        palm = common + low(ux, -fb - g.palm_thickness, -fb) + low(uz, -g.palm_height / 2, g.palm_height / 2)
        zf = low(uz, -g.finger_height / 2, g.finger_height / 2)
        out = np.empty(ux.shape + (len(offs), len(depths)), dtype=bool)
        for si, off in enumerate(offs):
            shift = -off * ux
            for di, dep in enumerate(depths):
                finger = common + low(ux, -fb, dep) + zf
                out[:, :, si, di] = np.minimum(finger, palm) + shift >= h_table + cfg.table_margin
        return out


def sample_antipodal_grasps(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    subset: Optional[Int[np.ndarray, "M"]] = None,
    config: Optional[AntipodalConfig] = None,
    up: Sequence[float] = (0.0, 0.0, 1.0),
    table_height: Optional[float] = None,
) -> Float[np.ndarray, "G 17"]:
    """(G, 17) grasps, score = geometric confidence, object_id = -1 (the caller fills it)."""
    return (config or AntipodalConfig()).setup().sample(points, normals, subset, up, table_height).grasps
