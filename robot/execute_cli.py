"""``lerftogo-execute``: pick the best feasible grasp from a ranked grasp file and execute it on the UR5.

Grasps are a best-first ``.npy`` of shape (N, 17) (graspnetAPI rows) in the robot's world frame
(metres, z up, origin at the table-top centre), as the grasping stage exports them. They are tried in
order; the first one with a collision-free pre-grasp -> grasp -> lift (paper appendix "Motion
Planning") is executed: open, move to the pre-grasp, approach, close, lift 10 cm. ``--scene-points``
(a .ply/.pcd point cloud or an (M, 3) .npy, same frame) adds the scene to the collision checks.
``--dry-run`` plans from ``--q-start`` (default: the home configuration), prints every command and
sends none.

Exit status: 0 when the grasp ran (or would have, in a dry run), 1 when no grasp was feasible or the robot
failed, 2 on bad input (before anything is sent), 130 when interrupted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import tyro
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from robot.cli_exit import EXIT_BAD_INPUT, EXIT_FAILURE, exit_with
from robot.grasp_execution import select_and_execute
from robot.hardware.grasp_row import load_grasp_rows
from robot.motion_planning import GraspPlan, MotionPlannerConfig
from robot.ur_driver import LimitViolation, MotionFailed, RobotStoppedError, URDriverConfig

CONSOLE = Console(width=120)


@dataclass
class ExecuteCLIConfig:
    grasps: Path
    """Ranked grasps, (N, 17) .npy, best first, world frame."""
    robot_ip: str = ""
    """The UR controller's address (not needed for --dry-run)."""
    scene_points: Optional[Path] = None
    """Scene point cloud for collision checks (.ply, .pcd or (M, 3) .npy), world frame."""
    object_points: Optional[Path] = None
    """Points of the object to be grasped (ignored while lifting, as they move with the gripper)."""
    dry_run: bool = False
    q_start: Optional[Tuple[float, float, float, float, float, float]] = None
    """Dry run: joint angles to plan from (default: the robot's home configuration)."""
    max_tries: Optional[int] = None
    """Only consider the first this many grasps."""
    planner: MotionPlannerConfig = field(default_factory=MotionPlannerConfig)
    driver: URDriverConfig = field(default_factory=URDriverConfig)


def load_points(path: Path) -> np.ndarray:
    """(M, 3) float array from a .npy or an Open3D-readable point cloud."""
    if not path.is_file():
        raise ValueError(f"point cloud {path} does not exist")
    if path.suffix == ".npy":
        try:
            pts = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            raise ValueError(f"{path} is not a readable .npy array ({err})") from None
    else:
        import open3d as o3d

        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    if np.asarray(pts).dtype.kind not in "fiu":
        raise ValueError(f"{path}: expected a numeric (M, 3) point cloud, got an array of {np.asarray(pts).dtype}")
    pts = np.asarray(pts, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"{path}: expected a non-empty (M, 3) point cloud, got shape {pts.shape}")
    return pts


class _DriverExecutor:
    """The real robot's executor of :func:`robot.grasp_execution.select_and_execute`: the driver runs the plan
    (its limits and protective stops checked before anything is sent)."""

    def __init__(self, driver: Any) -> None:
        self.driver = driver

    def refuse(self, grasp: np.ndarray) -> Optional[str]:
        return None

    def execute(self, grasp: np.ndarray, plan: GraspPlan) -> Any:
        return self.driver.execute_grasp_plan(plan)


def refusals_table(grasps: np.ndarray, refused: Dict[int, str], executed: Optional[int]) -> Table:
    table = Table(title="grasps tried (best first)", expand=False)
    for col in ("#", "score", "width", "result"):
        table.add_column(col)
    for i in sorted(set(refused) | ({executed} if executed is not None else set())):
        verdict = "[green]feasible: executing[/green]" if i == executed else escape(refused[i])
        table.add_row(str(i), f"{grasps[i, 0]:.3f}", f"{grasps[i, 1] * 1000:.0f} mm", verdict)
    return table


def main(config: ExecuteCLIConfig) -> int:
    driver_cfg = config.driver
    driver_cfg.robot_ip = config.robot_ip or driver_cfg.robot_ip
    driver_cfg.dry_run = config.dry_run or driver_cfg.dry_run
    driver_cfg.robot = config.planner.robot  # one robot description for planning and driving
    driver_cfg.limits.workspace = config.planner.workspace  # and one workspace box: what is planned is executable
    if config.q_start is not None:
        driver_cfg.dry_run_q = tuple(config.q_start)
    try:
        grasps = load_grasp_rows(config.grasps)
        scene = load_points(config.scene_points) if config.scene_points is not None else None
        obj = load_points(config.object_points) if config.object_points is not None else None
        if not driver_cfg.dry_run and not driver_cfg.robot_ip:
            raise ValueError("--robot-ip is required (or use --dry-run)")
        with driver_cfg.setup() as driver:
            q_start = driver.current_q()
            planner = config.planner.setup(scene)
            def announce(index: int, refused: Dict[int, str]) -> None:
                CONSOLE.print(refusals_table(grasps, refused, index))
                CONSOLE.print(f"executing grasp {index}")

            done = select_and_execute(grasps, planner, q_start, _DriverExecutor(driver), object_points=obj,
                                      max_tries=config.max_tries, announce=announce)
            if done.executed_index is None:
                CONSOLE.print(refusals_table(grasps, done.refused, None))
                CONSOLE.print(f"[bold red]no feasible grasp[/bold red] among the {len(done.refused)} tried")
                return EXIT_FAILURE
            report = done.outcome
    except (ValueError, LimitViolation) as err:
        CONSOLE.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT
    except (RobotStoppedError, MotionFailed, RuntimeError, TimeoutError, ConnectionError) as err:
        CONSOLE.print(f"[bold red]robot error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_FAILURE
    held = "" if report.holding is None else (" — holding an object" if report.holding else " — [yellow]gripper closed on nothing[/yellow]")
    CONSOLE.print(f"[bold green]done[/bold green]{' (dry run)' if report.dry_run else ''}: {' -> '.join(report.steps)}{held}")
    return 0


def entrypoint() -> None:
    exit_with(lambda: main(tyro.cli(ExecuteCLIConfig, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
