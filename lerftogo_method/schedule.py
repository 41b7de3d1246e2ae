"""The paper's staged training schedule ("NeRF Regularization", appendix).

Camera poses from a moving arm are slightly off; regularizing depth before they settle oversmooths
geometry. So: no depth regularization for the first ``settle_steps`` steps, then the depth-ranking
weight ramps linearly from 0 to 1 over ``ramp_steps``. The language field starts once geometry has
settled (``language_start_step``), because distilling features into un-converged free-space density
gives it a poor start.

Ours adds a language-only tail (``geometry_steps``): the language field needs several times the steps the
geometry does (held-out layout, oracle features: 2 400 steps resolve 13 of 15 parts, 600 steps 6), and since
language never moves geometry, those steps can run on geometry frozen after ``geometry_steps`` (its ray samples
cached, :mod:`lerftogo_method.language_tail`), at about a third of a full step's cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class StagedScheduleConfig:
    settle_steps: int = 500
    """Steps with no depth regularization while camera poses settle."""
    ramp_steps: int = 1500
    """Steps over which the depth-ranking weight rises from 0 to 1."""
    language_start: Optional[int] = None
    """Step at which language supervision starts; None = when the poses have settled (``settle_steps``)."""
    geometry_steps: Optional[int] = None
    """Steps that train geometry; from this step on geometry is frozen and only the language field trains
    (None = geometry trains to the end, as in the paper)."""

    def __post_init__(self) -> None:
        if self.settle_steps < 0 or self.ramp_steps < 0:
            raise ValueError("settle_steps and ramp_steps must be non-negative")
        if self.geometry_steps is not None and self.geometry_steps < 1:
            raise ValueError(f"geometry_steps must be at least 1 (or None), not {self.geometry_steps}")

    def depth_weight(self, step: int) -> float:
        """Fraction of the full depth-ranking weight at ``step`` (0 before settling, linear ramp, then 1)."""
        if step < self.settle_steps:
            return 0.0
        if self.ramp_steps == 0:
            return 1.0
        return min(1.0, (step - self.settle_steps) / self.ramp_steps)

    @property
    def language_start_step(self) -> int:
        return self.settle_steps if self.language_start is None else self.language_start

    def language_active(self, step: int) -> bool:
        return step >= self.language_start_step

    def geometry_frozen(self, step: int) -> bool:
        """Whether ``step`` is in the language-only tail (geometry no longer trained)."""
        return self.geometry_steps is not None and step >= self.geometry_steps
