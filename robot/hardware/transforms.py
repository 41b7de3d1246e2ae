"""Rigid transforms and rotations (metres, radians, 4x4 homogeneous matrices): the one place they are written."""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np
from jaxtyping import Float

__all__ = ["orthonormalize", "rigid_inverse", "rot_z", "rotation_about", "translation"]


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
