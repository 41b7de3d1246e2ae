"""CPU ray-cast renderer for simulated tabletop scenes (open3d's ``RaycastingScene``).

For one camera it returns a shaded RGB image and, exactly (from the same rays), metric z-depth, an
instance-id map and a part-id map, so the ground truth a capture writes agrees with its images pixel
for pixel. Surfaces carry procedural texture (wood grain on the table, fine value noise on objects) so
that a NeRF has something to triangulate, as real captures do.

Id conventions (also written into the capture's manifest): instance 0 = background (floor, sky),
1 = table, 2.. = the scene's objects in file order; part 0 = background, 1 = table top, then each
object's parts numbered consecutively.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import open3d as o3d
from jaxtyping import Float, UInt8, UInt16

from robot.hardware.camera import CameraIntrinsics
from robot.sim.primitives import Primitive, TriangleMesh, pose_from
from robot.sim.scene import Scene

BACKGROUND_ID = 0
TABLE_INSTANCE_ID = 1
TABLE_PART_ID = 1
FLOOR_DEPTH = 0.75
"""Table height: the floor plane sits this far below the table top."""


@dataclass(frozen=True)
class PartLabel:
    part_id: int
    instance_id: int
    object_id: str
    kind: str
    query: str
    part: str
    aliases: Tuple[str, ...]
    color: Tuple[float, float, float]
    salience: float = 1.0
    """How strongly the part alone looks like its object (:class:`robot.sim.objects.PartSpec`), for the oracle."""


@dataclass
class RenderConfig:
    """Lighting and surface appearance of the simulated camera's images."""

    light_direction: Tuple[float, float, float] = (0.35, -0.45, 1.0)
    """Direction towards the light (world frame)."""
    ambient: float = 0.38
    diffuse: float = 0.62
    shadows: bool = True
    specular: float = 0.0
    """Blinn-Phong specular strength on objects (0 = matte)."""
    shininess: float = 40.0
    texture_strength: float = 1.0
    """Multiplies every procedural texture's amplitude (0 = flat colours)."""
    sky_color: Tuple[float, float, float] = (0.78, 0.82, 0.88)
    floor_color: Tuple[float, float, float] = (0.42, 0.42, 0.45)


@dataclass
class RenderResult:
    rgb: UInt8[np.ndarray, "H W 3"]
    depth: Float[np.ndarray, "H W"]
    """Metric z-depth along the camera's optical axis; 0 where the ray hits nothing."""
    instance: UInt16[np.ndarray, "H W"]
    part: UInt16[np.ndarray, "H W"]
    normals: Float[np.ndarray, "H W 3"] = field(repr=False)


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) / 65535.0


def value_noise(points: Float[np.ndarray, "N 3"], frequency: float, seed: int = 0) -> Float[np.ndarray, "N"]:
    """Smooth 3D value noise in [0, 1]: a seeded lattice of random values, trilinearly blended."""
    g = points * frequency
    i = np.floor(g).astype(np.int64)
    f = g - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(points), dtype=np.float32)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += (wx * wy * wz) * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


class SceneRenderer:
    """Ray-casts one :class:`Scene`. Build once, render many cameras."""

    def __init__(self, scene: Scene, config: Optional[RenderConfig] = None) -> None:
        self.scene = scene
        self.config = config or RenderConfig()
        self._raycaster = o3d.t.geometry.RaycastingScene()
        self._geometry_part: List[int] = []  # geometry id -> part id
        self.labels: Dict[int, PartLabel] = {}
        self.part_meshes: Dict[int, TriangleMesh] = {}

        table = scene.table
        slab = Primitive("box", (table.size[0] / 2, table.size[1] / 2, table.thickness / 2), pose_from((0, 0, -table.thickness / 2)))
        self._add(TABLE_PART_ID, slab.mesh(), PartLabel(TABLE_PART_ID, TABLE_INSTANCE_ID, "table", "table", "table", "top", (), table.color))
        floor = Primitive("box", (5.0, 5.0, 0.01), pose_from((0, 0, -FLOOR_DEPTH - 0.01)))
        self._add(BACKGROUND_ID, floor.mesh(), None)

        part_id = TABLE_PART_ID + 1
        for index, obj in enumerate(scene.objects):
            model = scene.models[obj.id]
            for part in model.parts:
                color = tuple(part.color) if part.color is not None else obj.color
                mesh = TriangleMesh.concatenate([p.mesh() for p in part.primitives])
                label = PartLabel(part_id, index + 2, obj.id, obj.kind, obj.query, part.name, tuple(part.aliases), color,
                                  float(part.salience))
                self._add(part_id, mesh, label)
                part_id += 1

        n = max(self._geometry_part) + 1 if self._geometry_part else 1
        self._part_to_instance = np.zeros(max(part_id, n), dtype=np.uint16)
        self._part_color = np.zeros((max(part_id, n), 3), dtype=np.float32)
        for pid, lab in self.labels.items():
            self._part_to_instance[pid] = lab.instance_id
            self._part_color[pid] = lab.color
        self._part_color[BACKGROUND_ID] = self.config.floor_color
        self._geometry_part_arr = np.asarray(self._geometry_part, dtype=np.int64)

    def _add(self, part_id: int, mesh: TriangleMesh, label: Optional[PartLabel]) -> None:
        self._raycaster.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )
        self._geometry_part.append(part_id)
        if label is not None:
            self.labels[part_id] = label
            self.part_meshes[part_id] = mesh

    # -- rendering -------------------------------------------------------------------------
    def cast(self, origins: Float[np.ndarray, "N 3"], directions: Float[np.ndarray, "N 3"]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray distance (inf on miss), part id, and world normal facing the ray, per ray."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self._raycaster.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        normals = ans["primitive_normals"].numpy().astype(np.float64)
        hit = np.isfinite(t) & (gid != o3d.t.geometry.RaycastingScene.INVALID_ID)
        part = np.zeros(len(t), dtype=np.int64)
        part[hit] = self._geometry_part_arr[gid[hit]]
        flip = np.sum(normals * directions, axis=1) > 0
        normals[flip] *= -1
        t[~hit] = np.inf
        return t, part, normals

    def render(self, c2w_opencv: Float[np.ndarray, "4 4"], intrinsics: CameraIntrinsics) -> RenderResult:
        h, w = intrinsics.height, intrinsics.width
        dirs_cam = intrinsics.pixel_rays_opencv().reshape(-1, 3)  # z = 1
        rot, eye = c2w_opencv[:3, :3], c2w_opencv[:3, 3]
        dirs = dirs_cam @ rot.T
        norms = np.linalg.norm(dirs, axis=1, keepdims=True)
        unit = dirs / norms
        origins = np.broadcast_to(eye, unit.shape)
        t, part, normals = self.cast(origins, unit)
        hit = np.isfinite(t)
        points = origins + unit * np.where(hit, t, 0.0)[:, None]
        rgb = self._shade(points, normals, unit, part, hit)
        depth = np.where(hit, t / norms[:, 0], 0.0)  # ray distance -> z-depth
        instance = self._part_to_instance[part]
        return RenderResult(
            rgb=(np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3),
            depth=depth.astype(np.float32).reshape(h, w),
            instance=instance.astype(np.uint16).reshape(h, w),
            part=part.astype(np.uint16).reshape(h, w),
            normals=normals.reshape(h, w, 3),
        )

    def render_motion_blurred(self, c2w_opencv_samples: Sequence[np.ndarray], intrinsics: CameraIntrinsics) -> RenderResult:
        """Average the images of poses sampled over the exposure; ground truth is that of the middle pose."""
        middle = self.render(c2w_opencv_samples[len(c2w_opencv_samples) // 2], intrinsics)
        acc = np.zeros(middle.rgb.shape, dtype=np.float64)
        for pose in c2w_opencv_samples:
            acc += self.render(pose, intrinsics).rgb
        middle.rgb = (acc / len(c2w_opencv_samples) + 0.5).astype(np.uint8)
        return middle

    def _shade(self, points: np.ndarray, normals: np.ndarray, view: np.ndarray, part: np.ndarray, hit: np.ndarray) -> np.ndarray:
        cfg = self.config
        light = np.asarray(cfg.light_direction, float)
        light /= np.linalg.norm(light)
        albedo = self._part_color[part].astype(np.float64) * self._texture(points, part, hit)[:, None]
        lambert = np.clip(normals @ light, 0.0, None)
        if cfg.shadows and hit.any():
            idx = np.flatnonzero(hit & (lambert > 0))
            origins = points[idx] + normals[idx] * 1e-4
            rays = np.concatenate([origins, np.broadcast_to(light, origins.shape)], axis=1).astype(np.float32)
            occluded = self._raycaster.test_occlusions(o3d.core.Tensor(rays), tnear=1e-4, tfar=10.0).numpy()
            lambert[idx[occluded]] = 0.0
        color = albedo * (cfg.ambient + cfg.diffuse * lambert)[:, None]
        if cfg.specular > 0:
            half = light - view
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            spec = np.clip(np.sum(normals * half, axis=1), 0, None) ** cfg.shininess * (lambert > 0)
            is_object = self._part_to_instance[part] > TABLE_INSTANCE_ID
            color += (cfg.specular * spec * is_object)[:, None]
        sky = np.asarray(cfg.sky_color) * (0.9 + 0.1 * np.clip(view[:, 2:3], -1, 1))
        return np.where(hit[:, None], color, sky)

    def _texture(self, points: np.ndarray, part: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """Multiplicative brightness variation per surface type."""
        s = self.config.texture_strength
        tex = np.ones(len(points))
        if s == 0 or not hit.any():
            return tex
        table = hit & (part == TABLE_PART_ID)
        if table.any():
            p = points[table]
            warp = value_noise(p, 9.0, seed=1)
            grain = np.sin(p[:, 0] * 70.0 + 6.0 * warp)
            tex[table] = 1.0 + s * (0.09 * grain + 0.16 * (value_noise(p, 45.0, seed=2) - 0.5))
        floor = hit & (part == BACKGROUND_ID)
        if floor.any():
            p = points[floor]
            checker = (np.floor(p[:, 0] / 0.25) + np.floor(p[:, 1] / 0.25)) % 2
            tex[floor] = 1.0 + s * (0.25 * (checker - 0.5) + 0.2 * (value_noise(p, 6.0, seed=3) - 0.5))
        objects = hit & (part > TABLE_PART_ID)
        if objects.any():
            p = points[objects]
            tex[objects] = 1.0 + s * (0.22 * (value_noise(p, 120.0, seed=4) - 0.5) + 0.1 * (value_noise(p, 30.0, seed=5) - 0.5))
        return tex
