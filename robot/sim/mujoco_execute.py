"""Execute one grasp (a graspnetAPI row) on a simulated table top and report what happened.

The sequence follows the paper's robot protocol: the gripper opens at the pre-grasp pose 5 cm back
along the approach, moves in to the grasp pose, closes until the fingers stall at the force limit,
lifts 10 cm straight up in world z and holds. Every motion is a ramped (minimum-jerk) set-point:
step set-points jerk light objects out of the fingers.

Success is the paper's criterion: the object the fingers hold rose by the lift height and is
still between both fingers at the end. The rise is measured at the object's centre of mass and
the default threshold is 9.5 cm for the 10 cm lift: the weld that drives the palm and the pads'
soft contacts sag a few millimetres under load, and a held object may settle a little in the
jaws; a real slip loses centimetres.

Grasp geometry (``DESIGN.md``): rotation columns x = approach, y = closing axis, z = finger
height; t = grasp centre; the fingertips reach ``depth`` past t along the approach. The simulated
gripper is the robot's :class:`~robot.hardware.gripper.ParallelGripper` (its geoms are that description's
boxes), the same shape the grasp proposals and the motion planner check. The row's ``height`` and
``object_id`` are not used; the jaw opens to the gripper's ``opening(width)``.

Before simulating, a grasp is refused (``rejected``) if the open gripper would dip into the table
at the pre-grasp or grasp pose, or if its width exceeds the jaw's opening.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import mujoco
import numpy as np

from robot.hardware.gripper import ParallelGripper
from robot.hardware.protocol import DEFAULT_PROTOCOL, GraspProtocol
from robot.hardware.grasp_row import GRASP_ROW_LENGTH, GraspRow
from robot.sim.mujoco_scene import MujocoSceneConfig, SimWorld, build_world, settle
from robot.sim.scene import Scene

SIDES = ("left", "right")


@dataclass
class GraspExecutionConfig:
    """Timing, tolerances and the physics of one simulated grasp."""

    physics: MujocoSceneConfig = field(default_factory=MujocoSceneConfig)
    settle_time: float = 0.5
    """Seconds the objects rest (gripper parked) before the gripper appears."""
    protocol: GraspProtocol = field(default_factory=lambda: DEFAULT_PROTOCOL)
    """Pre-grasp distance and lift height."""
    table_margin: float = 0.003
    """A gripper geom may dip this far below the table top before a grasp is rejected (m)."""
    approach_time: float = 0.5
    close_speed: float = 0.1
    """Rate the jaw set-point closes at (m/s of opening; a 2F-85 does 0.02-0.15)."""
    max_close_time: float = 1.5
    close_still_time: float = 0.06
    """Closing ends once both fingers have moved slower than ``close_still_speed`` this long."""
    close_still_speed: float = 0.004
    lift_time: float = 1.0
    hold_time: float = 1.0
    success_height: float = 0.095
    """Centre-of-mass rise that counts as lifted (see the module docstring)."""


@dataclass
class GraspPose:
    """A grasp row's geometry."""

    rotation: np.ndarray
    centre: np.ndarray
    width: float
    depth: float

    @staticmethod
    def from_row(row: np.ndarray) -> "GraspPose":
        """Validated by :meth:`robot.hardware.grasp_row.GraspRow.from_array`, the validator every executor shares
        (it also removes float round-off from the rotation before it reaches MuJoCo)."""
        g = GraspRow.from_array(row)
        return GraspPose(g.rotation, g.center, g.width, g.depth)

    @property
    def approach(self) -> np.ndarray:
        return self.rotation[:, 0]

    def row(self, score: float = 1.0, height: float = 0.02, object_id: float = -1.0) -> np.ndarray:
        """Back to the (17,) graspnetAPI layout."""
        head = [score, self.width, height, self.depth]
        return np.concatenate([head, self.rotation.ravel(), self.centre, [object_id]])

    def fingertips(self) -> np.ndarray:
        """The gripper frame's origin at the grasp pose: midway between the fingertips."""
        return self.centre + self.depth * self.approach


@dataclass
class TouchedPart:
    object_id: str
    part: str
    contacts: int
    """Finger-contact samples (contact points x simulation steps) from closing onward."""
    impulse: float
    """Normal force integrated over time (N s)."""
    fingers: List[str]


@dataclass
class GraspOutcome:
    lifted: bool
    rejected: bool = False
    """True when the grasp was refused before simulating (``reason`` says why)."""
    reason: str = ""
    object_id: Optional[str] = None
    part: Optional[str] = None
    touched_parts: List[TouchedPart] = field(default_factory=list)
    initial_height: Optional[float] = None
    """The held object's centre-of-mass z before the grasp (m)."""
    final_height: Optional[float] = None
    lift_height: Optional[float] = None
    """Rise of the held object's centre of mass (m)."""
    both_fingers_in_contact: bool = False
    """At the end of the hold."""
    final_opening: Optional[float] = None
    opening: Optional[float] = None
    start_overlap: str = ""
    """Set when the open gripper already overlapped an object at the pre-grasp pose (a grasp the
    planner should have refused; simulated anyway, the overlap pushes the object away)."""
    sim_time: float = 0.0
    wall_time: float = 0.0

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


# --- geometry checks before simulating ----------------------------------------------------------


def gripper_boxes(
    rotation: np.ndarray, origin: np.ndarray, opening: float, g: ParallelGripper
) -> List[Tuple[str, np.ndarray, np.ndarray]]:
    """(name, world centre, half extents) of the gripper's boxes (fingertip frame at ``origin``), all
    axis-aligned with ``rotation``."""
    return [(b.name, origin + rotation @ b.center, b.half) for b in g.boxes(opening)]


def lowest_gripper_point(pose: GraspPose, config: GraspExecutionConfig) -> Tuple[float, str, str]:
    """(lowest z, geom, which pose) of the open gripper at the pre-grasp and grasp poses."""
    g = config.physics.gripper.geometry
    opening = jaw_opening(pose, config)
    tips = pose.fingertips()
    best = (np.inf, "", "")
    for which, origin in (("grasp", tips), ("pre-grasp", tips - config.protocol.pre_grasp_distance * pose.approach)):
        for name, centre, half in gripper_boxes(pose.rotation, origin, opening, g):
            z = float(centre[2] - np.abs(pose.rotation[2]) @ half)
            if z < best[0]:
                best = (z, name, which)
    return best


def table_rejection(pose: GraspPose, config: GraspExecutionConfig) -> Optional[str]:
    """Why the open gripper would go into the table at the (pre-)grasp pose, or None."""
    z, name, which = lowest_gripper_point(pose, config)
    if z < -config.table_margin:
        return (
            f"the gripper would go into the table: its {name} reaches {-z * 1000:.1f} mm below the table top "
            f"at the {which} pose (allowed {config.table_margin * 1000:.1f} mm)"
        )
    return None


def width_rejection(pose: GraspPose, config: GraspExecutionConfig) -> Optional[str]:
    g = config.physics.gripper.geometry
    if pose.width > g.max_opening:
        return f"grasp width {pose.width * 1000:.0f} mm exceeds the gripper's {g.max_opening * 1000:.0f} mm opening"
    return None


def pre_check(pose: GraspPose, config: GraspExecutionConfig) -> Optional[str]:
    """Why the grasp cannot be attempted at all (table penetration, width), or None."""
    return table_rejection(pose, config) or width_rejection(pose, config)


def jaw_opening(pose: GraspPose, config: GraspExecutionConfig) -> float:
    return config.physics.gripper.geometry.opening(pose.width)


# --- simulation ---------------------------------------------------------------------------------


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


class _Run:
    """One grasp's simulation state: set-points, contact bookkeeping."""

    def __init__(self, world: SimWorld, pose: GraspPose, config: GraspExecutionConfig) -> None:
        self.w, self.m, self.d, self.cfg, self.pose = world, world.model, world.data, config, pose
        self.mocap = world.mocap_index
        self.fq = [world.joint_qpos_adr(f"finger_{s}") for s in SIDES]
        self.fv = [world.joint_dof_adr(f"finger_{s}") for s in SIDES]
        self.act = [self.m.actuator(f"finger_{s}").id for s in SIDES]
        self.touch: Dict[Tuple[str, str], List[Any]] = {}
        self.recording = False

    def place(self, origin: np.ndarray, half_open: float) -> None:
        m, d = self.m, self.d
        mujoco.mj_resetData(m, d)
        d.qpos[:] = self.w.settled_qpos
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self.pose.rotation.ravel())
        adr = self.w.joint_qpos_adr("palm")
        d.qpos[adr : adr + 3] = origin
        d.qpos[adr + 3 : adr + 7] = quat
        d.mocap_pos[self.mocap] = origin
        d.mocap_quat[self.mocap] = quat
        for q, a in zip(self.fq, self.act):
            d.qpos[q] = half_open
            d.ctrl[a] = half_open
        mujoco.mj_forward(m, d)

    def overlaps(self, tolerance: float = 0.002) -> str:
        """Gripper-object interpenetration deeper than ``tolerance`` right now, as a sentence."""
        worst: Dict[Tuple[str, str], float] = {}
        for i in range(self.d.ncon):
            c = self.d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            other = g2 if g1 in self.w.gripper_geoms else g1 if g2 in self.w.gripper_geoms else -1
            if other in self.w.geom_parts and c.dist < -tolerance:
                key = self.w.geom_parts[other]
                worst[key] = max(worst.get(key, 0.0), -float(c.dist))
        return "; ".join(f"the open gripper overlaps {oid}/{part} by {depth * 1000:.1f} mm at the pre-grasp pose"
                         for (oid, part), depth in sorted(worst.items()))

    def step(self) -> None:
        mujoco.mj_step(self.m, self.d)
        if self.recording:
            dt = self.m.opt.timestep
            for side, oid, part, force in self.w.finger_contacts():
                rec = self.touch.setdefault((oid, part), [0, 0.0, set()])
                rec[0] += 1
                rec[1] += force * dt
                rec[2].add(SIDES[side])

    def move(self, start: np.ndarray, end: np.ndarray, seconds: float) -> None:
        n = max(int(round(seconds / self.m.opt.timestep)), 1)
        for i in range(1, n + 1):
            self.d.mocap_pos[self.mocap] = start + (end - start) * _min_jerk(i / n)
            self.step()

    def hold(self, seconds: float) -> None:
        for _ in range(max(int(round(seconds / self.m.opt.timestep)), 1)):
            self.step()

    def close(self, half_open: float) -> None:
        """Ramp the jaw set-point to past fully closed, so the servos saturate at the force
        limit whatever the object's width; stop once both fingers have stalled."""
        g, dt = self.cfg.physics.gripper, self.m.opt.timestep
        target_end = -1.2 * g.grip_force / g.finger_kp
        rate = self.cfg.close_speed / 2
        still_needed = max(int(round(self.cfg.close_still_time / dt)), 1)
        still, target, t = 0, half_open, 0.0
        while t < self.cfg.max_close_time:
            target = max(target - rate * dt, target_end)
            for a in self.act:
                self.d.ctrl[a] = target
            self.step()
            t += dt
            moving = any(abs(self.d.qvel[v]) > self.cfg.close_still_speed for v in self.fv)
            still = 0 if moving else still + 1
            if target <= target_end and still >= still_needed:
                break

    def opening(self) -> float:
        return float(sum(self.d.qpos[q] for q in self.fq))


def execute_grasp(
    scene: Scene,
    grasp_row: np.ndarray,
    config: Optional[GraspExecutionConfig] = None,
    world: Optional[SimWorld] = None,
) -> GraspOutcome:
    """Simulate ``grasp_row`` (graspnetAPI layout) in ``scene``; see the module docstring.

    ``world`` lets callers that execute many grasps in one scene build and settle it once; it must
    have been built from ``scene`` with ``config.physics``. Each grasp starts from the settled
    state, so grasps on one world do not affect each other. ``wall_time`` includes building and
    settling when no world is passed.
    """
    config = config or GraspExecutionConfig()
    t_wall = time.perf_counter()
    pose = GraspPose.from_row(grasp_row)
    why = pre_check(pose, config)
    if why:
        return GraspOutcome(lifted=False, rejected=True, reason=why, wall_time=time.perf_counter() - t_wall)
    if world is None:
        world = build_world(scene, config.physics)
    elif set(world.object_bodies) != {o.id for o in scene.objects}:
        raise ValueError("the given world was not built from this scene")
    if world.settled_qpos is None:
        settle(world, config.settle_time)

    opening = jaw_opening(pose, config)
    tips = pose.fingertips()
    pre = tips - config.protocol.pre_grasp_distance * pose.approach
    run = _Run(world, pose, config)
    run.place(pre, opening / 2)
    overlap = run.overlaps()
    start_com = {oid: world.object_com(oid) for oid in world.object_bodies}

    run.move(pre, tips, config.approach_time)
    run.recording = True
    run.close(opening / 2)
    lift_to = tips + np.array([0.0, 0.0, config.protocol.lift_height])
    run.move(tips, lift_to, config.lift_time)
    run.hold(config.hold_time)

    touched = sorted(
        (TouchedPart(oid, part, rec[0], rec[1], sorted(rec[2])) for (oid, part), rec in run.touch.items()),
        key=lambda tp: -tp.impulse,
    )
    outcome = GraspOutcome(
        lifted=False, touched_parts=touched, opening=opening, final_opening=run.opening(), start_overlap=overlap,
        sim_time=float(world.data.time),
    )
    if touched:
        per_object: Dict[str, float] = {}
        for tp in touched:
            per_object[tp.object_id] = per_object.get(tp.object_id, 0.0) + tp.impulse
        oid = max(per_object, key=per_object.__getitem__)
        outcome.object_id = oid
        outcome.part = next(tp.part for tp in touched if tp.object_id == oid)
        end = world.object_com(oid)
        outcome.initial_height, outcome.final_height = float(start_com[oid][2]), float(end[2])
        outcome.lift_height = float(end[2] - start_com[oid][2])
        sides = {side for side, o, _, _ in world.finger_contacts() if o == oid}
        outcome.both_fingers_in_contact = sides == {0, 1}
        outcome.lifted = outcome.lift_height >= config.success_height and outcome.both_fingers_in_contact
        if outcome.lifted:
            outcome.reason = f"lifted {oid} by its {outcome.part} {outcome.lift_height * 100:.1f} cm"
        elif not outcome.both_fingers_in_contact:
            outcome.reason = f"{oid} is no longer held by both fingers at the end of the hold"
        else:
            outcome.reason = (
                f"{oid} rose only {outcome.lift_height * 100:.2f} cm (needs {config.success_height * 100:.2f} cm)"
            )
    else:
        outcome.reason = "the fingers closed on nothing"
    outcome.wall_time = time.perf_counter() - t_wall
    return outcome
