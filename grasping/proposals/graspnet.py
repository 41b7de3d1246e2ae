"""GraspNet-baseline (Fang et al. 2020) as a grasp proposer, for users who have it installed with a checkpoint.

Imported lazily; a missing piece raises :class:`GraspNetUnavailableError` saying what to install and where
the checkpoint goes. GraspNet sees one view at a time, so it runs from the hemisphere of virtual cameras
(:mod:`grasping.proposals.hemisphere`) and the views' grasps merge by NMS, as in the paper.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from jaxtyping import Bool, Float

from robot.hardware.grasp_row import check_grasps, empty_grasps, transform_grasps, translations
from grasping.proposals.hemisphere import HemisphereConfig, plan_from_hemisphere, to_camera_frame

__all__ = ["GraspNetConfig", "GraspNetPlanner", "GraspNetProposer", "GraspNetUnavailableError", "HemisphereConfig"]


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
class GraspNetConfig:
    _target: type = field(default_factory=lambda: GraspNetProposer)
    hemisphere: HemisphereConfig = field(default_factory=HemisphereConfig)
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

    def setup(self) -> "GraspNetProposer":
        return self._target(self)


class GraspNetPlanner:
    """Thin adapter: camera-frame cloud in, GraspNet grasp rows out, back in the world frame."""

    def __init__(self, config: GraspNetConfig) -> None:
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
        pc = to_camera_frame(points, T)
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




class GraspNetProposer:
    """:class:`GraspNetPlanner` run from every camera of the hemisphere, merged by NMS."""

    def __init__(self, config: GraspNetConfig) -> None:
        self.config = config
        self.planner = GraspNetPlanner(config)

    def propose(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        colors: Optional[Float[np.ndarray, "N 3"]],
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> Float[np.ndarray, "G 17"]:
        h = self.config.hemisphere
        return plan_from_hemisphere(self.planner, points, normals, colors, np.asarray(h.center), radius=h.radius,
                                    num_views=h.views, elevations=h.elevations_deg, nms=h.nms, object_mask=object_mask)
