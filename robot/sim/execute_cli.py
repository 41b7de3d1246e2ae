"""``lerftogo-sim-execute``: execute the best feasible grasp of a ranked grasp file in MuJoCo.

Grasps (an (N, 17) ``.npy``, best first) go through the one execution path every executor shares
(:func:`robot.grasp_execution.select_and_execute`): the motion planner (the paper's pre-grasp / grasp /
post-grasp feasibility from the UR5's home pose against a point cloud sampled from the scene's objects) picks
the first feasible one, which is simulated. ``--max-tries N`` simulates up to N feasible grasps in turn until one lifts (the
paper executes one). The outcome JSON says whether the object was lifted, which object and part the
fingers held, which grasp ran and why the better-ranked ones were skipped.

Exit status: 0 when a grasp was simulated (lifted or not: see the JSON), 1 when no grasp was
feasible or the outcome could not be written, 2 on bad input (checked before simulating, the output
folder's writability included), 130 when interrupted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import tyro
from rich.console import Console
from rich.markup import escape

from robot.cli_exit import EXIT_BAD_INPUT, EXIT_FAILURE, exit_with
from robot.files import check_writable, os_error_sentence, write_json_atomic
from robot.grasp_execution import select_and_execute
from robot.hardware.grasp_row import load_grasp_rows
from robot.kinematics import RobotSetup
from robot.motion_planning import MotionPlannerConfig
from robot.sim.mujoco_execute import GraspExecutionConfig, GraspOutcome, GraspPose, execute_grasp, pre_check
from robot.sim.mujoco_scene import build_world, settle
from robot.sim.scene import Scene, SceneError, load_scene, scene_surface_points

CONSOLE = Console(width=120)
FEASIBILITY = ("motion planner (robot.motion_planning) from the UR5 home pose against the scene's surface samples, "
               "then the simulator's table check")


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


class SimGraspExecutor:
    """The MuJoCo executor of :func:`robot.grasp_execution.select_and_execute`: the scene is built and settled on
    the first grasp, each grasp then starts from the settled state."""

    def __init__(self, scene: Scene, config: GraspExecutionConfig) -> None:
        self.scene, self.config, self.world = scene, config, None

    def refuse(self, grasp: np.ndarray) -> Optional[str]:
        return pre_check(GraspPose.from_row(grasp), self.config)  # the simulator's own table and width check

    def execute(self, grasp: np.ndarray, plan: Any) -> GraspOutcome:
        if self.world is None:
            self.world = build_world(self.scene, self.config.physics)
            settle(self.world, self.config.settle_time)
        return execute_grasp(self.scene, grasp, self.config, world=self.world)


def run(config: SimExecuteConfig) -> Tuple[Dict[str, Any], int]:
    """Select and execute; returns the outcome record and the exit status."""
    if config.max_tries < 1:
        raise ValueError("--max-tries must be at least 1")
    scene = load_scene(config.scene)
    grasps = load_grasp_rows(config.grasps)
    setup = RobotSetup()
    motion = MotionPlannerConfig(robot=setup).setup(scene_surface_points(scene))
    CONSOLE.print(f"feasibility: {FEASIBILITY}")
    done = select_and_execute(grasps, motion, np.asarray(setup.home_q, float), SimGraspExecutor(scene, config.execution),
                              max_attempts=config.max_tries, succeeded=lambda outcome: outcome.lifted)
    attempts = [{"index": i, "outcome": o.to_dict()} for i, o in done.attempts]
    skipped = [{"index": i, "reason": why} for i, why in sorted(done.refused.items())]
    final = attempts[-1] if attempts else None
    record: Dict[str, Any] = {
        "scene": scene.name,
        "grasps_file": str(config.grasps),
        "num_grasps": int(len(grasps)),
        "feasibility": FEASIBILITY,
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
