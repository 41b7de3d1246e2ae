"""Grasp feasibility as the paper defines it (appendix "Motion Planning"): a grasp is feasible if the
arm can go pre-grasp -> grasp -> post-grasp without collision, the pre-grasp 5 cm back along the
approach, the post-grasp 10 cm up in world z, the path the joint-space linear interpolation between
IK solutions, and the 180 deg wrist flip allowed.

Collision model (deliberately simple and conservative, metres, world frame):

* arm links: capsules between the UR5 joint frames (radii 5–6 cm, offsets along the joint axes as on
  the real arm); the static base is not checked, the shoulder is checked against the cloud only;
* gripper: the boxes of :class:`robot.hardware.gripper.ParallelGripper` (the robot's ``gripper``: pads,
  finger links, palm, body up to the flange) in the grasp frame, the fingers opened for the approach — the
  same boxes the grasp-proposal sampler checks and the simulated gripper is built from;
* table: the plane z = ``table_height``; links must stay ``table_margin`` above it, the gripper body a
  little less, the fingertips may touch it;
* scene: a point cloud (scipy cKDTree). Points within ``table_point_band`` of the table are the table
  (handled by the plane) and dropped. Points inside the jaws at the grasp pose are the object being
  grasped and are ignored; during the lift, points within ``lift_ignore_radius`` of the grasp centre
  (or the given ``object_points``) move with the gripper and are ignored too.

Checks run cheapest first, so a rejected grasp costs little. Every rejection carries a reason
sentence (mentioning "table", "point cloud", "unreachable", "joint limits", ...).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import List, Literal, Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Float
from scipy.spatial import cKDTree

from robot.hardware.protocol import DEFAULT_PROTOCOL, GraspProtocol
from robot.hardware.grasp_row import GraspRow
from robot.hardware.transforms import rigid_inverse
from robot.kinematics import UR5_A, UR5_D, RobotSetup
from robot.workspace import Workspace


TABLE_SKIP, TABLE_BOTH, TABLE_FAR_END = 0, 1, 2


def _is_finger(box_name: str) -> bool:
    """Pads and finger links may touch the table (compliant pads); palm and body may not."""
    return "finger" in box_name


@dataclass
class ArmGeometry:
    """Capsules approximating the UR5's moving links, built from the DH joint frames.

    On the real arm the upper-arm tube sits ``shoulder_offset`` along the shoulder axis from the DH
    plane and the forearm ``elbow_offset`` back towards it (UR5: 135.85 mm and 119.7 mm).
    """

    shoulder_offset: float = 0.13585
    elbow_offset: float = 0.1197
    shoulder_radius: float = 0.06
    upper_arm_radius: float = 0.06
    elbow_radius: float = 0.06
    forearm_radius: float = 0.05
    wrist_radius: float = 0.05
    sample_spacing: float = 0.02
    """Capsule axes are sampled this densely for the point-cloud test (sphere union; error < 1 mm)."""

    def capsules(self, frames: Float[np.ndarray, "M 7 4 4"]) -> Tuple[List[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Names, end points a (M, L, 3), b (M, L, 3), radii (L,) and each capsule's table test
        (``TABLE_*``: the shoulder turns only about the vertical, and the upper arm's shoulder end with it,
        so their heights never change and are not tested)."""
        o = frames[:, :, :3, 3]
        z = frames[:, :, :3, 2]
        s, fo = self.shoulder_offset, self.shoulder_offset - self.elbow_offset
        spec = [
            ("shoulder", o[:, 1], o[:, 1] + s * z[:, 1], self.shoulder_radius, TABLE_SKIP),
            ("upper arm", o[:, 1] + s * z[:, 1], o[:, 2] + s * z[:, 2], self.upper_arm_radius, TABLE_FAR_END),
            ("elbow", o[:, 2] + fo * z[:, 2], o[:, 2] + s * z[:, 2], self.elbow_radius, TABLE_BOTH),
            ("forearm", o[:, 2] + fo * z[:, 2], o[:, 3] + fo * z[:, 3], self.forearm_radius, TABLE_BOTH),
            ("wrist 1", o[:, 3] + fo * z[:, 3], o[:, 4], self.wrist_radius, TABLE_BOTH),
            ("wrist 2", o[:, 4], o[:, 5], self.wrist_radius, TABLE_BOTH),
            ("wrist 3", o[:, 5], o[:, 6], self.wrist_radius, TABLE_BOTH),
        ]
        names = [n for n, *_ in spec]
        a = np.stack([x[1] for x in spec], axis=1)
        b = np.stack([x[2] for x in spec], axis=1)
        radii = np.array([x[3] for x in spec])
        table = np.array([x[4] for x in spec])
        return names, a, b, radii, table

    @staticmethod
    def lowest_points(a: np.ndarray, b: np.ndarray, radii: np.ndarray, table: np.ndarray) -> np.ndarray:
        """(M, L) lowest z of each capsule that the table test covers (+inf for the others)."""
        z = np.where(table == TABLE_FAR_END, b[..., 2], np.minimum(a[..., 2], b[..., 2])) - radii
        return np.where(table == TABLE_SKIP, np.inf, z)

    def link_lengths(self) -> np.ndarray:
        """Capsule axis lengths (constant: the links are rigid)."""
        s, fo = self.shoulder_offset, self.shoulder_offset - self.elbow_offset
        return np.array([s, -UR5_A[1], self.elbow_offset, -UR5_A[2], UR5_D[3] - fo, UR5_D[4], UR5_D[5]])


@dataclass
class GraspPlan:
    """The outcome of planning one grasp. Joint vectors are radians; poses are world-frame TCP poses."""

    feasible: bool
    reason: str
    """'ok' when feasible, else one sentence saying why not."""
    grasp: Optional[GraspRow] = None
    q_start: Optional[Float[np.ndarray, "6"]] = None
    q_pre: Optional[Float[np.ndarray, "6"]] = None
    q_grasp: Optional[Float[np.ndarray, "6"]] = None
    q_post: Optional[Float[np.ndarray, "6"]] = None
    path: Optional[Float[np.ndarray, "M 6"]] = None
    """Joint-space linear interpolation pre-grasp -> grasp -> post-grasp (what was collision-checked)."""
    grasp_index_in_path: int = 0
    transit: Optional[Float[np.ndarray, "K 6"]] = None
    """q_start -> pre-grasp, linear in joint space (a UR moveJ), checked when ``check_transit``."""
    T_pre: Optional[Float[np.ndarray, "4 4"]] = None
    T_grasp: Optional[Float[np.ndarray, "4 4"]] = None
    T_post: Optional[Float[np.ndarray, "4 4"]] = None
    open_width: float = 0.0
    flipped: bool = False
    """Whether the chosen branch realises the grasp rotated 180 deg about its approach."""
    branches_tried: int = 0

    @property
    def waypoints(self) -> Float[np.ndarray, "3 6"]:
        if not self.feasible:
            raise ValueError(f"an infeasible plan has no waypoints ({self.reason})")
        return np.stack([self.q_pre, self.q_grasp, self.q_post])


@dataclass
class MotionPlannerConfig:
    """Pre/post-grasp geometry, path resolution and collision margins (metres, radians)."""

    _target: type = field(default_factory=lambda: MotionPlanner)
    robot: RobotSetup = field(default_factory=RobotSetup)
    arm: ArmGeometry = field(default_factory=ArmGeometry)
    protocol: GraspProtocol = field(default_factory=lambda: DEFAULT_PROTOCOL)
    """Pre-grasp distance and lift height."""
    interpolation_steps: int = 10
    """At least this many intervals per path segment..."""
    max_joint_step: float = 0.02
    """...and no joint moves more than this between checked configurations (0.02 rad ~ 2 cm at full reach)."""
    table_height: float = 0.0
    table_margin: float = 0.02
    """Arm links keep this clearance above the table."""
    gripper_table_margin: float = 0.005
    """Palm and gripper body keep this clearance."""
    finger_table_margin: float = -0.002
    """Fingertips may touch the table (compliant pads, rounding of the grasp depth)."""
    table_point_band: float = 0.01
    """Cloud points lower than table_height + this are the table itself and are dropped."""
    cloud_margin: float = 0.01
    """Arm links keep this clearance from cloud points."""
    object_attach_radius: float = 0.01
    """With ``object_points`` given, cloud points this close to one of them are the grasped object's and travel with
    the gripper on the lift (a perceived cloud samples the object where its extraction did not)."""
    lift_ignore_radius: float = 0.08
    """During the lift, cloud points this close to the grasp centre travel with the object and are ignored
    (used when no ``object_points`` are given)."""
    check_transit: bool = True
    """Also check q_start -> pre-grasp (what the driver's first moveJ does)."""
    max_branch_jump: float = 1.0
    """Largest joint change allowed between pre-grasp, grasp and post-grasp (a bigger one is a branch switch)."""
    max_approach_deviation: float = 0.02
    """The TCP may stray this far from the straight approach line during the joint-space interpolation
    (``approach_path="joint"``)."""
    approach_path: Literal["linear", "joint"] = "linear"
    """How the arm moves pre-grasp -> grasp -> post-grasp: ``linear`` along the straight TCP lines (the driver's
    moveL and the simulated gripper; checked on IK solutions every ``linear_step`` along them, each the nearest to the
    last, so the checked joints follow the line to a millimetre), or ``joint``, the paper's one linear interpolation
    between the three IK configurations (moveJ; the TCP may stray ``max_approach_deviation`` off the line, too far
    for a pinch under a glass's bowl)."""
    linear_step: float = 0.005
    """Spacing (m) of the IK solutions along a straight approach or lift."""
    max_linear_joint_step: float = 0.3
    """A larger joint change between neighbouring IK solutions along a straight line is a branch switch (the
    controller's moveL would fail there)."""
    singularity_margin: float = 0.05
    """Reject configurations with |sin q5| below this (wrist singularity: unstable IK, fast wrist spins)."""
    workspace: Workspace = field(default_factory=Workspace)
    """The TCP box the driver enforces; transit, approach and lift are checked against it exactly as the
    driver will check them, so a feasible plan is never refused at execution."""

    def setup(self, scene_points: Optional[Float[np.ndarray, "P 3"]] = None) -> "MotionPlanner":
        return self._target(self, scene_points)


class MotionPlanner:
    """The arm's motion planning for grasps (not grasp *proposals*: :mod:`grasping.proposals`) against one scene;
    the scene's KD-tree is built once and shared by all grasps."""

    def __init__(self, config: MotionPlannerConfig, scene_points: Optional[Float[np.ndarray, "P 3"]] = None) -> None:
        self.config = config
        self.robot = config.robot
        self.set_scene(scene_points)

    # -- scene ---------------------------------------------------------------------------------
    def set_scene(self, scene_points: Optional[Float[np.ndarray, "P 3"]]) -> None:
        self.points: Optional[np.ndarray] = None
        self.tree: Optional[cKDTree] = None
        if scene_points is None:
            return
        pts = np.asarray(scene_points, dtype=float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        pts = pts[pts[:, 2] > self.config.table_height + self.config.table_point_band]
        if len(pts):
            self.points, self.tree = pts, cKDTree(pts)

    # -- geometry helpers ------------------------------------------------------------------------
    def _gripper_boxes(self, grasp: GraspRow) -> Tuple[List[str], np.ndarray, np.ndarray]:
        """Names, centres (K, 3) and half extents (K, 3) of the open gripper's boxes in the grasp frame."""
        boxes = self.robot.gripper.grasp_boxes(grasp.width, grasp.depth)
        return [b.name for b in boxes], np.stack([b.center for b in boxes]), np.stack([b.half for b in boxes])

    def waypoint_poses(self, grasp: GraspRow) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World TCP poses of pre-grasp, grasp and post-grasp."""
        T_grasp = self.robot.tcp_from_grasp(grasp.pose, grasp.depth)
        T_pre = T_grasp.copy()
        T_pre[:3, 3] -= self.config.protocol.pre_grasp_distance * grasp.approach
        T_post = T_grasp.copy()
        T_post[2, 3] += self.config.protocol.lift_height
        return T_pre, T_grasp, T_post

    def interpolate(self, q0: np.ndarray, q1: np.ndarray) -> Float[np.ndarray, "K 6"]:
        """Joint-space straight line q0 -> q1 (both ends included), as a UR moveJ executes it."""
        span = float(np.max(np.abs(q1 - q0)))
        n = max(self.config.interpolation_steps, int(math.ceil(span / self.config.max_joint_step)))
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        return q0[None] + t * (q1 - q0)[None]

    def _excluded(self, grasp: GraspRow, lift: bool, object_tree: Optional[cKDTree]) -> Optional[np.ndarray]:
        """Mask of cloud points that belong to the grasped object (ignored in collision tests)."""
        if self.points is None:
            return None
        lo, hi = self.robot.gripper.between_fingers(grasp.width, grasp.depth)
        local = (self.points - grasp.center) @ grasp.rotation
        mask = np.all((local >= lo - 1e-9) & (local <= hi + 1e-9), axis=1)
        if lift:
            if object_tree is not None:
                d, _ = object_tree.query(self.points, k=1, distance_upper_bound=self.config.object_attach_radius)
                mask |= np.isfinite(d)
            else:
                mask |= np.linalg.norm(self.points - grasp.center, axis=1) < self.config.lift_ignore_radius
        return mask

    # -- collision tests ----------------------------------------------------------------------------
    def _cloud_hit(self, centres: np.ndarray, radii: np.ndarray, excluded: Optional[np.ndarray]) -> Optional[int]:
        """Index of the first query sphere containing a non-excluded cloud point, else None."""
        assert self.tree is not None
        counts = self.tree.query_ball_point(centres, radii, return_length=True)
        for i in np.flatnonzero(counts):
            if excluded is None:
                return int(i)
            idx = self.tree.query_ball_point(centres[i], radii[i])
            if not np.all(excluded[idx]):
                return int(i)
        return None

    def _box_cloud_hit(self, T: np.ndarray, centre: np.ndarray, half: np.ndarray, margin: float,
                       excluded: Optional[np.ndarray]) -> bool:
        assert self.tree is not None and self.points is not None
        c_world = T[:3, :3] @ centre + T[:3, 3]
        idx = self.tree.query_ball_point(c_world, float(np.linalg.norm(half)) + margin)
        if not idx:
            return False
        idx = np.asarray(idx)
        if excluded is not None:
            idx = idx[~excluded[idx]]
            if len(idx) == 0:
                return False
        local = (self.points[idx] - c_world) @ T[:3, :3]
        return bool(np.any(np.all(np.abs(local) <= half + margin, axis=1)))

    def check_configurations(self, qs: Float[np.ndarray, "M 6"], grasp: GraspRow, phase: str,
                             excluded: Optional[np.ndarray], check_arm: bool = True) -> Optional[str]:
        """First collision along ``qs`` as a reason sentence, or None when all are clear."""
        cfg = self.config
        qs = np.atleast_2d(qs)
        frames = self.robot.joint_frames(qs)
        # Gripper against the table, then the arm against the table.
        names, centres, halves = self._gripper_boxes(grasp)
        T_g = frames[:, 6] @ self.robot.T_flange_tcp @ rigid_inverse(self.robot.T_grasp_tcp(grasp.depth))
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        for k, name in enumerate(names):
            corners = centres[k] + signs * halves[k]  # (8, 3) grasp frame
            z = np.einsum("mj,cj->mc", T_g[:, 2, :3], corners) + T_g[:, 2, 3][:, None]
            margin = cfg.finger_table_margin if _is_finger(name) else cfg.gripper_table_margin
            bad = np.flatnonzero(z.min(axis=1) < cfg.table_height + margin)
            if len(bad):
                return f"{name} goes below the table top ({z[bad[0]].min():+.3f} m) on {phase}"
        if check_arm:
            link_names, a, b, radii, table = cfg.arm.capsules(frames)
            bad = cfg.arm.lowest_points(a, b, radii, table) < cfg.table_height + cfg.table_margin
            if bad.any():
                m, l = np.argwhere(bad)[0]
                return f"arm {link_names[l]} comes within {cfg.table_margin:.2f} m of the table on {phase}"
        if self.tree is None:
            return None
        for m in range(len(qs)):
            for k, name in enumerate(names):
                if self._box_cloud_hit(T_g[m], centres[k], halves[k], cfg.protocol.gripper_clearance, excluded):
                    return f"{name} hits the scene point cloud on {phase}"
        if check_arm:
            lengths = cfg.arm.link_lengths()
            samples, sample_radius, sample_link = [], [], []
            for l, length in enumerate(lengths):
                n = max(2, int(math.ceil(length / cfg.arm.sample_spacing)) + 1)
                t = np.linspace(0.0, 1.0, n)[None, :, None]
                samples.append(a[:, l][:, None] + t * (b[:, l] - a[:, l])[:, None])  # (M, n, 3)
                sample_radius.append(np.full(n, radii[l] + cfg.cloud_margin))
                sample_link.append(np.full(n, l))
            P = np.concatenate(samples, axis=1)  # (M, S, 3)
            R = np.tile(np.concatenate(sample_radius), len(qs))
            L = np.concatenate(sample_link)
            hit = self._cloud_hit(P.reshape(-1, 3), R, excluded)
            if hit is not None:
                return f"arm {link_names[L[hit % P.shape[1]]]} hits the scene point cloud on {phase}"
        return None

    # -- planning ----------------------------------------------------------------------------------
    def plan_grasp(self, grasp_row: Float[np.ndarray, "17"] | GraspRow, q_start: Float[np.ndarray, "6"],
                   object_points: Optional[Float[np.ndarray, "Q 3"]] = None) -> GraspPlan:
        """Plan pre-grasp -> grasp -> post-grasp for one grasp from ``q_start`` (see the module docstring)."""
        cfg, robot = self.config, self.robot
        grasp = grasp_row if isinstance(grasp_row, GraspRow) else GraspRow.from_array(grasp_row)
        q_start = np.asarray(q_start, dtype=float).reshape(6)
        gripper = robot.gripper
        base = GraspPlan(False, "", grasp=grasp, q_start=q_start, open_width=gripper.opening(grasp.width))
        T_pre, T_grasp, T_post = self.waypoint_poses(grasp)
        base.T_pre, base.T_grasp, base.T_post = T_pre, T_grasp, T_post

        def fail(reason: str) -> GraspPlan:
            base.reason = reason
            return base

        if not robot.within_limits(q_start):
            return fail("the start configuration is outside the joint limits")
        if grasp.width > gripper.max_opening + 1e-9:
            return fail(f"grasp width {grasp.width:.3f} m exceeds the gripper's {gripper.max_opening:.3f} m opening")
        if not 0.0 <= grasp.depth <= gripper.max_depth + 1e-9:
            return fail(f"grasp depth {grasp.depth:.3f} m puts the contacts off the pads (0 to {gripper.max_depth:.3f} m)")
        object_tree = cKDTree(np.asarray(object_points, float).reshape(-1, 3)) if object_points is not None and len(object_points) else None
        excl_approach = self._excluded(grasp, lift=False, object_tree=None)
        excl_lift = self._excluded(grasp, lift=True, object_tree=object_tree)

        # 1. The gripper alone at the grasp pose (no IK needed).
        reason = self._check_gripper_at(grasp.pose, grasp, excl_approach)
        if reason:
            return fail(reason)

        # 2. Reachability of the three waypoints.
        sols = {}
        for label, T in (("grasp", T_grasp), ("pre-grasp", T_pre), ("post-grasp", T_post)):
            s = robot.ik_all(T)
            if len(s) == 0:
                reach = np.linalg.norm(T[:3, 3] - robot.joint_frames(np.zeros(6))[1, :3, 3])
                if len(robot.ik_flange(T @ rigid_inverse(robot.T_flange_tcp))) == 0:
                    return fail(f"unreachable: no IK solution for the {label} pose ({reach:.2f} m from the shoulder)")
                return fail(f"the {label} pose is reachable only outside the joint limits")
            sols[label] = s

        # 3. Branches of the grasp configuration, nearest to the start first.
        cands, valid = robot.nearest_wraps(sols["grasp"], q_start)
        cands = cands[valid]
        if len(cands) == 0:
            return fail("the grasp pose is reachable only outside the joint limits")
        cands = cands[np.argsort(np.linalg.norm(cands - q_start, axis=1))]
        reasons: List[str] = []
        for q_g in cands:
            base.branches_tried += 1
            plan_or_reason = self._try_branch(q_g, q_start, grasp, sols, (T_pre, T_grasp, T_post), excl_approach, excl_lift)
            if isinstance(plan_or_reason, str):
                reasons.append(plan_or_reason)
                continue
            plan = plan_or_reason
            plan.branches_tried = base.branches_tried
            return plan
        if len(set(reasons)) == 1:
            return fail(reasons[0] if len(reasons) == 1 else f"{reasons[0]} (all {len(reasons)} IK branches)")
        counts = Counter(reasons)
        summary = "; ".join(f"{r} ({n})" for r, n in counts.most_common())
        return fail(f"no collision-free IK branch among {len(reasons)}: {summary}")

    def _check_gripper_at(self, T_world_grasp: np.ndarray, grasp: GraspRow, excluded: Optional[np.ndarray]) -> Optional[str]:
        """The gripper alone at a grasp-frame pose against the table and the cloud (needs no IK)."""
        cfg = self.config
        names, centres, halves = self._gripper_boxes(grasp)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        T = T_world_grasp
        for k, name in enumerate(names):
            z = (T[:3, :3] @ (centres[k] + signs * halves[k]).T)[2] + T[2, 3]
            margin = cfg.finger_table_margin if _is_finger(name) else cfg.gripper_table_margin
            if z.min() < cfg.table_height + margin:
                return f"{name} goes below the table top ({z.min():+.3f} m) at the grasp pose"
        if self.tree is not None:
            for k, name in enumerate(names):
                if self._box_cloud_hit(T, centres[k], halves[k], cfg.protocol.gripper_clearance, excluded):
                    return f"{name} hits the scene point cloud at the grasp pose"
        return None

    def _try_branch(self, q_g: np.ndarray, q_start: np.ndarray, grasp: GraspRow, sols: dict,
                    poses: Tuple[np.ndarray, np.ndarray, np.ndarray], excl_approach: Optional[np.ndarray],
                    excl_lift: Optional[np.ndarray]) -> "GraspPlan | str":
        cfg, robot = self.config, self.robot
        T_pre, T_grasp, T_post = poses
        picks = []
        for label in ("pre-grasp", "post-grasp"):
            s, valid = robot.nearest_wraps(sols[label], q_g)
            s = s[valid]
            if len(s) == 0:
                return f"the {label} pose is reachable only outside the joint limits"
            picks.append(s[int(np.argmin(np.linalg.norm(s - q_g, axis=1)))])
        q_pre, q_post = picks
        jump = max(np.max(np.abs(q_pre - q_g)), np.max(np.abs(q_post - q_g)))
        if jump > cfg.max_branch_jump:
            return f"pre/post-grasp need a {jump:.2f} rad reconfiguration of the arm (IK branch switch)"
        if min(abs(math.sin(q[4])) for q in (q_pre, q_g, q_post)) < cfg.singularity_margin:
            return "the path passes through a wrist singularity"
        if cfg.approach_path == "linear":
            back = self._straight_chain(q_g, T_grasp, T_pre, "approach")
            up = self._straight_chain(q_g, T_grasp, T_post, "lift")
            if isinstance(back, str) or isinstance(up, str):
                return back if isinstance(back, str) else up
            q_pre, q_post = back[-1], up[-1]
            approach = self._densify(back[::-1])
            lift = self._densify(up)
        else:
            approach = self.interpolate(q_pre, q_g)
            lift = self.interpolate(q_g, q_post)
            # Straightness of the joint-space approach in Cartesian space.
            p = robot.fk_tcp(approach)[:, :3, 3]
            a0, a1 = T_pre[:3, 3], T_grasp[:3, 3]
            d = a1 - a0
            t = np.clip((p - a0) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
            dev = float(np.max(np.linalg.norm(p - (a0 + t[:, None] * d), axis=1)))
            if dev > cfg.max_approach_deviation:
                return f"the joint-space approach strays {dev * 100:.1f} cm from the straight approach line"
        reason = (cfg.workspace.joint_path_violation(robot, [q_start, q_pre], "transit to pre-grasp")
                  or cfg.workspace.joint_path_violation(robot, [q_pre, q_g, q_post], "approach and lift"))
        if reason:
            return reason
        # At the post-grasp pose the object has been lifted with the gripper: its points are not obstacles there.
        for qs, phase, excl in ((np.stack([q_pre, q_g]), "the waypoints", excl_approach),
                                (q_post[None], "the post-grasp waypoint", excl_lift),
                                (approach, "the approach", excl_approach), (lift, "the lift", excl_lift)):
            reason = self.check_configurations(qs, grasp, phase, excl)
            if reason:
                return reason
        transit = self.interpolate(q_start, q_pre)
        if cfg.check_transit:
            reason = self.check_configurations(transit, grasp, "the transit to the pre-grasp", excl_approach)
            if reason:
                return reason
        # Which variant of the grasp this branch realises (identity or the 180 deg flip about the approach).
        R_real = robot.fk_grasp(q_g, grasp.depth)[:3, :3]
        flipped = bool(np.dot(R_real[:, 1], grasp.rotation[:, 1]) < 0)
        return GraspPlan(
            True, "ok", grasp=grasp, q_start=q_start, q_pre=q_pre, q_grasp=q_g, q_post=q_post,
            path=np.concatenate([approach, lift[1:]]), grasp_index_in_path=len(approach) - 1, transit=transit,
            T_pre=T_pre, T_grasp=T_grasp, T_post=T_post, open_width=robot.gripper.opening(grasp.width), flipped=flipped,
        )

    def _straight_chain(self, q_from: np.ndarray, T_from: np.ndarray, T_to: np.ndarray, what: str) -> "np.ndarray | str":
        """IK solutions along the straight TCP line T_from -> T_to (same orientation), each the nearest to the last,
        starting from ``q_from`` at T_from; or why the line cannot be followed."""
        cfg, robot = self.config, self.robot
        n = max(1, int(math.ceil(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]) / cfg.linear_step)))
        chain = [np.asarray(q_from, float)]
        for k in range(1, n + 1):
            T = T_from.copy()
            T[:3, 3] = T_from[:3, 3] + (T_to[:3, 3] - T_from[:3, 3]) * (k / n)
            q = robot.ik_nearest(T, chain[-1])
            if q is None:
                return f"the straight {what} leaves the arm's reach or joint limits"
            if float(np.max(np.abs(q - chain[-1]))) > cfg.max_linear_joint_step:
                return f"the straight {what} needs an IK branch switch"
            chain.append(q)
        return np.stack(chain)

    def _densify(self, chain: np.ndarray) -> np.ndarray:
        """Joint-space interpolation between neighbouring IK solutions, no joint moving more than ``max_joint_step``."""
        out = [chain[:1]]
        for a, b in zip(chain[:-1], chain[1:]):
            n = max(1, int(math.ceil(float(np.max(np.abs(b - a))) / self.config.max_joint_step)))
            t = np.linspace(0.0, 1.0, n + 1)[1:, None]
            out.append(a[None] + t * (b - a)[None])
        return np.concatenate(out)

    def select_grasp(self, grasps: Float[np.ndarray, "N 17"], q_start: Float[np.ndarray, "6"],
                     object_points: Optional[Float[np.ndarray, "Q 3"]] = None,
                     max_tries: Optional[int] = None) -> Tuple[Optional[int], List[GraspPlan]]:
        """Try grasps in the given (best-first) order; return the first feasible one's index and the plans
        of every grasp tried (the rejected ones say why)."""
        grasps = np.asarray(grasps, dtype=float)
        if grasps.ndim != 2 or grasps.shape[1] != 17:
            raise ValueError(f"grasps must have shape (N, 17), got {grasps.shape}")
        plans: List[GraspPlan] = []
        for i, row in enumerate(grasps[: max_tries if max_tries is not None else len(grasps)]):
            plan = self.plan_grasp(row, q_start, object_points=object_points)
            plans.append(plan)
            if plan.feasible:
                return i, plans
        return None, plans


def plan_grasp(grasp_row: Float[np.ndarray, "17"], q_start: Float[np.ndarray, "6"],
               scene_points: Optional[Float[np.ndarray, "P 3"]] = None, config: Optional[MotionPlannerConfig] = None,
               object_points: Optional[Float[np.ndarray, "Q 3"]] = None) -> GraspPlan:
    """Plan one grasp (convenience wrapper around :class:`MotionPlanner`)."""
    return (config or MotionPlannerConfig()).setup(scene_points).plan_grasp(grasp_row, q_start, object_points)


def select_grasp(grasps: Float[np.ndarray, "N 17"], q_start: Float[np.ndarray, "6"],
                 scene_points: Optional[Float[np.ndarray, "P 3"]] = None, config: Optional[MotionPlannerConfig] = None,
                 object_points: Optional[Float[np.ndarray, "Q 3"]] = None,
                 max_tries: Optional[int] = None) -> Tuple[Optional[int], List[GraspPlan]]:
    """Index of the first feasible grasp of a best-first (N, 17) array (or None) and the plan of every
    grasp tried — the entry point for the MuJoCo executor, the grasp CLI and ``lerftogo-execute``."""
    return (config or MotionPlannerConfig()).setup(scene_points).select_grasp(grasps, q_start, object_points, max_tries)


def make_grasp_row(center: Sequence[float], approach: Sequence[float], jaw_axis: Sequence[float], width: float = 0.04,
                   height: float = 0.02, depth: float = 0.02, score: float = 1.0, object_id: int = 0) -> Float[np.ndarray, "17"]:
    """Build a (17,) grasp row from a centre, an approach direction and a jaw axis (orthogonalised)."""
    x = np.asarray(approach, float)
    x = x / np.linalg.norm(x)
    y = np.asarray(jaw_axis, float)
    y = y - (y @ x) * x
    y = y / np.linalg.norm(y)
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    return GraspRow(score, width, height, depth, R, np.asarray(center, float), object_id).to_array()
