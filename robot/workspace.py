"""The world box the robot's TCP must stay in: one definition for the motion planner and the driver.

The driver refuses any command whose TCP leaves the box anywhere along its path; the planner must
therefore never call a grasp feasible whose path the driver would refuse, or a run stops at the first
such grasp instead of trying the next one. Both sample a joint-space move (a UR ``moveJ``, linear in
joint space) the same way, through :meth:`Workspace.joint_path_violation`, so they agree exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Float

from robot.kinematics import RobotSetup

__all__ = ["Workspace"]


@dataclass
class Workspace:
    """World-frame box (metres) for the TCP at every checked point of every motion."""

    lower: Tuple[float, float, float] = (-0.65, -0.65, -0.01)
    upper: Tuple[float, float, float] = (0.65, 0.65, 0.75)
    """Default: the table and the capture hemisphere, with the base at world (-0.55, 0, 0)."""
    joint_step: float = 0.02
    """Joint-space moves are checked every this many radians of the leading joint."""

    def violation(self, points: Float[np.ndarray, "N 3"], what: str) -> Optional[str]:
        """A sentence naming the first point outside the box, or None when all are inside."""
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        points = np.asarray(points, float).reshape(-1, 3)
        outside = np.flatnonzero(np.any((points < lo - 1e-9) | (points > hi + 1e-9), axis=1))
        if not len(outside):
            return None
        p = points[outside[0]]
        return (f"{what}: the TCP would leave the workspace box at ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m "
                f"(box {tuple(self.lower)} .. {tuple(self.upper)})")

    def joint_path_points(self, robot: RobotSetup, q0: Float[np.ndarray, "6"],
                          q1: Float[np.ndarray, "6"]) -> Float[np.ndarray, "K 3"]:
        """TCP positions along the joint-space straight line q0 -> q1, both ends included."""
        q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
        n = max(1, int(math.ceil(float(np.max(np.abs(q1 - q0))) / self.joint_step)))
        qs = q0[None] + np.linspace(0.0, 1.0, n + 1)[:, None] * (q1 - q0)[None]
        return robot.fk_tcp(qs)[:, :3, 3]

    def joint_path_violation(self, robot: RobotSetup, chain: Sequence[np.ndarray], what: str) -> Optional[str]:
        """The first box violation along the joint-space path through ``chain`` (q_0 -> q_1 -> ...), or None."""
        for i in range(len(chain) - 1):
            reason = self.violation(self.joint_path_points(robot, chain[i], chain[i + 1]), f"{what} segment {i}")
            if reason:
                return reason
        return None
