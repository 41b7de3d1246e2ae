"""A scene's assets for the benchmark: its simulated capture, its trained model and its scene cloud, each made
once per settings and reused by later runs (a rerun of a trained scene only queries).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Callable, Dict, Tuple

import numpy as np

from lerftogo_eval.plan import RunPlan
from robot.files import write_atomic

__all__ = ["RESULT_FORMAT", "capture_scene", "feature_extractors", "jsonable", "load_or_build_scene_cloud", "scene_key",
           "train_scene", "write_json"]

RESULT_FORMAT = "lerftogo-bench-scene/2"
"""Version of a scene's ``result.json``: a stored result of another format is recomputed."""


def jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def write_json(path: Path, obj: Any) -> None:
    write_atomic(path, (json.dumps(jsonable(obj), indent=2) + "\n").encode())


def training_request(plan: RunPlan, data: Path, output_dir: Path, **run: Any):
    """The ``TrainingRequest`` of a scene's model under ``plan``: the one place the bench's training options
    (profile, steps, seed) reach training, for the result key and the training alike; ``run`` names the run."""
    from lerftogo_method.training import TrainingRequest

    c = plan.config
    return TrainingRequest(data=data, output_dir=output_dir, profile=c.profile, max_steps=c.max_steps,
                           seed=c.training_seed, **run)


def scene_key(plan: RunPlan, scene: str) -> Dict[str, Any]:
    """Everything a scene's result depends on; a stored result is reused only when this matches."""
    c = plan.config
    key = {"format": RESULT_FORMAT, "field": c.field, "capture": dataclasses.asdict(c.capture),
           "scene": plan.suite.scenes[scene].to_dict(), "queries": [q.to_dict() for q in plan.suite.runnable(scene)],
           "variants": [v for v in plan.variants if v not in plan.skipped_variants],
           "single_scale": c.single_scale, "cloud": [c.cloud_resolution_scale, c.cloud_max_views],
           "feasibility_points": c.feasibility_points, "planner": c.planner,
           "judging": dataclasses.asdict(c.judging)}
    if c.field == "nerf":
        from lerftogo_method.training import training_identity

        key.update(profile=c.profile, max_steps=c.max_steps,
                   training_config_sha256=training_identity(training_request(plan, Path("data"), Path("outputs"))))
    if plan.llm is not None:
        key["llm"] = [plan.llm.config.base_url, plan.llm.config.model, plan.llm.config.num_samples]
    return key


def capture_scene(plan: RunPlan, scene: str, scene_dir: Path, say: Callable[[str], None]) -> Tuple[Path, bool]:
    """The scene's simulated capture, reused when an earlier run made it with the same settings."""
    from robot.sim.capture import MANIFEST_FORMAT, SimCaptureConfig, run_sim_capture

    capture_dir = scene_dir / "capture"
    settings = {"capture": dataclasses.asdict(plan.config.capture), "scene": plan.suite.scenes[scene].to_dict(),
                "manifest": MANIFEST_FORMAT}
    stamp = scene_dir / "capture.json"
    if (capture_dir / "ground_truth" / "manifest.json").is_file() and stamp.is_file() \
            and json.loads(stamp.read_text()) == jsonable(settings):
        return capture_dir, True
    say("capture")
    scene_file = scene_dir / "scene.json"
    write_json(scene_file, settings["scene"])
    c = plan.config.capture
    run_sim_capture(SimCaptureConfig(scene=str(scene_file), output=capture_dir, width=c.width, height=c.height,
                                     num_frames=c.num_frames, seed=c.seed, overwrite=True, progress=False))
    write_json(stamp, settings)
    return capture_dir, False


def train_scene(plan: RunPlan, scene: str, scene_dir: Path, capture_dir: Path, say: Callable[[str], None]) -> Tuple[Path, bool]:
    """The trained model's ``config.yml``, reused when a finished one with the same settings exists: the same
    profile, steps and capture, and the same trainer configuration (:func:`training_identity`), so a profile
    edited in the code since then trains anew instead of reusing a model of the old one."""
    from lerftogo_method.training import find_checkpoint, train, training_identity

    c = plan.config
    train_dir = scene_dir / "train"
    request = training_request(plan, capture_dir, train_dir, experiment_name=scene, timestamp="run")
    settings = {"profile": c.profile, "max_steps": c.max_steps, "capture": dataclasses.asdict(c.capture),
                "training_config_sha256": training_identity(request)}
    stamp = scene_dir / "train.json"
    if stamp.is_file() and json.loads(stamp.read_text()).get("settings") == jsonable(settings):
        config_path = Path(json.loads(stamp.read_text())["config"])
        if config_path.is_file() and find_checkpoint(config_path) is not None:
            return config_path, True
    say("training")
    if train_dir.exists():
        shutil.rmtree(train_dir)  # a crashed or outdated run: start clean
    config_path = train(request)
    if find_checkpoint(config_path) is None:
        raise RuntimeError(f"training {scene} finished without a checkpoint beside {config_path}")
    write_json(stamp, {"settings": settings, "config": str(config_path)})
    return config_path, False


def feature_extractors(field_scene: Any, field: str) -> Dict[str, str]:
    if field == "oracle":
        return {"clip": "oracle-clip rules on the ground-truth meshes", "dino": "oracle-dino rules on the ground-truth meshes",
                "depth": "exact (ray-cast meshes)"}
    dm = field_scene.trainer_config.pipeline.datamanager
    mono = getattr(dm, "mono_depth", None)
    return {"clip": str(getattr(dm, "clip_extractor", "?")), "dino": str(getattr(dm, "dino_extractor", "?")),
            "depth": str(getattr(mono, "extractor", "?"))}


def load_or_build_scene_cloud(plan: RunPlan, field_scene: Any):
    """The scene cloud of ``field_scene`` and whether it was reused: the one the scene keeps itself (a trained
    model's beside its checkpoint, the ground truth's beside the capture's ground truth), shared with
    ``lerftogo-grasp`` and the grasp viewer, so a re-run does not pay for it again."""
    from grasping.scene_cloud import SceneCloudConfig, cached_scene_cloud

    c = plan.config
    cloud_config = SceneCloudConfig()
    if c.cloud_max_views is not None:
        cloud_config.max_views = c.cloud_max_views
    if c.cloud_resolution_scale is not None:
        cloud_config.resolution_scale = c.cloud_resolution_scale
    return cached_scene_cloud(field_scene, cloud_config)
