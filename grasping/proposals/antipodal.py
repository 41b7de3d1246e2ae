"""Antipodal grasp proposals from the object's cross-sections (our own sampler, CPU, numpy).

Why this way: the grasping stage must propose grasps on whatever part the query names -- a glass's stem, a
lollipop's stick, a flat knife handle -- on clouds that are exact (the simulator's meshes) or noisy and
partial (a NeRF's). Pairing single points along normal rays needs clean normals and a dense far side, and a
global sample count starves small parts. Here every proposal is built from a *region* of the cloud, the
material between the gripper's pads, and the gripper is the robot's own (:mod:`robot.hardware.gripper`), so
a proposal is clear for the motion planner and the simulated fingers too.

1. **Seeds where the object is.** One seed per occupied ``seed_spacing`` voxel of the object's points: every
   part gets seeds in proportion to its extent, not its share of the points, so a 9 mm stem has as many per
   centimetre as a bowl.
2. **Local frame.** The principal axes of the object's points within ``frame_radius`` of the seed: closing
   axes are tried across the major axis (``closing_angles`` of them, and the major axis itself), approaches
   about each closing axis (``approach_angles``), from above first. Approaches from below the table, or
   pointing back towards the arm's shoulder (:mod:`robot.hardware.mount`) more than ``min_reach_alignment``
   allows, are not tried: the arm could not execute them.
3. **Cross-section.** For each orientation and fingertip depth (``depths``, the fingertips that far beyond the
   seed), the object's points in the slab the pads cover are binned along the closing axis; the run of
   occupied bins (gaps up to ``max_gap``) through the seed is the material the fingers close on. Its two ends
   are the contacts; the grasp centre moves to their midpoint, the row's width is their distance plus
   ``width_margin``.
4. **Collisions.** With the gripper open (``opening(width)``), no scene point may lie in a finger (pads and
   links, swept back to the pre-grasp pose of :mod:`robot.hardware.protocol`), between a pad and its contact
   (it would be touched first), or in the palm and body swept from the pre-grasp pose; no corner may go below
   the table (fingers ``finger_table_margin`` above it, palm and body ``gripper_table_margin``). Points within
   ``table_band`` of the table plane are the table (its plane stands in for them); the band widens to the
   cloud's own table noise (``table_noise_factor`` x the robust spread of the points near the plane), so a
   NeRF's rough table does not block every pinch. The deepest clear depth is kept per orientation, and the
   deepest of the shallower ones whose run is narrower by ``tip_width_step`` (a tip beyond a wider part).
5. **Friction and confidence.** Where the run's end reaches inside the pad's area (a convex point or edge of the
   object against the flat pad) the pad pushes along its own normal; where it touches only the pad's edge, the
   contact's normal is the mean normal of the points at that end of the run (``contact_patch``): both contacts must
   lie within the friction cone (``friction_coef``) about the pads' push, which rejects wedges and single walls.
   An orientation whose points' normals pass at some clear depth keeps to those depths (an exact cloud's choice is
   the normals'); face contacts give a grasp to orientations the normals reject at every depth (a NeRF's cloud). A run thinner than ``thin_width`` (a wire, a stick) has no usable
   normals; it counts as antipodal when the closing axis crosses the part's major axis within the cone. Confidence in [0, 1]: ``alignment`` (the worse contact's cosine from the
   points' normals, face contacts included; 1 = the pads press straight on) and ``contact`` (share of the pad's length the run covers), weighted by
   ``confidence_weights``, and ``balance`` (how near the object's centroid the closing axis passes: the weight's
   torque about it is what pivots a held object), ``balance_weight`` of the whole. At most ``max_per_seed`` grasps per seed are kept
   (best first), then near-duplicates merge (:mod:`grasping.proposals.nms`); in both, the grasps the normals
   confirm go before face-contact-only ones, so adding face contacts never displaces a grasp an exact cloud gave.

Everything is in the world frame (metres): ``up`` and ``table_height`` describe the table plane.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy.spatial import cKDTree

from robot.hardware.grasp_row import SCORE, empty_grasps, make_grasps
from grasping.point_cloud import voxel_downsample
from grasping.proposals.nms import NMSConfig, nms_indices
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper
from robot.hardware.mount import DEFAULT_MOUNT, ArmMount
from robot.hardware.protocol import DEFAULT_PROTOCOL, GraspProtocol

__all__ = ["AntipodalConfig", "AntipodalProposals", "AntipodalProposer", "table_band"]


def table_band(heights: Float[np.ndarray, "N"], least: float, noise_factor: float, most: float) -> float:
    """Height (m) above the table plane under which points are the table, from their ``heights`` above it: the
    robust spread (1.4826 MAD) of the points within 1 cm of the plane times ``noise_factor``, within
    [``least``, ``most``]; ``least`` when fewer than 50 points are that close (nothing to measure the noise on)."""
    z = np.asarray(heights, dtype=np.float64)
    near = z[np.abs(z) < 0.01]
    if len(near) < 50:
        return float(least)
    spread = 1.4826 * float(np.median(np.abs(near - np.median(near))))
    return float(np.clip(noise_factor * spread, least, most))


@dataclass
class AntipodalConfig:
    """Sampler settings (metres); ``setup()`` builds an :class:`AntipodalProposer`."""

    _target: type = field(default_factory=lambda: AntipodalProposer)
    gripper: ParallelGripper = field(default_factory=lambda: DEFAULT_GRIPPER)
    mount: ArmMount = field(default_factory=lambda: DEFAULT_MOUNT)
    protocol: GraspProtocol = field(default_factory=lambda: DEFAULT_PROTOCOL)
    seed_spacing: float = 0.01
    """One seed per occupied voxel of this side on the object."""
    max_seeds: int = 500
    """Seeds beyond this are subsampled uniformly (seeded), keeping every part's share of the voxels."""
    workers: Optional[int] = None
    """Threads the seeds are shared among (None: one per CPU core); the proposals do not depend on it."""
    frame_radius: float = 0.015
    """Object points within this of a seed give its local principal axes."""
    closing_angles: int = 4
    """Closing axes across the local major axis (evenly over 180 deg), plus the major axis itself."""
    approach_angles: int = 12
    """Approaches about each closing axis (evenly over 360 deg): 30 deg apart, so a side grasp under an overhang (a
    glass's stem) also comes 30 and 60 deg from above, which the arm reaches where a level one would drag the upper
    arm along the table."""
    max_approach_up: float = 0.2
    """Approaches whose direction points up by more than this (``x . up``) are not tried."""
    min_reach_alignment: float = -0.6
    """Lowest ``x . u`` tried, ``u`` the unit vector from the arm's shoulder to the seed: an approach pointing
    back at the arm cannot be executed."""
    depths: Tuple[float, ...] = (0.003, 0.006, 0.01, 0.015, 0.02, 0.03, 0.04)
    """Fingertip depths beyond the seed tried (at most the gripper's ``max_depth``: contacts on the pads). Finer where
    shallow: a part that stands 1 cm above a wider one (a cork over a bottle's lip) is held only by fingertips
    that stop between the two, a window of a few millimetres."""
    bin_size: float = 0.0005
    """Cross-section bins along the closing axis (the contacts' resolution)."""
    max_gap: float = 0.006
    """Empty stretches longer than this end the run of material the fingers close on."""
    width_margin: float = 0.006
    """The row's width is the contact distance plus this."""
    thin_width: float = 0.01
    """Runs thinner than this (a wire, a stick, a stem, a blade) carry no usable contact normals -- a few cloud
    points across, their neighbourhood normals tilted by the part's own curvature; they count as antipodal when the
    closing axis crosses the part's local major axis within the friction cone, which is what holds a thin cylinder or
    strip between two pads."""
    contact_patch: float = 0.003
    """Points this close to a contact's end of the run are its patch (for the alignment)."""
    friction_coef: float = 0.7
    """Pad-on-object friction assumed: where a pad's edge touches a sloped surface, a contact normal more than atan of
    this from the pad's push slips (a wedge, a cone's flank); a run whose two ends face the same way there (one wall
    seen edge-on) is no grasp at all."""
    contact_tolerance: float = 0.002
    """A point outside the run but no further than this beyond a contact does not block the pad."""
    collision_margin: Optional[float] = None
    """Gripper boxes are inflated by this for the point tests; None: the protocol's ``gripper_clearance`` (what the
    motion planner checks) plus half a millimetre of slack, so a proposal never fails the planner's test."""
    coarse_voxel: float = 0.005
    """Palm and body (far from the contacts) are tested against the cloud on a grid this coarse, their boxes
    inflated by half its diagonal."""
    finger_table_margin: float = 0.001
    gripper_table_margin: float = 0.006
    table_height: float = 0.0
    up: Tuple[float, float, float] = (0.0, 0.0, 1.0)
    table_band: float = 0.003
    """Least band above the table plane whose points are the table."""
    table_noise_factor: float = 3.0
    """The band widens to this times the robust spread (1.4826 MAD) of the points within 1 cm of the plane."""
    max_table_band: float = 0.008
    confidence_weights: Tuple[float, float] = (0.7, 0.3)
    """(alignment, contact); they should sum to 1."""
    balance_weight: float = 0.2
    """Share of the confidence that is the grasp's balance, ``1 - lever / lever_scale`` (at least 0): ``lever`` is the
    horizontal distance from the grasp centre to the object's centroid across the closing axis, the arm of the
    weight's torque about that axis, which only the pads' torsional friction resists (a saucepan held at the
    handle's end pivots out of a 10 cm lift; held near the pot it does not). The rest is alignment and contact."""
    lever_scale: float = 0.15
    max_per_seed: int = 6
    tip_width_step: Optional[float] = 0.004
    """A shallower grasp whose material between the pads is this much narrower than the deepest grasp's (same
    seed and orientation) holds another part (a tip beyond a wider one) and is kept beside it; None: deepest only."""
    nms: NMSConfig = field(default_factory=lambda: NMSConfig(translation_threshold=0.006, rotation_threshold_deg=15.0))
    """Merges near-duplicates only: the ranking, not the sampler, picks among nearby grasps on different parts."""
    seed: int = 0

    def setup(self) -> "AntipodalProposer":
        return self._target(self)


@dataclass
class AntipodalProposals:
    grasps: Float[np.ndarray, "G 17"]
    """World-frame rows, score = confidence, best first."""
    seed_index: Int[np.ndarray, "G"]
    """The seed (cloud index) each grasp was built from."""
    alignment: Float[np.ndarray, "G"]
    contact: Float[np.ndarray, "G"]
    confirmed: Bool[np.ndarray, "G"]
    """The points' normals pass the friction test (not a face contact alone)."""
    balance: Float[np.ndarray, "G"]
    """``1 - lever / lever_scale`` per grasp (see ``AntipodalConfig.balance_weight``)."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _voxel_seeds(points: np.ndarray, idx: np.ndarray, spacing: float, max_seeds: int, rng: np.random.Generator) -> np.ndarray:
    """One cloud index per occupied voxel (the point nearest the voxel's mean), at most ``max_seeds``."""
    p = points[idx]
    keys = np.floor(p / spacing).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = int(inv.max()) + 1
    mean = np.zeros((n, 3))
    np.add.at(mean, inv, p)
    mean /= np.bincount(inv, minlength=n)[:, None]
    d = np.linalg.norm(p - mean[inv], axis=1)
    order = np.lexsort((d, inv))
    first = order[np.r_[True, inv[order][1:] != inv[order][:-1]]]
    seeds = idx[first]
    if len(seeds) > max_seeds:
        seeds = np.sort(rng.choice(seeds, max_seeds, replace=False))
    return seeds


class AntipodalProposer:
    def __init__(self, config: AntipodalConfig) -> None:
        g = config.gripper
        if not config.depths or min(config.depths) < 0 or max(config.depths) > g.max_depth + 1e-9:
            raise ValueError(f"depths must lie in [0, {g.max_depth}] (the gripper's pads)")
        if config.seed_spacing <= 0 or config.bin_size <= 0:
            raise ValueError("seed_spacing and bin_size must be positive")
        if config.collision_margin is None:
            config = replace(config, collision_margin=config.protocol.gripper_clearance + 0.0005)
        self.config = config

    # -- the table -------------------------------------------------------------------------------
    def table_band(self, points: np.ndarray, up: np.ndarray, h: float) -> float:
        """Height above the table plane under which points are the table (at least ``table_band``)."""
        cfg = self.config
        return table_band(points @ up - h, cfg.table_band, cfg.table_noise_factor, cfg.max_table_band)

    # -- frames ----------------------------------------------------------------------------------
    def _orientations(self, major: np.ndarray, seed_pt: np.ndarray, up: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Approach (O, 3) and closing (O, 3) axes to try at one seed, most downward approaches first."""
        cfg = self.config
        e1 = _unit(major)
        # the first closing axis across the part is horizontal (parallel to the table): a part lying on the table is
        # pinched across with both fingertips at the same height
        e2 = np.cross(e1, up)
        if np.linalg.norm(e2) < 1e-6:
            e2 = np.cross(e1, np.array([1.0, 0, 0]) if abs(e1[0]) < 0.9 else np.array([0, 1.0, 0]))
        e2 = _unit(e2)
        e3 = np.cross(e1, e2)
        th = np.pi * np.arange(cfg.closing_angles) / max(cfg.closing_angles, 1)
        ys = np.concatenate([np.cos(th)[:, None] * e2 + np.sin(th)[:, None] * e3, e1[None]])
        down = -up
        a0 = down[None] - (ys @ down)[:, None] * ys
        weak = np.linalg.norm(a0, axis=1) < 1e-6  # closing axis vertical: every approach is horizontal
        if weak.any():
            alt = np.where(np.abs(ys[weak, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
            a0[weak] = np.cross(ys[weak], alt)
        a0 = _unit(a0)
        c0 = np.cross(a0, ys)
        phi = 2 * np.pi * np.arange(cfg.approach_angles) / cfg.approach_angles
        xs = np.cos(phi)[None, :, None] * a0[:, None] + np.sin(phi)[None, :, None] * c0[:, None]  # (Y, A, 3)
        yy = np.broadcast_to(ys[:, None], xs.shape)
        xs, yy = xs.reshape(-1, 3), yy.reshape(-1, 3)
        u = _unit(seed_pt - cfg.mount.shoulder)
        ok = (xs @ up <= cfg.max_approach_up + 1e-9) & (xs @ u >= cfg.min_reach_alignment)
        xs, yy = xs[ok], yy[ok]
        order = np.argsort(xs @ up, kind="stable")  # from above first
        return xs[order], yy[order]

    # -- everything ------------------------------------------------------------------------------
    def propose(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        colors: Optional[Float[np.ndarray, "N 3"]] = None,
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> Float[np.ndarray, "G 17"]:
        """World-frame grasps on the masked points, best first (the :class:`GraspProposer` interface)."""
        return self.propose_detailed(points, normals, object_mask).grasps

    def propose_detailed(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> AntipodalProposals:
        """Grasps on the ``object_mask`` points, collision-checked against all ``points`` (world frame)."""
        cfg, g = self.config, self.config.gripper
        points = np.asarray(points, dtype=np.float64)
        normals = None if normals is None else _unit(np.asarray(normals, dtype=np.float64))
        up = _unit(np.asarray(cfg.up, dtype=np.float64))
        h = float(cfg.table_height)
        empty = AntipodalProposals(empty_grasps(), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, bool),
                                   np.zeros(0))
        if len(points) == 0:
            return empty
        band = self.table_band(points, up, h)
        above = points @ up > h + band
        mask = np.ones(len(points), bool) if object_mask is None else np.asarray(object_mask, bool)
        obj_idx = np.flatnonzero(mask & above)
        if len(obj_idx) == 0:
            return empty
        rng = np.random.default_rng(cfg.seed)
        seeds = _voxel_seeds(points, obj_idx, cfg.seed_spacing, cfg.max_seeds, rng)

        obst = np.flatnonzero(above)
        scene = _Obstacles(points[obst], mask[obst], None if normals is None else normals[obst], cfg)
        obj_tree = cKDTree(points[obj_idx])
        frames = obj_tree.query_ball_point(points[seeds], r=cfg.frame_radius, workers=-1)
        runs = scene.object_tree.query_ball_point(points[seeds], r=scene.run_radius, workers=-1)

        centroid = points[obj_idx].mean(axis=0)  # the weight's point of application, as far as the cloud tells

        def at_seed(job):
            s, fr, rp = job
            p0 = points[s]
            local = points[obj_idx[fr]] - p0
            major = np.linalg.eigh(local.T @ local)[1][:, 2] if len(local) >= 3 else np.array([1.0, 0.0, 0.0])
            xs, ys = self._orientations(major, p0, up)
            if len(xs) == 0 or not rp:
                return None
            near = np.asarray(scene.fine_tree.query_ball_point(p0, r=scene.near_radius), np.int64)
            far = np.asarray(scene.coarse_tree.query_ball_point(p0, r=scene.far_radius), np.int64)
            return self._at_seed(p0, xs, ys, _unit(major), scene, scene.object_rows[np.asarray(rp, np.int64)], near, far, up, h)

        rows, seed_of, aligns, contacts, confirms, balances = [], [], [], [], [], []
        # Seeds are independent and numpy releases the GIL in their array work: threads, results in seed order.
        workers = max(1, min(cfg.workers or (os.cpu_count() or 1), len(seeds)))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            outs = list(pool.map(at_seed, zip(seeds, frames, runs))) if workers > 1 else [at_seed(j) for j in zip(seeds, frames, runs)]
        for s, out in zip(seeds, outs):
            if out is None:
                continue
            R, t, width, depth, align, contact, is_tip, confirmed = out
            balance = self._balance(R, t, centroid, up)
            conf = np.clip(cfg.confidence_weights[0] * align + cfg.confidence_weights[1] * contact, 0, 1)
            conf = (1 - cfg.balance_weight) * conf + cfg.balance_weight * balance
            # the cap applies to the deepest grasps and to the tips separately: a tip's pads hold less material, so
            # its contact share (and confidence) is lower by construction, and the ranking, not the cap, must judge it.
            # Grasps the points' normals confirm come first; face-contact-only grasps fill the places left.
            order = np.lexsort((-conf, ~confirmed))
            keep = np.concatenate([order[~is_tip[order]][: cfg.max_per_seed], order[is_tip[order]][: cfg.max_per_seed]])
            rows.append(make_grasps(conf[keep], width[keep], g.finger_width, depth[keep], R[keep], t[keep], -1))
            seed_of.append(np.full(len(keep), s))
            aligns.append(align[keep])
            contacts.append(contact[keep])
            confirms.append(confirmed[keep])
            balances.append(balance[keep])
        if not rows:
            return empty
        grasps = np.concatenate(rows)
        seed_of, align, contact = np.concatenate(seed_of), np.concatenate(aligns), np.concatenate(contacts)
        confirmed, balance = np.concatenate(confirms), np.concatenate(balances)
        # a face-contact-only grasp never merges away a normal-confirmed duplicate, whatever their scores
        kept = nms_indices(grasps, cfg.nms, priority=confirmed.astype(np.int64))
        kept = kept[np.argsort(-grasps[kept, SCORE], kind="stable")]  # best first by score
        return AntipodalProposals(grasps[kept], seed_of[kept], align[kept], contact[kept], confirmed[kept], balance[kept])

    def _at_seed(self, p0, xs, ys, major, scene: "_Obstacles", run_pts: np.ndarray, near: np.ndarray, far: np.ndarray, up, h):
        """Every orientation's deepest clear grasp at one seed, and its tip grasp where there is one: (R, t, width,
        depth, alignment, contact, is_tip, confirmed by the normals), or None.

        Cheapest tests first: the cross-section (object points near the seed), the contact normals, the table
        (analytic), then the fingers against the fine cloud and the palm and body against the coarse one, each on
        the (depth, orientation) pairs still open.
        """
        cfg, g = self.config, self.config.gripper
        m, pre = cfg.collision_margin, cfg.protocol.pre_grasp_distance
        zs = np.cross(xs, ys)
        depths = np.asarray(cfg.depths, dtype=np.float64)[::-1]  # deepest first
        O, D = len(xs), len(depths)
        hz = g.finger_width / 2
        half_open_max = g.max_opening / 2

        # 3: the run of material through the seed in the pads' slab, per (depth, orientation), from the object's
        # points near the seed.
        rel = (scene.points[run_pts] - p0).astype(np.float32)
        A, B, C = (v.astype(np.float32) @ rel.T for v in (xs, ys, zs))  # (O, M)
        C = np.abs(C)
        o_i, n_i = np.nonzero((C <= hz) & (np.abs(B) < half_open_max) & (A <= depths[0]) & (A >= depths[-1] - g.pad_length))
        if len(o_i) == 0:
            return None
        a_s, b_s = A[o_i, n_i], B[o_i, n_i]
        bs = cfg.bin_size
        nbins = int(math.ceil(half_open_max / bs))
        bins = np.clip(np.floor(b_s / bs).astype(np.int64) + nbins, 0, 2 * nbins - 1)
        d_i, r_i = np.nonzero((a_s[None] <= depths[:, None]) & (a_s[None] >= depths[:, None] - g.pad_length))
        occ = np.zeros((D, O, 2 * nbins), dtype=bool)
        occ[d_i, o_i[r_i], bins[r_i]] = True
        lo_bin, hi_bin = _runs(occ, nbins, max(1, int(round(cfg.max_gap / bs))))  # (D, O); -1: no run
        has = lo_bin >= 0
        b_lo = np.where(has, (lo_bin - nbins) * bs, 0.0)
        b_hi = np.where(has, (hi_bin - nbins + 1) * bs, 0.0)
        w_c = b_hi - b_lo
        ok = has & (w_c + cfg.width_margin <= g.max_opening)
        if not ok.any():
            return None
        # the run's own points, keyed by (depth, orientation)
        o_r = o_i[r_i]
        inrun = ok[d_i, o_r] & (bins[r_i] >= lo_bin[d_i, o_r]) & (bins[r_i] <= hi_bin[d_i, o_r])
        key = d_i[inrun] * O + o_r[inrun]
        rr = r_i[inrun]
        holds, align = self._alignment(key, b_s[rr], a_s[rr], C[o_i[rr], n_i[rr]], np.repeat(depths, O), scene.normals,
                                       run_pts[n_i[rr]], ys[o_i[rr]], b_lo.ravel(), b_hi.ravel(), D * O)
        across = np.sqrt(np.clip(1.0 - (ys @ major) ** 2, 0.0, 1.0))  # (O,): 1 = closing at right angles to the part
        thin = (w_c < cfg.thin_width).ravel()
        align = np.where(thin, np.broadcast_to(across[None], (D, O)).ravel(), align)
        holds = np.where(thin, align, holds)
        cone = math.cos(math.atan(cfg.friction_coef))
        by_normals = align.reshape(D, O) >= cone
        ok &= holds.reshape(D, O) >= cone
        width = w_c + cfg.width_margin
        shift = 0.5 * (b_lo + b_hi)
        half_o = g.openings(width) / 2

        # 4a: the table, for every box at the grasp and swept back to the pre-grasp pose (analytic).
        ux, uy, uz = xs @ up, ys @ up, zs @ up
        base = (p0 @ up - h) + shift * uy[None]

        def low(u, lo, hi):
            return np.minimum(u * lo, u * hi)

        dd = depths[:, None]
        fy = half_o + g.finger_thickness
        finger_low = base + low(ux[None], dd - g.finger_length - pre, dd) + low(uy[None], -fy, fy) + low(uz[None], -hz, hz)
        gy, gz = max(g.palm_half_width, g.body_half_width), max(g.palm_half_height, g.body_half_height)
        palm_low = (base + low(ux[None], dd - g.finger_length - g.palm_depth - g.body_length - pre, dd - g.finger_length)
                    + low(uy[None], -gy, gy) + low(uz[None], -gz, gz))
        ok &= (finger_low >= cfg.finger_table_margin) & (palm_low >= cfg.gripper_table_margin)
        if not ok.any():
            return None

        # 4b: fingers (pads, links) and the pads' closing sweep at the grasp pose, against the fine cloud.
        ok &= ~self._blocked(ok, p0, xs, ys, zs, scene.points[near], shift, half_o, w_c, depths, m, fingers=True)
        if not ok.any():
            return None
        # 4c: palm and body swept from the pre-grasp pose (with the fingers' stretch behind the palm face), against
        # the coarse cloud, inflated by its voxel.
        if len(far):
            ok &= ~self._blocked(ok, p0, xs, ys, zs, scene.coarse[far], shift, half_o, w_c, depths, scene.coarse_margin,
                                 fingers=False)
        # An orientation that the points' normals accept at some clear depth keeps to those depths (exact clouds: the
        # normals' choice); face contacts give a grasp to the orientations the normals reject at every depth (a NeRF's).
        ok = np.where((ok & by_normals).any(axis=0)[None], ok & by_normals, ok)
        chosen = np.where(ok.any(axis=0), np.argmax(ok, axis=0), -1)  # depths are deepest first
        o_ok = np.flatnonzero(chosen >= 0)
        if len(o_ok) == 0:
            return None
        di = chosen[o_ok]
        n_deepest = len(o_ok)
        if cfg.tip_width_step is not None:
            # A tip: a shallower clear depth whose run is narrower than the deepest one's holds other material (a
            # cork above a bottle's lip, a nib beyond its barrel); the deepest such depth is kept too.
            tip = np.zeros_like(ok)
            tip[:, o_ok] = ok[:, o_ok] & (w_c[:, o_ok] < w_c[di, o_ok][None] - cfg.tip_width_step)
            tip_d = np.where(tip.any(axis=0), np.argmax(tip, axis=0), -1)
            o_tip = np.flatnonzero(tip_d >= 0)
            o_ok, di = np.concatenate([o_ok, o_tip]), np.concatenate([di, tip_d[o_tip]])

        # 5: confidence of the chosen grasps.
        want = np.full(D * O, -1, dtype=np.int64)
        want[di * O + o_ok] = np.arange(len(o_ok))
        k = want[key]
        sel = k >= 0
        contact = self._contact(k[sel], a_s[rr[sel]], depths[di], len(o_ok))
        R = np.stack([xs[o_ok], ys[o_ok], zs[o_ok]], axis=2)
        t = p0[None] + shift[di, o_ok][:, None] * ys[o_ok]
        is_tip = np.arange(len(o_ok)) >= n_deepest
        confirmed = by_normals[di, o_ok]
        return R, t, width[di, o_ok], depths[di], align.reshape(D, O)[di, o_ok], contact, is_tip, confirmed

    def _balance(self, R: np.ndarray, t: np.ndarray, centroid: np.ndarray, up: np.ndarray) -> np.ndarray:
        """Per grasp, ``1 - lever / lever_scale`` in [0, 1]: ``lever`` is the arm of the weight (along ``-up``, at
        ``centroid``) about the closing axis through the grasp centre, ``|((centroid - t) x up) . y|``."""
        r = centroid[None] - t
        lever = np.abs(np.einsum("ij,ij->i", np.cross(r, up[None]), R[:, :, 1]))
        return np.clip(1.0 - lever / self.config.lever_scale, 0.0, 1.0)

    def _blocked(self, ok, p0, xs, ys, zs, pts, shift, half_o, w_c, depths, margin, fingers: bool) -> np.ndarray:
        """(D, O): the open (depth, orientation) pairs whose gripper boxes hold one of ``pts``."""
        cfg, g = self.config, self.config.gripper
        pre, hz = cfg.protocol.pre_grasp_distance, g.finger_width / 2
        D, O = ok.shape
        blocked = np.zeros((D, O), dtype=bool)
        oo = np.flatnonzero(ok.any(axis=0))
        if len(pts) == 0 or len(oo) == 0:
            return blocked
        rel = (pts - p0).astype(np.float32)
        A = xs[oo].astype(np.float32) @ rel.T
        C = np.abs(zs[oo].astype(np.float32) @ rel.T)
        if fingers:
            a_hi, a_lo, c_hi = depths[0] + margin, depths[-1] - g.finger_length - margin, hz + margin
        else:
            a_hi = depths[0] - g.finger_length + margin
            a_lo = depths[-1] - g.finger_length - g.palm_depth - g.body_length - pre - margin
            c_hi = max(g.palm_half_height, g.body_half_height) + margin
        k_o, k_p = np.nonzero((C <= c_hi) & (A <= a_hi) & (A >= a_lo))
        if len(k_o) == 0:
            return blocked
        po = oo[k_o]
        a, c = A[k_o, k_p], C[k_o, k_p]
        b = np.einsum("ij,ij->i", rel[k_p], ys[po].astype(np.float32))
        cd, cr = np.nonzero(ok[:, po])  # every open depth of each row's orientation
        po, a, b, c = po[cr], a[cr], b[cr], c[cr]
        bp = np.abs(b - shift[cd, po])
        ho, d_ = half_o[cd, po], depths[cd]
        if fingers:
            hit = (a <= d_ + margin) & (a >= d_ - g.finger_length - margin) & (bp >= ho - margin) \
                & (bp <= ho + g.finger_thickness + margin)
            hit |= ((a >= d_ - g.pad_length) & (a <= d_ + margin) & (c <= hz)
                    & (bp > w_c[cd, po] / 2 + cfg.contact_tolerance) & (bp < ho - margin))
        else:
            xp = d_ - g.finger_length
            xb = xp - g.palm_depth
            wide = np.maximum(g.palm_half_width, ho + g.finger_thickness)
            hit = (a <= xp + margin) & (a >= xp - g.palm_depth - pre - margin) & (bp <= wide + margin) \
                & (c <= g.palm_half_height + margin)
            hit |= ((a <= xb + margin) & (a >= xb - g.body_length - pre - margin) & (bp <= g.body_half_width + margin)
                    & (c <= g.body_half_height + margin))
        blocked[cd[hit], po[hit]] = True
        return blocked

    def _contact(self, k: np.ndarray, a: np.ndarray, depth: np.ndarray, n: int) -> np.ndarray:
        """Share of each grasp's pad length (along the approach) that the run of material covers."""
        pad = self.config.gripper.pad_length
        a_lo, a_hi = np.full(n, np.inf), np.full(n, -np.inf)
        if len(k):
            order = np.lexsort((a, k))
            ks, as_ = k[order], a[order]
            first = np.r_[True, ks[1:] != ks[:-1]]
            last = np.r_[ks[1:] != ks[:-1], True]
            a_lo[ks[first]], a_hi[ks[last]] = as_[first], as_[last]
        span = np.minimum(a_hi, depth) - np.maximum(a_lo, depth - pad)
        return np.clip(np.where(np.isfinite(span), span, 0.0) / pad, 0.0, 1.0)

    def _alignment(self, key, b, a, c, key_depth, normals, idx, y, b_lo, b_hi, n) -> Tuple[np.ndarray, np.ndarray]:
        """Per key (depth, orientation), the worse side's cosine between its contact normal and the pad's push: for
        the friction test (face contacts count 1), and from the points' normals alone (the confidence's alignment,
        so that the grasps the normals already accepted keep their order).

        A flat pad touching a convex point of the object (a support point, an edge) pushes along its own normal,
        whatever the points' normals say: that is a *face contact* (cosine 1), recognised by the end's patch (the
        run's points within ``contact_patch`` of that end) reaching inside the pad's area by more than
        ``contact_patch / friction_coef`` on every side -- a surface sloping away from the pad faster than the
        friction cone allows reaches the patch's depth only within that distance of the pad's edge. Otherwise the
        pad's edge touches a sloped surface, whose normal is the mean normal of the patch (robust to noise; 0.5
        when the cloud has no normals). The face test needs no normals, which is what a NeRF's cloud gets wrong:
        smoothed over a cylinder's equator, missing on a box's walls seen edge-on."""
        cfg, g = self.config, self.config.gripper
        width = b_hi[key] - b_lo[key]
        patch = np.minimum(cfg.contact_patch, 0.25 * width)
        inset = patch / cfg.friction_coef
        dep = key_depth[key]
        inside_pad = (a >= dep - g.pad_length + inset) & (a <= dep - inset) & (c <= g.finger_width / 2 - inset)
        nrm = None if normals is None else normals[idx]
        holds, out = np.ones(n), np.ones(n)
        for side, sign in ((b <= b_lo[key] + patch, -1.0), (b >= b_hi[key] - patch, 1.0)):
            face = np.zeros(n, dtype=bool)
            face[key[side & inside_pad]] = True
            if nrm is None:
                holds = np.minimum(holds, np.where(face, 1.0, 0.5))
                out = np.minimum(out, 0.5)
                continue
            k = key[side]
            mean = np.stack([np.bincount(k, weights=nrm[side, j], minlength=n) for j in range(3)], axis=1)
            push = np.zeros((n, 3))
            push[k] = sign * y[side]  # every point of a key has the same closing axis
            length = np.linalg.norm(mean, axis=1)
            cos = np.where(length > 1e-9, np.einsum("ij,ij->i", mean, push) / np.maximum(length, 1e-12), 0.0)
            holds = np.minimum(holds, np.where(face, 1.0, cos))
            out = np.minimum(out, cos)
        return np.clip(holds, 0.0, 1.0), np.clip(out, 0.0, 1.0)


class _Obstacles:
    """The scene points above the table band: fine (as given) near the fingers, coarse for palm and body."""

    def __init__(self, points: np.ndarray, is_object: np.ndarray, normals: Optional[np.ndarray], cfg: AntipodalConfig) -> None:
        g = cfg.gripper
        self.points, self.is_object, self.normals = points, is_object, normals
        self.fine_tree = cKDTree(points)
        self.object_rows = np.flatnonzero(is_object)
        self.object_tree = cKDTree(points[self.object_rows] if len(self.object_rows) else np.zeros((0, 3)))
        self.run_radius = math.sqrt(max(cfg.depths) ** 2 + g.pad_length ** 2 + (g.max_opening / 2) ** 2 + (g.finger_width / 2) ** 2)
        coarse, _, _ = voxel_downsample(points, cfg.coarse_voxel) if len(points) else (points, None, None)
        self.coarse = coarse
        self.coarse_tree = cKDTree(coarse if len(coarse) else np.zeros((0, 3)))
        # a voxel's mean lies within half its diagonal of the points it stands for
        self.coarse_margin = cfg.collision_margin + 0.5 * math.sqrt(3) * cfg.coarse_voxel
        d_max = max(cfg.depths)
        half_y = g.max_opening / 2 + g.finger_thickness + cfg.collision_margin
        self.near_radius = math.sqrt((g.finger_length + d_max) ** 2 + half_y**2 + (g.finger_width / 2 + cfg.collision_margin) ** 2)
        back = g.finger_length + g.palm_depth + g.body_length + cfg.protocol.pre_grasp_distance
        self.far_radius = math.sqrt((back + d_max) ** 2 + max(g.palm_half_width, half_y) ** 2
                                    + max(g.palm_half_height, g.body_half_height) ** 2) + self.coarse_margin


def _runs(occupied: Bool[np.ndarray, "D O K"], centre: int, gap: int) -> Tuple[np.ndarray, np.ndarray]:
    """First and last bin of the run of occupied bins through ``centre`` (empty stretches shorter than ``gap``
    bins bridged), per leading index; -1 where the centre bin is empty."""
    D, O, K = occupied.shape
    occ = occupied.reshape(-1, K)
    has = occ[:, centre]
    empty = (~occ).astype(np.int32)
    csum = np.concatenate([np.zeros((len(occ), 1), np.int32), np.cumsum(empty, axis=1)], axis=1)
    starts = np.arange(K - gap + 1)
    all_empty = (csum[:, starts + gap] - csum[:, starts]) == gap  # window [k, k + gap) empty
    idx = np.arange(K)
    # forward: the first all-empty window at or after the centre ends the run; else the last occupied bin
    fwd = np.where(all_empty & (starts >= centre)[None], starts[None], K)
    k_f = fwd.min(axis=1)
    last_occ = np.where(occ, idx[None], -1).max(axis=1)
    hi = np.where(k_f < K, k_f - 1, last_occ)
    # backward: the last all-empty window ending at or before the centre
    bwd = np.where(all_empty & (starts + gap - 1 <= centre)[None], starts[None] + gap - 1, -1)
    k_b = bwd.max(axis=1)
    first_occ = np.where(occ, idx[None], K).min(axis=1)
    lo = np.where(k_b >= 0, k_b + 1, first_occ)
    lo, hi = np.where(has, lo, -1), np.where(has, hi, -1)
    return lo.reshape(D, O), hi.reshape(D, O)
