"""Grasp planners behind one interface, chosen by name, and the paper's hemisphere of virtual cameras.

The paper ("Grasping"): GraspNet "from a single view often misses key grasps on target object parts. To
mitigate this ... we create a hemisphere of virtual cameras oriented towards the scene's center. For
every virtual camera, we convert the scene's point cloud to the camera coordinate frames before
providing it as input ... we combine the generated grasps from the virtual cameras using non-maximum
suppression". :func:`plan_from_hemisphere` does exactly that for any :class:`GraspPlanner`.

Planners (``make_planner(name, **options)``):

* ``antipodal`` (default, CPU): :mod:`grasping.antipodal` run in the camera's frame. To imitate a
  single-view input, only points *seen* by the camera (in front of it and facing it, ``n . (p - c) < 0``)
  are used; ``visibility`` says how: ``"contacts"`` (default) samples the first contact among the seen
  points but lets the opposite contact and the collision test use the whole cloud -- the NeRF cloud is
  complete, and a geometric sampler cannot hallucinate hidden back faces the way GraspNet's learned
  prior does; ``"cloud"`` drops unseen points altogether (a strict single view; few antipodal pairs
  survive); ``"none"`` ignores the camera.
* ``graspnet``: GraspNet-baseline (Fang et al. 2020) for users who have it installed with a
  checkpoint; imported lazily, and a missing piece raises :class:`GraspNetUnavailableError` saying what
  to install and where the checkpoint goes.

Camera poses are 4x4 camera-to-world matrices in the **OpenCV** convention (x right, y down, z forward),
which is what GraspNet expects of its input frame and what ``robot.capture`` writes before converting
to nerfstudio's OpenGL convention.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, Literal, Optional, Protocol, Sequence, Tuple, Type, runtime_checkable

import numpy as np
from jaxtyping import Bool, Float

from grasping.antipodal import AntipodalConfig
from grasping.grasp_array import check_grasps, empty_grasps, transform_grasps, translations
from grasping.nms import NMSConfig, grasp_nms

__all__ = [
    "AntipodalPlanner",
    "AntipodalPlannerConfig",
    "GraspNetPlanner",
    "GraspNetPlannerConfig",
    "GraspNetUnavailableError",
    "GraspPlanner",
    "PLANNERS",
    "hemisphere_poses",
    "look_at_opencv",
    "make_planner",
    "plan_from_hemisphere",
    "planner_config",
]


@runtime_checkable
class GraspPlanner(Protocol):
    def plan(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        colors: Optional[Float[np.ndarray, "N 3"]],
        camera_pose: Float[np.ndarray, "4 4"],
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> Float[np.ndarray, "G 17"]:
        """World-frame grasps (graspnetAPI rows, score = the planner's confidence) for a cloud seen from
        ``camera_pose``; ``object_mask`` optionally limits grasps to one object's points."""
        ...


def _invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def _to_camera(points: np.ndarray, normals: Optional[np.ndarray], camera_pose: np.ndarray):
    T = np.asarray(camera_pose, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"camera_pose must be a 4x4 camera-to-world matrix, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    pc = (np.asarray(points, dtype=np.float64) - t) @ R
    nc = None if normals is None else np.asarray(normals, dtype=np.float64) @ R
    return pc, nc


# ---------------------------------------------------------------------------------------------------
# antipodal


@dataclass
class AntipodalPlannerConfig:
    _target: type = field(default_factory=lambda: AntipodalPlanner)
    sampler: AntipodalConfig = field(default_factory=lambda: AntipodalConfig(num_samples=1500))
    """Per view; the hemisphere multiplies it by the number of views."""
    visibility: Literal["contacts", "cloud", "none"] = "contacts"
    up: Tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World up (the table normal)."""
    table_height: float = 0.0
    """World height of the table top (metres)."""

    def setup(self) -> "AntipodalPlanner":
        return self._target(self)


class AntipodalPlanner:
    def __init__(self, config: AntipodalPlannerConfig) -> None:
        self.config = config
        self.sampler = config.sampler.setup()

    def visible(self, points_cam: np.ndarray, normals_cam: np.ndarray) -> Bool[np.ndarray, "N"]:
        """In front of the camera and facing it (camera at the origin of ``points_cam``'s frame)."""
        return (points_cam[:, 2] > 0) & (np.einsum("ij,ij->i", normals_cam, points_cam) < 0)

    def plan(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        colors: Optional[Float[np.ndarray, "N 3"]],
        camera_pose: Float[np.ndarray, "4 4"],
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> Float[np.ndarray, "G 17"]:
        if normals is None:
            raise ValueError("the antipodal planner needs normals (grasping.point_cloud.estimate_normals)")
        cfg = self.config
        T = np.asarray(camera_pose, dtype=np.float64)
        pc, nc = _to_camera(points, normals, T)
        up_w = np.asarray(cfg.up, dtype=np.float64) / np.linalg.norm(cfg.up)
        up_c = T[:3, :3].T @ up_w
        table_c = cfg.table_height - float(up_w @ T[:3, 3])
        subset = np.arange(len(pc)) if object_mask is None else np.flatnonzero(object_mask)
        pool = None
        if cfg.visibility != "none":
            seen = self.visible(pc, nc)
            if cfg.visibility == "cloud":
                keep = np.flatnonzero(seen)
                remap = np.full(len(pc), -1)
                remap[keep] = np.arange(len(keep))
                subset = remap[subset[seen[subset]]]
                pc, nc = pc[keep], nc[keep]
            else:
                pool = np.flatnonzero(seen)
        result = self.sampler.sample(pc, nc, subset=subset, up=up_c, table_height=table_c, contact_pool=pool)
        return transform_grasps(result.grasps, T)


# ---------------------------------------------------------------------------------------------------
# graspnet


class GraspNetUnavailableError(RuntimeError):
    """GraspNet-baseline, graspnetAPI or the checkpoint is missing."""


_GRASPNET_HELP = (
    "The 'graspnet' planner needs (1) graspnetAPI (`pip install graspnetAPI`), (2) a checkout of "
    "https://github.com/graspnet/graspnet-baseline with its pointnet2 and knn CUDA extensions built "
    "(`cd pointnet2 && python setup.py install`, `cd knn && python setup.py install`), passed as "
    "baseline_dir=..., and (3) a checkpoint from that README (checkpoint-rs.tar or checkpoint-kn.tar) "
    "passed as checkpoint=...; or use the default planner 'antipodal', which needs none of these."
)


@dataclass
class GraspNetPlannerConfig:
    _target: type = field(default_factory=lambda: GraspNetPlanner)
    checkpoint: Optional[Path] = None
    """GraspNet-baseline checkpoint (``checkpoint-rs.tar`` / ``checkpoint-kn.tar``)."""
    baseline_dir: Optional[Path] = None
    """graspnet-baseline checkout; its ``models``, ``utils`` and ``pointnet2`` folders go on ``sys.path``."""
    device: str = "cuda"
    num_points: int = 20000
    """Points sampled from the cloud per view (the baseline's demo input size)."""
    collision_threshold: float = 0.01
    """The baseline's model-free collision detector; 0 disables it."""
    collision_voxel_size: float = 0.01
    seed: int = 0

    def setup(self) -> "GraspNetPlanner":
        return self._target(self)


class GraspNetPlanner:
    """Thin adapter: camera-frame cloud in, GraspNet grasp rows out, back in the world frame."""

    def __init__(self, config: GraspNetPlannerConfig) -> None:
        self.config = config
        if config.checkpoint is None:
            raise GraspNetUnavailableError(f"No GraspNet checkpoint given. {_GRASPNET_HELP}")
        if not Path(config.checkpoint).is_file():
            raise GraspNetUnavailableError(f"GraspNet checkpoint {config.checkpoint} does not exist. {_GRASPNET_HELP}")
        added = []
        if config.baseline_dir is not None:  # the baseline is a source tree, not a package
            base = Path(config.baseline_dir)
            for folder in (base, base / "models", base / "utils", base / "pointnet2", base / "knn"):
                if folder.is_dir() and str(folder) not in sys.path:
                    sys.path.insert(0, str(folder))
                    added.append(str(folder))
        try:
            import torch
            from graspnet import GraspNet, pred_decode  # graspnet-baseline/models/graspnet.py
            import graspnetAPI  # noqa: F401  (GraspGroup, used by the collision detector)
        except ImportError as exc:
            for folder in added:
                sys.path.remove(folder)
            raise GraspNetUnavailableError(f"cannot import GraspNet ({exc}). {_GRASPNET_HELP}") from exc
        self._torch, self._decode = torch, pred_decode
        # The released checkpoints were trained with these settings (graspnet-baseline's README).
        self.net = GraspNet(input_feature_dim=0, num_view=300, num_angle=12, num_depth=4, cylinder_radius=0.05,
                            hmin=-0.02, hmax_list=[0.01, 0.02, 0.03, 0.04], is_training=False)
        state = torch.load(config.checkpoint, map_location=config.device)
        self.net.load_state_dict(state["model_state_dict"] if "model_state_dict" in state else state)
        self.net.to(config.device).eval()

    def plan(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        colors: Optional[Float[np.ndarray, "N 3"]],
        camera_pose: Float[np.ndarray, "4 4"],
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> Float[np.ndarray, "G 17"]:
        cfg, torch = self.config, self._torch
        T = np.asarray(camera_pose, dtype=np.float64)
        pc, _ = _to_camera(points, None, T)
        front = pc[:, 2] > 0
        cloud = pc[front]
        if len(cloud) == 0:
            return empty_grasps()
        rng = np.random.default_rng(cfg.seed)
        pick = rng.choice(len(cloud), cfg.num_points, replace=len(cloud) < cfg.num_points)
        inputs = {"point_clouds": torch.as_tensor(cloud[pick], dtype=torch.float32, device=cfg.device)[None]}
        if colors is not None:
            inputs["cloud_colors"] = torch.as_tensor(np.asarray(colors)[front][pick], dtype=torch.float32, device=cfg.device)[None]
        with torch.no_grad():
            rows = self._decode(self.net(inputs))[0].detach().cpu().numpy().astype(np.float64)
        if cfg.collision_threshold > 0 and len(rows):
            from collision_detector import ModelFreeCollisionDetector  # graspnet-baseline/utils
            from graspnetAPI import GraspGroup

            detector = ModelFreeCollisionDetector(cloud, voxel_size=cfg.collision_voxel_size)
            colliding = detector.detect(GraspGroup(rows), approach_dist=0.05, collision_thresh=cfg.collision_threshold)
            rows = rows[~np.asarray(colliding, dtype=bool)]
        grasps = transform_grasps(check_grasps(rows), T)
        if object_mask is not None and len(grasps):
            from scipy.spatial import cKDTree

            obj = np.asarray(points)[np.asarray(object_mask, dtype=bool)]
            if len(obj) == 0:
                return empty_grasps()
            d, _ = cKDTree(obj).query(translations(grasps))
            grasps = grasps[d <= 0.02]
        return grasps


# ---------------------------------------------------------------------------------------------------
# registry


PLANNERS: Dict[str, Type[Any]] = {"antipodal": AntipodalPlannerConfig, "graspnet": GraspNetPlannerConfig}


def planner_config(name: str = "antipodal", **options: Any) -> Any:
    """The config of planner ``name`` with ``options`` set (nothing is imported or loaded yet)."""
    if name not in PLANNERS:
        raise ValueError(f"unknown grasp planner {name!r}; choose one of {', '.join(sorted(PLANNERS))}")
    cls = PLANNERS[name]
    unknown = set(options) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"planner {name!r} has no option(s) {', '.join(sorted(unknown))}")
    return cls(**options)


def make_planner(name: str = "antipodal", **options: Any) -> GraspPlanner:
    return planner_config(name, **options).setup()


# ---------------------------------------------------------------------------------------------------
# hemisphere


def look_at_opencv(eye: Float[np.ndarray, "3"], target: Float[np.ndarray, "3"], up: Sequence[float] = (0, 0, 1)) -> Float[np.ndarray, "4 4"]:
    """Camera-to-world pose (OpenCV: x right, y down, z towards ``target``)."""
    eye, target, up_v = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up_v)
    if np.linalg.norm(x) < 1e-6:  # looking straight down/up: any right vector will do
        x = np.cross(z, np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def hemisphere_poses(
    center: Float[np.ndarray, "3"],
    radius: float,
    num_views: int = 6,
    elevations_deg: Sequence[float] = (30.0, 60.0),
    azimuth_offset_deg: float = 0.0,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> Float[np.ndarray, "V 4 4"]:
    """``num_views`` azimuths (evenly spaced, staggered between rings) at each elevation above the
    table plane, all looking at ``center`` from ``radius`` metres."""
    c = np.asarray(center, dtype=np.float64)
    up_v = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    e1 = np.cross(up_v, [1.0, 0, 0]) if abs(up_v[0]) < 0.9 else np.cross(up_v, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up_v, e1)
    poses = []
    for ring, elev in enumerate(elevations_deg):
        el = math.radians(elev)
        for k in range(num_views):
            az = math.radians(azimuth_offset_deg) + 2 * math.pi * (k + 0.5 * (ring % 2)) / num_views
            direction = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * up_v
            poses.append(look_at_opencv(c + radius * direction, c, up_v))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def plan_from_hemisphere(
    planner: GraspPlanner,
    points: Float[np.ndarray, "N 3"],
    normals: Optional[Float[np.ndarray, "N 3"]],
    colors: Optional[Float[np.ndarray, "N 3"]],
    center: Float[np.ndarray, "3"],
    radius: float = 0.45,
    num_views: int = 6,
    elevations: Sequence[float] = (30.0, 60.0),
    nms: Optional[NMSConfig] = None,
    object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> Float[np.ndarray, "G 17"]:
    """Plan from every virtual camera of :func:`hemisphere_poses` (elevations in degrees; the radius
    defaults to the capture's 0.45 m) and merge by NMS: world-frame grasps, best first."""
    per_view = [
        planner.plan(points, normals, colors, pose, object_mask=object_mask)
        for pose in hemisphere_poses(center, radius, num_views, elevations, up=up)
    ]
    merged = np.concatenate([empty_grasps()] + [check_grasps(g) for g in per_view])
    return grasp_nms(merged, nms)
