"""Reconstruction quality of a trained model against a simulated capture's exact ground truth.

Used by the end-to-end test and the ablation benchmark: PSNR of rendered views, and the median
absolute depth error in metres on the tabletop (table and objects; floor and sky excluded) and on the
objects alone. The simulated table is one flat colour, so no view constrains its depth photometrically: a
half-transparent table in front of a backdrop renders the same image, and the tabletop error can be large while
every object (what the grasping stage uses) is right to millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch
from PIL import Image

from lerftogo_method.dataparser import SCENE_UNITS_PER_METRE
from robot.sim.renderer import TABLE_INSTANCE_ID
from robot.hardware.camera import CameraIntrinsics


@dataclass
class GeometryMetrics:
    psnr: float
    depth_median_abs_error_m: float
    depth_within_1cm: float
    """Fraction of tabletop pixels whose rendered depth is within 1 cm of the truth."""
    floater_fraction: float
    """Fraction of tabletop pixels rendered more than 5 cm in front of the true surface (floaters)."""
    num_views: int
    object_depth_median_abs_error_m: float = float("nan")
    """Median absolute depth error on the objects' pixels only (the table left out)."""


def _ray_norms(camera) -> np.ndarray:
    """Length of each pixel's unit-z ray in a nerfstudio camera (z-depth -> distance along the ray), pinhole."""
    rays = CameraIntrinsics(int(camera.width), int(camera.height),
                            *(float(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))).pixel_rays_opencv()
    return np.sqrt(rays[..., 0] ** 2 + rays[..., 1] ** 2 + 1.0)


@torch.no_grad()
def evaluate_views(pipeline, capture_dir: Path, split: str = "eval", max_views: Optional[int] = None) -> GeometryMetrics:
    """Render the split's cameras and compare with ``capture_dir/ground_truth``."""
    datamanager = pipeline.datamanager
    dataset = datamanager.eval_dataset if split == "eval" else datamanager.train_dataset
    units = float(dataset.metadata.get(SCENE_UNITS_PER_METRE, 1.0))
    indices: Sequence[int] = range(len(dataset)) if max_views is None else np.linspace(0, len(dataset) - 1, max_views).astype(int)
    psnrs: List[float] = []
    errors: List[np.ndarray] = []
    signed: List[np.ndarray] = []
    object_errors: List[np.ndarray] = []
    model = pipeline.model
    was_training = model.training
    model.eval()
    for i in indices:
        camera = dataset.cameras[int(i) : int(i) + 1].to(model.device)
        outputs = model.get_outputs_for_camera(camera)
        name = Path(dataset.image_filenames[int(i)]).stem
        gt_rgb = np.asarray(Image.open(dataset.image_filenames[int(i)]).convert("RGB"), np.float32) / 255.0
        rgb = outputs["rgb"].cpu().numpy()
        psnrs.append(float(-10 * np.log10(np.mean((rgb - gt_rgb) ** 2) + 1e-12)))
        gt_z = np.load(capture_dir / "ground_truth" / "depth" / f"{name}.npy")
        instance = np.asarray(Image.open(capture_dir / "ground_truth" / "instance" / f"{name}.png"))
        gt_dist = gt_z * _ray_norms(dataset.cameras[int(i)])
        pred_dist = outputs["depth"][..., 0].cpu().numpy() / units
        mask = (instance >= 1) & (gt_z > 0)
        errors.append(np.abs(pred_dist - gt_dist)[mask])
        object_errors.append(np.abs(pred_dist - gt_dist)[mask & (instance > TABLE_INSTANCE_ID)])
        signed.append((pred_dist - gt_dist)[mask])
    model.train(was_training)
    err = np.concatenate(errors)
    floaters = float(np.mean(np.concatenate(signed) < -0.05))
    on_objects = np.concatenate(object_errors)
    return GeometryMetrics(float(np.mean(psnrs)), float(np.median(err)), float(np.mean(err < 0.01)), floaters, len(psnrs),
                           float(np.median(on_objects)) if len(on_objects) else float("nan"))
