"""A scene as a MuJoCo model: the table, every object as a free body of convex geoms, and a
parallel-jaw gripper built from the robot's gripper description (:mod:`robot.hardware.gripper`).

Why it is built this way:

- Every :class:`~robot.sim.primitives.Primitive` becomes exactly one geom (MuJoCo collides convex
  shapes only, and the object library is built from convex pieces for that reason). Frustums have
  no MuJoCo shape and become convex ``mesh`` assets from the primitive's own vertices.
- Geom names spell ``object_id/part/k`` so a contact can be read by eye, but code uses the lookup
  table :attr:`SimWorld.geom_parts` (geom id -> (object id, part)), which never parses names.
- The table collides as a plane at z = 0 (MuJoCo's plane colliders give multi-point contact patches
  for boxes, cylinders, capsules and meshes, which keeps small objects from rocking); a box of the
  table's size sits under it for looks only. The plane is unbounded: nothing a grasp does carries
  an object past the table's edge.
- The gripper palm is a free body welded to a mocap body. Moving the mocap target drives the palm
  through a stiff spring-damper, so the palm has real velocities and friction holds a lifted object
  (a kinematically teleported palm would slide out of it). Palm and fingers are gravity-compensated,
  like an arm holding its tool.
- Fingers are two slide joints with position servos whose force saturates at ``grip_force``
  (the 2F-85 grips with 20-235 N), coupled to move as one like the 2F-85's linkage
  (``GripperPhysics.coupled_fingers``). Each finger is a rigid link with a high-friction pad on its
  inner face; pad contacts are 6-dimensional with torsional friction, which stands in for the
  pad's area (an object pivoting about the jaw axis spins about the contact normal).

Frames: the palm body's frame is the *fingertip frame*: x = approach, y = closing axis, z = finger
height (the grasp rotation), origin midway between the fingertips. A grasp row with centre t and
depth d therefore puts the palm frame at ``t + d * x``. Finger joint q is the half-opening: the
pads' inner faces sit at y = ±q.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, FrozenSet, List, Optional, Tuple
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from robot.hardware.gripper import GripperBox, ParallelGripper
from robot.sim.primitives import Primitive
from robot.sim.scene import Scene

#: Where the gripper waits (world) while objects settle: far above anything on the table.
PARK_POSITION = (0.0, 0.0, 1.0)


@dataclass
class GripperPhysics:
    """The simulated gripper: its shape is the robot's :class:`~robot.hardware.gripper.ParallelGripper`
    (``geometry``: every geom is one of its boxes), the rest is physics that only the simulator needs."""

    geometry: ParallelGripper = field(default_factory=ParallelGripper)
    palm_mass: float = 2.0
    palm_inertia: float = 0.05
    """Palm rotational inertia (kg m^2, each principal axis). Far above a bare gripper's: it stands
    in for the arm's stiffness, since the weld's stiffness scales with the palm's inertia and a
    cantilevered load (a pan held by its handle) would otherwise tip a light palm by degrees."""
    finger_mass: float = 0.08
    grip_force: float = 70.0
    """Squeeze per finger once closed on something (N): the servos' force limit."""
    finger_kp: float = 10000.0
    """Servo stiffness (N/m); with the force limit this is a stiff, force-capped position servo."""
    finger_kv: float = 60.0
    finger_armature: float = 0.3
    """Reflected motor inertia on each finger joint (kg): keeps the stiff servo stable at 2 ms."""
    pad_friction: Tuple[float, float, float] = (1.2, 0.01, 0.001)
    """Sliding, torsional (m), rolling (m). Torsional ~ mu x an effective pad radius of ~1 cm."""
    link_friction: Tuple[float, float, float] = (0.6, 0.005, 0.0001)
    weld_solref: Tuple[float, float] = (0.008, 1.0)
    """Palm-to-target weld: time constant (s) and damping ratio; stiff but above 2 x timestep."""
    weld_solimp: Tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    coupled_fingers: bool = True
    """The fingers move as one, mirrored (an equality constraint between the two slides), as the 2F-85's
    linkage moves them. With two independent force-capped servos, a jaw closed vertically (a side grasp
    pinching a handle from above and below) cannot carry the object's weight: both servos sit at the force
    limit, so the held object and both fingers sink together until the upper finger reaches its stop."""
    finger_limit_solref: Tuple[float, float] = (0.004, 1.0)
    """Finger joints' travel limits: time constant (s) and damping ratio."""
    coupling_solref: Tuple[float, float] = (0.004, 1.0)
    """Finger coupling: time constant (s) and damping ratio, as stiff as ``finger_limit_solref``."""


@dataclass
class MujocoSceneConfig:
    """Physics of the simulated table top."""

    timestep: float = 0.002
    density: float = 600.0
    """kg/m^3 on the (solid) primitive volumes of kinds without a mass below."""
    kind_masses: Dict[str, float] = field(
        default_factory=lambda: {
            "mug": 0.30, "teacup": 0.15, "teapot": 0.55, "saucepan": 0.80, "wine_bottle": 0.60,
            "spray_bottle": 0.35, "hammer": 0.45, "martini_glass": 0.20,
        }
    )
    """Total mass (kg, at scale 1; scaled by scale^3) for hollow or dense kinds where solid
    volume x one density is far off (a solid-ceramic mug would weigh ~0.5 kg, a steel-headed hammer
    far more than a wooden one)."""
    object_friction: Tuple[float, float, float] = (1.0, 0.005, 0.0001)
    table_friction: Tuple[float, float, float] = (1.0, 0.005, 0.0001)
    solref: Tuple[float, float] = (0.005, 1.0)
    """Contact time constant (s) and damping ratio: stiffer than MuJoCo's 0.02 default so light
    objects do not sink into each other or the pads."""
    solimp: Tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    cone: str = "elliptic"
    impratio: float = 10.0
    """Friction-to-normal impedance ratio; > 1 makes friction stiff so held objects creep less."""
    noslip_iterations: int = 5
    """Post-solve friction iterations that remove the soft-contact creep of held objects: without
    them a pan held by its handle (a 1.3 N m cantilever) pivots ~1 cm per second in the pads."""
    multiccd: bool = True
    """Multiple contact points for general convex pairs (box finger on a cylinder, a frustum on a
    box), so pads hold objects on patches rather than single points."""
    mesh_segments: int = 16
    gripper: GripperPhysics = field(default_factory=GripperPhysics)


@dataclass
class SimWorld:
    """A compiled scene plus the index tables that execution needs."""

    model: mujoco.MjModel
    data: mujoco.MjData
    xml: str
    geom_parts: Dict[int, Tuple[str, str]]
    """Geom id -> (object id, part name), for every object geom."""
    object_bodies: Dict[str, int]
    finger_geoms: Tuple[FrozenSet[int], FrozenSet[int]]
    """Geom ids of the (left = -y, right = +y) finger, link and pad."""
    gripper_geoms: FrozenSet[int]
    config: MujocoSceneConfig
    settled_qpos: Optional[np.ndarray] = None

    @property
    def palm_body(self) -> int:
        return self.model.body("palm").id

    @property
    def mocap_index(self) -> int:
        return int(self.model.body_mocapid[self.model.body("gripper_target").id])

    def joint_qpos_adr(self, name: str) -> int:
        return int(self.model.jnt_qposadr[self.model.joint(name).id])

    def joint_dof_adr(self, name: str) -> int:
        return int(self.model.jnt_dofadr[self.model.joint(name).id])

    def finger_contacts(self) -> List[Tuple[int, str, str, float]]:
        """(finger 0 = left / 1 = right, object id, part, normal force N) for each current contact."""
        out = []
        f6 = np.zeros(6)
        left, right = self.finger_geoms
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            for finger_geom, other in ((g1, g2), (g2, g1)):
                side = 0 if finger_geom in left else 1 if finger_geom in right else -1
                if side >= 0 and other in self.geom_parts:
                    mujoco.mj_contactForce(self.model, self.data, i, f6)
                    oid, part = self.geom_parts[other]
                    out.append((side, oid, part, abs(float(f6[0]))))
        return out

    def object_com(self, object_id: str) -> np.ndarray:
        return self.data.xipos[self.object_bodies[object_id]].copy()


# --- primitive -> geom --------------------------------------------------------------------------


def primitive_volume(p: Primitive) -> float:
    """Solid volume (m^3): the basis of geom masses."""
    s = p.size
    if p.type == "box":
        return 8.0 * s[0] * s[1] * s[2]
    if p.type == "cylinder":
        return math.pi * s[0] ** 2 * 2 * s[1]
    if p.type == "capsule":
        return math.pi * s[0] ** 2 * 2 * s[1] + 4.0 / 3.0 * math.pi * s[0] ** 3
    if p.type == "sphere":
        return 4.0 / 3.0 * math.pi * s[0] ** 3
    if p.type == "ellipsoid":
        return 4.0 / 3.0 * math.pi * s[0] * s[1] * s[2]
    rb, rt, h = s
    return math.pi * 2 * h / 3.0 * (rb * rb + rb * rt + rt * rt)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _el(tag: str, children: str = "", **attrs: Any) -> str:
    """One XML element; numbers and arrays become MJCF number lists, strings are quoted."""
    parts = [tag]
    for key, value in attrs.items():
        text = value if isinstance(value, str) else _fmt(value)
        parts.append(f"{key.rstrip('_')}={quoteattr(text)}")
    head = " ".join(parts)
    return f"<{head}>{children}</{tag}>" if children else f"<{head}/>"


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).ravel())
    return q


def _geom_xml(p: Primitive, local_pose: np.ndarray, name: str, mass: float, mesh_name: Optional[str]) -> str:
    # MuJoCo's size conventions for box/cylinder/capsule/sphere/ellipsoid match Primitive.size.
    shape = {"type": "mesh", "mesh": mesh_name or ""} if p.type == "frustum" else {"type": p.type, "size": p.size}
    return _el("geom", name=name, **shape, pos=local_pose[:3, 3], quat=_quat(local_pose[:3, :3]), mass=mass,
               class_="object")


def _object_mass(kind: str, scale: float, volumes: List[float], config: MujocoSceneConfig) -> float:
    if kind in config.kind_masses:
        return config.kind_masses[kind] * scale**3
    return config.density * sum(volumes)


# --- the MJCF -----------------------------------------------------------------------------------


def _box_geom(box: GripperBox, name: str, **attrs: Any) -> str:
    return _el("geom", name=name, type="box", size=box.half, pos=box.center, **attrs)


def _finger_xml(g: GripperPhysics, side: str, sign: int) -> str:
    """Body frame on the pad's inner face (the geometry's boxes at zero opening); the slide joint moves it
    outward along ``sign * y`` by half the opening, which puts the geoms exactly on the open gripper's boxes."""
    geo = g.geometry
    boxes = {b.name: b for b in geo.boxes(0.0)}
    joint = _el("joint", name=f"finger_{side}", type="slide", axis=(0, sign, 0), range=(0, geo.max_opening / 2),
                solreflimit=g.finger_limit_solref, armature=g.finger_armature, damping=1.0)
    link = _box_geom(boxes[f"{side} finger"], f"finger_{side}_link", mass=0.8 * g.finger_mass, class_="gripper",
                     friction=g.link_friction)
    pad = _box_geom(boxes[f"{side} finger pad"], f"finger_{side}_pad", mass=0.2 * g.finger_mass, class_="pad")
    return _el("body", joint + link + pad, name=f"finger_{side}", gravcomp=1.0)


def _gripper_xml(g: GripperPhysics) -> str:
    boxes = {b.name: b for b in g.geometry.boxes(0.0)}
    target = _el("body", _el("site", name="gripper_target", size=0.004, rgba=(1, 0, 0, 0.5)),
                 name="gripper_target", mocap="true", pos=PARK_POSITION)
    palm = _el(
        "body",
        _el("freejoint", name="palm")
        + _el("inertial", pos=boxes["palm"].center, mass=g.palm_mass, diaginertia=[g.palm_inertia] * 3)
        + _box_geom(boxes["palm"], "palm", class_="gripper")
        + _box_geom(boxes["body"], "gripper_body", class_="gripper")
        + _el("site", name="fingertips", size=0.003, rgba=(0, 1, 0, 0.5))
        + _finger_xml(g, "left", -1)
        + _finger_xml(g, "right", 1),
        name="palm", pos=PARK_POSITION, gravcomp=1.0,
    )
    return target + "\n    " + palm


def _finger_actuator(g: GripperPhysics, side: str) -> str:
    half = g.geometry.max_opening / 2
    return _el("position", name=f"finger_{side}", joint=f"finger_{side}", kp=g.finger_kp, kv=g.finger_kv,
               ctrlrange=(-half, half), forcerange=(-g.grip_force, g.grip_force))


def build_mjcf(scene: Scene, config: Optional[MujocoSceneConfig] = None) -> Tuple[str, Dict[str, Tuple[str, str]]]:
    """The MJCF text for ``scene`` and a map geom name -> (object id, part name)."""
    config = config or MujocoSceneConfig()
    g = config.gripper
    hx, hy = scene.table.size[0] / 2, scene.table.size[1] / 2
    th = scene.table.thickness
    assets: List[str] = []
    bodies: List[str] = []
    names: Dict[str, Tuple[str, str]] = {}
    for obj in scene.objects:
        body_pose = obj.pose
        inv = np.linalg.inv(body_pose)
        prims = [(part.name, p) for part in scene.models[obj.id].parts for p in part.primitives]
        volumes = [max(primitive_volume(p), 1e-9) for _, p in prims]
        total = _object_mass(obj.kind, obj.scale, volumes, config)
        geoms = []
        for k, ((part_name, p), vol) in enumerate(zip(prims, volumes)):
            name = f"{obj.id}/{part_name}/{k}"
            names[name] = (obj.id, part_name)
            mesh_name = None
            if p.type == "frustum":
                mesh_name = f"mesh:{name}"
                assets.append(_el("mesh", name=mesh_name, vertex=p.local_mesh(config.mesh_segments).vertices))
            geoms.append(_geom_xml(p, inv @ p.pose, name, total * vol / sum(volumes), mesh_name))
        bodies.append(_el("body", _el("freejoint", name=obj.id) + "".join(geoms), name=obj.id,
                          pos=body_pose[:3, 3], quat=_quat(body_pose[:3, :3])))
    option = _el("option", _el("flag", multiccd="enable") if config.multiccd else "", timestep=config.timestep,
                 integrator="implicitfast", cone=config.cone, impratio=config.impratio,
                 noslip_iterations=str(config.noslip_iterations))
    table_rgba = (*scene.table.color, 1.0)
    table = _el("geom", name="table", type="plane", size=(hx, hy, 0.01), condim=4.0, friction=config.table_friction,
                rgba=table_rgba)
    table_body = _el("geom", name="table_body", type="box", size=(hx, hy, th / 2), pos=(0, 0, -th / 2 - 1e-4),
                     contype=0.0, conaffinity=0.0, rgba=table_rgba)
    weld = _el("weld", name="palm_weld", body1="gripper_target", body2="palm", relpose=(0, 0, 0, 1, 0, 0, 0),
               solref=g.weld_solref, solimp=g.weld_solimp)
    # q is each finger's half-opening, so mirrored motion is q_left = q_right
    coupling = _el("joint", name="finger_coupling", joint1="finger_left", joint2="finger_right", polycoef=(0, 1, 0, 0, 0),
                   solref=g.coupling_solref) if g.coupled_fingers else ""
    xml = f"""<mujoco model={quoteattr("lerftogo_" + scene.name)}>
  <compiler angle="radian" autolimits="true"/>
  {option}
  <default>
    {_el("geom", solref=config.solref, solimp=config.solimp)}
    <default class="object">{_el("geom", condim=4.0, friction=config.object_friction)}</default>
    <default class="gripper">{_el("geom", condim=4.0, rgba=(0.2, 0.2, 0.22, 1))}</default>
    <default class="pad">{_el("geom", condim=6.0, friction=g.pad_friction, rgba=(0.05, 0.05, 0.05, 1))}</default>
  </default>
  <asset>
    {"".join(assets)}
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    {table}
    {table_body}
    {"".join(bodies)}
    {_gripper_xml(g)}
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <equality>
    {weld}
    {coupling}
  </equality>
  <actuator>
    {_finger_actuator(g, "left")}
    {_finger_actuator(g, "right")}
  </actuator>
</mujoco>
"""
    return xml, names


def build_world(scene: Scene, config: Optional[MujocoSceneConfig] = None) -> SimWorld:
    """Compile ``scene`` into a :class:`SimWorld` (objects not yet settled; see :func:`settle`)."""
    config = config or MujocoSceneConfig()
    xml, names = build_mjcf(scene, config)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    geom_parts = {model.geom(name).id: part for name, part in names.items()}
    left, right = (
        frozenset(model.geom(f"finger_{side}_{piece}").id for piece in ("link", "pad")) for side in ("left", "right")
    )
    gripper = frozenset(left | right | {model.geom("palm").id, model.geom("gripper_body").id})
    bodies = {o.id: model.body(o.id).id for o in scene.objects}
    world = SimWorld(model, data, xml, geom_parts, bodies, (left, right), gripper, config)
    park_gripper(world)
    return world


def park_gripper(world: SimWorld) -> None:
    """Gripper open and out of the way, at rest."""
    m, d = world.model, world.data
    adr = world.joint_qpos_adr("palm")
    d.qpos[adr : adr + 3] = PARK_POSITION
    d.qpos[adr + 3 : adr + 7] = (1, 0, 0, 0)
    d.mocap_pos[world.mocap_index] = PARK_POSITION
    d.mocap_quat[world.mocap_index] = (1, 0, 0, 0)
    half_open = world.config.gripper.geometry.max_opening / 2
    for side in ("left", "right"):
        d.qpos[world.joint_qpos_adr(f"finger_{side}")] = half_open
        d.ctrl[m.actuator(f"finger_{side}").id] = half_open
    mujoco.mj_forward(m, d)


def settle(world: SimWorld, seconds: float = 0.5) -> np.ndarray:
    """Let the objects come to rest on the table (gripper parked) and remember that state."""
    mujoco.mj_resetData(world.model, world.data)
    park_gripper(world)
    steps = int(round(seconds / world.model.opt.timestep))
    mujoco.mj_step(world.model, world.data, nstep=max(steps, 1))
    world.data.qvel[:] = 0.0
    world.settled_qpos = world.data.qpos.copy()
    return world.settled_qpos
