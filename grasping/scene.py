"""The scene interface the grasping stage works against, and the virtual cameras it renders.

Two implementations: :class:`grasping.nerf_scene.NerfScene` (a trained ``lerftogo`` model loaded from its
``config.yml``) and :class:`grasping.ground_truth_scene.GroundTruthScene` (the meshes and manifest of a
simulated capture, with the oracle extractors' rules applied in 3D), so that object extraction, part
queries and grasp ranking can run, be tested and be benchmarked without training a NeRF.

Everything crossing this interface is in the **world frame, metres** (z up, origin at the table-top
centre). A scene knows its own transform to whatever frame it computes in (nerfstudio's normalised
frame for a NeRF) and converts at the boundary.

A :class:`VirtualCamera` is a pose plus the robot's camera model (:mod:`robot.hardware.camera`); its
:meth:`~VirtualCamera.project_world` is the one world-to-pixel projection of the grasping stage and the
evaluation. :func:`relevancy_scale_search` is the plugin's scale search on a per-scale table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np
from jaxtyping import Bool, Float

from robot.hardware.camera import CameraIntrinsics

__all__ = ["GraspScene", "MAX_DEPTH_SPREAD", "PointRelevancy", "RELEVANCY_EVEN", "SceneView", "VirtualCamera",
           "load_grasp_scene", "relevancy_scale_search"]

RELEVANCY_EVEN = 0.5
"""LERF's relevancy where a phrase is no closer to an embedding than the canonical negatives are
(:mod:`lerftogo_method.relevancy`): above it the phrase describes what is there better than "stuff" does."""

MAX_DEPTH_SPREAD = 0.01
"""Metres: a pixel whose ray spreads the middle half of its weight (:attr:`SceneView.depth_spread`) over more than
this has no single depth, and neither the scene cloud nor an object's cloud takes its point. Measured on the
cpu-fast Tools NeRF (25 training views, ground-truth meshes): pixels with a spread under 6 mm lie on a surface
(0.4 % farther than 5 mm from it), 6-10 mm ones mostly (21 % farther than 5 mm, 3 % farther than 1 cm), 10-20 mm
ones are the haze over flat objects and the "tent" a briefly trained NeRF spreads from an object's top edge to the
table (67 % farther than 5 mm): the tent is what blocked every finger beside a measuring tape or a screwdriver
handle. The value is the grasping stage's own precision (a pad's clearance plus a width margin, about 1 cm), not
fitted to a scene."""


@dataclass(frozen=True)
class VirtualCamera:
    """A posed pinhole camera: ``c2w`` is camera-to-world in the OpenCV convention (x right, y down, z forward),
    ``intrinsics`` the robot's one camera model (:class:`robot.hardware.camera.CameraIntrinsics`: pixel centres
    at +0.5), so a capture's cameras and the grasping stage's virtual ones cannot drift apart."""

    c2w: Float[np.ndarray, "4 4"]
    intrinsics: CameraIntrinsics

    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    @property
    def fx(self) -> float:
        return self.intrinsics.fx

    @property
    def fy(self) -> float:
        return self.intrinsics.fy

    @property
    def cx(self) -> float:
        return self.intrinsics.cx

    @property
    def cy(self) -> float:
        return self.intrinsics.cy

    @classmethod
    def from_fov(cls, c2w: np.ndarray, width: int, height: int, vertical_fov_deg: float) -> "VirtualCamera":
        f = 0.5 * height / math.tan(math.radians(vertical_fov_deg) / 2)
        return cls(np.asarray(c2w, dtype=np.float64), CameraIntrinsics(int(width), int(height), f, f, width / 2.0, height / 2.0))

    def scaled(self, factor: float) -> "VirtualCamera":
        """The same view at ``factor`` times the resolution (each side rounded, at least one pixel)."""
        w, h = max(1, int(round(self.width * factor))), max(1, int(round(self.height * factor)))
        return VirtualCamera(self.c2w, self.intrinsics.resized(w, h))

    def pixel_directions(self) -> Float[np.ndarray, "H W 3"]:
        """World-frame ray directions through pixel centres, scaled so that their camera-z component is 1."""
        return self.intrinsics.pixel_rays_opencv() @ self.c2w[:3, :3].T

    def project_world(self, points: Float[np.ndarray, "N 3"]) -> Tuple[Float[np.ndarray, "N 2"], Float[np.ndarray, "N"]]:
        """Continuous pixel coordinates (pixel centres at +0.5) and camera z-depth of world points: the one
        world-to-pixel projection. ``uv`` is meaningless where ``z <= 0`` (behind the camera; the caller masks)."""
        local = (np.asarray(points, dtype=np.float64) - self.c2w[:3, 3]) @ self.c2w[:3, :3]  # world -> camera: R^T (p - t)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = self.intrinsics.project(local)
        return uv, local[:, 2]

    @property
    def position(self) -> Float[np.ndarray, "3"]:
        return self.c2w[:3, 3].copy()


@dataclass
class SceneView:
    """What a scene renders for one camera. Pixels with ``valid`` False hit nothing."""

    camera: VirtualCamera
    rgb: Float[np.ndarray, "H W 3"]
    """Colours in [0, 1]."""
    depth: Float[np.ndarray, "H W"]
    """z-depth in metres along the camera's optical axis (0 where invalid)."""
    points: Float[np.ndarray, "H W 3"]
    """World positions of the surface seen at each pixel."""
    valid: Bool[np.ndarray, "H W"]
    dino: Optional[Float[np.ndarray, "H W C"]] = None
    relevancy: Dict[str, Float[np.ndarray, "H W S"]] = field(default_factory=dict)
    """Per phrase: relevancy at each scale of ``scales`` (the caller runs the scale search, with a mask)."""
    scales: Tuple[float, ...] = ()
    depth_spread: Optional[Float[np.ndarray, "H W"]] = None
    """Metres between the 25 % and 75 % quantiles of each ray's weight along it (a NeRF's; None: exact depth)."""


@dataclass
class PointRelevancy:
    """A phrase's relevancy at 3D points after the scale search."""

    relevancy: Float[np.ndarray, "N"]
    scale: float
    """Chosen scale in metres."""
    activation: float
    """Maximum relevancy over the considered points at that scale."""
    per_scale_activation: Float[np.ndarray, "S"]


@runtime_checkable
class GraspScene(Protocol):
    """A queryable 3D scene: rendering, features at points, and the views it was captured from."""

    name: str
    feature_source: str
    """Which feature extractors stand behind the relevancy (e.g. ``"oracle-clip + oracle-dino"``,
    ``"openclip + dino"``): reports must say whether a result is a CLIP one."""
    query_scales: Tuple[float, ...]
    """Scales (metres) searched by default."""
    relevancy_floor: float
    """Best relevancy below which a phrase counts as absent. Feature-dependent: LERF's relevancy is 0.5 where
    a phrase is no closer than the canonical negatives, CLIP puts present objects at ~0.55-0.75, while the
    oracle's sentence encoder saturates (present objects >= 0.99, absent ones measured 0.34-0.61)."""

    def render(self, camera: VirtualCamera, phrases: Sequence[str] = (), with_dino: bool = True) -> SceneView:
        """RGB, depth, world points, DINO and per-scale relevancy of ``phrases`` for one camera."""
        ...

    def dino_at(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N C"]:
        """DINO features at world points."""
        ...

    def relevancy_at(
        self,
        points: Float[np.ndarray, "N 3"],
        phrase: str,
        mask: Optional[Bool[np.ndarray, "N"]] = None,
        scales: Optional[Sequence[float]] = None,
    ) -> PointRelevancy:
        """Relevancy of ``phrase`` at world points; the scale search considers only ``mask``'s points."""
        ...

    def per_scale_relevancy(self, points: Float[np.ndarray, "N 3"], phrases: Sequence[str],
                            scales: Sequence[float]) -> Dict[str, Float[np.ndarray, "N S"]]:
        """Relevancy of each phrase at every one of ``scales`` (no search): the features at the points are read once
        for all phrases and scales."""
        ...

    def training_cameras(self) -> List[VirtualCamera]:
        """The cameras the scene was captured (and trained) from."""
        ...

    def workspace(self) -> Tuple[Float[np.ndarray, "3"], Float[np.ndarray, "3"]]:
        """Default world box (lower, upper) for grasping: the table top and what stands on it."""
        ...

    def object_names(self) -> List[str]:
        """Names of the objects in the scene when known (simulated scenes), else an empty list."""
        ...


def relevancy_scale_search(per_scale: Float[np.ndarray, "N S"], scales: Sequence[float],
                           mask: Optional[Bool[np.ndarray, "N"]] = None) -> PointRelevancy:
    """Keep the scale whose maximum relevancy over ``mask`` (or all) is highest: LERF's scale search
    (:func:`lerftogo_method.relevancy.search_over_scales`, the one implementation) on a per-scale table, in float64."""
    import torch  # here, not at the top: the scene interface is imported by torch-free tools

    from lerftogo_method.relevancy import search_over_scales

    r = np.ascontiguousarray(per_scale, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != len(scales) or len(scales) == 0:
        raise ValueError(f"per-scale relevancy of shape {r.shape} does not match {len(scales)} scales")
    table = torch.from_numpy(r)
    keep = None if mask is None else torch.from_numpy(np.ascontiguousarray(mask, dtype=bool))
    found = search_over_scales(lambda i: table[:, i], scales, keep)
    return PointRelevancy(relevancy=found.relevancy.numpy().copy(), scale=found.scale, activation=found.activation,
                          per_scale_activation=found.per_scale_activation.numpy())


def load_grasp_scene(load_config: Optional[Path], scene_gt: Optional[Path],
                     object_names: Optional[Sequence[str]] = None) -> GraspScene:
    """The scene behind exactly one of ``--load-config`` (a trained model's ``config.yml``) and ``--scene-gt`` (the
    output directory of ``lerftogo-sim-capture``), for every command that queries one. ``object_names`` (what the
    user lists with ``--objects``) tells a trained model's object extraction the scene's objects; a simulated
    capture's ground truth has its manifest. Raises ValueError / FileNotFoundError with one sentence on bad input,
    before the slow imports."""
    if (load_config is None) == (scene_gt is None):
        raise ValueError("pass exactly one of --load-config CONFIG.yml (a trained model) or --scene-gt DIR (a simulated capture)")
    path = Path(scene_gt if scene_gt is not None else load_config)
    if not (path.is_dir() if scene_gt is not None else path.is_file()):
        raise FileNotFoundError(f"{path} does not exist: --scene-gt takes the output directory of lerftogo-sim-capture"
                                if scene_gt is not None else f"{path} does not exist: --load-config takes the config.yml ns-train wrote")
    if scene_gt is not None:
        from grasping.ground_truth_scene import GroundTruthSceneConfig

        return GroundTruthSceneConfig().setup(path)
    from grasping.nerf_scene import NerfSceneConfig

    names = None if object_names is None else tuple(object_names)
    return NerfSceneConfig(object_names=names).setup(path)
