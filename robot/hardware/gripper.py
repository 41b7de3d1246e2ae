"""The robot's parallel-jaw gripper, described once: every stage that needs its shape reads it here.

The grasp-proposal sampler's collision test, the arm's motion planner, the MuJoCo gripper, the grasp
viewer's meshes, the ranking's grasp volume, the benchmark's figure and its judge all take their boxes from
:class:`ParallelGripper`, so a grasp the sampler thinks clear is clear for the planner and for the simulated
fingers too. A user with another gripper changes this one description (pure numpy: no simulator, no driver).

Frames (metres). The **fingertip frame** is fixed to the gripper: origin midway between the fingertips, x =
approach (from the palm towards the object), y = closing axis, z = finger width. The **grasp frame** of a
grasp row (graspnetAPI layout, :mod:`robot.hardware.grasp_row`) has the same axes with its origin at the grasp
centre ``t`` (the midpoint of the two contacts), and the row's ``depth`` is how far the fingertips reach
beyond it: grasp frame = fingertip frame shifted by ``-depth`` along x. Unlike graspnetAPI's drawing, whose
fingers grow with the depth, the fingers here have one length: a shallow grasp keeps the palm further
from the object (a stand-off), a deep one brings it closer.

Shape (Robotiq 2F-85-sized): two fingers, each a rigid link with a friction pad on the inner face at its
tip; a palm box behind the fingers; the body (coupling and housing) from the palm back to the arm's flange.
Every part is a box aligned with the fingertip frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np
from jaxtyping import Float

__all__ = ["GripperBox", "ParallelGripper", "DEFAULT_GRIPPER"]


@dataclass(frozen=True)
class GripperBox:
    """One box of the gripper, axis-aligned in the frame it was asked for."""

    name: str
    lo: Float[np.ndarray, "3"]
    hi: Float[np.ndarray, "3"]

    @property
    def center(self) -> Float[np.ndarray, "3"]:
        return 0.5 * (self.lo + self.hi)

    @property
    def half(self) -> Float[np.ndarray, "3"]:
        return 0.5 * (self.hi - self.lo)

    def shifted(self, dx: float) -> "GripperBox":
        """The box moved ``dx`` along the approach."""
        d = np.array([dx, 0.0, 0.0])
        return GripperBox(self.name, self.lo + d, self.hi + d)

    def extended_back(self, distance: float) -> "GripperBox":
        """The volume the box sweeps when it moves ``distance`` forward along the approach to where it is."""
        lo = self.lo.copy()
        lo[0] -= distance
        return GripperBox(self.name, lo, self.hi.copy())

    def corners(self) -> Float[np.ndarray, "8 3"]:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return self.center + signs * self.half


@dataclass(frozen=True)
class ParallelGripper:
    """A Robotiq 2F-85-sized parallel-jaw gripper (defaults), as boxes.

    The finger's ``pad_length`` is where contacts may be (the grasp centre must lie on the pads, so a row's
    depth is in ``[0, pad_length]``); behind the pad the link is ``pad_thickness`` further out, so only the
    pads touch what the fingers close on.
    """

    max_opening: float = 0.085
    """Largest distance between the pads' inner faces."""
    open_clearance: float = 0.01
    """The gripper opens this much wider than a grasp's width (total, both sides) before approaching."""
    finger_length: float = 0.06
    """From the palm's face to the fingertip, along the approach."""
    pad_length: float = 0.04
    """Length of the friction pad at the fingertip, along the approach."""
    finger_width: float = 0.022
    """Finger and pad extent along z (written as a grasp row's ``height``)."""
    finger_thickness: float = 0.008
    """Link plus pad, along the closing axis."""
    pad_thickness: float = 0.003
    palm_depth: float = 0.04
    """Palm box length along the approach, behind the fingers."""
    palm_half_width: float = 0.05
    """Half size of the palm along the closing axis (it holds the fingers' guides at full opening)."""
    palm_half_height: float = 0.035
    body_length: float = 0.075
    """From the palm's back to the arm's tool flange (housing and coupling)."""
    body_half_width: float = 0.04
    body_half_height: float = 0.04

    def __post_init__(self) -> None:
        if not 0 < self.pad_length <= self.finger_length:
            raise ValueError("the pad must be a positive part of the finger's length")
        if not 0 < self.pad_thickness < self.finger_thickness:
            raise ValueError("the pad must be thinner than the finger")
        if min(self.max_opening, self.finger_width, self.palm_depth, self.palm_half_width, self.palm_half_height,
               self.body_length, self.body_half_width, self.body_half_height) <= 0 or self.open_clearance < 0:
            raise ValueError("gripper sizes must be positive (open_clearance non-negative)")

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def flange_to_fingertips(self) -> float:
        """Distance from the arm's flange to the fingertips along the approach: the robot's TCP offset."""
        return self.finger_length + self.palm_depth + self.body_length

    @property
    def max_depth(self) -> float:
        """Deepest a grasp may be: the contacts still on the pads."""
        return self.pad_length

    def opening(self, width: float) -> float:
        """Distance between the pads while the gripper approaches a grasp of this width."""
        return float(self.openings(np.array([width]))[0])

    def openings(self, widths: Float[np.ndarray, "*N"]) -> Float[np.ndarray, "*N"]:
        """:meth:`opening` for many widths at once."""
        return np.minimum(self.max_opening, np.maximum(np.asarray(widths, dtype=np.float64), 0.0) + self.open_clearance)

    # -- boxes ---------------------------------------------------------------------------------
    def boxes(self, opening: float) -> List[GripperBox]:
        """Every part in the fingertip frame with the pads ``opening`` apart (left = -y, right = +y).

        The MuJoCo gripper is built from exactly these boxes (the fingers' boxes at their joints' positions).
        """
        q, pt, ft, L, pl = opening / 2, self.pad_thickness, self.finger_thickness, self.finger_length, self.pad_length
        hz = self.finger_width / 2
        out = []
        for side, s in (("left", -1.0), ("right", 1.0)):
            pad_y = sorted((s * q, s * (q + pt)))
            link_y = sorted((s * (q + pt), s * (q + ft)))
            out.append(GripperBox(f"{side} finger pad", np.array([-pl, pad_y[0], -hz]), np.array([0.0, pad_y[1], hz])))
            out.append(GripperBox(f"{side} finger", np.array([-L, link_y[0], -hz]), np.array([0.0, link_y[1], hz])))
        x_palm = -L - self.palm_depth
        out.append(GripperBox("palm", np.array([x_palm, -self.palm_half_width, -self.palm_half_height]),
                              np.array([-L, self.palm_half_width, self.palm_half_height])))
        out.append(GripperBox("body", np.array([x_palm - self.body_length, -self.body_half_width, -self.body_half_height]),
                              np.array([x_palm, self.body_half_width, self.body_half_height])))
        return out

    def grasp_boxes(self, width: float, depth: float) -> List[GripperBox]:
        """The open gripper's boxes in a grasp's frame (fingertips ``depth`` beyond the grasp centre)."""
        return [b.shifted(depth) for b in self.boxes(self.opening(width))]

    def jaw_box(self, width: float, depth: float) -> Tuple[Float[np.ndarray, "3"], Float[np.ndarray, "3"]]:
        """Lower and upper corners (grasp frame) of the space between the pads: what the closing fingers hold.

        This is the grasp volume the ranking scores (the paper's "points within the grasp volume") and the
        volume the benchmark's judge reads the grasped part from.
        """
        lo, hi = self.jaw_boxes(np.array([width]), np.array([depth]))
        return lo[0], hi[0]

    def jaw_boxes(self, widths: Float[np.ndarray, "N"], depths: Float[np.ndarray, "N"]
                  ) -> Tuple[Float[np.ndarray, "N 3"], Float[np.ndarray, "N 3"]]:
        """:meth:`jaw_box` for many grasps at once."""
        w, d = np.asarray(widths, dtype=np.float64) / 2, np.asarray(depths, dtype=np.float64)
        hz = np.full_like(d, self.finger_width / 2)
        return np.stack([d - self.pad_length, -w, -hz], axis=1), np.stack([d, w, hz], axis=1)

    def between_fingers(self, width: float, depth: float) -> Tuple[Float[np.ndarray, "3"], Float[np.ndarray, "3"]]:
        """Lower and upper corners (grasp frame) of all the space between the open fingers.

        What lies there at the grasp pose is what the gripper is closing on, not an obstacle (motion planning).
        """
        o, hz = self.opening(width) / 2, self.finger_width / 2
        return np.array([depth - self.finger_length, -o, -hz]), np.array([depth, o, hz])

    def closing_sweep(self, contact_width: float, width: float, depth: float) -> List[GripperBox]:
        """The two slabs (grasp frame) the pads sweep from the open width to contacts ``contact_width`` apart.

        A point there would be touched before the contacts; sampling uses it to keep only pairs that really are
        the first contacts.
        """
        lo_x, hz = depth - self.pad_length, self.finger_width / 2
        c, o = contact_width / 2, self.opening(width) / 2
        return [GripperBox("left sweep", np.array([lo_x, -o, -hz]), np.array([depth, -c, hz])),
                GripperBox("right sweep", np.array([lo_x, c, -hz]), np.array([depth, o, hz]))]


DEFAULT_GRIPPER = ParallelGripper()
"""The gripper every stage uses unless told otherwise."""
