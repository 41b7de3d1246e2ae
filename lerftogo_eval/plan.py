"""What a ``lerftogo-bench`` run will do: its settings (:class:`BenchConfig`), validated into a :class:`RunPlan`
before any work (bad input is one sentence and exit status 2).

Variants: ``lerftogo`` always runs; ``--ablations`` adds the paper's comparisons (``no-object-mask``: object x
part relevancy, no flood fill; ``geometric-only``: the planner's most confident grasp on the object mask;
``single-scale``: one CLIP scale, the ConceptFusion-like baseline) and ``gt-part`` (the part relevancy replaced
by the ground truth: 1 on the expected part, 0 elsewhere; how far geometry alone can go). ``llm-part`` runs
when an LLM endpoint is given: the object and part come from each query's task.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import re
import subprocess
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Tuple

from rich.console import Console

from lerftogo_eval.judging import JudgingConfig
from lerftogo_eval.suite import BenchSuite, SuiteError, load_suite

__all__ = ["ABLATIONS", "BenchConfig", "BenchError", "CaptureSettings", "GT_PART_VARIANT", "LLM_VARIANT", "MAIN_VARIANT",
           "RunPlan", "make_plan", "plan_run", "quiet_dependency_warnings"]

CONSOLE = Console(width=120)
ABLATIONS = ("no-object-mask", "geometric-only", "single-scale", "gt-part")
MAIN_VARIANT = "lerftogo"
LLM_VARIANT = "llm-part"
GT_PART_VARIANT = "gt-part"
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
    """Comma-separated: none, no-object-mask, geometric-only, single-scale, gt-part (or all)."""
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
    training_seed: Optional[int] = None
    """nerfstudio's ``--machine.seed`` for every scene's training (None: its default, 42). One cpu-fast training is one
    draw: another seed trains another model from the same capture, which is how to tell a change's effect on a
    suite from the draw's."""
    planner: str = "antipodal"
    """Grasp proposals for every variant: ``antipodal`` (built in) or ``contact-graspnet`` (cgn-pytorch)."""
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
    """torch CPU threads (default: torch's choice). Another thread count changes float sums, so a training run
    draws another model; cpu-fast training collapses for some draws (see the README)."""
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
    from grasping.proposals import PROPOSERS

    if config.planner not in PROPOSERS:
        raise BenchError(f"--planner must be one of {', '.join(sorted(PROPOSERS))}, got {config.planner!r}")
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
            from grasping.task_planner import LLMPlannerConfig

            llm_cfg = LLMPlannerConfig(base_url=base_url)
            if config.llm_model:
                llm_cfg.model = config.llm_model
            try:
                llm = llm_cfg.setup()
            except ValueError as err:
                raise BenchError(str(err)) from None
    return RunPlan(config, suite, variants, skipped, llm)



def versions() -> Dict[str, str]:
    out = {}
    for dist in ("lerftogo", "nerfstudio", "torch", "numpy", "scipy", "open3d", "mujoco", "open-clip-torch", "pillow",
                 "cgn-pytorch"):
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
        status = subprocess.run(["git", "status", "--porcelain", "--", "lerftogo_eval", "grasping", "lerftogo_method", "robot"],
                                cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None}
    if commit.returncode != 0:
        return {"git_commit": None}
    return {"git_commit": commit.stdout.strip(), "modified_files": status.stdout.split("\n")[:-1] if status.stdout else []}
