"""Where the arm stands on the table (world frame, metres): the one place its base pose is set.

The grasp-proposal stage reads it to prefer approach directions the arm can reach (a UR5 cannot come at an
object from the far side of the table); :class:`robot.kinematics.RobotSetup` builds its base transform from it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np
from jaxtyping import Float

__all__ = ["ArmMount", "DEFAULT_MOUNT"]


@dataclass(frozen=True)
class ArmMount:
    """A UR5 base plate on the table top, 55 cm behind the workspace centre (world -x), axes aligned."""

    base_position: Tuple[float, float, float] = (-0.55, 0.0, 0.0)
    """Base origin in the world; z = 0 is the table top."""
    base_yaw_deg: float = 0.0
    """Rotation of the base about world z."""
    shoulder_height: float = 0.089159
    """Height of the shoulder joint above the base (the UR5's first DH offset)."""
    reach: float = 0.85
    """Nominal reach of the arm from the shoulder to the flange (UR5: 850 mm)."""

    @property
    def shoulder(self) -> Float[np.ndarray, "3"]:
        return np.asarray(self.base_position, dtype=np.float64) + np.array([0.0, 0.0, self.shoulder_height])


DEFAULT_MOUNT = ArmMount()
