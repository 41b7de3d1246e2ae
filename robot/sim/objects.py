"""Procedural object library: every scene object as named parts made of convex primitives.

Objects are built from parts (a mug is a body and a handle) because the benchmark asks for a
*part* of an object ("mug; handle"): the renderer colours parts, the synthetic CLIP oracle
weighs them by ``salience``, the ground truth labels them, and the MuJoCo stage turns each
primitive into one convex collision geom.

Conventions (object frame, metres): z up; the object rests in a stable pose on the plane
z = 0 (its lowest point is exactly at z = 0); its xy bounding box is centred on the origin;
elongated objects lie along +x. Sizes follow the real objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from robot.sim.primitives import (
    Primitive,
    TriangleMesh,
    capsule_chain,
    pose_from,
    rot_y,
    rot_z,
    rotation_aligning_z,
    segment,
    tapered_segment,
)

RGB = tuple[float, float, float]

# Fixed colours of parts whose look does not depend on the scene's colour word.
STEEL: RGB = (0.74, 0.75, 0.77)
DARK_STEEL: RGB = (0.42, 0.43, 0.46)
BLACK_PLASTIC: RGB = (0.08, 0.08, 0.09)
DARK_GREY: RGB = (0.22, 0.22, 0.24)
MID_GREY: RGB = (0.55, 0.56, 0.58)
WHITE_PLASTIC: RGB = (0.93, 0.93, 0.91)
OFF_WHITE: RGB = (0.97, 0.96, 0.93)
WOOD: RGB = (0.62, 0.43, 0.25)
CORK: RGB = (0.76, 0.6, 0.4)
BRISTLE: RGB = (0.9, 0.84, 0.62)
DARK_BRISTLE: RGB = (0.18, 0.17, 0.16)
LEAF_GREEN: RGB = (0.2, 0.5, 0.18)
TAPE_YELLOW: RGB = (0.95, 0.8, 0.12)
WAFFLE: RGB = (0.82, 0.62, 0.34)
TINTED_GLASS: RGB = (0.1, 0.1, 0.12)
GLASS_GREY: RGB = (0.72, 0.76, 0.78)
LEATHER: RGB = (0.42, 0.27, 0.16)
STOP_RED: RGB = (0.86, 0.07, 0.05)
LID_BLUE: RGB = (0.12, 0.32, 0.72)


def _norm(name: str) -> str:
    return name.strip().lower().replace("_", " ")


@dataclass(frozen=True)
class PartSpec:
    """One named part of an object: convex pieces in the object frame plus its look."""

    name: str
    primitives: tuple[Primitive, ...]
    color: RGB | None  # None: the object's colour from the scene
    salience: float  # how strongly this part alone "looks like the object" to CLIP
    aliases: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.primitives:
            raise ValueError(f"part {self.name!r} has no primitives")
        if not 0.0 <= self.salience <= 1.0:
            raise ValueError(f"part {self.name!r}: salience must be in [0, 1]")
        if self.color is not None and not all(0.0 <= c <= 1.0 for c in self.color):
            raise ValueError(f"part {self.name!r}: colour must be RGB in [0, 1]")
        object.__setattr__(self, "primitives", tuple(self.primitives))
        object.__setattr__(self, "aliases", tuple(self.aliases))

    def names(self) -> tuple[str, ...]:
        """The canonical name and the aliases, normalised (lower case, '_' as space)."""
        return (_norm(self.name),) + tuple(_norm(a) for a in self.aliases)

    def mesh(self, segments: int = 24) -> TriangleMesh:
        return TriangleMesh.concatenate([p.mesh(segments) for p in self.primitives])

    def transformed(self, pose: np.ndarray) -> "PartSpec":
        return self._with(tuple(p.transformed(pose) for p in self.primitives))

    def scaled(self, s: float) -> "PartSpec":
        return self._with(tuple(_scale_primitive(p, s) for p in self.primitives))

    def _with(self, primitives: tuple[Primitive, ...]) -> "PartSpec":
        return PartSpec(self.name, primitives, self.color, self.salience, self.aliases)


@dataclass(frozen=True)
class ObjectModel:
    """A whole object: its kind and its parts (all in one frame; object frame unless transformed)."""

    kind: str
    parts: tuple[PartSpec, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "parts", tuple(self.parts))
        seen: dict[str, str] = {}
        for part in self.parts:
            for n in part.names():
                if n in seen:
                    raise ValueError(f"{self.kind}: name {n!r} used by both {seen[n]!r} and {part.name!r}")
                seen[n] = part.name

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    @property
    def primitives(self) -> tuple[Primitive, ...]:
        return tuple(p for part in self.parts for p in part.primitives)

    def part(self, name: str) -> PartSpec:
        """Look a part up by canonical name or alias (case and '_' vs ' ' ignored)."""
        key = _norm(name)
        for part in self.parts:
            if key in part.names():
                return part
        raise KeyError(f"{self.kind} has no part {name!r}; parts: {list(self.part_names)}")

    def mesh(self, segments: int = 24) -> TriangleMesh:
        return TriangleMesh.concatenate([p.mesh(segments) for p in self.parts])

    def part_mesh(self, name: str, segments: int = 24) -> TriangleMesh:
        return self.part(name).mesh(segments)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact axis-aligned bounds of the solids (not of their tessellation)."""
        return _bounds(self.primitives)

    def footprint_radius(self) -> float:
        """Largest horizontal distance of the surface from the frame's z axis (for placement)."""
        v = self.mesh().vertices
        return float(np.max(np.hypot(v[:, 0], v[:, 1])))

    def scaled(self, s: float) -> "ObjectModel":
        """Uniformly scaled about the frame origin (keeps resting on z = 0 in the object frame)."""
        if not s > 0:
            raise ValueError(f"scale must be positive, got {s}")
        return ObjectModel(self.kind, tuple(p.scaled(s) for p in self.parts))

    def transformed(self, pose: np.ndarray) -> "ObjectModel":
        """Every primitive moved by the rigid 4x4 ``pose`` (e.g. object frame -> world)."""
        return ObjectModel(self.kind, tuple(p.transformed(np.asarray(pose, float)) for p in self.parts))


# --- exact geometry of primitives --------------------------------------------------------------


def _support(p: Primitive, d: np.ndarray) -> float:
    """max of d.x over the solid; lets objects rest exactly on z = 0 whatever their tilt."""
    rot, t = p.pose[:3, :3], p.pose[:3, 3]
    dl = rot.T @ d
    base = float(t @ d)
    s = p.size
    if p.type == "box":
        return base + float(np.abs(dl) @ np.asarray(s))
    if p.type == "sphere":
        return base + s[0] * float(np.linalg.norm(d))
    if p.type == "ellipsoid":
        return base + float(np.linalg.norm(np.asarray(s) * dl))
    if p.type == "capsule":
        return base + s[1] * abs(float(dl[2])) + s[0] * float(np.linalg.norm(d))
    radial = float(np.hypot(dl[0], dl[1]))
    r_bottom, r_top, h = (s[0], s[0], s[1]) if p.type == "cylinder" else s
    return base + max(-h * dl[2] + r_bottom * radial, h * dl[2] + r_top * radial)


def _bounds(prims: Iterable[Primitive]) -> tuple[np.ndarray, np.ndarray]:
    prims = list(prims)
    axes = np.eye(3)
    lo = np.array([min(-_support(p, -a) for p in prims) for a in axes])
    hi = np.array([max(_support(p, a) for p in prims) for a in axes])
    return lo, hi


def _min_z(prims: Iterable[Primitive]) -> float:
    return _bounds(prims)[0][2]


def _scale_primitive(p: Primitive, s: float) -> Primitive:
    pose = p.pose.copy()
    pose[:3, 3] *= s
    return Primitive(p.type, tuple(v * s for v in p.size), pose)


# --- construction helpers ----------------------------------------------------------------------


def _vcyl(r: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0) -> Primitive:
    """Upright cylinder from z0 to z1."""
    return Primitive("cylinder", (r, (z1 - z0) / 2), pose_from((x, y, (z0 + z1) / 2)))


def _vfrustum(r_bottom: float, r_top: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0) -> Primitive:
    return Primitive("frustum", (r_bottom, r_top, (z1 - z0) / 2), pose_from((x, y, (z0 + z1) / 2)))


def _box(center, half, rotation: np.ndarray | None = None) -> Primitive:
    return Primitive("box", tuple(half), pose_from(center, rotation))


def _ellipsoid(center, radii, rotation: np.ndarray | None = None) -> Primitive:
    return Primitive("ellipsoid", tuple(radii), pose_from(center, rotation))


def _sphere(center, r: float) -> Primitive:
    return Primitive("sphere", (r,), pose_from(center))


def _ellipsoid_top(center, radii, x: float, y: float) -> float:
    """Height of an upright ellipsoid's upper surface above (x, y): where to seat buttons."""
    u = ((x - center[0]) / radii[0]) ** 2 + ((y - center[1]) / radii[1]) ** 2
    return center[2] + radii[2] * math.sqrt(max(0.0, 1.0 - u))


def _arc_points(a, m, b, count: int) -> np.ndarray:
    """``count + 1`` points on the circular arc from a through m to b (handle loops)."""
    a, m, b = (np.asarray(p, float) for p in (a, m, b))
    ab, ac = m - a, b - a
    n = np.cross(ab, ac)
    nn = float(n @ n)
    if nn < 1e-18:
        raise ValueError("arc points are collinear")
    center = a + (np.cross(n, ab) * (ac @ ac) + np.cross(ac, n) * (ab @ ab)) / (2 * nn)
    u = a - center
    radius = float(np.linalg.norm(u))
    u /= radius
    normal = np.cross(a - center, m - center)
    normal /= np.linalg.norm(normal)
    v = np.cross(normal, u)

    def angle(p: np.ndarray) -> float:
        q = p - center
        return math.atan2(q @ v, q @ u) % (2 * math.pi)

    theta_m, theta_b = angle(m), angle(b)
    sweep = theta_b if theta_b > theta_m else theta_b - 2 * math.pi
    t = np.linspace(0.0, sweep, count + 1)
    return center + radius * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)


def _loop_handle(top, outer, bottom, tube_radius: float, count: int = 8) -> tuple[Primitive, ...]:
    """A D-shaped handle: an arc of capsules whose ends are buried in the body."""
    return capsule_chain(_arc_points(top, outer, bottom, count), tube_radius)


def _tilt_until_both_touch(parts: list[PartSpec], front: set[str], back: set[str]) -> list[PartSpec]:
    """Rotate about y until the ``front`` and ``back`` parts both touch the ground.

    This is how an axial object lying on its side really rests (a lightbulb on its glass
    and the rim of its screw), instead of floating on its widest part.
    """

    def gap(theta: float) -> float:
        pose = pose_from(rotation=rot_y(theta))
        moved = {p.name: p.transformed(pose) for p in parts}
        lo_f = _min_z(q for n in front for q in moved[n].primitives)
        lo_b = _min_z(q for n in back for q in moved[n].primitives)
        return lo_f - lo_b

    lo, hi = -0.8, 0.8
    if gap(lo) * gap(hi) > 0:
        raise ValueError("cannot tilt the parts into a two-point rest")
    for _ in range(60):
        mid = (lo + hi) / 2
        if gap(lo) * gap(mid) <= 0:
            hi = mid
        else:
            lo = mid
    pose = pose_from(rotation=rot_y((lo + hi) / 2))
    return [p.transformed(pose) for p in parts]


def _assemble(kind: str, parts: list[PartSpec]) -> ObjectModel:
    """Rest the object on z = 0 and centre its xy bounding box on the origin."""
    lo, hi = _bounds(q for p in parts for q in p.primitives)
    shift = pose_from((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]))
    return ObjectModel(kind, tuple(p.transformed(shift) for p in parts))


def _part(
    name: str, prims: Iterable[Primitive], color: RGB | None, salience: float, aliases: tuple[str, ...] = ()
) -> PartSpec:
    return PartSpec(name, tuple(prims), color, salience, aliases)


# --- registry ----------------------------------------------------------------------------------

KINDS: dict[str, Callable[[], ObjectModel]] = {}


def _register(kind: str) -> Callable[[Callable[[], list[PartSpec]]], Callable[[], list[PartSpec]]]:
    def wrap(builder: Callable[[], list[PartSpec]]) -> Callable[[], list[PartSpec]]:
        KINDS[kind] = lambda: _assemble(kind, builder())
        return builder

    return wrap


def known_kinds() -> list[str]:
    return sorted(KINDS)


REST_POSES = ("standing", "lying")
"""How an object rests: ``standing`` is the pose its kind is built in (upright, or lying for kinds that only lie:
knives, tools); ``lying`` is on its side, for the upright kinds that also rest that way."""

_LYING: dict[str, tuple[set[str], set[str]] | None] = {
    "wine_bottle": None,
    "spray_bottle": None,
    "martini_glass": ({"bowl"}, {"base"}),
}
"""Upright kinds that also lie on their side, and the two parts that then touch the table (None: the widest
part alone, e.g. a bottle's body). Only kinds that lie still: the wipes canister's lid is wider than its body, so
on its side it slowly rolls in a circle (4.8 mm in 2 s in MuJoCo) and is left standing."""


def rest_poses(kind: str) -> tuple[str, ...]:
    """The rest poses a kind has."""
    return REST_POSES if kind in _LYING else REST_POSES[:1]


def _lay_down(kind: str, model: ObjectModel) -> ObjectModel:
    """On its side: the upright axis turned to -x (what faced +x now faces up, so a spray head or a handle does not
    prop the object up), then rested on its two touching parts and on z = 0."""
    parts = [p.transformed(pose_from(rotation=rot_y(-math.pi / 2))) for p in model.parts]
    touch = _LYING[kind]
    if touch is not None:
        parts = _tilt_until_both_touch(parts, *touch)
    return _assemble(kind, parts)


def build_object(kind: str, scale: float = 1.0, rest: str = "standing") -> ObjectModel:
    """The object of ``kind`` in its object frame, uniformly scaled by ``scale``, resting ``rest``."""
    if kind not in KINDS:
        raise ValueError(f"unknown object kind {kind!r}; known kinds: {', '.join(known_kinds())}")
    if rest not in rest_poses(kind):
        raise ValueError(f"a {kind} cannot rest {rest!r}; it rests {' or '.join(rest_poses(kind))}")
    model = KINDS[kind]()
    if rest == "lying":
        model = _lay_down(kind, model)
    return model if scale == 1.0 else model.scaled(scale)


# --- kitchenware -------------------------------------------------------------------------------


@_register("mug")
def _mug() -> list[PartSpec]:
    r, h = 0.04, 0.095
    body = _vcyl(r, 0.0, h)
    # Outer middle of the handle 3.2 cm off the wall: a 2.5 cm gap for a finger.
    handle = _loop_handle((r - 0.004, 0, 0.080), (r + 0.032, 0, 0.050), (r - 0.004, 0, 0.022), 0.0065)
    return [_part("body", [body], None, 0.95), _part("handle", handle, None, 0.25)]


@_register("teacup")
def _teacup() -> list[PartSpec]:
    foot = _vcyl(0.022, 0.0, 0.007)
    bowl = _vfrustum(0.028, 0.045, 0.006, 0.062)
    handle = _loop_handle((0.039, 0, 0.052), (0.065, 0, 0.038), (0.030, 0, 0.020), 0.005)
    return [_part("body", [foot, bowl], None, 0.95), _part("handle", handle, None, 0.25)]


@_register("teapot")
def _teapot() -> list[PartSpec]:
    c, rx, rz = np.array([0.0, 0.0, 0.062]), 0.07, 0.062

    def wall_x(z: float) -> float:  # body radius at height z
        return rx * math.sqrt(1 - ((z - c[2]) / rz) ** 2)

    body = [_ellipsoid(c, (rx, rx, rz)), _vcyl(0.045, 0.0, 0.014)]
    lid = [_vfrustum(0.045, 0.038, 0.108, 0.124), _vcyl(0.005, 0.12, 0.13), _sphere((0, 0, 0.132), 0.011)]
    joint = np.array([0.095, 0.0, 0.075])
    spout = [
        tapered_segment((0.05, 0, 0.05), joint, 0.017, 0.012),
        _sphere(joint, 0.012),
        tapered_segment(joint, (0.125, 0, 0.108), 0.012, 0.008),
    ]
    handle = _loop_handle(
        (-(wall_x(0.100) - 0.005), 0, 0.100), (-0.115, 0, 0.068), (-(wall_x(0.035) - 0.005), 0, 0.035), 0.0075
    )
    return [
        _part("body", body, None, 0.95),
        _part("handle", handle, None, 0.25),
        _part("spout", spout, None, 0.5),
        _part("lid", lid, None, 0.45),
    ]


@_register("saucepan")
def _saucepan() -> list[PartSpec]:
    pot = [_vcyl(0.08, 0.0, 0.09)]
    lid = [_vfrustum(0.083, 0.072, 0.088, 0.101)]
    knob = [_vcyl(0.006, 0.099, 0.109), _ellipsoid((0, 0, 0.113), (0.016, 0.016, 0.0065))]
    # Long handle rising 10 degrees from the rim: 8 cm of air beneath it for the fingers.
    handle = [_box((0.083, 0, 0.078), (0.008, 0.014, 0.008)), segment((0.076, 0, 0.078), (0.245, 0, 0.098), 0.011)]
    return [
        _part("pot", pot, None, 0.9),
        _part("handle", handle, BLACK_PLASTIC, 0.3),
        _part("lid", lid, GLASS_GREY, 0.5),
        _part("lid knob", knob, BLACK_PLASTIC, 0.2, ("knob",)),
    ]


def _flat_knife(handle_len: float, handle_half: tuple[float, float], blade_len: float, blade_width: float,
                tip_len: float, tip_width: float, edge_offset: float) -> list[PartSpec]:
    """A knife lying flat: blade on the table, the taller handle flush with its underside.

    The blade runs from x = 0 to ``blade_len`` and ends in an elliptic tip; the handle
    (at least 1.5 cm tall so a top-down grasp can pinch it) runs back from x = 0.
    """
    thick = 0.0025
    handle = _box((-handle_len / 2, 0, handle_half[1]), (handle_len / 2, handle_half[0], handle_half[1]))
    bolster = _box((0.004, 0, handle_half[1] * 0.8), (0.006, handle_half[0] * 0.85, handle_half[1] * 0.8))
    y = -edge_offset
    blade = _box((blade_len / 2, y, thick / 2), (blade_len / 2, blade_width / 2, thick / 2))
    tip = _ellipsoid((blade_len, y + (blade_width - tip_width) / 2, thick / 2), (tip_len, tip_width / 2, thick / 2))
    return [_part("blade", [bolster, blade, tip], STEEL, 0.9), _part("handle", [handle], None, 0.3)]


@_register("knife")
def _knife() -> list[PartSpec]:
    """A 30 cm chef's knife: wide blade tapering to a point."""
    return _flat_knife(0.11, (0.011, 0.0095), 0.10, 0.045, 0.085, 0.045, 0.008)


@_register("bread_knife")
def _bread_knife() -> list[PartSpec]:
    """A 33 cm bread knife: long straight blade with a rounded end."""
    return _flat_knife(0.12, (0.0115, 0.01), 0.20, 0.028, 0.014, 0.028, 0.004)


@_register("steak_knife")
def _steak_knife() -> list[PartSpec]:
    """A 23 cm steak knife: short narrow pointed blade."""
    return _flat_knife(0.105, (0.0105, 0.0085), 0.07, 0.02, 0.055, 0.02, 0.002)


@_register("box_cutter")
def _box_cutter() -> list[PartSpec]:
    """A utility knife lying on its side; the short blade pokes out of the front."""
    hz = 0.01
    body = _box((0, 0, hz), (0.075, 0.0175, hz))
    slider = _box((0.02, 0.0175, hz), (0.012, 0.003, 0.004))
    blade = _box((0.085, -0.007, hz), (0.012, 0.007, 0.0005))
    point = _box((0.093, -0.009, hz), (0.009, 0.0045, 0.0005), rot_z(math.radians(-35)))
    return [_part("blade", [blade, point], STEEL, 0.8), _part("handle", [body, slider], None, 0.55)]


@_register("spoon")
def _spoon() -> list[PartSpec]:
    """A 29 cm cooking spoon lying on its back; handle 1.5 cm thick."""
    bowl = _ellipsoid((0.0, 0, 0.0085), (0.04, 0.027, 0.0085))
    handle = [segment((-0.025, 0, 0.0075), (-0.24, 0, 0.0075), 0.0075)]
    return [_part("bowl", [bowl], None, 0.85), _part("handle", handle, None, 0.25)]


@_register("scrub_brush")
def _scrub_brush() -> list[PartSpec]:
    """A dish brush lying bristles-down; the handle rises off the head and rests on its end."""
    bristles = _box((0.03, 0, 0.011), (0.03, 0.024, 0.011))
    back = _ellipsoid((0.03, 0, 0.024), (0.034, 0.027, 0.006))
    stick = segment((0.025, 0, 0.026), (-0.175, 0, 0.011), 0.011)
    return [_part("bristles", [bristles], BRISTLE, 0.9), _part("handle", [back, stick], None, 0.3)]


@_register("dust_brush")
def _dust_brush() -> list[PartSpec]:
    """A hand brush lying bristles-down; the handle juts out 2 cm above the table."""
    bristles = _box((0, 0, 0.0125), (0.07, 0.022, 0.0125))
    back = _box((0, 0, 0.031), (0.073, 0.025, 0.007))
    stick = segment((0.06, 0, 0.031), (0.175, 0, 0.031), 0.01)
    return [_part("bristles", [bristles], DARK_BRISTLE, 0.85), _part("handle", [back, stick], None, 0.3)]


@_register("wine_bottle")
def _wine_bottle() -> list[PartSpec]:
    body = [_vcyl(0.0375, 0.0, 0.205), _vfrustum(0.0375, 0.0148, 0.204, 0.245)]
    neck = [_vcyl(0.0145, 0.243, 0.292), _vcyl(0.016, 0.284, 0.292)]
    cork = [_vcyl(0.0105, 0.288, 0.305)]
    return [
        _part("body", body, None, 0.9),
        _part("neck", neck, None, 0.3, ("bottle neck",)),
        _part("cork", cork, CORK, 0.2),
    ]


@_register("corkscrew")
def _corkscrew() -> list[PartSpec]:
    """A T-handle corkscrew lying flat: wooden crossbar along y, the worm along +x."""
    coil, wire = 0.0045, 0.0016
    axis_z = coil + wire  # so the worm's underside touches the table too
    crossbar = segment((0, -0.04, 0.012), (0, 0.04, 0.012), 0.012)
    shank = segment((0.0, 0, axis_z), (0.026, 0, axis_z), 0.003)
    turns, per_turn, start, length = 5, 8, 0.025, 0.06
    t = np.linspace(0, 2 * math.pi * turns, turns * per_turn + 1)
    helix = np.column_stack([start + length * t / t[-1], coil * np.cos(t), axis_z + coil * np.sin(t)])
    return [_part("handle", [crossbar], None, 0.3), _part("screw", [shank, *capsule_chain(helix, wire)], STEEL, 0.8)]


@_register("spray_bottle")
def _spray_bottle() -> list[PartSpec]:
    body = [_vcyl(0.037, 0.0, 0.17), _vfrustum(0.037, 0.016, 0.169, 0.195)]
    neck = [_vcyl(0.0155, 0.192, 0.222)]
    head = _box((0.012, 0, 0.238), (0.033, 0.013, 0.017))
    nozzle = _box((0.049, 0, 0.245), (0.007, 0.008, 0.008))
    lever = segment((0.03, 0, 0.224), (0.045, 0, 0.186), 0.006)
    return [
        _part("body", body, None, 0.85),
        _part("neck", neck, WHITE_PLASTIC, 0.3, ("bottle neck",)),
        _part("trigger", [head, nozzle, lever], MID_GREY, 0.4, ("spray trigger",)),
    ]


@_register("wipes_canister")
def _wipes_canister() -> list[PartSpec]:
    body = [_vcyl(0.039, 0.0, 0.16)]
    lid = [_vcyl(0.0405, 0.155, 0.18)]
    towel = [
        _ellipsoid((0, 0, 0.195), (0.022, 0.003, 0.03)),
        _ellipsoid((0.006, 0.003, 0.19), (0.015, 0.003, 0.022), rot_z(math.radians(40))),
    ]
    return [
        _part("body", body, None, 0.85),
        _part("lid", lid, LID_BLUE, 0.45),
        _part("wet towel", towel, OFF_WHITE, 0.3, ("wipe", "towel")),
    ]


@_register("tissue_box")
def _tissue_box() -> list[PartSpec]:
    box = [_box((0, 0, 0.045), (0.11, 0.058, 0.045))]
    tissue = [
        _ellipsoid((0, 0, 0.09), (0.045, 0.004, 0.045)),
        _ellipsoid((0.012, 0.003, 0.088), (0.035, 0.004, 0.029), rot_z(math.radians(20))),
    ]
    return [_part("box", box, None, 0.85), _part("tissue", tissue, OFF_WHITE, 0.35)]


# --- tools -------------------------------------------------------------------------------------


@_register("screwdriver")
def _screwdriver() -> list[PartSpec]:
    r = 0.014
    handle = [segment((-0.1, 0, r), (0.0, 0, r), r), tapered_segment((-0.01, 0, r), (0.015, 0, r), r * 0.9, 0.006)]
    shaft = [
        segment((0.01, 0, r), (0.11, 0, r), 0.003, "cylinder"),
        tapered_segment((0.11, 0, r), (0.118, 0, r), 0.003, 0.001),
    ]
    return [_part("shaft", shaft, STEEL, 0.45), _part("handle", handle, None, 0.6)]


@_register("hammer")
def _hammer() -> list[PartSpec]:
    """A claw hammer lying flat: handle along x, head across it at the +x end."""
    r = 0.0125
    handle = [segment((-0.24, 0, r), (0.005, 0, r), r)]
    hz = 0.0135
    block = _box((0.012, 0.0, hz), (0.014, 0.035, hz))
    face = segment((0.012, -0.035, hz), (0.012, -0.055, hz), hz, "cylinder")
    claw = _box((0.012, 0.05, hz * 0.8), (0.011, 0.022, hz * 0.8), rot_z(math.radians(8)))
    return [_part("head", [block, face, claw], DARK_STEEL, 0.9), _part("handle", handle, None, 0.3)]


@_register("soldering_iron")
def _soldering_iron() -> list[PartSpec]:
    r = 0.0115
    handle = [
        segment((-0.11, 0, r), (-0.005, 0, r), r, "cylinder"),
        tapered_segment((-0.01, 0, r), (0.012, 0, r), r, 0.006),
    ]
    tip = [
        segment((0.008, 0, r), (0.075, 0, r), 0.0035, "cylinder"),
        tapered_segment((0.075, 0, r), (0.095, 0, r), 0.0035, 0.0008),
    ]
    c = 0.003  # the cable falls off the handle's back and curls on the table
    cable = capsule_chain(
        [(-0.105, 0, r), (-0.13, 0, 0.007), (-0.155, 0.02, c), (-0.175, 0.05, c), (-0.18, 0.085, c)], c
    )
    return [
        _part("tip", tip, STEEL, 0.75),
        _part("handle", handle, None, 0.45),
        _part("cable", cable, BLACK_PLASTIC, 0.15),
    ]


@_register("measuring_tape")
def _measuring_tape() -> list[PartSpec]:
    """A tape measure lying on its side with 4 cm of blade pulled out (an upright strip)."""
    hz, a, rc = 0.018, 0.023, 0.01
    case = [_box((0, 0, hz), (a + rc, a, hz)), _box((0, 0, hz), (a, a + rc, hz))]
    case += [_vcyl(rc, 0.0, 2 * hz, sx * a, sy * a) for sx in (-1, 1) for sy in (-1, 1)]
    y = -0.025
    strip = _box((a + rc + 0.02, y, hz), (0.022, 0.0006, 0.0125))
    hook = _box((a + rc + 0.0415, y + 0.003, hz), (0.001, 0.004, 0.0135))
    return [_part("base", case, None, 0.8), _part("tape", [strip, hook], TAPE_YELLOW, 0.4)]


@_register("wire_cutters")
def _wire_cutters() -> list[PartSpec]:
    z = 0.0075
    jaws = [
        _ellipsoid((0.02, 0, z), (0.024, 0.011, 0.006)),
        _vcyl(0.01, z - 0.006, z + 0.006),
        *[segment((0, s * 0.003, z), (-0.03, s * 0.009, z), 0.005) for s in (-1, 1)],
    ]
    grips = [segment((-0.026, s * 0.009, z), (-0.125, s * 0.028, z), z) for s in (-1, 1)]
    return [_part("jaws", jaws, STEEL, 0.85), _part("handle", grips, None, 0.3, ("handles",))]


# --- flowers, glasses, sweets ------------------------------------------------------------------


@_register("flower")
def _flower() -> list[PartSpec]:
    """A flower lying on the table: tilted bloom, stem sloping to the table, two flat leaves."""
    n = np.array([math.cos(math.radians(35)), 0, math.sin(math.radians(35))])  # bloom faces +x and up
    rot = rotation_aligning_z(n)
    petals = _ellipsoid((0, 0, 0), (0.032, 0.032, 0.006), rot)
    cup = _ellipsoid(-0.006 * n, (0.022, 0.022, 0.012), rot)  # fullness behind the petals
    centre = _sphere(0.004 * n, 0.012)
    lift = -_min_z([petals, cup])
    c = np.array([0.0, 0.0, lift])
    bloom = [q.transformed(pose_from(c)) for q in (petals, cup, centre)]
    base = c - 0.024 * n
    sepal = tapered_segment(base, c - 0.004 * n, 0.004, 0.011)
    r = 0.0035
    path = [base, base + np.array([-0.05, 0.0, -(base[2] - r) * 0.55]), (-0.14, 0.004, r), (-0.22, 0.0, r)]
    stem = capsule_chain(path, r)
    leaves = [
        _ellipsoid((-0.14 - 0.022 * math.cos(math.radians(30)), s * 0.022 * math.sin(math.radians(30)), 0.0015),
                   (0.028, 0.01, 0.0015), rot_z(s * math.radians(-30)))
        for s in (-1, 1)
    ]
    return [
        _part("bloom", bloom, None, 0.9, ("blossom",)),
        _part("stem", [sepal, *stem, *leaves], LEAF_GREEN, 0.25, ("plant stem",)),
    ]


@_register("martini_glass")
def _martini_glass() -> list[PartSpec]:
    base = [_vcyl(0.036, 0.0, 0.005)]
    stem = [_vfrustum(0.011, 0.0045, 0.004, 0.015), _vcyl(0.0045, 0.014, 0.096)]
    bowl = [_vfrustum(0.006, 0.056, 0.092, 0.165)]
    return [_part("bowl", bowl, None, 0.9), _part("stem", stem, None, 0.2), _part("base", base, None, 0.35)]


@_register("lollipop")
def _lollipop() -> list[PartSpec]:
    candy = _part("candy", [_sphere((0, 0, 0), 0.017)], None, 0.9)
    stick = _part("stick", [segment((-0.008, 0, 0), (-0.1, 0, 0), 0.0028)], OFF_WHITE, 0.2)
    return _tilt_until_both_touch([candy, stick], {"candy"}, {"stick"})


@_register("ice_cream")
def _ice_cream() -> list[PartSpec]:
    """A (toy) ice cream cone lying on its side, resting on the scoop and the cone's tip."""
    scoop = _part("scoop", [_sphere((0.03, 0, 0), 0.03), _ellipsoid((0.013, 0, 0), (0.008, 0.031, 0.031))], None, 0.9)
    # Two frustums of one taper: the narrow half (under 3.5 cm across) is where fingers close.
    cone = [
        tapered_segment((-0.09, 0, 0), (-0.032, 0, 0), 0.003, 0.0161),
        tapered_segment((-0.032, 0, 0), (0.016, 0, 0), 0.0161, 0.027),
    ]
    cone = _part("cone", cone, WAFFLE, 0.4)
    return _tilt_until_both_touch([scoop, cone], {"scoop"}, {"cone"})


@_register("sunglasses")
def _sunglasses() -> list[PartSpec]:
    """Open sunglasses standing as put down: on the rims' bottoms and the earhook tips."""
    rim_r, lens_y, lens_z, ay, az = 0.0022, 0.034, 0.024, 0.028, 0.022
    lenses, frame = [], []
    for s in (-1, 1):
        lenses.append(_ellipsoid((0, s * lens_y, lens_z), (0.0015, ay - 0.001, az - 0.001)))
        t = np.linspace(0, 2 * math.pi, 12, endpoint=False)
        ring = np.column_stack([np.zeros_like(t), s * lens_y + ay * np.cos(t), lens_z + az * np.sin(t)])
        frame += capsule_chain(ring, rim_r, closed=True)
        frame.append(_box((-0.004, s * 0.062, 0.034), (0.006, 0.004, 0.004)))
    frame += capsule_chain(_arc_points((0, -0.0095, 0.034), (0, 0, 0.038), (0, 0.0095, 0.034), 3), 0.0025)
    hook_r = 0.0022
    tip_z = lens_z - az - rim_r + hook_r  # the tips touch the table like the rims do
    earhooks = []
    for s in (-1, 1):
        y = s * 0.065
        earhooks += capsule_chain(
            [(-0.006, y, 0.034), (-0.115, y, 0.031), (-0.132, y, 0.022), (-0.141, y, 0.011), (-0.144, y, tip_z)], hook_r
        )
    return [
        _part("lenses", lenses, TINTED_GLASS, 0.85, ("lens",)),
        _part("frame", frame, None, 0.7),
        _part("earhooks", earhooks, None, 0.2, ("ear hooks", "earhook", "temples")),
    ]


# --- electronics -------------------------------------------------------------------------------


@_register("camera")
def _camera() -> list[PartSpec]:
    """A mirrorless camera on its base; the lens faces -y, the strap lies in a loop behind."""
    body = [
        _box((0, 0, 0.037), (0.062, 0.021, 0.037)),
        _box((0.046, -0.026, 0.033), (0.014, 0.01, 0.033)),
        _box((-0.005, 0, 0.078), (0.02, 0.018, 0.008)),
    ]
    lens = [segment((-0.005, -0.015, 0.038), (-0.005, -0.07, 0.038), 0.031, "cylinder"),
            segment((-0.005, -0.07, 0.038), (-0.005, -0.076, 0.038), 0.029, "cylinder")]
    r = 0.004
    half = [(0.06, 0.0, 0.064), (0.074, 0.03, 0.045), (0.08, 0.055, 0.016), (0.075, 0.078, r), (0.04, 0.1, r)]
    path = half + [(0.0, 0.106, r)] + [(-x, y, z) for x, y, z in reversed(half)]
    return [
        _part("body", body, None, 0.85),
        _part("lens", lens, DARK_GREY, 0.7),
        _part("strap", capsule_chain(path, r), LEATHER, 0.2),
    ]


@_register("lightbulb")
def _lightbulb() -> list[PartSpec]:
    """An A19 bulb lying on its side, resting on the glass and the screw's rim."""
    bulb = [_sphere((0, 0, 0), 0.03), tapered_segment((-0.015, 0, 0), (-0.046, 0, 0), 0.025, 0.0135)]
    screw = [
        segment((-0.045, 0, 0), (-0.07, 0, 0), 0.013, "cylinder"),
        tapered_segment((-0.07, 0, 0), (-0.077, 0, 0), 0.011, 0.005),
    ]
    parts = [_part("bulb", bulb, None, 0.9, ("glass",)), _part("screw", screw, STEEL, 0.35, ("base", "screw base"))]
    return _tilt_until_both_touch(parts, {"bulb"}, {"screw"})


@_register("power_strip")
def _power_strip() -> list[PartSpec]:
    strip = _box((0, 0, 0.018), (0.14, 0.028, 0.018))
    switch = _box((0.115, 0, 0.037), (0.01, 0.012, 0.003))
    c = 0.0035
    path = [(-0.135, 0, 0.01), (-0.165, 0, c), (-0.185, 0.03, c), (-0.175, 0.065, c), (-0.14, 0.08, c), (-0.095, 0.08, c)]
    cable = capsule_chain(path, c)  # loops back so the plug lies beside the strip
    plug = [_box((-0.078, 0.08, 0.013), (0.02, 0.016, 0.013))]
    plug += [_box((-0.05, 0.08 + s * 0.006, 0.013), (0.009, 0.001, 0.0035)) for s in (-1, 1)]
    return [_part("base", [strip, switch, *cable], None, 0.85), _part("plug", plug, WHITE_PLASTIC, 0.4)]


@_register("ethernet_dongle")
def _ethernet_dongle() -> list[PartSpec]:
    body = _box((0, 0, 0.009), (0.032, 0.014, 0.009))
    c = 0.0025
    cable = capsule_chain([(-0.03, 0, 0.005), (-0.06, 0.012, c), (-0.085, 0.0, c), (-0.1, 0.0, 0.005)], c)
    ethernet = [_box((0.034, 0, 0.009), (0.004, 0.009, 0.0075))]
    usb = [_box((-0.112, 0, 0.006), (0.014, 0.008, 0.006)), _box((-0.132, 0, 0.006), (0.007, 0.006, 0.00225))]
    return [
        _part("body", [body, *cable], None, 0.8),
        _part("usb", usb, DARK_GREY, 0.4, ("usb plug",)),
        _part("ethernet", ethernet, BLACK_PLASTIC, 0.45, ("ethernet port",)),
    ]


@_register("computer_mouse")
def _computer_mouse() -> list[PartSpec]:
    c, radii = (0.0, 0.0, 0.02), (0.058, 0.031, 0.02)
    # A flat pad under the dome gives a stable rest; it is inscribed in the dome's outline.
    body = [_ellipsoid(c, radii), _box((0, 0, 0.004), (0.033, 0.0175, 0.004))]
    z = _ellipsoid_top(c, radii, 0.03, 0.0)
    wheel = [segment((0.03, -0.004, z - 0.004), (0.03, 0.004, z - 0.004), 0.009, "cylinder")]
    return [_part("body", body, None, 0.85), _part("scroll wheel", wheel, DARK_GREY, 0.3, ("wheel",))]


@_register("game_controller")
def _game_controller() -> list[PartSpec]:
    """A gamepad lying on its back; body and both grips touch the table."""
    c, radii = (0.0, 0.008, 0.017), (0.055, 0.03, 0.017)
    body = [_ellipsoid(c, radii)]
    body += [_ellipsoid((s * 0.047, -0.022, 0.018), (0.02, 0.036, 0.018), rot_z(s * math.radians(30))) for s in (-1, 1)]

    def seat(x: float, y: float) -> float:
        return _ellipsoid_top(c, radii, x, y)

    buttons = [
        _vcyl(0.0045, seat(x, y) - 0.003, seat(x, y) + 0.003, x, y)
        for x, y in ((0.03, 0.021), (0.03, 0.003), (0.021, 0.012), (0.039, 0.012))
    ]
    sticks = []
    for x, y in ((-0.028, 0.012), (0.012, -0.006)):
        z = seat(x, y)
        sticks += [_vcyl(0.004, z - 0.003, z + 0.006, x, y), _vcyl(0.009, z + 0.005, z + 0.009, x, y)]
    return [
        _part("body", body, None, 0.85),
        _part("buttons", buttons, MID_GREY, 0.35, ("button",)),
        _part("joystick", sticks, DARK_GREY, 0.35, ("joysticks", "thumbstick")),
    ]


@_register("spacemouse")
def _spacemouse() -> list[PartSpec]:
    base = [_vfrustum(0.039, 0.034, 0.0, 0.022)]
    cap = [_vfrustum(0.023, 0.0245, 0.02, 0.048)]
    return [_part("base", base, None, 0.8), _part("button", cap, BLACK_PLASTIC, 0.6, ("cap", "knob"))]


@_register("estop")
def _estop() -> list[PartSpec]:
    base = [_box((0, 0, 0.035), (0.037, 0.037, 0.035)), _vcyl(0.017, 0.069, 0.077)]
    button = [
        _vcyl(0.011, 0.075, 0.086),
        _vfrustum(0.02, 0.019, 0.084, 0.097),
        _ellipsoid((0, 0, 0.097), (0.019, 0.019, 0.004)),
    ]
    return [_part("base", base, None, 0.6), _part("red button", button, STOP_RED, 0.9, ("button",))]
