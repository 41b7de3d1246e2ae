"""Tests of the procedural object library and the shipped scene files.

The geometric checks work on the primitives' own triangle meshes (every primitive is convex,
so a primitive's mesh is its convex hull), which lets them catch real construction bugs:
floating parts, handles without a finger gap, objects that would topple, scenes whose
objects overlap.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from robot.sim.objects import KINDS, ObjectModel, PartSpec, build_object, known_kinds
from robot.sim.primitives import Primitive, pose_from, rot_z

SCENES_DIR = Path(__file__).resolve().parents[1] / "robot" / "sim" / "scenes"

EXPECTED_PARTS: dict[str, tuple[str, ...]] = {
    "mug": ("body", "handle"),
    "teacup": ("body", "handle"),
    "teapot": ("body", "handle", "spout", "lid"),
    "knife": ("blade", "handle"),
    "bread_knife": ("blade", "handle"),
    "steak_knife": ("blade", "handle"),
    "box_cutter": ("blade", "handle"),
    "spoon": ("bowl", "handle"),
    "scrub_brush": ("bristles", "handle"),
    "dust_brush": ("bristles", "handle"),
    "screwdriver": ("shaft", "handle"),
    "hammer": ("head", "handle"),
    "soldering_iron": ("tip", "handle", "cable"),
    "measuring_tape": ("base", "tape"),
    "wire_cutters": ("jaws", "handle"),
    "wine_bottle": ("body", "neck", "cork"),
    "corkscrew": ("handle", "screw"),
    "saucepan": ("pot", "handle", "lid", "lid knob"),
    "spray_bottle": ("body", "neck", "trigger"),
    "flower": ("bloom", "stem"),
    "martini_glass": ("bowl", "stem", "base"),
    "sunglasses": ("lenses", "frame", "earhooks"),
    "camera": ("body", "lens", "strap"),
    "lightbulb": ("bulb", "screw"),
    "power_strip": ("base", "plug"),
    "ethernet_dongle": ("body", "usb", "ethernet"),
    "lollipop": ("candy", "stick"),
    "ice_cream": ("scoop", "cone"),
    "wipes_canister": ("body", "lid", "wet towel"),
    "tissue_box": ("box", "tissue"),
    "computer_mouse": ("body", "scroll wheel"),
    "game_controller": ("body", "buttons", "joystick"),
    "spacemouse": ("base", "button"),
    "estop": ("base", "red button"),
}

# Longest extent in cm of the real objects (catches unit slips and badly proportioned builders).
LONGEST_CM: dict[str, tuple[float, float]] = {
    "mug": (10, 13), "teacup": (9, 13), "teapot": (18, 28), "knife": (22, 32), "bread_knife": (28, 38),
    "steak_knife": (20, 26), "box_cutter": (14, 20), "spoon": (18, 32), "scrub_brush": (20, 30),
    "dust_brush": (18, 32), "screwdriver": (15, 30), "hammer": (25, 36), "soldering_iron": (18, 36),
    "measuring_tape": (6, 14), "wire_cutters": (12, 22), "wine_bottle": (28, 33), "corkscrew": (8, 16),
    "saucepan": (28, 40), "spray_bottle": (22, 30), "flower": (18, 40), "martini_glass": (14, 20),
    "sunglasses": (12, 18), "camera": (10, 22), "lightbulb": (10, 14), "power_strip": (25, 40),
    "ethernet_dongle": (10, 22), "lollipop": (8, 16), "ice_cream": (12, 20), "wipes_canister": (16, 24),
    "tissue_box": (20, 26), "computer_mouse": (9, 13), "game_controller": (13, 17), "spacemouse": (6, 10),
    "estop": (7, 12),
}

# The part a robot grasps each kind by (the benchmark's part queries).
GRASP_PART: dict[str, str] = {
    "mug": "handle", "teacup": "handle", "teapot": "handle", "knife": "handle", "bread_knife": "handle",
    "steak_knife": "handle", "box_cutter": "handle", "spoon": "handle", "scrub_brush": "handle",
    "dust_brush": "handle", "screwdriver": "handle", "hammer": "handle", "soldering_iron": "handle",
    "measuring_tape": "tape", "wire_cutters": "handle", "wine_bottle": "neck", "corkscrew": "handle",
    "saucepan": "handle", "spray_bottle": "neck", "flower": "stem", "martini_glass": "stem",
    "sunglasses": "earhooks", "camera": "strap", "lightbulb": "screw", "power_strip": "plug",
    "ethernet_dongle": "usb", "lollipop": "stick", "ice_cream": "cone", "wipes_canister": "wet towel",
    "tissue_box": "tissue", "game_controller": "joystick", "spacemouse": "button", "estop": "red button",
}
THIN_GRASP_PARTS = {"handle", "stem", "stick", "earhooks", "strap", "neck", "cork", "cable", "plug", "usb"}
# Handles that make up most of the object, so they look like it: not held to the thin-part salience.
BULKY_HANDLED = {"box_cutter", "screwdriver", "soldering_iron"}
FLAT_HANDLED = ("knife", "bread_knife", "steak_knife", "box_cutter")
# Handles a finger goes through (loops) or under (the saucepan's stick): body part and slicing axis.
FINGER_GAP = {"mug": ("body", 2), "teacup": ("body", 2), "teapot": ("body", 2), "saucepan": ("pot", 0)}

ALIASES = [
    ("flower", "plant stem", "stem"),
    ("wine_bottle", "bottle neck", "neck"),
    ("spray_bottle", "spray trigger", "trigger"),
    ("sunglasses", "ear hooks", "earhooks"),
    ("sunglasses", "earhook", "earhooks"),
    ("saucepan", "knob", "lid knob"),
    ("saucepan", "lid_knob", "lid knob"),
    ("computer_mouse", "Scroll Wheel", "scroll wheel"),
    ("estop", "red_button", "red button"),
]

EXPECTED_SCENES: dict[str, list[tuple[str, str]]] = {
    "kitchen": [("spoon", "black matte spoon"), ("spoon", "shiny black spoon"), ("teapot", "teapot"),
                ("scrub_brush", "dish scrub brush"), ("dust_brush", "dust brush")],
    "flowers": [("flower", "daisy"), ("flower", "rose")],
    "mugs": [("mug", "blue mug"), ("teacup", "pink teacup"), ("mug", "turquoise mug"), ("mug", "white mug"),
             ("mug", "black mug")],
    "tools": [("measuring_tape", "measuring tape"), ("screwdriver", "screwdriver"), ("wire_cutters", "wire cutters"),
              ("soldering_iron", "soldering iron"), ("hammer", "hammer")],
    "knives": [("bread_knife", "bread knife"), ("steak_knife", "steak knife"), ("box_cutter", "box cutter")],
    "martinis": [("martini_glass", "red martini glass"), ("martini_glass", "grey martini glass")],
    "fragile": [("camera", "camera"), ("sunglasses", "pink sunglasses"), ("sunglasses", "blue sunglasses"),
                ("lightbulb", "lightbulb")],
    "cords": [("power_strip", "power strip"), ("ethernet_dongle", "ethernet dongle")],
    "messy": [("ice_cream", "ice cream"), ("lollipop", "green lollipop"), ("lollipop", "blue lollipop")],
    "pasta": [("wine_bottle", "wine"), ("saucepan", "saucepan"), ("corkscrew", "corkscrew")],
    "cleaning": [("wipes_canister", "clorox"), ("tissue_box", "tissue box")],
    "bottles": [("spray_bottle", "meyer's cleaning spray"), ("spray_bottle", "purple cleaning spray")],
    "electronics": [("estop", "e-stop"), ("computer_mouse", "computer mouse"), ("game_controller", "controller"),
                    ("spacemouse", "spacemouse"), ("game_controller", "white controller")],
}
VIEW_HALF = (0.22, 0.18)  # the camera orbit keeps this region in view
VIEW_SLACK = 0.02
CLEARANCE = 0.015


# --- geometry helpers --------------------------------------------------------------------------


def _halfspaces(prim: Primitive) -> tuple[np.ndarray, np.ndarray]:
    """Outward face normals and offsets of a convex primitive's mesh (n.x <= d inside)."""
    mesh = prim.mesh(16)
    a, b, c = (mesh.vertices[mesh.triangles[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1)
    keep = length > 1e-12
    n, a = n[keep] / length[keep, None], a[keep]
    centroid = mesh.vertices.mean(axis=0)
    flip = np.einsum("ij,ij->i", n, a - centroid) < 0
    n[flip] *= -1
    return n, np.einsum("ij,ij->i", n, a)


def _touches(p: Primitive, q: Primitive, tol: float = 1e-3) -> bool:
    """Whether two convex primitives overlap or touch (within ``tol``)."""
    for inner, outer in ((p, q), (q, p)):
        n, d = _halfspaces(outer)
        v = inner.mesh(16).vertices
        if np.any(np.max(v @ n.T - d, axis=1) <= tol):
            return True
    return False


def _components(prims: list[Primitive]) -> int:
    parent = list(range(len(prims)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    boxes = [(m.min(0), m.max(0)) for m in (p.mesh(16).vertices for p in prims)]
    for i in range(len(prims)):
        for j in range(i + 1, len(prims)):
            (lo_i, hi_i), (lo_j, hi_j) = boxes[i], boxes[j]
            if np.any(lo_i > hi_j + 2e-3) or np.any(lo_j > hi_i + 2e-3):
                continue
            if find(i) != find(j) and _touches(prims[i], prims[j]):
                parent[find(i)] = find(j)
    return len({find(i) for i in range(len(prims))})


def _hull_2d(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2D points, by the monotone chain."""
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) <= 2:
        return pts

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[np.ndarray] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[np.ndarray] = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _point_segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (P x S) from points to segments a[k]-b[k]."""
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    t = np.clip(np.einsum("pij,ij->pi", points[:, None, :] - a[None], ab) / denom, 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2)


def _edges(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return poly, np.roll(poly, -1, axis=0)


def _polygon_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Distance between two convex polygons (0 if they overlap)."""
    for poly in (p, q):
        if len(poly) < 3:
            continue
        a, b = _edges(poly)
        normals = np.column_stack([b[:, 1] - a[:, 1], a[:, 0] - b[:, 0]])
        pp, qq = p @ normals.T, q @ normals.T
        if np.any((pp.max(0) < qq.min(0)) | (qq.max(0) < pp.min(0))):
            break  # a separating axis: disjoint
    else:
        return 0.0
    d1 = _point_segment_distances(p, *_edges(q)).min()
    d2 = _point_segment_distances(q, *_edges(p)).min()
    return float(min(d1, d2))


def _distance_to_polygon(point: np.ndarray, poly: np.ndarray) -> float:
    if len(poly) >= 3:
        a, b = _edges(poly)
        crosses = (b[:, 0] - a[:, 0]) * (point[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (point[0] - a[:, 0])
        if np.all(crosses >= 0):
            return 0.0
    if len(poly) == 1:
        return float(np.linalg.norm(point - poly[0]))
    return float(_point_segment_distances(point[None], *_edges(poly)).min())


def _footprints(model: ObjectModel) -> list[np.ndarray]:
    """xy convex hull of each primitive (each primitive is convex, so this is exact up to tessellation)."""
    return [_hull_2d(p.mesh(24).vertices[:, :2]) for p in model.primitives]


def _volume_and_centroid(p: Primitive) -> tuple[float, np.ndarray]:
    s, local = p.size, np.zeros(3)
    if p.type == "box":
        vol = 8 * s[0] * s[1] * s[2]
    elif p.type == "cylinder":
        vol = math.pi * s[0] ** 2 * 2 * s[1]
    elif p.type == "capsule":
        vol = math.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * math.pi * s[0] ** 3
    elif p.type == "sphere":
        vol = 4 / 3 * math.pi * s[0] ** 3
    elif p.type == "ellipsoid":
        vol = 4 / 3 * math.pi * s[0] * s[1] * s[2]
    else:
        r1, r2, h = s
        k = r1 * r1 + r1 * r2 + r2 * r2
        vol = math.pi * 2 * h / 3 * k
        local[2] = -h + 2 * h * (r1 * r1 + 2 * r1 * r2 + 3 * r2 * r2) / (4 * k)
    return vol, p.pose[:3, :3] @ local + p.pose[:3, 3]


def _place(obj: dict) -> ObjectModel:
    pose = pose_from((obj["position"][0], obj["position"][1], 0.0), rot_z(math.radians(obj["yaw_deg"])))
    return build_object(obj["kind"], obj["scale"]).transformed(pose)


def _load_scenes() -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(SCENES_DIR.glob("*.json"))}


# --- objects -----------------------------------------------------------------------------------

ALL_KINDS = sorted(EXPECTED_PARTS)


def test_registry_is_exactly_the_expected_kinds():
    assert set(KINDS) == set(EXPECTED_PARTS)
    assert known_kinds() == sorted(EXPECTED_PARTS)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_kind_has_the_expected_parts(kind):
    model = build_object(kind)
    assert isinstance(model, ObjectModel) and model.kind == kind
    assert model.part_names == EXPECTED_PARTS[kind]
    for part in model.parts:
        assert isinstance(part, PartSpec) and part.primitives
        assert 0.0 <= part.salience <= 1.0
        assert part.color is None or (len(part.color) == 3 and all(0 <= c <= 1 for c in part.color))
        assert len(model.part_mesh(part.name).triangles) > 0


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_rests_on_the_table_centred(kind):
    model = build_object(kind)
    lo, hi = model.bounds()
    assert lo[2] == pytest.approx(0.0, abs=1e-9)
    v = model.mesh().vertices
    assert v[:, 2].min() >= -1e-9 and v[:, 2].min() < 5e-4
    np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-9)
    np.testing.assert_allclose(v.min(0), lo, atol=2e-3)  # exact bounds agree with the mesh
    np.testing.assert_allclose(v.max(0), hi, atol=2e-3)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_rest_is_stable(kind):
    """The centre of mass lies over the support polygon (contact points on the table)."""
    model = build_object(kind)
    vols, cents = zip(*(_volume_and_centroid(p) for p in model.primitives))
    com = np.average(np.array(cents), axis=0, weights=np.array(vols))
    v = model.mesh(32).vertices
    support = _hull_2d(v[v[:, 2] < 5e-4][:, :2])
    assert _distance_to_polygon(com[:2], support) < 3e-3


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_is_one_connected_solid(kind):
    model = build_object(kind)
    assert _components(list(model.primitives)) == 1


def test_connectivity_check_catches_a_floating_part():
    mug = build_object("mug")
    moved = mug.part("handle").transformed(pose_from((0.03, 0, 0)))
    assert _components(list(mug.part("body").primitives + moved.primitives)) == 2


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_size_is_realistic(kind):
    lo, hi = build_object(kind).bounds()
    extent = hi - lo
    assert 0.03 <= extent.max() <= 0.40
    low, high = LONGEST_CM[kind]
    assert low <= extent.max() * 100 <= high, f"{kind} longest extent {extent.max() * 100:.1f} cm"


def test_reference_dimensions():
    lo, hi = build_object("mug").bounds()
    assert hi[2] == pytest.approx(0.095, abs=0.01)
    body = build_object("mug").part_mesh("body").vertices
    assert np.ptp(body[:, 1]) == pytest.approx(0.08, abs=0.01)
    lo, hi = build_object("wine_bottle").bounds()
    assert 0.28 <= hi[2] <= 0.32 and 0.07 <= hi[0] - lo[0] <= 0.08
    lo, hi = build_object("knife").bounds()
    assert 0.22 <= hi[0] - lo[0] <= 0.30


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_elongated_objects_lie_along_x(kind):
    lo, hi = build_object(kind).bounds()
    ext = hi - lo
    if ext[0] > 1.5 * ext[2] and max(ext[0], ext[1]) > 1.5 * min(ext[0], ext[1]):
        assert ext[0] >= ext[1]


def test_unknown_kind_names_the_known_kinds():
    with pytest.raises(ValueError) as err:
        build_object("nope")
    assert "mug" in str(err.value) and "wine_bottle" in str(err.value)


@pytest.mark.parametrize("kind, alias, canonical", ALIASES)
def test_aliases_resolve(kind, alias, canonical):
    assert build_object(kind).part(alias).name == canonical


def test_unknown_part_raises():
    with pytest.raises(KeyError):
        build_object("mug").part("spout")


@pytest.mark.parametrize("kind", ["mug", "knife", "sunglasses"])
def test_scaled_and_transformed(kind):
    model = build_object(kind)
    lo, hi = model.bounds()
    lo2, hi2 = build_object(kind, 1.2).bounds()
    np.testing.assert_allclose(lo2, 1.2 * lo, atol=1e-9)
    np.testing.assert_allclose(hi2, 1.2 * hi, atol=1e-9)
    moved = model.transformed(pose_from((0.1, -0.05, 0.0), rot_z(math.pi / 2)))
    v, w = model.mesh().vertices, moved.mesh().vertices
    np.testing.assert_allclose(w, np.column_stack([-v[:, 1] + 0.1, v[:, 0] - 0.05, v[:, 2]]), atol=1e-12)
    radius = model.footprint_radius()
    assert np.hypot(*np.maximum(-lo[:2], hi[:2])) >= radius >= max(-lo[0], hi[0], -lo[1], hi[1]) - 2e-3
    assert moved.footprint_radius() >= radius


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_salience(kind):
    model = build_object(kind)
    assert max(p.salience for p in model.parts) >= 0.6
    for part in model.parts:
        if part.name in THIN_GRASP_PARTS and kind not in BULKY_HANDLED:
            assert part.salience <= 0.4, f"{kind}.{part.name}"


@pytest.mark.parametrize("kind", sorted(GRASP_PART))
def test_grasp_part_fits_the_gripper(kind):
    """Every convex piece of the grasp part fits the open gripper; one is under 4 cm across."""
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(600, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs = np.vstack([dirs, np.eye(3)])
    widths = []
    for prim in build_object(kind).part(GRASP_PART[kind]).primitives:
        proj = prim.mesh(24).vertices @ dirs.T
        widths.append((proj.max(0) - proj.min(0)).min())
    assert max(widths) <= 0.085 and min(widths) <= 0.04


@pytest.mark.parametrize("kind", FLAT_HANDLED)
def test_flat_handles_are_tall_enough_to_pinch(kind):
    v = build_object(kind).part_mesh("handle").vertices
    assert np.ptp(v[:, 2]) >= 0.015


def _finger_gap(model: ObjectModel, body_name: str, axis: int) -> tuple[float, float]:
    """(min distance to the body, min height) of the middle fifth of the handle along ``axis``."""
    rng = np.random.default_rng(1)
    handle = model.part("handle").mesh().area_weighted_samples(6000, rng)
    body = model.part(body_name).mesh().area_weighted_samples(30000, rng)
    lo, hi = handle[:, axis].min(), handle[:, axis].max()
    mid = (lo + hi) / 2
    middle = handle[np.abs(handle[:, axis] - mid) <= 0.1 * (hi - lo)]
    d2 = (middle**2).sum(1)[:, None] + (body**2).sum(1)[None] - 2 * middle @ body.T
    return float(np.sqrt(max(d2.min(), 0.0))), float(middle[:, 2].min())


@pytest.mark.parametrize("kind", sorted(FINGER_GAP))
def test_handle_leaves_a_finger_gap(kind):
    body_name, axis = FINGER_GAP[kind]
    gap, height = _finger_gap(build_object(kind), body_name, axis)
    assert gap >= 0.015, f"{kind}: handle middle only {gap * 100:.1f} cm from the {body_name}"
    assert height >= 0.015


def test_finger_gap_check_catches_a_tight_handle():
    mug = build_object("mug")
    tight = ObjectModel("mug", (mug.part("body"), mug.part("handle").transformed(pose_from((-0.015, 0, 0)))))
    assert _finger_gap(tight, "body", 2)[0] < 0.015


# --- scenes ------------------------------------------------------------------------------------


def test_all_scene_files_present():
    assert set(_load_scenes()) == set(EXPECTED_SCENES)


@pytest.mark.parametrize("name", sorted(EXPECTED_SCENES))
def test_scene_schema(name):
    scene = _load_scenes()[name]
    assert scene["name"] == name and isinstance(scene["description"], str) and scene["description"]
    tx, ty = scene["table"]["size"]
    assert tx >= 2 * VIEW_HALF[0] and ty >= 2 * VIEW_HALF[1]
    assert re.fullmatch(r"#[0-9a-fA-F]{6}", scene["table"]["color"])
    ids = [o["id"] for o in scene["objects"]]
    assert len(ids) == len(set(ids))
    for obj in scene["objects"]:
        assert set(obj) == {"id", "kind", "query", "color", "position", "yaw_deg", "scale"}
        assert re.fullmatch(r"[a-z][a-z0-9_]*", obj["id"])
        assert obj["kind"] in KINDS
        assert isinstance(obj["query"], str) and obj["query"].strip()
        assert re.fullmatch(r"#[0-9a-fA-F]{6}", obj["color"])
        assert len(obj["position"]) == 2
        assert abs(obj["position"][0]) <= VIEW_HALF[0] and abs(obj["position"][1]) <= VIEW_HALF[1]
        assert 0.8 <= obj["scale"] <= 1.2
        assert math.isfinite(obj["yaw_deg"])
    listed = [(o["kind"], o["query"]) for o in scene["objects"]]
    for expected in EXPECTED_SCENES[name]:
        assert expected in listed, f"{name} misses {expected}"


@pytest.mark.parametrize("name", sorted(EXPECTED_SCENES))
def test_scene_objects_stay_on_table_and_in_view(name):
    scene = _load_scenes()[name]
    tx, ty = scene["table"]["size"]
    for obj in scene["objects"]:
        lo, hi = _place(obj).bounds()
        assert lo[2] == pytest.approx(0.0, abs=1e-9)
        assert -tx / 2 <= lo[0] and hi[0] <= tx / 2 and -ty / 2 <= lo[1] and hi[1] <= ty / 2
        assert max(-lo[0], hi[0]) <= VIEW_HALF[0] + VIEW_SLACK, f"{obj['id']} leaves the view in x"
        assert max(-lo[1], hi[1]) <= VIEW_HALF[1] + VIEW_SLACK, f"{obj['id']} leaves the view in y"


@pytest.mark.parametrize("name", sorted(EXPECTED_SCENES))
def test_scene_footprints_do_not_overlap(name):
    placed = [(o["id"], _place(o)) for o in _load_scenes()[name]["objects"]]
    prints = {oid: _footprints(m) for oid, m in placed}
    for i, (a, ma) in enumerate(placed):
        for b, mb in placed[i + 1:]:
            gap = min(_polygon_distance(p, q) for p in prints[a] for q in prints[b])
            assert gap >= CLEARANCE, f"{name}: {a} and {b} only {gap * 100:.1f} cm apart"


def test_footprint_check_catches_overlap():
    mug = build_object("mug")
    a = _footprints(mug.transformed(pose_from((0.0, 0.0, 0.0))))
    b = _footprints(mug.transformed(pose_from((0.09, 0.0, 0.0))))
    c = _footprints(mug.transformed(pose_from((0.0, 0.2, 0.0))))
    assert min(_polygon_distance(p, q) for p in a for q in b) == 0.0
    assert min(_polygon_distance(p, q) for p in a for q in c) == pytest.approx(0.2 - 0.08, abs=2e-3)


def test_part_fit_measures_the_jaws_need():
    """bench_part_fit's geometry: a box's narrowest caliper is its thinnest side, whatever its yaw; a button's top
    below the dome around it stands at a negative height."""
    import math

    from benchmarks.bench_part_fit import _directions, _level_directions, narrowest_width, standing_height

    rng = np.random.default_rng(0)
    box = rng.uniform(-0.5, 0.5, (4000, 3)) * np.array([0.08, 0.03, 0.05])
    a = math.radians(37.0)
    box = box @ np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]).T
    dirs = np.concatenate([_directions(3000), _level_directions()])
    assert narrowest_width(box, dirs) == pytest.approx(0.03, abs=0.001)
    assert narrowest_width(box, _level_directions()) == pytest.approx(0.03, abs=0.001)
    button = np.array([[0.0, 0.0, 0.010], [0.003, 0.0, 0.012]])
    dome = np.array([[0.008, 0.0, 0.015], [0.05, 0.0, 0.030]])  # only the first lies within reach
    assert standing_height(button, dome, 0.013) == pytest.approx(-0.003)
    assert standing_height(button, np.zeros((0, 3)), 0.013) == pytest.approx(0.002)
