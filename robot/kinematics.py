"""UR5 kinematics in the world frame: forward kinematics from the standard DH table, analytic inverse
kinematics through ``ur_analytic_ik``, and the parallel-jaw grasp <-> tool conventions.

Frames (all 4x4 homogeneous, metres):

* **world** — as everywhere in ``robot/``: z up, origin at the centre of the table top, robot base
  towards -x.
* **base** — the UR controller's base frame (the frame of UR's published DH table, and the frame
  ``ur_rtde``'s ``getActualTCPPose``/``moveL`` poses are expressed in): origin at the centre of the
  bottom of the mounting plate, z along joint 1. At q = 0 the arm lies stretched along base -x. ROS's
  ``base_link`` is this frame rotated by 180 deg about z; do not mix them.
* **flange** — DH frame 6 (ROS ``tool0``): origin on the tool flange face, z out of the flange.
* **tcp** — the gripper's tool centre point: midway between the fingertips, ``tcp_offset`` (the gripper's
  :attr:`~robot.hardware.gripper.ParallelGripper.flange_to_fingertips`) along flange z, same axes as the
  flange. The gripper closes along tcp y. It is fixed to the gripper, so the controller keeps one TCP.
* **grasp** — graspnetAPI's grasp frame (x = approach, y = jaw closing axis, z = finger height, origin =
  grasp centre). tcp z = grasp x, tcp y = grasp y, tcp x = -grasp z; the TCP sits ``depth`` (the row's) beyond
  the grasp centre along the approach, where the fingertips are.

``ur_analytic_ik`` conventions, determined by experiment (``tests/test_kinematics.py`` keeps them
checked): ``ur5.forward_kinematics(*q)`` equals the product of our standard-DH link transforms
exactly (base = DH frame 0, end = DH frame 6 = flange, no tool offset and no extra rotation);
``forward_kinematics_with_tcp(*q, T)`` is ``FK(q) @ T``; ``inverse_kinematics(T_base_flange)``
returns up to 8 solutions with every angle in [-pi, pi] (fewer at singularities, none when out of
reach).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np
import ur_analytic_ik
from jaxtyping import Float

from robot.hardware.gripper import ParallelGripper
from robot.hardware.mount import DEFAULT_MOUNT
from robot.hardware.transforms import rigid_inverse, rot_z, translation

# Standard UR5 DH parameters (Universal Robots' published table), metres / radians.
UR5_D: Tuple[float, ...] = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
UR5_A: Tuple[float, ...] = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
UR5_ALPHA: Tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

TWO_PI = 2.0 * math.pi

#: grasp frame -> TCP frame rotation: tcp x = -grasp z, tcp y = grasp y, tcp z = grasp x (approach).
R_GRASP_TCP: Float[np.ndarray, "3 3"] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def dh_frames(q: Float[np.ndarray, "*batch 6"]) -> Float[np.ndarray, "*batch 7 4 4"]:
    """Base-frame poses of DH frames 0..6 (0 = base, 6 = flange) for a batch of joint vectors."""
    q = np.asarray(q, dtype=float)
    batch = q.shape[:-1]
    frames = np.empty(batch + (7, 4, 4))
    frames[..., 0, :, :] = np.eye(4)
    T = np.broadcast_to(np.eye(4), batch + (4, 4)).copy()
    for i in range(6):
        ct, st = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = math.cos(UR5_ALPHA[i]), math.sin(UR5_ALPHA[i])
        A = np.zeros(batch + (4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = ct, -st * ca, st * sa, UR5_A[i] * ct
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = st, ct * ca, -ct * sa, UR5_A[i] * st
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, UR5_D[i]
        A[..., 3, 3] = 1.0
        T = T @ A
        frames[..., i + 1, :, :] = T
    return frames


def fk_flange_base(q: Float[np.ndarray, "*batch 6"]) -> Float[np.ndarray, "*batch 4 4"]:
    """Base -> flange for a batch of joint vectors (our DH; equals ``ur_analytic_ik.ur5.forward_kinematics``)."""
    return dh_frames(q)[..., 6, :, :]


@dataclass
class RobotSetup:
    """Where the arm stands, what it holds and how far its joints may turn.

    The defaults (:mod:`robot.hardware.mount`) put the base plate on the table top 55 cm behind the workspace
    centre (world -x), base axes aligned with the world, so base +x points at the workspace (the arm's zero
    pose, stretched along base -x, points away from it and q1 = pi faces the table); the gripper is
    :class:`~robot.hardware.gripper.ParallelGripper` (Robotiq 2F-85-sized), its fingertips
    ``gripper.flange_to_fingertips`` out along the flange z.
    """

    base_position: Tuple[float, float, float] = DEFAULT_MOUNT.base_position
    """Base origin in the world (metres); z = 0 is the table top."""
    base_yaw_deg: float = DEFAULT_MOUNT.base_yaw_deg
    """Rotation of the base about world z (0 = base axes aligned with the world)."""
    gripper: ParallelGripper = field(default_factory=ParallelGripper)
    joint_lower: Tuple[float, ...] = (-TWO_PI, -TWO_PI, -math.pi, -TWO_PI, -TWO_PI, -TWO_PI)
    joint_upper: Tuple[float, ...] = (TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI)
    """Joint limits (rad): the UR5's +-2 pi everywhere except the elbow, which its own links limit to +-pi."""
    allow_wrist_flip: bool = True
    """Parallel-jaw grasps are symmetric: also accept the grasp rotated 180 deg about its approach (q6 +- pi)."""
    home_q: Tuple[float, ...] = (math.pi, -1.5, 1.3, -1.37, -math.pi / 2, 0.0)
    """A safe start above the table: facing +x, elbow up over the base, TCP pointing down about
    36 cm above the table near its centre (world (-0.04, 0.11, 0.36) with the default setup)."""

    def __post_init__(self) -> None:
        if len(self.joint_lower) != 6 or len(self.joint_upper) != 6:
            raise ValueError("joint limits need 6 values each")
        if any(lo >= hi for lo, hi in zip(self.joint_lower, self.joint_upper)):
            raise ValueError("every joint's lower limit must be below its upper limit")

    # -- fixed transforms ------------------------------------------------------------------
    @property
    def T_world_base(self) -> Float[np.ndarray, "4 4"]:
        return translation(self.base_position) @ rot_z(math.radians(self.base_yaw_deg))

    @property
    def tcp_offset(self) -> float:
        """Flange -> TCP (midway between the fingertips) distance along flange z."""
        return self.gripper.flange_to_fingertips

    @property
    def T_flange_tcp(self) -> Float[np.ndarray, "4 4"]:
        return translation((0.0, 0.0, self.tcp_offset))

    @staticmethod
    def T_grasp_tcp(depth: float) -> Float[np.ndarray, "4 4"]:
        """Grasp frame -> TCP frame for a grasp of this depth (tcp z = approach, origin at the fingertips)."""
        T = np.eye(4)
        T[:3, :3] = R_GRASP_TCP
        T[0, 3] = depth
        return T

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.joint_lower, float)

    @property
    def upper(self) -> np.ndarray:
        return np.asarray(self.joint_upper, float)

    # -- forward kinematics -----------------------------------------------------------------
    def joint_frames(self, q: Float[np.ndarray, "*batch 6"]) -> Float[np.ndarray, "*batch 7 4 4"]:
        """World poses of DH frames 0..6 (base .. flange)."""
        return self.T_world_base @ dh_frames(q)

    def fk_flange(self, q: Float[np.ndarray, "*batch 6"]) -> Float[np.ndarray, "*batch 4 4"]:
        return self.T_world_base @ fk_flange_base(q)

    def fk_tcp(self, q: Float[np.ndarray, "*batch 6"]) -> Float[np.ndarray, "*batch 4 4"]:
        return self.fk_flange(q) @ self.T_flange_tcp

    def fk_grasp(self, q: Float[np.ndarray, "*batch 6"], depth: float) -> Float[np.ndarray, "*batch 4 4"]:
        """World pose of the frame of a grasp of ``depth`` that the gripper realises at ``q``."""
        return self.fk_tcp(q) @ rigid_inverse(self.T_grasp_tcp(depth))

    def tcp_from_grasp(self, T_world_grasp: Float[np.ndarray, "4 4"], depth: float) -> Float[np.ndarray, "4 4"]:
        """World TCP pose that realises a grasp (its frame and depth)."""
        return np.asarray(T_world_grasp, float) @ self.T_grasp_tcp(depth)

    def world_to_base(self, T_world: Float[np.ndarray, "*batch 4 4"]) -> Float[np.ndarray, "*batch 4 4"]:
        return rigid_inverse(self.T_world_base) @ T_world

    # -- limits ------------------------------------------------------------------------------
    def within_limits(self, q: Float[np.ndarray, "*batch 6"], tol: float = 1e-9) -> np.ndarray:
        q = np.asarray(q, float)
        return np.all((q >= self.lower - tol) & (q <= self.upper + tol), axis=-1)

    def nearest_wraps(self, qs: Float[np.ndarray, "k 6"], q_ref: Float[np.ndarray, "6"]) -> Tuple[np.ndarray, np.ndarray]:
        """Shift every joint of every solution by the multiple of 2 pi that brings it closest to
        ``q_ref`` while staying within limits. Returns the shifted solutions and which are valid."""
        qs = np.atleast_2d(np.asarray(qs, float))
        q_ref = np.asarray(q_ref, float)
        shifts = np.array([-2, -1, 0, 1, 2], float) * TWO_PI
        cand = qs[:, :, None] + shifts  # (k, 6, 5)
        ok = (cand >= self.lower[None, :, None] - 1e-9) & (cand <= self.upper[None, :, None] + 1e-9)
        dist = np.where(ok, np.abs(cand - q_ref[None, :, None]), np.inf)
        best = np.argmin(dist, axis=2)
        out = np.take_along_axis(cand, best[:, :, None], axis=2)[:, :, 0]
        valid = np.all(np.isfinite(np.take_along_axis(dist, best[:, :, None], axis=2)[:, :, 0]), axis=1)
        return out, valid

    # -- inverse kinematics ---------------------------------------------------------------------
    def ik_flange(self, T_world_flange: Float[np.ndarray, "4 4"]) -> Float[np.ndarray, "k 6"]:
        """All analytic solutions (angles in [-pi, pi]) placing the flange at a world pose; unfiltered."""
        T_base = np.ascontiguousarray(self.world_to_base(np.asarray(T_world_flange, float)))
        sols = ur_analytic_ik.ur5.inverse_kinematics(T_base)
        if not sols:
            return np.zeros((0, 6))
        qs = np.array(sols, dtype=float)
        return qs[np.all(np.isfinite(qs), axis=1)]

    def ik_all(self, T_world_tcp: Float[np.ndarray, "4 4"], flip: Optional[bool] = None,
               tool: Optional[Float[np.ndarray, "4 4"]] = None, tol: float = 1e-6) -> Float[np.ndarray, "k 6"]:
        """Every distinct IK branch (angles in [-pi, pi]) reaching ``T_world_tcp`` within the joint limits.

        ``flip`` (default: ``allow_wrist_flip``) adds the branches for the pose rotated 180 deg about
        the TCP z (= approach) axis, i.e. q6 +- pi — right for a symmetric parallel-jaw grasp, wrong
        for a camera pose. ``tool`` replaces the flange -> target transform (default: the TCP).
        A branch whose angles fall outside a narrowed limit is kept if a 2 pi shift brings it inside
        (reported shifted). Use :meth:`ik_nearest` to pick the one to move to.
        """
        flip = self.allow_wrist_flip if flip is None else flip
        T_flange_target = self.T_flange_tcp if tool is None else np.asarray(tool, float)
        T_world_flange = np.asarray(T_world_tcp, float) @ rigid_inverse(T_flange_target)
        qs = self.ik_flange(T_world_flange)
        if len(qs) == 0:
            return qs
        if flip:
            # Rotating the target 180 deg about its own z = rotating the flange about its z (the TCP
            # offset lies on that axis) = turning the last joint by pi.
            flipped = qs.copy()
            flipped[:, 5] = np.mod(flipped[:, 5] + math.pi + math.pi, TWO_PI) - math.pi
            qs = np.concatenate([qs, flipped])
        # Verify (the solver returns junk near singularities) and drop duplicates.
        T_check = self.fk_flange(qs)
        if flip:
            T_check[len(qs) // 2:] = T_check[len(qs) // 2:] @ rot_z(math.pi)
        err = np.abs(T_check - T_world_flange).max(axis=(1, 2))
        qs = qs[err < 1e-6]
        qs, valid = self.nearest_wraps(qs, np.clip(np.zeros(6), self.lower, self.upper))
        qs = qs[valid]
        if len(qs) <= 1:
            return qs
        # Drop duplicates (equal modulo 2 pi; singular poses repeat solutions): keep the first of each.
        same = np.max(np.abs(_wrap_pi(qs[:, None, :] - qs[None, :, :])), axis=2) < tol
        first = ~np.any(np.tril(same, k=-1), axis=1)
        return qs[first]

    def ik_nearest(self, T_world_tcp: Float[np.ndarray, "4 4"], q_current: Float[np.ndarray, "6"],
                   flip: Optional[bool] = None, tool: Optional[Float[np.ndarray, "4 4"]] = None) -> Optional[Float[np.ndarray, "6"]]:
        """The IK solution closest (Euclidean, after choosing each joint's best 2 pi wrap) to ``q_current``,
        or None when the pose is unreachable within the limits."""
        sols = self.ik_all(T_world_tcp, flip=flip, tool=tool)
        if len(sols) == 0:
            return None
        sols, valid = self.nearest_wraps(sols, q_current)
        sols = sols[valid]
        if len(sols) == 0:
            return None
        return sols[int(np.argmin(np.linalg.norm(sols - np.asarray(q_current, float), axis=1)))]


def _wrap_pi(x: np.ndarray) -> np.ndarray:
    return np.mod(np.asarray(x) + math.pi, TWO_PI) - math.pi


def angles_equal_mod_2pi(a: Float[np.ndarray, "6"], b: Float[np.ndarray, "6"], tol: float = 1e-6) -> bool:
    return bool(np.max(np.abs(_wrap_pi(np.asarray(a) - np.asarray(b)))) < tol)
