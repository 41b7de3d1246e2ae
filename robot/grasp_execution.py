"""The one execution path every executor shares: select -> plan -> execute -> outcome.

Grasps arrive ranked best first. The arm's motion planner (:class:`robot.motion_planning.MotionPlanner`) picks the
first it can execute from the start configuration (pre-grasp, grasp, lift and the transit, checked against the
scene); the executor may still refuse it for a reason of its own (the simulator's table check), and then the next
feasible one is taken. An executed grasp that did not succeed can be followed by the next one, up to
``max_attempts``. ``lerftogo-sim-execute`` (MuJoCo), ``lerftogo-execute`` (a UR5 through ur_rtde) and the
benchmark all run this loop; only the executor differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Protocol, Tuple, runtime_checkable

import numpy as np
from jaxtyping import Float

from robot.motion_planning import GraspPlan, MotionPlanner

__all__ = ["ExecutionRecord", "GraspExecutor", "select_and_execute"]


@runtime_checkable
class GraspExecutor(Protocol):
    def refuse(self, grasp: Float[np.ndarray, "17"]) -> Optional[str]:
        """Why this executor cannot attempt a planned grasp (one sentence), or None."""
        ...

    def execute(self, grasp: Float[np.ndarray, "17"], plan: GraspPlan) -> Any:
        """Carry the grasp out along ``plan`` and return what happened."""
        ...


@dataclass
class ExecutionRecord:
    attempts: List[Tuple[int, Any]] = field(default_factory=list)
    """(grasp index, outcome) of every executed grasp, in order."""
    refused: Dict[int, str] = field(default_factory=dict)
    """Why each grasp tried and not executed was refused (planner or executor), by index."""
    plans: Dict[int, GraspPlan] = field(default_factory=dict)
    """The plan of every executed grasp, by index."""

    @property
    def executed_index(self) -> Optional[int]:
        return self.attempts[-1][0] if self.attempts else None

    @property
    def outcome(self) -> Any:
        return self.attempts[-1][1] if self.attempts else None


def select_and_execute(grasps: Float[np.ndarray, "N 17"], motion: MotionPlanner, q_start: Float[np.ndarray, "6"],
                       executor: GraspExecutor, object_points: Optional[Float[np.ndarray, "M 3"]] = None,
                       max_attempts: int = 1, succeeded: Callable[[Any], bool] = lambda outcome: True,
                       max_tries: Optional[int] = None,
                       announce: Optional[Callable[[int, Dict[int, str]], None]] = None) -> ExecutionRecord:
    """Execute the best feasible grasps of a ranked array until one ``succeeded`` or ``max_attempts`` were made.

    ``max_tries`` bounds how many grasps are planned at all (None: every one); ``announce(index, refused)`` is called
    just before a grasp is executed, with the refusals so far (a CLI prints them before the robot moves)."""
    if max_attempts < 1:
        raise ValueError("max_attempts must be at least 1")
    grasps = np.asarray(grasps, dtype=np.float64)
    limit = len(grasps) if max_tries is None else min(len(grasps), max_tries)
    record = ExecutionRecord()
    start = 0
    while len(record.attempts) < max_attempts and start < limit:
        idx, plans = motion.select_grasp(grasps[start:limit], q_start, object_points=object_points)
        for k, p in enumerate(plans):
            if not p.feasible:
                record.refused[start + k] = p.reason
        if idx is None:
            break
        idx += start
        why = executor.refuse(grasps[idx])
        if why is not None:
            record.refused[idx] = why
        else:
            if announce is not None:
                announce(idx, dict(record.refused))
            outcome = executor.execute(grasps[idx], plans[idx - start])
            record.attempts.append((idx, outcome))
            record.plans[idx] = plans[idx - start]
            if succeeded(outcome):
                break
        start = idx + 1
    return record
