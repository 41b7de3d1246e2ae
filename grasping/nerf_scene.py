"""A :class:`~grasping.scene.GraspScene` over a trained ``lerftogo`` model (loaded from its ``config.yml``).

Loading is :func:`lerftogo_method.model_loading.load_trained_model` (nerfstudio's ``eval_setup`` with
``test_mode="inference"``: no images, no feature extraction; from any directory, refusing non-lerftogo
configs in one sentence);
the world <-> nerfstudio transform is the dataparser's (``p_ns = scale * (R p + t)``), so everything the
grasping stage sees stays in world metres. Depth comes from the rendered median depth along each ray,
turned into world points with the camera's own ray origins and directions, so any camera model the
dataparser produced works.

Renders ask the model for exactly what the caller needs (:class:`lerftogo_method.lerftogo_model.RenderRequest`):
geometry only for the scene cloud, DINO only on the pixels that hit something (``accumulation_threshold``)
for the top-down and orbit views; relevancy at 3D points searches every scale on a subsample of the
considered points and evaluates the chosen one on all (:meth:`LerfTogoModel.point_relevancy`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from jaxtyping import Bool, Float

from grasping.scene import PointRelevancy, SceneView, VirtualCamera
from lerftogo_method.lerftogo_model import INFERENCE_SAMPLES_PER_RAY
from robot.hardware.camera import CameraIntrinsics
from robot.hardware.transforms import opencv_to_opengl, opengl_to_opencv
from grasping.scene_cloud import CACHE_FILE as CLOUD_CACHE_FILE
from grasping.scene_cloud import write_npz_atomic
from robot.files import file_digest

__all__ = ["NerfScene", "NerfSceneConfig"]


@dataclass
class NerfSceneConfig:
    _target: type = field(default_factory=lambda: NerfScene)
    accumulation_threshold: float = 0.5
    """Pixels whose rendered opacity is below this hit nothing."""
    eval_num_rays_per_chunk: Optional[int] = None
    """Rays per forward pass when rendering (the model's own setting when None)."""
    query_scales: Optional[Tuple[float, ...]] = None
    """Scales (m) to search; the model's ``query_scales_m`` when None."""
    relevancy_floor: Optional[float] = None
    """Absent-phrase threshold; None: 0.8 for oracle-clip features (its encoder saturates), 0.5 otherwise."""
    workspace_half_extent: Tuple[float, float] = (0.35, 0.35)
    """Default grasping box around the capture's centre (x, y half sizes, metres)."""
    workspace_height: Tuple[float, float] = (-0.01, 0.35)
    object_names: Optional[Tuple[str, ...]] = None
    """The scene's objects, as phrases ("blue mug", ...), when the user knows them: object extraction tells
    look-alike neighbours apart with them (its identity test, the bridged and detached pieces). None: the capture's
    ground-truth manifest where it has one (simulated), else none (a real capture: those tests are off)."""
    samples_per_ray: Optional[Tuple[int, ...]] = INFERENCE_SAMPLES_PER_RAY
    """Samples per ray of the model's two proposal passes and of its field in every render here (None: the trained
    counts)."""

    def setup(self, config_path: Path) -> "NerfScene":
        return self._target(self, Path(config_path))


class NerfScene:
    """A trained model behind the :class:`~grasping.scene.GraspScene` interface."""

    def __init__(self, config: NerfSceneConfig, config_path: Path) -> None:
        from lerftogo_method.model_loading import load_trained_model

        self.config = config
        self.config_path = Path(config_path)
        self.trainer_config, self.pipeline, self.checkpoint, self.step = load_trained_model(
            self.config_path, eval_num_rays_per_chunk=config.eval_num_rays_per_chunk)
        self.model = self.pipeline.model
        self.model.eval()
        if getattr(self.model, "language_field", None) is None:
            raise ValueError(f"the model at {config_path} was trained without a language field (no CLIP features): "
                             f"retrain with --pipeline.datamanager.clip-extractor set")
        self.device = self.model.device
        outputs = self.pipeline.datamanager.train_dataparser_outputs
        T = outputs.dataparser_transform.detach().cpu().numpy().astype(np.float64)  # (3, 4)
        self._R, self._t, self._s = T[:3, :3], T[:3, 3], float(outputs.dataparser_scale)
        self._train_cameras = self.pipeline.datamanager.train_dataset.cameras if hasattr(self.pipeline.datamanager, "train_dataset") \
            else outputs.cameras
        self.data_dir = Path(self.trainer_config.data or self.trainer_config.pipeline.datamanager.data or ".")
        dm = self.trainer_config.pipeline.datamanager
        self.name = self.data_dir.name
        self.feature_source = f"{getattr(dm, 'clip_extractor', '?')} + {getattr(dm, 'dino_extractor', '?')}"
        self.query_scales = tuple(config.query_scales or self.model.config.query_scales_m)
        oracle = str(getattr(dm, "clip_extractor", "")).startswith("oracle")
        self.relevancy_floor = config.relevancy_floor if config.relevancy_floor is not None else (0.8 if oracle else 0.5)
        self.cloud_source_path: Optional[Path] = Path(self.checkpoint) if self.checkpoint else None
        """The checkpoint: the scene cloud cached beside it is rebuilt when it changes."""
        self.cloud_cache_path: Path = self.config_path.parent / CLOUD_CACHE_FILE

    # -- frames -------------------------------------------------------------------------------
    def world_to_nerf(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        return self._s * (np.asarray(points, dtype=np.float64) @ self._R.T + self._t)

    def nerf_to_world(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        return (np.asarray(points, dtype=np.float64) / self._s - self._t) @ self._R

    def _nerf_camera(self, camera: VirtualCamera):
        from nerfstudio.cameras.cameras import Cameras, CameraType

        c2w = np.asarray(camera.c2w, dtype=np.float64)
        rot = opencv_to_opengl(self._R @ c2w[:3, :3])
        pos = self.world_to_nerf(c2w[None, :3, 3])[0]
        c2w_ns = torch.from_numpy(np.concatenate([rot, pos[:, None]], axis=1)).float()[None]
        return Cameras(camera_to_worlds=c2w_ns, fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx),
                       cy=float(camera.cy), width=int(camera.width), height=int(camera.height),
                       camera_type=CameraType.PERSPECTIVE).to(self.device)

    def training_cameras(self) -> List[VirtualCamera]:
        cams = self._train_cameras
        out = []
        for i in range(len(cams)):
            c2w_ns = cams.camera_to_worlds[i].detach().cpu().numpy().astype(np.float64)
            rot = opengl_to_opencv(self._R.T @ c2w_ns[:3, :3])
            c2w = np.eye(4)
            c2w[:3, :3], c2w[:3, 3] = rot, self.nerf_to_world(c2w_ns[None, :3, 3])[0]
            out.append(VirtualCamera(c2w, CameraIntrinsics(int(cams.width[i]), int(cams.height[i]), float(cams.fx[i]),
                                                           float(cams.fy[i]), float(cams.cx[i]), float(cams.cy[i]))))
        return out

    def workspace(self) -> Tuple[np.ndarray, np.ndarray]:
        centre = np.zeros(3)
        transforms = self.data_dir / "transforms.json"
        if transforms.is_file():
            meta = json.loads(transforms.read_text()).get("lerftogo", {})
            centre = np.asarray(meta.get("trajectory", {}).get("center", centre), dtype=np.float64)
        hx, hy = self.config.workspace_half_extent
        lo, hi = self.config.workspace_height
        return centre + np.array([-hx, -hy, lo]), centre + np.array([hx, hy, hi])

    def object_names(self) -> List[str]:
        if self.config.object_names is not None:
            return [n.strip() for n in self.config.object_names if n.strip()]
        manifest = self.data_dir / "ground_truth" / "manifest.json"
        if not manifest.is_file():
            return []
        m = json.loads(manifest.read_text())
        return [i["query"] for i in m["instances"] if i.get("kind") not in ("background", "table") and i.get("query")]

    # -- rendering ----------------------------------------------------------------------------
    @property
    def render_settings(self) -> Dict[str, object]:
        """What a render here depends on beside the checkpoint and the camera (the cached scene cloud's stamp)."""
        return {"samples_per_ray": list(self.config.samples_per_ray or ()),
                "accumulation_threshold": self.config.accumulation_threshold}

    @torch.no_grad()
    def render(self, camera: VirtualCamera, phrases: Sequence[str] = (), with_dino: bool = True) -> SceneView:
        from lerftogo_method.lerftogo_model import RenderRequest

        cams = self._nerf_camera(camera)
        bundle = cams.generate_rays(camera_indices=0, keep_shape=True)
        request = RenderRequest(depth_spread=True, dino=with_dino, phrases=tuple(phrases), per_scale=bool(phrases),
                                min_accumulation=self.config.accumulation_threshold,
                                samples_per_ray=self.config.samples_per_ray)
        out = self.model.render_camera(bundle, request)
        h, w = camera.height, camera.width
        depth_ns = out["depth"].reshape(h, w).detach().cpu().numpy().astype(np.float64)
        origins = bundle.origins.reshape(h, w, 3).detach().cpu().numpy().astype(np.float64)
        dirs = bundle.directions.reshape(h, w, 3).detach().cpu().numpy().astype(np.float64)
        points = self.nerf_to_world((origins + dirs * depth_ns[..., None]).reshape(-1, 3)).reshape(h, w, 3)
        valid = out["accumulation"].reshape(h, w).detach().cpu().numpy() > self.config.accumulation_threshold
        depth = (points - camera.position) @ camera.c2w[:3, 2]
        depth = np.where(valid, depth, 0.0)
        rgb = out["rgb"].reshape(h, w, 3).detach().cpu().numpy().clip(0, 1).astype(np.float32)
        dino = out["dino"].reshape(h, w, -1).detach().cpu().numpy().astype(np.float32) if with_dino and "dino" in out else None
        rel: Dict[str, np.ndarray] = {}
        for i, phrase in enumerate(phrases):
            rel[phrase] = out[f"relevancy_scales_{i}"].reshape(h, w, -1).detach().cpu().numpy().astype(np.float32)
        spread = out["depth_spread"].reshape(h, w).detach().cpu().numpy().astype(np.float64) / self._s
        return SceneView(camera=camera, rgb=rgb, depth=depth, points=points, valid=valid, dino=dino, relevancy=rel,
                         scales=tuple(self.model.config.query_scales_m), depth_spread=spread)

    def render_cached(self, camera: VirtualCamera, with_dino: bool = True) -> SceneView:
        """:meth:`render`, kept beside the model for views that do not depend on the query (the top-down view
        object extraction starts from): rendered once per checkpoint, camera and settings, then read back
        (``<run>/render_cache/``). Without a checkpoint, or where the folder is not writable, it just renders."""
        import hashlib

        if self.cloud_source_path is None or not self.cloud_source_path.exists():
            return self.render(camera, with_dino=with_dino)
        key = json.dumps({"checkpoint_sha256": file_digest(self.cloud_source_path),
                          "c2w": np.asarray(camera.c2w).round(9).tolist(), "size_px": [camera.width, camera.height],
                          "intrinsics": [camera.fx, camera.fy, camera.cx, camera.cy], "dino": with_dino,
                          "accumulation_threshold": self.config.accumulation_threshold,
                          "samples_per_ray": self.model.config.query_samples_per_ray,
                          "sampler": list(self.config.samples_per_ray or ())}, sort_keys=True)
        path = self.config_path.parent / "render_cache" / f"{hashlib.sha256(key.encode()).hexdigest()[:24]}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return SceneView(camera=camera, rgb=z["rgb"], depth=z["depth"], points=z["points"], valid=z["valid"],
                                     dino=z["dino"] if with_dino else None, scales=tuple(self.model.config.query_scales_m),
                                     depth_spread=z["depth_spread"])
        except (OSError, KeyError, ValueError):
            pass
        view = self.render(camera, with_dino=with_dino)
        arrays = dict(rgb=view.rgb, depth=view.depth, points=view.points, valid=view.valid, depth_spread=view.depth_spread,
                      key=np.array(key))
        if view.dino is not None:
            arrays["dino"] = view.dino
        try:
            path.parent.mkdir(exist_ok=True)
            write_npz_atomic(path, **arrays)
        except OSError:
            pass
        return view

    # -- features at points -------------------------------------------------------------------
    def _points_tensor(self, points: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.world_to_nerf(points)).float().to(self.device)

    @torch.no_grad()
    def dino_at(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N C"]:
        pts = np.asarray(points).reshape(-1, 3)
        return self.model.dino_at_points(self._points_tensor(pts)).cpu().numpy().astype(np.float32)

    @torch.no_grad()
    def per_scale_relevancy(self, points: Float[np.ndarray, "N 3"], phrases: Sequence[str],
                            scales: Sequence[float]) -> Dict[str, Float[np.ndarray, "N S"]]:
        table = self.model.point_relevancy_per_scale(self._points_tensor(np.asarray(points).reshape(-1, 3)),
                                                     list(phrases), [float(s) for s in scales])
        return {p: table[k].detach().cpu().numpy().astype(np.float64) for k, p in enumerate(phrases)}

    def relevancy_at(self, points: Float[np.ndarray, "N 3"], phrase: str, mask: Optional[Bool[np.ndarray, "N"]] = None,
                     scales: Optional[Sequence[float]] = None) -> PointRelevancy:
        """Every scale on an even subsample of the considered points (the model's ``scale_search_rays``),
        then the chosen scale on all points."""
        scales = tuple(scales or self.query_scales)
        pts = self._points_tensor(np.asarray(points).reshape(-1, 3))
        if len(pts) == 0:
            raise ValueError("no points to query")
        m = None if mask is None else torch.from_numpy(np.asarray(mask, dtype=bool).reshape(-1)).to(self.device)
        res = self.model.point_relevancy(pts, phrase, mask=m, scales=scales)
        return PointRelevancy(relevancy=res.relevancy.detach().cpu().numpy().astype(np.float64), scale=res.scale,
                              activation=res.activation, per_scale_activation=res.per_scale_activation.numpy())
