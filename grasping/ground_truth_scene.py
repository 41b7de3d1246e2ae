"""A :class:`~grasping.scene.GraspScene` over the exact ground truth of a simulated capture (no NeRF).

It reads what ``lerftogo-sim-capture`` writes beside the dataset (``ground_truth/manifest.json``,
``scene.json`` and the world-frame part meshes) and answers the grasping stage's questions with the
rules of the ``oracle-clip`` / ``oracle-dino`` extractors applied in 3D:

* **rendering** ray-casts the part meshes (open3d): depth, world points, a flat-shaded colour per part;
* **DINO** at a surface point is the oracle's direction for its part (objects share a foreground
  component, parts sit near their object) plus seeded noise;
* **CLIP** at a point and scale ``s`` embeds the labels of the surface inside a ball of diameter ``s``
  around it -- the ball stands for the image crop: a Gaussian *centre* coverage (sigma =
  ``center_sigma`` x s) and the ball's whole content as the *box* coverage -- read as parts, objects or
  the scene by the ratio of ``s`` to each object's size (the geometric mean of its two largest
  bounding-box extents), with the same salience, bag-of-words and context rules and the same phrase
  embeddings (all-MiniLM-L6-v2) as :class:`lerftogo_method.features.oracle.OracleClipExtractor`.

The surface is represented by area-uniform samples of every part mesh, voxelised per scale (voxel side
``s / voxels_per_scale``), so a query costs a few dozen neighbours per point at any scale.

It also *judges* grasps: which labelled surface lies between a grasp's jaws
(:meth:`GroundTruthScene.grasp_contents`), which the tests and the benchmark use as the truth.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import open3d as o3d
import torch
from jaxtyping import Bool, Float, Int
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from grasping.ranking import points_in_grasp_volumes
from grasping.scene import PointRelevancy, SceneView, VirtualCamera, relevancy_scale_search
from grasping.scene_cloud import CACHE_FILE as CLOUD_CACHE_FILE
from lerftogo_method.features.oracle import (ROLE_BACKGROUND, ROLE_OBJECT, ROLE_TABLE, OracleClipConfig,
                                             OracleClipExtractor, OracleDinoConfig, OracleDinoExtractor,
                                             SceneLabels, scene_labels)
from lerftogo_method.relevancy import CANONICAL_NEGATIVES, relevancy
from robot.hardware.camera import CameraIntrinsics
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper
from robot.hardware.transforms import opengl_to_opencv

__all__ = ["GraspContents", "GroundTruthScene", "GroundTruthSceneConfig", "default_gt_scales"]


def default_gt_scales() -> Tuple[float, ...]:
    """12 log-spaced scales from 1 cm to 30 cm (the NeRF's default grid is 30 linear ones)."""
    return tuple(float(round(s, 4)) for s in np.geomspace(0.01, 0.30, 12))


@dataclass
class GroundTruthSceneConfig:
    _target: type = field(default_factory=lambda: GroundTruthScene)
    clip: OracleClipConfig = field(default_factory=OracleClipConfig)
    """The oracle's rules (scale transitions, salience use, bag of words, context, noise, seed)."""
    dino: OracleDinoConfig = field(default_factory=OracleDinoConfig)
    surface_spacing: float = 0.002
    """Mean spacing (m) of the labelled surface samples on objects."""
    table_spacing: float = 0.005
    voxels_per_scale: float = 5.0
    """Voxel side = scale / this, for the CLIP ball queries."""
    query_scales: Tuple[float, ...] = field(default_factory=default_gt_scales)
    relevancy_floor: float = 0.8
    """Absent phrases measured 0.34-0.61 on the Tools scene ("spoon" 0.88), present objects >= 0.99."""
    dino_max_distance: float = 0.01
    """Points farther than this from any surface read the background's DINO direction."""
    light_direction: Tuple[float, float, float] = (0.3, -0.4, 1.0)
    seed: int = 0

    def setup(self, capture_dir: Path) -> "GroundTruthScene":
        return self._target(self, Path(capture_dir))


@dataclass
class GraspContents:
    """The labelled ground-truth surface between one grasp's jaws."""

    num_points: int
    object_fraction: Dict[str, float]
    """Share of the points on each object id (and ``"table"``)."""
    part_fraction: Dict[str, float]
    """Share of the points of the *dominant object* on each of its parts."""
    dominant_object: Optional[str]
    dominant_part: Optional[str]


def _sample_mesh(vertices: np.ndarray, triangles: np.ndarray, spacing: float, rng: np.random.Generator) -> np.ndarray:
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(areas.sum())
    n = max(8, int(math.ceil(total / spacing**2)))
    tri = rng.choice(len(triangles), size=n, p=areas / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])


def _flat(hits: Sequence[list]) -> Tuple[np.ndarray, np.ndarray]:
    lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
    cols = np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64, count=int(lengths.sum()))
    return np.repeat(np.arange(len(hits)), lengths), cols


def _read_json(path: Path, text: Optional[str] = None) -> Any:
    """A JSON file of the capture; ValueError naming it when it is missing or damaged."""
    try:
        return json.loads(path.read_text() if text is None else text)
    except (ValueError, OSError) as err:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not readable JSON ({err}): capture the scene again") from None


class GroundTruthScene:
    """The ground truth of a ``lerftogo-sim-capture`` output directory, queryable like a trained model."""

    def __init__(self, config: GroundTruthSceneConfig, capture_dir: Path) -> None:
        self.config = config
        self.capture_dir = Path(capture_dir)
        gt = self.capture_dir / "ground_truth"
        manifest_path = gt / "manifest.json"
        if not manifest_path.is_file():
            raise FileNotFoundError(f"{self.capture_dir} has no ground_truth/manifest.json: --scene-gt needs the output "
                                    f"directory of lerftogo-sim-capture")
        manifest_text = manifest_path.read_text()
        self.manifest = _read_json(manifest_path, manifest_text)
        self.scene_spec = _read_json(gt / "scene.json")
        self.name = str(self.manifest.get("scene", self.capture_dir.name))
        self.feature_source = "oracle (ground-truth scene: oracle-clip + oracle-dino rules in 3D)"
        self.query_scales = tuple(config.query_scales)
        self.relevancy_floor = config.relevancy_floor
        self.labels: SceneLabels = scene_labels(manifest_text, config.clip.default_salience)
        self._label_of_part = {pid: k for k, pid in enumerate(self.labels.part_ids)}
        self._background = self.labels.roles.index(ROLE_BACKGROUND) if ROLE_BACKGROUND in self.labels.roles else 0
        self.part_info = {int(p["part_id"]): p for p in self.manifest["parts"]}

        rng = np.random.default_rng(config.seed)
        self._raycast = o3d.t.geometry.RaycastingScene()
        self._geometry_label: Dict[int, int] = {}
        samples, sample_labels = [], []
        meshes: List[Path] = []
        for p in self.manifest["parts"]:
            if "mesh" not in p:
                continue
            meshes.append(gt / p["mesh"])
            mesh = o3d.io.read_triangle_mesh(str(gt / p["mesh"]))
            if len(mesh.triangles) == 0:
                raise ValueError(f"ground-truth mesh {gt / p['mesh']} is empty")
            k = self._label_of_part[int(p["part_id"])]
            verts, tris = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
            gid = self._raycast.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
            self._geometry_label[int(gid)] = k
            spacing = config.table_spacing if self.labels.roles[k] == ROLE_TABLE else config.surface_spacing
            pts = _sample_mesh(verts, tris, spacing, rng)
            samples.append(pts)
            sample_labels.append(np.full(len(pts), k, np.int64))
        self.surface_points: Float[np.ndarray, "M 3"] = np.concatenate(samples)
        self.surface_labels: Int[np.ndarray, "M"] = np.concatenate(sample_labels)
        self._surface_tree = cKDTree(self.surface_points)
        self._geometry_lut = np.full(max(self._geometry_label) + 2, self._background, np.int64)
        for gid, k in self._geometry_label.items():
            self._geometry_lut[gid] = k

        # object sizes (m): geometric mean of the two largest extents of each instance's bounding box
        self.label_sizes = np.ones(self.labels.num_labels)
        for iid in set(self.labels.instance_ids):
            ks = [k for k in range(self.labels.num_labels) if self.labels.instance_ids[k] == iid]
            if self.labels.roles[ks[0]] != ROLE_OBJECT:
                continue
            pts = self.surface_points[np.isin(self.surface_labels, ks)]
            ext = np.sort(pts.max(axis=0) - pts.min(axis=0))[::-1]
            self.label_sizes[ks] = math.sqrt(max(ext[0] * ext[1], 1e-8))
        self.cloud_cache_path: Path = gt / CLOUD_CACHE_FILE
        """The scene cloud is kept beside the ground truth, rebuilt when the capture (cameras, meshes) changes."""
        self.cloud_source_path: Tuple[Path, ...] = (self.capture_dir / "transforms.json", manifest_path, *meshes)
        self._clip = OracleClipExtractor(config.clip)
        self._dino_dirs = OracleDinoExtractor(config.dino).label_directions(self.labels).astype(np.float32)
        self._calls = itertools.count()

    @property
    def render_settings(self) -> Dict[str, object]:
        """What a render here depends on beside the capture's files (the cached scene cloud's stamp)."""
        return {"light_direction": list(self.config.light_direction)}

    # -- geometry -----------------------------------------------------------------------------
    def training_cameras(self) -> List[VirtualCamera]:
        t = json.loads((self.capture_dir / "transforms.json").read_text())
        shared = {k: v for k, v in t.items() if k != "frames"}
        cams = []
        for f in t["frames"]:
            c2w = opengl_to_opencv(np.asarray(f["transform_matrix"], dtype=np.float64))
            # a frame's own intrinsics override the shared ones, as nerfstudio's parser reads them
            cams.append(VirtualCamera(c2w, CameraIntrinsics.from_transforms_dict({**shared, **f})))
        return cams

    def workspace(self) -> Tuple[np.ndarray, np.ndarray]:
        sx, sy = self.scene_spec["table"]["size"]
        return np.array([-sx / 2, -sy / 2, -0.01]), np.array([sx / 2, sy / 2, 0.4])

    def object_names(self) -> List[str]:
        return [i["query"] for i in self.manifest["instances"] if i.get("kind") not in ("background", "table") and i.get("query")]

    def label_of_points(self, points: Float[np.ndarray, "N 3"], max_distance: Optional[float] = None) -> Int[np.ndarray, "N"]:
        """Label index (into ``self.labels``) of the nearest surface sample; background beyond ``max_distance``."""
        d, j = self._surface_tree.query(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        lab = self.surface_labels[j].copy()
        lab[d > (max_distance if max_distance is not None else self.config.dino_max_distance)] = self._background
        return lab

    def object_id_of_label(self, k: int) -> Optional[str]:
        return self.labels.object_ids[k]

    # -- rendering ----------------------------------------------------------------------------
    def render(self, camera: VirtualCamera, phrases: Sequence[str] = (), with_dino: bool = True) -> SceneView:
        h, w = camera.height, camera.width
        dirs = camera.pixel_directions().reshape(-1, 3)
        unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        origin = np.broadcast_to(camera.position, unit.shape)
        rays = o3d.core.Tensor(np.concatenate([origin, unit], axis=1).astype(np.float32))
        hit = self._raycast.cast_rays(rays)
        t = hit["t_hit"].numpy().astype(np.float64)
        valid = np.isfinite(t)
        gids = hit["geometry_ids"].numpy().astype(np.int64)
        labels = np.full(len(t), self._background, np.int64)
        labels[valid] = self._geometry_lut[np.clip(gids[valid], 0, len(self._geometry_lut) - 1)]
        t_safe = np.where(valid, t, 0.0)
        points = camera.position + unit * t_safe[:, None]
        depth = t_safe * (unit @ camera.c2w[:3, 2])
        normals = hit["primitive_normals"].numpy().astype(np.float64)
        normals *= np.where(np.einsum("ij,ij->i", normals, unit) > 0, -1.0, 1.0)[:, None]
        light = np.asarray(self.config.light_direction, dtype=np.float64)
        light /= np.linalg.norm(light)
        shade = 0.35 + 0.65 * np.clip(normals @ light, 0, 1)
        colors = np.array([self.part_info[pid].get("color", [0.5, 0.5, 0.5]) for pid in self.labels.part_ids])
        rgb = np.where(valid[:, None], colors[labels] * shade[:, None], 0.0)
        dino = self._dino_of_labels(labels) if with_dino else None
        rel: Dict[str, np.ndarray] = {}
        if phrases:
            vidx = np.flatnonzero(valid)
            per_phrase = self.per_scale_relevancy(points[vidx], list(phrases), self.query_scales) if len(vidx) else {}
            for phrase in phrases:
                full = np.zeros((len(t), len(self.query_scales)), np.float32)
                if len(vidx):
                    full[vidx] = per_phrase[phrase]
                rel[phrase] = full.reshape(h, w, -1)
        return SceneView(camera=camera, rgb=rgb.reshape(h, w, 3).astype(np.float32), depth=depth.reshape(h, w),
                         points=points.reshape(h, w, 3), valid=valid.reshape(h, w),
                         dino=None if dino is None else dino.reshape(h, w, -1), relevancy=rel, scales=self.query_scales)

    # -- DINO ---------------------------------------------------------------------------------
    def _dino_of_labels(self, labels: np.ndarray) -> np.ndarray:
        cfg = self.config.dino
        feats = self._dino_dirs[labels]
        rng = np.random.default_rng([self.config.seed, next(self._calls)])
        noise = rng.standard_normal(feats.shape).astype(np.float32) * (cfg.noise * cfg.feature_scale / math.sqrt(cfg.feature_dim))
        return feats + noise

    def dino_at(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N C"]:
        return self._dino_of_labels(self.label_of_points(points))

    # -- CLIP ---------------------------------------------------------------------------------
    @functools.lru_cache(maxsize=64)
    def _voxels(self, scale: float) -> Tuple[cKDTree, np.ndarray]:
        """Voxel centres of the labelled surface at side scale / voxels_per_scale, with label areas (V, K)."""
        side = max(scale / self.config.voxels_per_scale, 0.5 * self.config.surface_spacing)
        keys = np.floor(self.surface_points / side).astype(np.int64)
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        v = int(inv.max()) + 1
        counts = np.zeros((v, self.labels.num_labels), np.float32)
        np.add.at(counts, (inv, self.surface_labels), 1.0)
        centres = np.zeros((v, 3))
        np.add.at(centres, inv, self.surface_points)
        centres /= counts.sum(axis=1, keepdims=True)
        return cKDTree(centres), counts

    @functools.cached_property
    def _phrase_vectors(self) -> torch.Tensor:
        return torch.cat(self._clip.label_phrases(self.labels), dim=0).float().cpu()  # (2K, D)

    @functools.cached_property
    def _negatives(self) -> torch.Tensor:
        return self._clip.encode_text(list(CANONICAL_NEGATIVES)).float().cpu()

    def clip_at(self, points: Float[np.ndarray, "N 3"], scale: float, rng: Optional[np.random.Generator] = None) -> torch.Tensor:
        """(N, 384) oracle CLIP embeddings at world points for a ball of diameter ``scale``."""
        cfg = self.config.clip
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n, k = len(pts), self.labels.num_labels
        tree, counts = self._voxels(float(scale))
        hits = tree.query_ball_point(pts, r=0.5 * scale)
        row, col = _flat(hits)
        d = np.linalg.norm(tree.data[col] - pts[row], axis=1)
        sigma = max(cfg.center_sigma * scale, 1e-4)
        w_centre = np.exp(-0.5 * (d / sigma) ** 2)
        centre = csr_matrix((w_centre, (row, col)), shape=(n, len(counts))) @ counts
        box = csr_matrix((np.ones_like(d), (row, col)), shape=(n, len(counts))) @ counts
        # a point with an empty ball (off every surface) reads its nearest label
        empty = np.flatnonzero(box.sum(axis=1) == 0)
        if len(empty):
            lab = self.label_of_points(pts[empty], max_distance=np.inf)
            centre[empty, lab] = 1.0
            box[empty, lab] = 1.0
        centre /= centre.sum(axis=1, keepdims=True)
        box /= box.sum(axis=1, keepdims=True)
        centre_t, box_t = torch.from_numpy(centre).float(), torch.from_numpy(box).float()
        is_obj = torch.tensor([r == ROLE_OBJECT for r in self.labels.roles], dtype=torch.float32)
        sal = torch.tensor(self.labels.saliences, dtype=torch.float32)
        part_r, obj_r, scene_r = (torch.from_numpy(a).float() for a in self._clip.scale_readings(float(scale), self.label_sizes))
        w_part = centre_t * (is_obj * (part_r + obj_r * (1 - sal)))
        w_obj = centre_t * (is_obj * obj_r * sal + (1 - is_obj))
        context = (centre_t * (is_obj * scene_r)).sum(dim=1, keepdim=True) + cfg.context_weight
        w_obj = w_obj + context * box_t
        emb = torch.nn.functional.normalize(torch.cat([w_part, w_obj], dim=1) @ self._phrase_vectors, dim=-1)
        rng = rng or np.random.default_rng([self.config.seed, next(self._calls)])
        noise = torch.from_numpy(rng.standard_normal(tuple(emb.shape)).astype(np.float32)) * (cfg.noise / math.sqrt(emb.shape[-1]))
        return torch.nn.functional.normalize(emb + noise, dim=-1)

    def per_scale_relevancy(self, points: Float[np.ndarray, "N 3"], phrases: Sequence[str],
                            scales: Sequence[float]) -> Dict[str, Float[np.ndarray, "N S"]]:
        """Relevancy of each phrase at every scale (the embeddings are computed once per scale)."""
        positives = self._clip.encode_text(list(phrases)).float().cpu()
        rng = np.random.default_rng([self.config.seed, len(points)])
        out: Dict[str, list] = {p: [] for p in phrases}
        for s in scales:
            emb = self.clip_at(points, s, rng)
            for phrase, positive in zip(phrases, positives):
                out[phrase].append(relevancy(emb, positive, self._negatives).numpy())
        return {p: np.stack(v, axis=1) if v else np.zeros((len(points), 0), np.float32) for p, v in out.items()}

    def relevancy_at(self, points: Float[np.ndarray, "N 3"], phrase: str, mask: Optional[Bool[np.ndarray, "N"]] = None,
                     scales: Optional[Sequence[float]] = None) -> PointRelevancy:
        scales = tuple(scales or self.query_scales)
        return relevancy_scale_search(self.per_scale_relevancy(points, [phrase], scales)[phrase], scales, mask)

    # -- judging ------------------------------------------------------------------------------
    def grasp_contents(self, grasps: Float[np.ndarray, "N 17"], gripper: ParallelGripper = DEFAULT_GRIPPER) -> List[GraspContents]:
        """What labelled surface lies between each grasp's pads (the gripper's jaw box, the volume the ranking
        scores too)."""
        out = []
        for idx in points_in_grasp_volumes(grasps, self.surface_points, gripper=gripper, tree=self._surface_tree):
            labs = self.surface_labels[idx]
            labs = labs[np.array([self.labels.roles[k] != ROLE_BACKGROUND for k in labs], dtype=bool)] if len(labs) else labs
            if len(labs) == 0:
                out.append(GraspContents(0, {}, {}, None, None))
                continue
            objs = np.array([self.labels.object_ids[k] for k in labs], dtype=object)
            names, cnt = np.unique(objs, return_counts=True)
            obj_frac = {str(nm): float(c) / len(labs) for nm, c in zip(names, cnt)}
            dominant = str(names[int(np.argmax(cnt))])
            on = labs[objs == dominant]
            pn, pc = np.unique(np.array([self.labels.part_names[k] for k in on], dtype=object), return_counts=True)
            part_frac = {str(nm): float(c) / len(on) for nm, c in zip(pn, pc)}
            out.append(GraspContents(len(labs), obj_frac, part_frac, dominant, str(pn[int(np.argmax(pc))])))
        return out

    def object_id_for_query(self, phrase: str) -> Optional[str]:
        """The object id whose query, id or kind is ``phrase`` (case-insensitive), if any."""
        p = phrase.strip().lower()
        for inst in self.manifest["instances"]:
            if inst.get("kind") in ("background", "table"):
                continue
            names = {str(inst.get("query") or "").lower(), str(inst.get("object_id") or "").lower().replace("_", " "),
                     str(inst.get("kind") or "").lower().replace("_", " ")}
            if p in names:
                return inst["object_id"]
        return None
