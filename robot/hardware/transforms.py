"""Rigid transforms, rotations and camera axis conventions (metres, radians, 4x4 homogeneous matrices): the one
place they are written.

Camera poses are camera-to-world matrices named by their axes: OpenCV (x right, y down, z forward: hand-eye
calibration, our renderers, every grasping-stage camera) and OpenGL (x right, y up, z back: nerfstudio's
``transforms.json`` and its ``Cameras``). One flip of the y and z columns turns either into the other."""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np
from jaxtyping import Float

__all__ = ["OPENCV_TO_OPENGL", "look_at_opencv", "opencv_to_opengl", "opengl_to_opencv", "orthonormalize", "rigid_inverse",
           "rot_z", "rotation_about", "translation"]

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Flips the y and z axes: OpenCV camera <-> OpenGL/nerfstudio camera (its own inverse)."""


def opencv_to_opengl(c2w_opencv: Float[np.ndarray, "*batch 4 4"]) -> Float[np.ndarray, "*batch 4 4"]:
    """Camera-to-world in OpenCV axes -> the same camera in OpenGL (nerfstudio) axes. Also takes 3x3 rotations."""
    c2w = np.asarray(c2w_opencv, dtype=np.float64)
    return c2w @ OPENCV_TO_OPENGL[: c2w.shape[-1], : c2w.shape[-1]]


def opengl_to_opencv(c2w_opengl: Float[np.ndarray, "*batch 4 4"]) -> Float[np.ndarray, "*batch 4 4"]:
    """Camera-to-world in OpenGL axes -> OpenCV axes (the same flip)."""
    return opencv_to_opengl(c2w_opengl)


def look_at_opencv(eye: Float[np.ndarray, "3"], target: Float[np.ndarray, "3"],
                   up: Tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0)) -> Float[np.ndarray, "4 4"]:
    """Camera-to-world pose (OpenCV axes) of a camera at ``eye`` looking at ``target`` with no roll about ``up``.
    Looking along ``up`` (straight down at a table) leaves the roll free: the image's x is then taken across world
    y (or world x when looking along y), so a top-down view has a defined orientation instead of an error."""
    eye, target, up_v = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    norm = np.linalg.norm(z)
    if norm < 1e-12:
        raise ValueError("look-at needs a target away from the eye")
    z = z / norm
    x = np.cross(z, up_v)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def translation(xyz: Tuple[float, float, float] | np.ndarray) -> Float[np.ndarray, "4 4"]:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def rot_z(angle: float) -> Float[np.ndarray, "4 4"]:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rigid_inverse(T: Float[np.ndarray, "*batch 4 4"]) -> Float[np.ndarray, "*batch 4 4"]:
    """Inverse of rigid transforms (R^T, -R^T t): exact and far cheaper than a general inverse."""
    T = np.asarray(T, float)
    inv = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    inv[..., :3, :3] = Rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def orthonormalize(R: Float[np.ndarray, "3 3"]) -> Float[np.ndarray, "3 3"]:
    """Nearest rotation (grasp files are float32 and may drift from orthonormal)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, float))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def rotation_about(axis: Float[np.ndarray, "3"], angle: float) -> Float[np.ndarray, "3 3"]:
    """Rodrigues' rotation matrix about ``axis`` (any length) by ``angle``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
