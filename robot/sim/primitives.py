"""Convex solid primitives that procedural objects are assembled from.

Every primitive is convex on purpose: the renderer only needs triangles, but the MuJoCo
execution stage turns each primitive into one collision geom, and MuJoCo collides convex
shapes only. Non-convex parts (a mug handle) are therefore built from several primitives.

All primitives are defined in their own frame (z is the symmetry axis where there is one)
and placed by a 4x4 ``pose`` (object-local frame, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Tuple

import numpy as np
from jaxtyping import Float, Int

PrimitiveType = Literal["box", "cylinder", "capsule", "sphere", "ellipsoid", "frustum"]


@dataclass(frozen=True)
class TriangleMesh:
    """A plain triangle mesh (no open3d object, so it pickles and tests cheaply)."""

    vertices: Float[np.ndarray, "V 3"]
    triangles: Int[np.ndarray, "T 3"]

    def transformed(self, pose: Float[np.ndarray, "4 4"]) -> "TriangleMesh":
        v = self.vertices @ pose[:3, :3].T + pose[:3, 3]
        return TriangleMesh(v, self.triangles)

    @staticmethod
    def concatenate(meshes: "list[TriangleMesh]") -> "TriangleMesh":
        if not meshes:
            return TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        verts, tris, offset = [], [], 0
        for m in meshes:
            verts.append(m.vertices)
            tris.append(m.triangles + offset)
            offset += len(m.vertices)
        return TriangleMesh(np.concatenate(verts), np.concatenate(tris))

    def area_weighted_samples(self, count: int, rng: np.random.Generator) -> Float[np.ndarray, "N 3"]:
        """Uniform samples on the surface (used by ground-truth tests and evaluation)."""
        a, b, c = (self.vertices[self.triangles[:, i]] for i in range(3))
        areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        idx = rng.choice(len(areas), size=count, p=areas / areas.sum())
        r1, r2 = rng.random(count), rng.random(count)
        s = np.sqrt(r1)
        return (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]


@dataclass(frozen=True)
class Primitive:
    """One convex solid.

    ``size`` meaning by type (metres):
      box: (half_x, half_y, half_z); cylinder: (radius, half_height);
      capsule: (radius, half_length of the straight segment); sphere: (radius,);
      ellipsoid: (rx, ry, rz); frustum: (bottom_radius, top_radius, half_height).
    Axis-symmetric types are aligned with their local z axis.
    """

    type: PrimitiveType
    size: Tuple[float, ...]
    pose: Float[np.ndarray, "4 4"] = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        expected = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1, "ellipsoid": 3, "frustum": 3}
        if self.type not in expected:
            raise ValueError(f"unknown primitive type {self.type!r}")
        if len(self.size) != expected[self.type]:
            raise ValueError(f"{self.type} needs {expected[self.type]} size values, got {self.size}")
        if not all(math.isfinite(s) and s >= 0 for s in self.size):
            raise ValueError(f"{self.type} sizes must be finite and non-negative, got {self.size}")
        object.__setattr__(self, "pose", np.asarray(self.pose, dtype=np.float64))

    def local_mesh(self, segments: int = 24) -> TriangleMesh:
        """The primitive's triangle mesh in its own frame."""
        if self.type == "box":
            return _box(np.asarray(self.size))
        if self.type == "cylinder":
            r, h = self.size
            return _frustum(r, r, h, segments)
        if self.type == "frustum":
            rb, rt, h = self.size
            return _frustum(rb, rt, h, segments)
        if self.type == "capsule":
            r, h = self.size
            return _capsule(r, h, segments)
        if self.type == "sphere":
            (r,) = self.size
            return _ellipsoid(np.array([r, r, r]), segments)
        return _ellipsoid(np.asarray(self.size), segments)

    def mesh(self, segments: int = 24) -> TriangleMesh:
        return self.local_mesh(segments).transformed(self.pose)

    def transformed(self, pose: Float[np.ndarray, "4 4"]) -> "Primitive":
        return Primitive(self.type, self.size, pose @ self.pose)


def pose_from(translation=(0.0, 0.0, 0.0), rotation: np.ndarray | None = None) -> Float[np.ndarray, "4 4"]:
    """A 4x4 pose from a translation and an optional 3x3 rotation."""
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotation_aligning_z(direction: np.ndarray) -> np.ndarray:
    """A rotation whose z column is ``direction`` (for placing axis-symmetric primitives)."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def segment(start, end, radius: float, kind: Literal["capsule", "cylinder"] = "capsule") -> Primitive:
    """A capsule or cylinder from point ``start`` to point ``end``."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length <= 0:
        raise ValueError("segment needs distinct end points")
    return Primitive(kind, (radius, length / 2), pose_from((start + end) / 2, rotation_aligning_z(axis)))


# --- mesh builders -------------------------------------------------------------------------


def _box(half: np.ndarray) -> TriangleMesh:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    # index = 4*ix + 2*iy + iz ; faces listed with outward normals (counter-clockwise)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, c, d in quads:
        tris += [(a, b, c), (a, c, d)]
    return TriangleMesh(corners, np.array(tris, dtype=np.int64))


def _frustum(r_bottom: float, r_top: float, half_h: float, segments: int) -> TriangleMesh:
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    bottom = np.column_stack([ring * r_bottom, np.full(segments, -half_h)])
    top = np.column_stack([ring * r_top, np.full(segments, half_h)])
    verts = np.vstack([bottom, top, [[0, 0, -half_h], [0, 0, half_h]]])
    cb, ct = 2 * segments, 2 * segments + 1
    tris = []
    for i in range(segments):
        j = (i + 1) % segments
        tris += [(i, j, segments + j), (i, segments + j, segments + i)]
        tris += [(cb, j, i), (ct, segments + i, segments + j)]
    return TriangleMesh(verts, np.array(tris, dtype=np.int64))


def _ellipsoid(radii: np.ndarray, segments: int) -> TriangleMesh:
    rings = max(segments // 2, 4)
    verts = [[0, 0, -1.0]]
    for k in range(1, rings):
        phi = -np.pi / 2 + np.pi * k / rings
        for i in range(segments):
            th = 2 * np.pi * i / segments
            verts.append([np.cos(phi) * np.cos(th), np.cos(phi) * np.sin(th), np.sin(phi)])
    verts.append([0, 0, 1.0])
    verts = np.array(verts) * radii
    tris = []
    top = len(verts) - 1
    for i in range(segments):
        j = (i + 1) % segments
        tris.append((0, 1 + j, 1 + i))
        base = 1 + (rings - 2) * segments
        tris.append((top, base + i, base + j))
    for k in range(rings - 2):
        for i in range(segments):
            j = (i + 1) % segments
            a, b = 1 + k * segments + i, 1 + k * segments + j
            c, d = a + segments, b + segments
            tris += [(a, b, d), (a, d, c)]
    return TriangleMesh(verts, np.array(tris, dtype=np.int64))


def _capsule(radius: float, half_len: float, segments: int) -> TriangleMesh:
    rings = max(segments // 4, 3)
    verts = [[0, 0, -half_len - radius]]
    for hemi, zoff in ((-1, -half_len), (1, half_len)):
        ks = range(1, rings + 1) if hemi < 0 else range(0, rings)
        for k in ks:
            phi = (-np.pi / 2 + (np.pi / 2) * k / rings) if hemi < 0 else (np.pi / 2) * k / rings
            for i in range(segments):
                th = 2 * np.pi * i / segments
                verts.append([radius * np.cos(phi) * np.cos(th), radius * np.cos(phi) * np.sin(th), zoff + radius * np.sin(phi)])
    verts.append([0, 0, half_len + radius])
    verts = np.array(verts)
    n_rings = 2 * rings
    tris = []
    top = len(verts) - 1
    for i in range(segments):
        j = (i + 1) % segments
        tris.append((0, 1 + j, 1 + i))
        base = 1 + (n_rings - 1) * segments
        tris.append((top, base + i, base + j))
    for k in range(n_rings - 1):
        for i in range(segments):
            j = (i + 1) % segments
            a, b = 1 + k * segments + i, 1 + k * segments + j
            c, d = a + segments, b + segments
            tris += [(a, b, d), (a, d, c)]
    return TriangleMesh(verts, np.array(tris, dtype=np.int64))


def tapered_segment(start, end, start_radius: float, end_radius: float) -> Primitive:
    """A frustum from ``start`` (radius ``start_radius``) to ``end``: spouts, cones, necks."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length <= 0:
        raise ValueError("tapered_segment needs distinct end points")
    return Primitive(
        "frustum", (start_radius, end_radius, length / 2), pose_from((start + end) / 2, rotation_aligning_z(axis))
    )


def capsule_chain(points, radius: float, closed: bool = False) -> Tuple[Primitive, ...]:
    """Capsules joining consecutive points: the convex-piece stand-in for a bent tube
    (handle loop, cable, strap, helix), since MuJoCo cannot collide one non-convex tube."""
    pts = [np.asarray(p, float) for p in points]
    if closed:
        pts.append(pts[0])
    if len(pts) < 2:
        raise ValueError("capsule_chain needs at least two points")
    return tuple(segment(a, b, radius) for a, b in zip(pts[:-1], pts[1:]))
