"""Simulated capture: render a scene along the hemispherical trajectory and write a nerfstudio dataset
plus exact ground truth beside it.

Output layout (``DIR``)::

    transforms.json, images/, depths/           the nerfstudio dataset (kept frames only)
    ground_truth/scene.json                     the scene as loaded (colours normalised)
    ground_truth/manifest.json                  ids -> object id / kind / query / part names; frames; blur report
    ground_truth/depth/frame_XXXXX.npy          float32 metric z-depth (exact; the PNGs are rounded to mm)
    ground_truth/instance/frame_XXXXX.png       uint16 instance ids
    ground_truth/part/frame_XXXXX.png           uint16 part ids
    ground_truth/meshes/<object_id>/<part>.ply  world-frame part meshes (and table.ply)
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import open3d as o3d
from PIL import Image
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from robot.capture.blur import BlurFilterConfig, BlurReport
from robot.hardware.camera import CameraIntrinsics
from robot.capture.dataset_writer import NerfstudioDatasetWriter, frame_name
from robot.capture.trajectory import HemisphereTrajectoryConfig
from robot.hardware.transforms import look_at_opencv
from robot.sim.primitives import TriangleMesh
from robot.sim.renderer import BACKGROUND_ID, TABLE_INSTANCE_ID, TABLE_PART_ID, RenderConfig, SceneRenderer
from robot.sim.scene import Scene, load_scene

MANIFEST_FORMAT = "lerftogo-sim-capture/2"
"""/2: every object part carries its ``salience`` (the oracle extractors read it from here, not from the simulator)."""


@dataclass
class MotionBlurConfig:
    """Camera shake during exposure, so the blur filter has real work to do."""

    probability: float = 0.1
    """Chance that a frame is shaken."""
    shake: float = 0.02
    """Metres the look-at point sweeps during a shaken exposure."""
    samples: int = 7
    """Sub-frames averaged per shaken frame."""


@dataclass
class SimCaptureConfig:
    scene: str = "mugs"
    """A shipped scene name, or a scene JSON file."""
    output: Path = Path("outputs/capture")
    width: int = 320
    height: int = 180
    num_frames: Optional[int] = None
    """Override the number of frames (default: from arm speed and frame rate, ~60)."""
    seed: int = 0
    overwrite: bool = False
    trajectory: HemisphereTrajectoryConfig = field(default_factory=HemisphereTrajectoryConfig)
    blur: MotionBlurConfig = field(default_factory=MotionBlurConfig)
    blur_filter: BlurFilterConfig = field(default_factory=BlurFilterConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    progress: bool = True


@dataclass
class SimCaptureResult:
    output: Path
    num_rendered: int
    num_kept: int
    blur: BlurReport
    seconds: float


def _write_ply(mesh: TriangleMesh, path: Path) -> None:
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32)))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_triangle_mesh(str(path), legacy, write_ascii=False):
        raise OSError(f"could not write {path}")


def _shake_poses(c2w: np.ndarray, center: np.ndarray, cfg: MotionBlurConfig, rng: np.random.Generator) -> List[np.ndarray]:
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    offsets = np.linspace(-0.5, 0.5, max(cfg.samples, 2)) * cfg.shake
    return [look_at_opencv(c2w[:3, 3], center + o * direction) for o in offsets]


def build_manifest(scene: Scene, renderer: SceneRenderer) -> Dict[str, Any]:
    instances = [{"instance_id": BACKGROUND_ID, "object_id": None, "kind": "background", "query": None, "parts": []},
                 {"instance_id": TABLE_INSTANCE_ID, "object_id": "table", "kind": "table", "query": "table", "parts": [TABLE_PART_ID]}]
    for index, obj in enumerate(scene.objects):
        iid = index + 2
        instances.append({"instance_id": iid, "object_id": obj.id, "kind": obj.kind, "query": obj.query,
                          "parts": [pid for pid, lab in renderer.labels.items() if lab.instance_id == iid]})
    parts = [{"part_id": BACKGROUND_ID, "instance_id": BACKGROUND_ID, "object_id": None, "name": "background", "aliases": []}]
    for pid, lab in sorted(renderer.labels.items()):
        parts.append({"part_id": pid, "instance_id": lab.instance_id, "object_id": lab.object_id, "name": lab.part,
                      "aliases": list(lab.aliases), "color": list(lab.color), "salience": lab.salience,
                      "mesh": f"meshes/{lab.object_id}/{lab.part.replace(' ', '_')}.ply" if lab.object_id != "table" else "meshes/table.ply"})
    return {"format": MANIFEST_FORMAT, "scene": scene.name, "world_frame": "metres, z up, origin at the table-top centre, robot base towards -x",
            "instances": instances, "parts": parts}


def run_sim_capture(config: SimCaptureConfig) -> SimCaptureResult:
    """Render, filter and write one simulated capture. Raises on bad input before writing anything."""
    start = time.perf_counter()
    scene = load_scene(config.scene)
    intrinsics = CameraIntrinsics.webcam(config.width, config.height)
    traj_cfg = config.trajectory
    if config.num_frames is not None:
        traj_cfg = HemisphereTrajectoryConfig(**{**asdict(traj_cfg), "num_frames": config.num_frames})
    trajectory = traj_cfg.setup()
    blur_filter = config.blur_filter.setup()
    renderer = SceneRenderer(scene, config.render)
    rng = np.random.default_rng(config.seed)
    center = np.asarray(traj_cfg.center, float)

    renders, shaken = [], []
    columns = (TextColumn("[bold blue]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    with Progress(*columns, disable=not config.progress, transient=True) as progress:
        task = progress.add_task(f"rendering {scene.name}", total=len(trajectory))
        for pose in trajectory.c2w_opencv:
            if rng.random() < config.blur.probability:
                renders.append(renderer.render_motion_blurred(_shake_poses(pose, center, config.blur, rng), intrinsics))
                shaken.append(True)
            else:
                renders.append(renderer.render(pose, intrinsics))
                shaken.append(False)
            progress.advance(task)
    report = blur_filter([r.rgb for r in renders])
    if not report.kept:
        raise RuntimeError("every frame was rejected as blurry; lower the blur filter threshold")

    manifest = build_manifest(scene, renderer)
    metadata = {"lerftogo": {"source": "sim", "scene": scene.name, "world_frame": manifest["world_frame"],
                             "trajectory": {k: v for k, v in asdict(traj_cfg).items()}}}
    with NerfstudioDatasetWriter(config.output, intrinsics, overwrite=config.overwrite, metadata=metadata) as writer:
        frames = []
        for capture_index in report.kept:
            r = renders[capture_index]
            pose = trajectory.c2w_opencv[capture_index]
            name = writer.add_frame(r.rgb, pose, depth=r.depth, extra={"timestamp": float(trajectory.timestamps[capture_index])})
            np.save(writer.path(f"ground_truth/depth/{name}.npy"), r.depth)
            Image.fromarray(r.instance).save(writer.path(f"ground_truth/instance/{name}.png"))
            Image.fromarray(r.part).save(writer.path(f"ground_truth/part/{name}.png"))
            frames.append({"name": name, "capture_index": capture_index, "c2w_opencv": pose.tolist(),
                           "sharpness": report.scores[capture_index], "shaken": shaken[capture_index]})
        manifest["frames"] = frames
        manifest["intrinsics"] = asdict(intrinsics)
        manifest["blur_filter"] = {"threshold": report.threshold, "rejected_capture_indices": report.rejected,
                                   "shaken_capture_indices": [i for i, s in enumerate(shaken) if s],
                                   "scores": report.scores}
        writer.path("ground_truth/manifest.json").write_text(json.dumps(manifest, indent=2))
        writer.path("ground_truth/scene.json").write_text(json.dumps(scene.to_dict(), indent=2))
        for pid, mesh in renderer.part_meshes.items():
            rel = next(p["mesh"] for p in manifest["parts"] if p["part_id"] == pid)
            _write_ply(mesh, writer.path(f"ground_truth/{rel}"))
    return SimCaptureResult(config.output, len(renders), len(report.kept), report, time.perf_counter() - start)
