"""The grasp protocol (paper, appendix "Motion Planning"), defined once for planners, executors and proposals.

The arm opens the gripper at a pre-grasp pose ``pre_grasp_distance`` back along the approach, moves straight
in to the grasp, closes, and lifts ``lift_height`` straight up in world z. Grasp proposals keep the gripper's
sweep from the pre-grasp pose ``gripper_clearance`` clear of the scene, the motion planner checks the same
path and clearance for the arm, and the simulated and real executors move along it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["GraspProtocol", "DEFAULT_PROTOCOL"]


@dataclass(frozen=True)
class GraspProtocol:
    pre_grasp_distance: float = 0.05
    """Pre-grasp = the grasp moved back along its approach by this much (paper: 5 cm)."""
    lift_height: float = 0.10
    """Post-grasp = the grasp moved up world z by this much (paper: 10 cm)."""
    gripper_clearance: float = 0.003
    """The gripper's boxes keep this far from every point of the scene cloud that is not being grasped: what the
    proposals promise and the motion planner checks."""


DEFAULT_PROTOCOL = GraspProtocol()
