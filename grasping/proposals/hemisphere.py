"""Virtual cameras on a hemisphere around the workspace, for grasp planners that see one view at a time.

The paper runs GraspNet "from a hemisphere of virtual cameras around the scene centre" and merges the
views' grasps by NMS: a learned planner is trained on single-view clouds, so the scene cloud is handed to
it as seen from each camera in turn. Camera poses are 4x4 camera-to-world matrices in the **OpenCV**
convention (x right, y down, z forward), what GraspNet expects of its input frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np
from jaxtyping import Bool, Float

from robot.hardware.grasp_row import check_grasps, empty_grasps
from robot.hardware.transforms import look_at_opencv
from grasping.proposals.nms import NMSConfig, grasp_nms

__all__ = ["HemisphereConfig", "ViewGraspPlanner", "hemisphere_poses", "plan_from_hemisphere", "to_camera_frame"]


@dataclass
class HemisphereConfig:
    """Where the virtual cameras of a view-based planner stand (metres, degrees)."""

    center: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Looked-at point: the workspace centre on the table (world)."""
    radius: float = 0.45
    """The capture's radius."""
    views: int = 6
    elevations_deg: Tuple[float, ...] = (30.0, 60.0)
    nms: NMSConfig = field(default_factory=NMSConfig)


@runtime_checkable
class ViewGraspPlanner(Protocol):
    def plan(
        self,
        points: Float[np.ndarray, "N 3"],
        normals: Optional[Float[np.ndarray, "N 3"]],
        colors: Optional[Float[np.ndarray, "N 3"]],
        camera_pose: Float[np.ndarray, "4 4"],
        object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    ) -> Float[np.ndarray, "G 17"]:
        """World-frame grasps (graspnetAPI rows, score = the planner's confidence) for a cloud seen from
        ``camera_pose``; ``object_mask`` optionally limits grasps to one object's points."""
        ...


def to_camera_frame(points: Float[np.ndarray, "N 3"], camera_pose: Float[np.ndarray, "4 4"]) -> Float[np.ndarray, "N 3"]:
    """World points in the frame of the camera whose camera-to-world matrix is ``camera_pose``."""
    T = np.asarray(camera_pose, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"camera_pose must be a 4x4 camera-to-world matrix, got shape {T.shape}")
    return (np.asarray(points, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]


def hemisphere_poses(
    center: Float[np.ndarray, "3"],
    radius: float,
    num_views: int = 6,
    elevations_deg: Sequence[float] = (30.0, 60.0),
    azimuth_offset_deg: float = 0.0,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> Float[np.ndarray, "V 4 4"]:
    """``num_views`` azimuths (evenly spaced, staggered between rings) at each elevation above the
    table plane, all looking at ``center`` from ``radius`` metres."""
    c = np.asarray(center, dtype=np.float64)
    up_v = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    e1 = np.cross(up_v, [1.0, 0, 0]) if abs(up_v[0]) < 0.9 else np.cross(up_v, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up_v, e1)
    poses = []
    for ring, elev in enumerate(elevations_deg):
        el = math.radians(elev)
        for k in range(num_views):
            az = math.radians(azimuth_offset_deg) + 2 * math.pi * (k + 0.5 * (ring % 2)) / num_views
            direction = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * up_v
            poses.append(look_at_opencv(c + radius * direction, c, up_v))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def plan_from_hemisphere(
    planner: ViewGraspPlanner,
    points: Float[np.ndarray, "N 3"],
    normals: Optional[Float[np.ndarray, "N 3"]],
    colors: Optional[Float[np.ndarray, "N 3"]],
    center: Float[np.ndarray, "3"],
    radius: float = 0.45,
    num_views: int = 6,
    elevations: Sequence[float] = (30.0, 60.0),
    nms: Optional[NMSConfig] = None,
    object_mask: Optional[Bool[np.ndarray, "N"]] = None,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> Float[np.ndarray, "G 17"]:
    """Plan from every virtual camera of :func:`hemisphere_poses` (elevations in degrees; the radius
    defaults to the capture's 0.45 m) and merge by NMS: world-frame grasps, best first."""
    per_view = [
        planner.plan(points, normals, colors, pose, object_mask=object_mask)
        for pose in hemisphere_poses(center, radius, num_views, elevations, up=up)
    ]
    merged = np.concatenate([empty_grasps()] + [check_grasps(g) for g in per_view])
    return grasp_nms(merged, nms)
