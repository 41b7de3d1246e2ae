"""``lerftogo-sim-execute``: execute the best feasible grasp of a ranked grasp file in MuJoCo.

Grasps (an (N, 17) ``.npy``, best first) are checked in order by the motion planner
(:func:`robot.motion_planning.select_grasp`, the paper's pre-grasp / grasp / post-grasp feasibility
from the UR5's home pose against a point cloud sampled from the scene's objects); the first feasible
one is simulated. ``--max-tries N`` simulates up to N feasible grasps in turn until one lifts (the
paper executes one). The outcome JSON says whether the object was lifted, which object and part the
fingers held, which grasp ran and why the better-ranked ones were skipped.

Exit status: 0 when a grasp was simulated (lifted or not: see the JSON), 1 when no grasp was
feasible or the outcome could not be written, 2 on bad input (checked before simulating, the output
folder's writability included), 130 when interrupted.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import tyro
from rich.console import Console
from rich.markup import escape

from robot.capture.dataset_writer import os_error_sentence
from robot.cli_exit import EXIT_BAD_INPUT, EXIT_FAILURE, exit_with
from robot.hardware.grasp_row import load_grasp_rows
from robot.sim.mujoco_execute import GraspExecutionConfig, GraspPose, execute_grasp, pre_check
from robot.sim.mujoco_scene import build_world, settle
from robot.sim.scene import Scene, SceneError, load_scene

CONSOLE = Console(width=120)
SCENE_POINTS_PER_OBJECT = 1500


@dataclass
class SimExecuteConfig:
    scene: str
    """A shipped scene name, a scene JSON file, or the output directory of lerftogo-sim-capture."""
    grasps: Path
    """(N, 17) graspnetAPI rows, best first (.npy)."""
    output: Optional[Path] = None
    """Where to write the outcome JSON: a file, or a folder to write <grasps>.outcome.json into (default:
    beside the grasps)."""
    max_tries: int = 1
    """Simulate up to this many feasible grasps, stopping at the first that lifts."""
    execution: GraspExecutionConfig = field(default_factory=GraspExecutionConfig)


@dataclass
class Feasibility:
    """The first feasible grasp at or after ``start`` and why the ones before it were skipped."""

    index: Optional[int]
    skipped: List[Tuple[int, str]]
    checker: str


def scene_points(scene: Scene, per_object: int = SCENE_POINTS_PER_OBJECT, seed: int = 0) -> np.ndarray:
    """World-frame surface samples of every object: the planner's stand-in for the NeRF point cloud."""
    rng = np.random.default_rng(seed)
    return np.concatenate([m.mesh(16).area_weighted_samples(per_object, rng) for m in scene.models.values()])


def _reason(plan: Any) -> str:
    return str(getattr(plan, "reason", plan))


def first_feasible(grasps: np.ndarray, scene: Scene, config: Optional[GraspExecutionConfig] = None,
                   start: int = 0) -> Feasibility:
    """The first grasp from ``start`` on that the motion planner accepts (or, while
    ``robot.motion_planning`` cannot be imported, the first that passes the simulator's own
    pre-check: gripper clear of the table, width within the jaw's opening)."""
    config = config or GraspExecutionConfig()
    try:
        from robot.kinematics import RobotSetup
        from robot.motion_planning import select_grasp
    except ImportError as err:
        checker = (f"table pre-check only (robot.motion_planning is not importable: {err}; "
                   "no arm reachability or collision check)")
        skipped = []
        for i in range(start, len(grasps)):
            why = pre_check(GraspPose.from_row(grasps[i]), config)
            if why is None:
                return Feasibility(i, skipped, checker)
            skipped.append((i, why))
        return Feasibility(None, skipped, checker)
    q_home = np.asarray(RobotSetup().home_q, float)
    index, plans = select_grasp(grasps[start:], q_home, scene_points=scene_points(scene))
    skipped = [(start + i, _reason(p)) for i, p in enumerate(plans) if index is None or i < index]
    return Feasibility(None if index is None else start + int(index), skipped,
                       "motion planner (robot.motion_planning.select_grasp) from the UR5 home pose")


def run(config: SimExecuteConfig) -> Tuple[Dict[str, Any], int]:
    """Select and execute; returns the outcome record and the exit status."""
    if config.max_tries < 1:
        raise ValueError("--max-tries must be at least 1")
    scene = load_scene(config.scene)
    grasps = load_grasp_rows(config.grasps)
    world = None
    attempts: List[Dict[str, Any]] = []
    skipped: List[Dict[str, Any]] = []
    checker = ""
    start = 0
    while len(attempts) < config.max_tries and start < len(grasps):
        feas = first_feasible(grasps, scene, config.execution, start)
        if not checker:
            CONSOLE.print(f"feasibility: {feas.checker}")
        checker = feas.checker
        skipped += [{"index": i, "reason": why} for i, why in feas.skipped]
        if feas.index is None:
            break
        CONSOLE.print(f"executing grasp {feas.index} (score {grasps[feas.index, 0]:.3f})")
        if world is None:
            world = build_world(scene, config.execution.physics)
            settle(world, config.execution.settle_time)
        outcome = execute_grasp(scene, grasps[feas.index], config.execution, world=world)
        if outcome.rejected:  # the planner accepted it, the simulator's own table check did not
            skipped.append({"index": feas.index, "reason": outcome.reason})
        else:
            attempts.append({"index": feas.index, "outcome": outcome.to_dict()})
            if outcome.lifted:
                break
        start = feas.index + 1
    final = attempts[-1] if attempts else None
    record: Dict[str, Any] = {
        "scene": scene.name,
        "grasps_file": str(config.grasps),
        "num_grasps": int(len(grasps)),
        "feasibility": checker,
        "executed_index": final["index"] if final else None,
        "lifted": bool(final and final["outcome"]["lifted"]),
        "object_id": final["outcome"]["object_id"] if final else None,
        "part": final["outcome"]["part"] if final else None,
        "reason": final["outcome"]["reason"] if final else "no grasp was feasible",
        "attempts": attempts,
        "skipped": skipped,
    }
    return record, 0 if attempts else 1


def outcome_path(config: SimExecuteConfig) -> Path:
    """The outcome file: ``--output`` itself, ``--output``/<grasps>.outcome.json for a folder, or beside the grasps."""
    default_name = config.grasps.with_suffix(".outcome.json").name
    if config.output is None:
        return config.grasps.with_suffix(".outcome.json")
    if config.output.is_dir():
        return config.output / default_name
    return config.output


def check_writable(path: Path) -> None:
    """Raise ValueError unless ``path`` can be written: a probe file in its nearest existing folder (checked
    before simulating; permission bits lie to root, so it writes)."""
    folder = path.parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"cannot write {path}: {folder} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ValueError(f"cannot write {path}: the folder {folder} is not writable ({err.strerror or err})") from None


def write_json_atomic(path: Path, record: Dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(record, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(config: SimExecuteConfig) -> int:
    output = outcome_path(config)
    try:
        check_writable(output)
        record, status = run(config)
    except (SceneError, ValueError) as err:
        CONSOLE.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT
    try:
        write_json_atomic(output, record)
    except OSError as err:
        CONSOLE.print(f"[bold red]error:[/bold red] could not write the outcome: {escape(os_error_sentence(err))}",
                      highlight=False, soft_wrap=True)
        return EXIT_FAILURE
    for s in record["skipped"]:
        CONSOLE.print(f"  skipped grasp {s['index']}: {escape(s['reason'])}", highlight=False)
    for a in record["attempts"]:
        o = a["outcome"]
        mark = "[bold green]lifted[/bold green]" if o["lifted"] else "[bold yellow]not lifted[/bold yellow]"
        parts = ", ".join(f"{t['object_id']}/{t['part']}" for t in o["touched_parts"]) or "nothing"
        CONSOLE.print(f"  grasp {a['index']}: {mark} — {escape(o['reason'])} (touched {escape(parts)}; {o['wall_time']:.2f} s)",
                      highlight=False)
    if status:
        CONSOLE.print("[bold red]no feasible grasp[/bold red]")
    CONSOLE.print(f"wrote {output}", highlight=False)
    return EXIT_FAILURE if status else 0


def entrypoint() -> None:
    exit_with(lambda: main(tyro.cli(SimExecuteConfig, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
