"""``lerftogo-bench``: the paper's part-oriented grasping evaluation on simulated scenes.

For each scene of a suite (:mod:`benchmarks.suite`)::

    simulated capture -> lerftogo training (--field nerf) -> scene cloud -> for each query and variant:
    object extraction, part query, grasps -> best feasible grasp (UR5 motion planner, from the home pose)
    -> executed in MuJoCo -> judged on the scene's meshes (correct object, correct part, lifted)

``--field oracle`` skips training and runs the grasping stage on the ground-truth scene (the oracle
extractors' rules applied to the meshes); the capture is then only used for its ground truth and camera
poses (the scene cloud is rendered from the meshes at those poses), so a small one is enough. Oracle
results are never CLIP results: the report's header says which features stand behind every number.

Variants (``--ablations`` adds the paper's comparisons to the always-run ``lerftogo``): ``no-object-mask``
(object x part relevancy, no flood fill), ``geometric-only`` (the planner's most confident grasp on the
object mask), ``single-scale`` (one CLIP scale, ``--single-scale`` metres, for object and part: the
ConceptFusion-like baseline). ``llm-part`` runs when an LLM endpoint is given (``--llm-base-url`` or
``OPENAI_BASE_URL``): the object and part come from each query's task through the paper's prompt and
7-sample vote (:mod:`grasping.llm_planner`).

Output (``--output DIR``): ``report.json``, ``report.md``, ``figures/<scene>.png``, and per scene
``scenes/<scene>/`` with the capture, the trained model, the scene cloud and ``result.json``. A finished
scene (its ``result.json`` written for the same settings) is skipped on a rerun, so an interrupted run
continues where it stopped; a crashed scene keeps its capture, trained model and scene cloud. The header
records the code's commit: a long run keeps the modules it imported even if the working tree changes.

Exit status: 0 when the run finished, 2 on bad input (one sentence, before any work).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import warnings
from collections import Counter
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Tuple

import numpy as np
import tyro
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from benchmarks.bench_figure import FigureConfig, png_bytes, query_panel, scene_figure
from benchmarks.bench_report import VARIANTS, markdown, summarize, write_atomic
from benchmarks.judging import JudgingConfig, judge_grasps
from benchmarks.suite import BenchQuery, BenchSuite, SuiteError, load_suite

__all__ = ["ABLATIONS", "BenchConfig", "BenchError", "CaptureSettings", "RunPlan", "entrypoint", "main", "make_plan", "plan_run",
           "run_bench"]

CONSOLE = Console(width=120)
ABLATIONS = ("no-object-mask", "geometric-only", "single-scale")
MAIN_VARIANT = "lerftogo"
LLM_VARIANT = "llm-part"
RESULT_FORMAT = "lerftogo-bench-scene/1"


DEPENDENCY_WARNINGS: Tuple[Tuple[str, type], ...] = (
    ("`torch.jit.script` is deprecated", FutureWarning),
    ("`torch.cuda.amp.custom_fwd", FutureWarning),
    ("`torch.cuda.amp.custom_bwd", FutureWarning),
    ("`torch.cuda.amp.GradScaler", FutureWarning),
    ("Using a non-tuple sequence for multidimensional indexing is deprecated", UserWarning),
    ("Converting a tensor with requires_grad=True to a scalar may lead to unexpected behavior", UserWarning),
    ("This DataLoader will create", UserWarning),
    ("Detected call of `lr_scheduler.step()` before `optimizer.step()`", UserWarning),
)
"""Warnings raised inside nerfstudio and torch on every run, not by this project: silenced in the command-line
tools (the same exact-prefix filters as pyproject's pytest settings) so the progress output stays readable."""


def quiet_dependency_warnings() -> None:
    for message, category in DEPENDENCY_WARNINGS:
        warnings.filterwarnings("ignore", message=re.escape(message), category=category)


class BenchError(ValueError):
    """Bad input to the benchmark (reported in one sentence, exit status 2)."""


@dataclasses.dataclass
class CaptureSettings:
    """The simulated capture made per scene (``lerftogo-sim-capture``)."""

    width: int = 160
    height: int = 90
    num_frames: int = 25
    """Views on the hemisphere before blur rejection (the shipped trained-model tests use 25 at 160x90)."""
    seed: int = 0


@dataclasses.dataclass
class BenchConfig:
    suite: str
    """``paper``, ``smoke`` (shipped) or a suite JSON file."""
    output: Path
    """Run directory: reports, figures, and per-scene captures, models and results."""
    field: Literal["nerf", "oracle"] = "nerf"
    """``nerf``: capture, train and query the trained model; ``oracle``: query the ground-truth scene."""
    profile: Literal["cpu-fast", "paper"] = "cpu-fast"
    """Training profile (``--field nerf``): ``cpu-fast`` (oracle features, 600 steps) or ``paper`` (OpenCLIP,
    DINO, ZoeDepth, 2k steps; needs a GPU and the weights)."""
    ablations: str = "none"
    """Comma-separated: none, no-object-mask, geometric-only, single-scale (or all)."""
    scenes: Optional[str] = None
    """Comma-separated subset of the suite's scenes (default: all)."""
    llm_base_url: Optional[str] = None
    """OpenAI-compatible endpoint for the LLM-provided-part variant (default ``$OPENAI_BASE_URL``; without
    either the variant is skipped)."""
    llm_model: Optional[str] = None
    """Chat model (default ``$OPENAI_MODEL`` or the planner's default)."""
    llm: bool = True
    """Run the LLM-provided-part variant when an endpoint is configured (``--no-llm``: never)."""
    single_scale: float = 0.05
    """The single-scale ablation's CLIP scale (m): about a handle's size, between part and object scales."""
    max_steps: Optional[int] = None
    """Override the profile's training steps."""
    capture: CaptureSettings = dataclasses.field(default_factory=CaptureSettings)
    feasibility_points: Literal["scene-cloud", "meshes"] = "scene-cloud"
    """What the motion planner checks the arm and gripper against: ``scene-cloud``, the point cloud the grasping
    stage perceives (the paper's robot had nothing else; a NeRF's floaters count as obstacles), or ``meshes``,
    surface samples of the simulated objects (``lerftogo-sim-execute``'s stand-in for a clean cloud)."""
    cloud_max_views: Optional[int] = None
    """Training views the scene cloud is rendered from (0: all); None: the grasping stage's default."""
    cloud_resolution_scale: Optional[float] = None
    """Fraction of the capture's resolution the cloud's views are rendered at; None: the grasping stage's
    default (a pixel budget per view and in all)."""
    judging: JudgingConfig = dataclasses.field(default_factory=JudgingConfig)
    threads: Optional[int] = None
    """torch CPU threads (default: torch's choice)."""
    resume: bool = True
    """Skip scenes whose result was written by an earlier run with the same settings (``--no-resume`` recomputes
    them; captures and trained models made with the same settings are reused either way)."""
    progress: bool = True


@dataclasses.dataclass
class RunPlan:
    """A validated configuration: what will run."""

    config: BenchConfig
    suite: BenchSuite
    variants: List[str]
    skipped_variants: Dict[str, str]
    llm: Optional[Any] = None
    """The LLM planner, when the llm-part variant runs."""
    code: Dict[str, Any] = dataclasses.field(default_factory=lambda: _code_version())
    """The code the run started with (a long run outlives edits to the working tree)."""


# -- input -----------------------------------------------------------------------------------------


def _csv(value: Optional[str]) -> List[str]:
    return [s.strip() for s in (value or "").split(",") if s.strip()]


def _ablations(value: str) -> List[str]:
    names = _csv(value)
    if names in ([], ["none"]):
        return []
    if names == ["all"]:
        return list(ABLATIONS)
    bad = [n for n in names if n not in ABLATIONS]
    if bad:
        raise BenchError(f"unknown ablation {bad[0]!r}; choose none, all or any of {', '.join(ABLATIONS)}")
    return [a for a in ABLATIONS if a in names]


def plan_run(config: BenchConfig) -> RunPlan:
    """Load the suite and validate everything that can be checked before any work; raises :class:`BenchError`."""
    try:
        suite = load_suite(config.suite).select(_csv(config.scenes))
    except SuiteError as err:
        raise BenchError(str(err)) from None
    return make_plan(config, suite)


def make_plan(config: BenchConfig, suite: BenchSuite) -> RunPlan:
    """The plan for running ``suite`` with ``config`` (the suite already loaded); raises :class:`BenchError`."""
    if config.output.exists() and not config.output.is_dir():
        raise BenchError(f"--output {config.output} exists and is not a directory")
    c = config.capture
    if min(c.width, c.height, c.num_frames) < 1:
        raise BenchError("the capture's width, height and number of frames must be positive")
    if not config.single_scale > 0:
        raise BenchError(f"--single-scale must be a positive scale in metres, got {config.single_scale}")
    if (config.cloud_resolution_scale is not None and config.cloud_resolution_scale <= 0) or \
            (config.cloud_max_views is not None and config.cloud_max_views < 0):
        raise BenchError("--cloud-resolution-scale must be positive and --cloud-max-views non-negative")
    if config.max_steps is not None and config.max_steps < 1:
        raise BenchError(f"--max-steps must be at least 1, got {config.max_steps}")
    if config.field == "nerf" and config.profile == "paper":
        import torch

        if not torch.cuda.is_available():
            raise BenchError("the paper profile trains OpenCLIP, DINO and ZoeDepth features on a GPU and this machine "
                             "has no CUDA device: use --profile cpu-fast or --field oracle")
    variants = [MAIN_VARIANT] + _ablations(config.ablations)
    skipped: Dict[str, str] = {}
    llm = None
    if config.llm:
        variants.append(LLM_VARIANT)
        base_url = config.llm_base_url or os.environ.get("OPENAI_BASE_URL", "").strip() or None
        if base_url is None:
            skipped[LLM_VARIANT] = "no LLM endpoint (pass --llm-base-url or set OPENAI_BASE_URL)"
        elif not any(q.task for q in suite.runnable()):
            skipped[LLM_VARIANT] = "no query of the suite has a task"
        else:
            if not base_url.startswith(("http://", "https://")):
                raise BenchError(f"--llm-base-url must be an http(s) URL, got {base_url!r}")
            from grasping.llm_planner import LLMPlannerConfig

            llm_cfg = LLMPlannerConfig(base_url=base_url)
            if config.llm_model:
                llm_cfg.model = config.llm_model
            try:
                llm = llm_cfg.setup()
            except ValueError as err:
                raise BenchError(str(err)) from None
    return RunPlan(config, suite, variants, skipped, llm)


# -- per-scene work --------------------------------------------------------------------------------


def _versions() -> Dict[str, str]:
    out = {}
    for dist in ("lerftogo", "nerfstudio", "torch", "numpy", "scipy", "open3d", "mujoco", "open-clip-torch", "pillow"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    out["python"] = platform.python_version()
    return out


def _code_version() -> Dict[str, Any]:
    """The repository's commit and whether the working tree differs from it (results depend on the code)."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        status = subprocess.run(["git", "status", "--porcelain", "--", "benchmarks", "grasping", "lerftogo_method", "robot"],
                                cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None}
    if commit.returncode != 0:
        return {"git_commit": None}
    return {"git_commit": commit.stdout.strip(), "modified_files": status.stdout.split("\n")[:-1] if status.stdout else []}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def _write_json(path: Path, obj: Any) -> None:
    write_atomic(path, (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


def scene_key(plan: RunPlan, scene: str) -> Dict[str, Any]:
    """Everything a scene's result depends on; a stored result is reused only when this matches."""
    c = plan.config
    key = {"format": RESULT_FORMAT, "field": c.field, "capture": dataclasses.asdict(c.capture),
           "scene": plan.suite.scenes[scene].to_dict(), "queries": [q.to_dict() for q in plan.suite.runnable(scene)],
           "variants": [v for v in plan.variants if v not in plan.skipped_variants],
           "single_scale": c.single_scale, "cloud": [c.cloud_resolution_scale, c.cloud_max_views],
           "feasibility_points": c.feasibility_points,
           "judging": dataclasses.asdict(c.judging)}
    if c.field == "nerf":
        key.update(profile=c.profile, max_steps=c.max_steps)
    if plan.llm is not None:
        key["llm"] = [plan.llm.config.base_url, plan.llm.config.model, plan.llm.config.num_samples]
    return key


def _capture(plan: RunPlan, scene: str, scene_dir: Path, say: Callable[[str], None]) -> Tuple[Path, bool]:
    """The scene's simulated capture, reused when an earlier run made it with the same settings."""
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    capture_dir = scene_dir / "capture"
    settings = {"capture": dataclasses.asdict(plan.config.capture), "scene": plan.suite.scenes[scene].to_dict()}
    stamp = scene_dir / "capture.json"
    if (capture_dir / "ground_truth" / "manifest.json").is_file() and stamp.is_file() \
            and json.loads(stamp.read_text()) == _jsonable(settings):
        return capture_dir, True
    say("capture")
    scene_file = scene_dir / "scene.json"
    _write_json(scene_file, settings["scene"])
    c = plan.config.capture
    run_sim_capture(SimCaptureConfig(scene=str(scene_file), output=capture_dir, width=c.width, height=c.height,
                                     num_frames=c.num_frames, seed=c.seed, overwrite=True, progress=False))
    _write_json(stamp, settings)
    return capture_dir, False


def _train(plan: RunPlan, scene: str, scene_dir: Path, capture_dir: Path, say: Callable[[str], None]) -> Tuple[Path, bool]:
    """The trained model's ``config.yml``, reused when a finished one with the same settings exists."""
    from lerftogo_method.training import TrainingRequest, find_checkpoint, train

    c = plan.config
    train_dir = scene_dir / "train"
    settings = {"profile": c.profile, "max_steps": c.max_steps, "capture": dataclasses.asdict(c.capture)}
    stamp = scene_dir / "train.json"
    if stamp.is_file() and json.loads(stamp.read_text()).get("settings") == _jsonable(settings):
        config_path = Path(json.loads(stamp.read_text())["config"])
        if config_path.is_file() and find_checkpoint(config_path) is not None:
            return config_path, True
    say("training")
    if train_dir.exists():
        shutil.rmtree(train_dir)  # a crashed or outdated run: start clean
    config_path = train(TrainingRequest(data=capture_dir, output_dir=train_dir, profile=c.profile, max_steps=c.max_steps,
                                        experiment_name=scene, timestamp="run"))
    if find_checkpoint(config_path) is None:
        raise RuntimeError(f"training {scene} finished without a checkpoint beside {config_path}")
    _write_json(stamp, {"settings": settings, "config": str(config_path)})
    return config_path, False


def _feature_extractors(field_scene: Any, field: str) -> Dict[str, str]:
    if field == "oracle":
        return {"clip": "oracle-clip rules on the ground-truth meshes", "dino": "oracle-dino rules on the ground-truth meshes",
                "depth": "exact (ray-cast meshes)"}
    dm = field_scene.trainer_config.pipeline.datamanager
    mono = getattr(dm, "mono_depth", None)
    return {"clip": str(getattr(dm, "clip_extractor", "?")), "dino": str(getattr(dm, "dino_extractor", "?")),
            "depth": str(getattr(mono, "extractor", "?"))}


def _grasp_config(variant: str, single_scale: float):
    from grasping.grasp_query import GraspQueryConfig

    if variant == "no-object-mask":
        return GraspQueryConfig(semantics="object-times-part")
    if variant == "geometric-only":
        return GraspQueryConfig(semantics="geometric")
    if variant == "single-scale":
        return GraspQueryConfig(single_scale=single_scale)
    return GraspQueryConfig()


def _plan_summary(plan: Any) -> Dict[str, Any]:
    return {"action": plan.action, "object": plan.object, "part": plan.part, "has_majority": plan.has_majority,
            "object_part_votes": [[list(k), n] for k, n in plan.votes.get("object_part", Counter()).most_common()],
            "invalid_answers": len(plan.invalid)}


class SceneRunner:
    """One scene's grasping, planning, execution and judging, with everything built once per scene."""

    def __init__(self, plan: RunPlan, scene: str, capture_dir: Path, model_config: Optional[Path],
                 cloud_cache: Optional[Path] = None) -> None:
        from grasping.ground_truth_scene import GroundTruthSceneConfig
        from robot.kinematics import RobotSetup
        from robot.motion_planning import MotionPlannerConfig
        from robot.sim.mujoco_execute import GraspExecutionConfig
        from robot.sim.mujoco_scene import build_world, settle
        from robot.sim.scene import load_scene

        self.plan, self.scene, self.timings = plan, scene, {}
        t = time.perf_counter()
        self.gt = GroundTruthSceneConfig().setup(capture_dir)
        if model_config is None:
            self.field_scene = self.gt
        else:
            from grasping.nerf_scene import NerfSceneConfig

            self.field_scene = NerfSceneConfig().setup(model_config)
        self.timings["scene_setup_s"] = time.perf_counter() - t
        self.feature_source = self.field_scene.feature_source
        self.feature_extractors = _feature_extractors(self.field_scene, plan.config.field)

        t = time.perf_counter()
        self.cloud, self.reused_cloud = self._scene_cloud(model_config, cloud_cache)
        self.timings["scene_cloud_s"] = time.perf_counter() - t

        t = time.perf_counter()
        self.sim_scene = load_scene(capture_dir)
        self.execution = GraspExecutionConfig()
        self.world = build_world(self.sim_scene, self.execution.physics)
        settle(self.world, self.execution.settle_time)
        if plan.config.feasibility_points == "meshes":
            from robot.sim.execute_cli import scene_points

            obstacles = scene_points(self.sim_scene)
        else:
            obstacles = self.cloud.points
        self.motion = MotionPlannerConfig().setup(obstacles)
        self.q_start = np.asarray(RobotSetup().home_q, dtype=float)
        self.timings["sim_setup_s"] = time.perf_counter() - t
        self.panels: List[Any] = []
        self.llm_failed: Optional[str] = None

    def _scene_cloud(self, model_config: Optional[Path], cache: Optional[Path]):
        """The scene cloud: a trained model's is the one cached beside its checkpoint (shared with lerftogo-grasp
        and the grasp viewer); the ground truth's is cached at ``cache`` (a re-run should not pay for it again)."""
        from grasping.scene_cloud import SceneCloudConfig, cached_scene_cloud

        c = self.plan.config
        cloud_config = SceneCloudConfig()
        if c.cloud_max_views is not None:
            cloud_config.max_views = c.cloud_max_views
        if c.cloud_resolution_scale is not None:
            cloud_config.resolution_scale = c.cloud_resolution_scale
        if model_config is None:
            return cached_scene_cloud(self.field_scene, cloud_config, cache=cache, source=self.gt.capture_dir / "transforms.json")
        return cached_scene_cloud(self.field_scene, cloud_config)

    def _panel_without_grasps(self, rec: Dict[str, Any], grasp_config: Any) -> None:
        """A figure panel for a query whose object was found but had no grasp: the extraction is run again
        (the grasp stage's exception does not carry it) so the figure shows what the mask covered."""
        from grasping.object_extraction import extract_objects

        ex = extract_objects(self.field_scene, rec["object"], grasp_config.extraction)[0]
        rec["extraction"] = {"seed": ex.seed.tolist(), "seed_relevancy": ex.seed_relevancy, "object_scale_m": ex.scale,
                             "num_object_points": int(len(ex.points)), "rerun_for_figure": True}
        caption = [f"{rec['object']}; {rec['part']}", "no grasp on the object mask"]
        self.panels.append(query_panel(ex.top_down, ex.points, ex.seed, np.zeros((0, 17)), None, "infeasible", caption))

    # -- selection and execution --------------------------------------------------------------
    def _select_and_execute(self, grasps: np.ndarray, object_points: Optional[np.ndarray], timings: Dict[str, float]):
        """Best feasible grasp (motion planner, then the simulator's own table check) and its outcome."""
        from robot.sim.mujoco_execute import execute_grasp

        reasons: List[str] = []
        start = 0
        timings["motion_planning_s"] = timings["execution_s"] = 0.0
        while start < len(grasps):
            t = time.perf_counter()
            idx, plans = self.motion.select_grasp(grasps[start:], self.q_start, object_points=object_points)
            timings["motion_planning_s"] += time.perf_counter() - t
            reasons += [p.reason for p in plans if not p.feasible]
            if idx is None:
                break
            idx += start
            t = time.perf_counter()
            outcome = execute_grasp(self.sim_scene, grasps[idx], self.execution, world=self.world)
            timings["execution_s"] += time.perf_counter() - t
            if not outcome.rejected:
                return idx, outcome, reasons
            reasons.append(outcome.reason)
            start = idx + 1
        return None, None, reasons

    # -- one query ----------------------------------------------------------------------------
    def run_query(self, query: BenchQuery, variant: str, say: Callable[[str], None]) -> Optional[Dict[str, Any]]:
        """The record of one query in one variant (None when the variant cannot run it)."""
        from grasping.grasp_query import NoGraspError, run_grasp_query
        from grasping.object_extraction import ObjectNotFoundError

        rec: Dict[str, Any] = {"scene": query.scene, "variant": variant, "object": query.object, "part": query.part,
                               "expect_object": query.expect_object, "expect_part": query.expect_part, "task": query.task,
                               "correct_object": False, "correct_part": False, "lifted": None, "success": False,
                               "error": None, "timings": {}}
        judged_query = query.expect_object is not None
        if not judged_query:
            rec["correct_object"] = rec["correct_part"] = None
        t_query = time.perf_counter()
        if variant == LLM_VARIANT:
            if not query.task:
                return None
            if self.llm_failed:
                rec["error"] = f"LLM not asked: {self.llm_failed}"
                return rec
            from grasping.llm_planner import LLMEndpointError, NoValidAnswerError

            say("LLM planning")
            t = time.perf_counter()
            try:
                llm_plan = self.plan.llm.plan(query.task, self.gt.object_names())
            except LLMEndpointError as err:
                self.llm_failed = str(err)
                rec["error"] = f"LLM endpoint failed: {err}"
                return rec
            except NoValidAnswerError as err:
                rec["error"] = f"no valid LLM answer: {err}"
                return rec
            finally:
                rec["timings"]["llm_s"] = time.perf_counter() - t
            rec["llm"] = _plan_summary(llm_plan)
            rec["object"], rec["part"] = llm_plan.object, llm_plan.part
        grasp_config = _grasp_config(variant, self.plan.config.single_scale)
        try:
            result = run_grasp_query(self.field_scene, rec["object"], rec["part"], grasp_config, cloud=self.cloud,
                                     progress=say)
        except (ObjectNotFoundError, NoGraspError) as err:
            rec["error"] = f"{type(err).__name__}: {err}"
            rec["timings"]["total_s"] = time.perf_counter() - t_query
            if variant == MAIN_VARIANT and isinstance(err, NoGraspError):
                say("object extraction for the figure")
                self._panel_without_grasps(rec, grasp_config)
            return rec
        rec["timings"].update(result.timings)
        grasps, ranked = result.grasps, result.ranked
        ex = result.extracted
        if ex is not None:
            rec["extraction"] = {"seed": ex.seed.tolist(), "seed_relevancy": ex.seed_relevancy, "object_scale_m": ex.scale,
                                 "num_object_points": int(len(ex.points))}
        if result.part is not None:
            rec["part_scale_m"] = getattr(result.part, "scale", None)
        say("motion planning and execution")
        idx, outcome, reasons = self._select_and_execute(grasps, None if ex is None else ex.points, rec["timings"])
        rec["num_grasps"] = int(len(grasps))
        rec["selected_index"] = idx
        rec["infeasible"] = {"count": len(reasons),
                             "reasons": [[r, n] for r, n in Counter(x.split(" at ")[0] for x in reasons).most_common(3)]}
        judged = 0 if idx is None else idx
        rec["judged"] = "selected" if idx is not None else "top-ranked (no feasible grasp)"
        say("judging")
        t = time.perf_counter()
        verdicts = judge_grasps(self.gt, grasps[[judged, 0]], query.expect_object, query.expect_part, self.plan.config.judging)
        rec["timings"]["judging_s"] = time.perf_counter() - t
        mine, top = verdicts
        if judged_query:
            rec["correct_object"] = bool(mine.correct_object)
            rec["correct_part"] = None if query.expect_part is None else bool(mine.correct_part)
        rec["top_ranked"] = {"correct_object": top.correct_object, "correct_part": top.correct_part}
        rec["contents"] = mine.to_dict()

        def parts(i: int) -> Dict[str, float]:
            return {"score": float(ranked.score[i]), "semantic": float(ranked.semantic[i]),
                    "geometric": float(ranked.geometric[i]), "points_in_volume": int(ranked.num_points[i])}

        rec["scores"] = {"selected": parts(judged), "top": parts(0)}
        if outcome is not None:
            rec["lifted"] = bool(outcome.lifted)
            rec["execution"] = {"reason": outcome.reason, "object_id": outcome.object_id, "part": outcome.part,
                                "lift_height_m": outcome.lift_height,
                                "touched_parts": [[tp.object_id, tp.part] for tp in outcome.touched_parts],
                                "start_overlap": outcome.start_overlap or None}
            if judged_query:
                rec["success"] = bool(outcome.lifted and outcome.object_id == query.expect_object
                                      and rec["correct_part"] is not False)
            else:
                rec["success"] = None
        elif not judged_query:
            rec["success"] = None
        rec["timings"]["total_s"] = time.perf_counter() - t_query
        if variant == MAIN_VARIANT and ex is not None:
            status = "infeasible" if outcome is None else ("lifted" if outcome.lifted else "not lifted")
            def word(b: Optional[bool]) -> str:
                return "-" if b is None else ("yes" if b else "no")

            verdict = (f"object {word(rec['correct_object'])} | part {word(rec['correct_part'])} | "
                       if judged_query else "not judged | ")
            lifted = "- (no feasible grasp)" if outcome is None else ("yes" if rec["success"] else
                                                                      f"no ({outcome.reason})")
            caption = [f"{rec['object']}; {rec['part']}", f"{verdict}lifted {lifted}"]
            self.panels.append(query_panel(ex.top_down, ex.points, ex.seed, grasps, judged, status, caption, FigureConfig()))
        return rec


def _stage_say(progress: Optional[Progress], task: Any, prefix: str) -> Callable[[str], None]:
    def say(stage: str) -> None:
        if progress is not None:
            progress.update(task, description=f"{prefix} [dim]{stage}[/dim]")
    return say


def run_scene(plan: RunPlan, scene: str, progress: Optional[Progress] = None, console: Console = CONSOLE) -> Dict[str, Any]:
    """Capture, train, query, execute and judge one scene; writes and returns its result."""
    c = plan.config
    scene_dir = c.output / "scenes" / scene
    scene_dir.mkdir(parents=True, exist_ok=True)
    t_scene = time.perf_counter()
    timings: Dict[str, float] = {}
    queries = plan.suite.runnable(scene)
    variants = [v for v in plan.variants if v not in plan.skipped_variants]
    work = [(q, v) for v in variants for q in queries if v != LLM_VARIANT or q.task]
    task = progress.add_task(f"{scene}", total=len(work)) if progress is not None else None
    say = _stage_say(progress, task, scene)

    t = time.perf_counter()
    capture_dir, reused_capture = _capture(plan, scene, scene_dir, say)
    timings["capture_s"] = time.perf_counter() - t
    model_config = None
    reused_model = False
    if c.field == "nerf":
        t = time.perf_counter()
        model_config, reused_model = _train(plan, scene, scene_dir, capture_dir, say)
        timings["training_s"] = time.perf_counter() - t
    say("scene setup")
    runner = SceneRunner(plan, scene, capture_dir, model_config, cloud_cache=scene_dir / "scene_cloud.npz")
    timings.update(runner.timings)
    records = []
    t = time.perf_counter()
    for q, v in work:
        prefix = f"{scene}: {q.phrase} [{v}]"
        rec = runner.run_query(q, v, _stage_say(progress, task, prefix))
        if rec is not None:
            records.append(rec)
            mark = (lambda b: "[green]yes[/green]" if b else ("[red]no[/red]" if b is False else "–"))
            error = f"  ({escape(rec['error'])})" if rec["error"] else ""
            console.print(f"  {scene:<12} {escape(f'[{v}]'):<17} {escape(rec['object'] + '; ' + rec['part']):<32} "
                          f"object {mark(rec['correct_object'])}  part {mark(rec['correct_part'])}  "
                          f"lifted {mark(rec['success'])}  {rec['timings'].get('total_s', 0):5.1f} s{error}")
        if progress is not None:
            progress.advance(task)
    timings["queries_s"] = time.perf_counter() - t
    figure = None
    if runner.panels:
        t = time.perf_counter()
        title = f"{scene} | field {c.field}: {runner.feature_source} | {VARIANTS[MAIN_VARIANT]}"
        write_atomic(c.output / "figures" / f"{scene}.png", png_bytes(scene_figure(runner.panels, title)))
        figure = f"figures/{scene}.png"
        timings["figure_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_scene
    result = {"format": RESULT_FORMAT, "scene": scene, "key": scene_key(plan, scene), "field": c.field,
              "feature_source": runner.feature_source, "feature_extractors": runner.feature_extractors,
              "capture": str(capture_dir), "reused_capture": reused_capture,
              "model_config": None if model_config is None else str(model_config), "reused_model": reused_model,
              "figure": figure, "timings": timings, "num_cloud_points": int(len(runner.cloud)),
              "reused_cloud": runner.reused_cloud,
              "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "queries": records}
    _write_json(scene_dir / "result.json", result)
    if progress is not None:
        progress.remove_task(task)
    return result


def _stored_result(plan: RunPlan, scene: str) -> Optional[Dict[str, Any]]:
    path = plan.config.output / "scenes" / scene / "result.json"
    if not plan.config.resume or not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return result if result.get("key") == _jsonable(scene_key(plan, scene)) else None


# -- the report ------------------------------------------------------------------------------------


def build_report(plan: RunPlan, results: Dict[str, Dict[str, Any]], resumed: List[str], started: str) -> Dict[str, Any]:
    c = plan.config
    records = [r for s in plan.suite.scenes if s in results for r in results[s]["queries"]]
    sources = sorted({results[s]["feature_source"] for s in results})
    uses_clip = any("openclip" in s.lower() for s in sources)
    if c.field == "oracle":
        note = ("ORACLE features on the ground-truth scene (oracle-clip / oracle-dino rules applied to the meshes, exact "
                "geometry, no NeRF): these are not CLIP results.")
    elif uses_clip:
        note = "NeRF trained on OpenCLIP + DINO features: CLIP results."
    else:
        note = (f"NeRF trained ({c.profile}) on synthetic oracle features ({', '.join(sources)}), not CLIP: these "
                f"are not CLIP results.")
    cap = dataclasses.asdict(c.capture)
    cap["note"] = (f"{c.capture.width}x{c.capture.height}, {c.capture.num_frames} views, seed {c.capture.seed}"
                   + ("; with --field oracle only its ground truth and camera poses are used (the scene cloud is "
                      "rendered from the meshes at those poses)" if c.field == "oracle" else "; the NeRF's training data"))
    extractors = {s: results[s]["feature_extractors"] for s in results}
    header = {
        "suite": plan.suite.name, "suite_file": str(plan.suite.source), "field": c.field,
        "profile": c.profile if c.field == "nerf" else None, "feature_source": sources, "uses_clip": uses_clip,
        "feature_note": note, "feature_extractors": extractors, "variants": plan.variants,
        "skipped_variants": plan.skipped_variants, "single_scale_m": c.single_scale, "capture": cap,
        "feasibility_points": c.feasibility_points, "package_versions": _versions(), "code": plan.code, "platform": f"{platform.platform()}, {os.cpu_count()} CPUs",
        "date": started, "config": dataclasses.asdict(c), "scenes": list(plan.suite.scenes),
        "resumed_scenes": resumed, "num_queries": len(plan.suite.runnable()),
        "num_skipped_queries": len(plan.suite.skipped()),
        "judging": "grasp contents from the scene's meshes (benchmarks.judging): correct object = most surface between "
                   f"the jaws on the expected object; correct part = and >= {c.judging.part_share:.0%} of it on the "
                   "expected part; lifted = executed in MuJoCo, held after the 10 cm lift, expected object and part",
    }
    scenes = {s: {k: results[s].get(k) for k in ("timings", "feature_source", "figure", "model_config", "reused_model",
                                                 "reused_capture", "reused_cloud", "num_cloud_points")} for s in results}
    for s in scenes:
        scenes[s]["resumed"] = s in resumed
    return {"header": header, "summary": summarize(records, plan.variants, plan.skipped_variants), "scenes": scenes,
            "queries": records, "skipped_queries": [q.to_dict() for q in plan.suite.skipped()]}


def _write_report(plan: RunPlan, report: Dict[str, Any]) -> None:
    _write_json(plan.config.output / "report.json", report)
    write_atomic(plan.config.output / "report.md", markdown(report).encode())


def run_bench(plan: RunPlan, console: Console = CONSOLE) -> Dict[str, Any]:
    """Run (or resume) every scene of the plan and write the reports; returns ``report.json``'s content."""
    c = plan.config
    if c.threads:
        import torch

        torch.set_num_threads(c.threads)
    c.output.mkdir(parents=True, exist_ok=True)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    results: Dict[str, Dict[str, Any]] = {}
    resumed: List[str] = []
    columns = (TextColumn("[bold blue]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console, disable=not c.progress, transient=True) as progress:
        overall = progress.add_task("scenes", total=len(plan.suite.scenes))
        for scene in plan.suite.scenes:
            stored = _stored_result(plan, scene)
            if stored is not None:
                results[scene] = stored
                resumed.append(scene)
                console.print(f"[dim]{scene}: finished in an earlier run, skipped[/dim]")
            else:
                results[scene] = run_scene(plan, scene, progress if c.progress else None, console)
                console.print(f"[bold]{scene}[/bold] done in {results[scene]['timings']['total_s']:.0f} s")
            _write_report(plan, build_report(plan, results, resumed, started))
            progress.advance(overall)
    report = build_report(plan, results, resumed, started)
    _write_report(plan, report)
    return report


def _print_summary(report: Dict[str, Any], output: Path, console: Console) -> None:
    console.print(f"[bold]features:[/bold] {report['header']['feature_note']}")
    for v, s in report["summary"].items():
        if "skipped" in s:
            console.print(f"  {v:<15} skipped: {s['skipped']}")
            continue
        p = s["overall"]["percent"]
        console.print(f"  {v:<15} correct object {p['correct_object']} %  correct part {p['correct_part']} %  "
                      f"lifted {p['lifted']} %  ({s['overall']['queries']} queries)")
    console.print(f"wrote {output / 'report.json'} and {output / 'report.md'}")


def main(config: BenchConfig, console: Console = CONSOLE) -> int:
    try:
        plan = plan_run(config)
    except BenchError as err:
        console.print(f"[bold red]error:[/bold red] {err}")
        return 2
    report = run_bench(plan, console)
    _print_summary(report, config.output, console)
    return 0


def entrypoint() -> None:
    quiet_dependency_warnings()
    sys.exit(main(tyro.cli(BenchConfig, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
