"""Surface normals of a rendered view, from its own depth (world points per pixel).

Why: normals estimated from a point cloud's neighbourhoods follow its noise, and a NeRF cloud is noisiest at
exactly the thin edges grasps need. A view's depth image is a height field seen from one camera, so the
cross product of its points' image-space differences is the surface normal there, whatever the cloud's
density. Pixels at a depth discontinuity (a neighbour much farther or nearer than the pixel spacing allows)
get no normal.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

from grasping.scene import SceneView

__all__ = ["view_normals"]


def view_normals(view: SceneView, max_slope: float = 4.0) -> tuple[Float[np.ndarray, "H W 3"], Bool[np.ndarray, "H W"]]:
    """Unit world-frame normals facing the camera, and where they are defined.

    A pixel's normal is the cross product of its horizontal and vertical central differences (one-sided at a
    border or an invalid neighbour). It is undefined where a neighbour lies more than ``max_slope`` times the
    pixel's footprint away in depth (an occlusion edge, not a surface).
    """
    p, valid = view.points.astype(np.float64), view.valid
    h, w = valid.shape
    cam = view.camera
    footprint = np.where(valid, view.depth, 0.0) / max(cam.fx, 1e-9)  # metres per pixel at each pixel's depth

    def diff(axis: int):
        fwd = np.zeros_like(p)
        bwd = np.zeros_like(p)
        ok_f = np.zeros(valid.shape, bool)
        ok_b = np.zeros(valid.shape, bool)
        sl = [slice(None)] * 2
        a, b = list(sl), list(sl)
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        d = p[tuple(a)] - p[tuple(b)]
        both = valid[tuple(a)] & valid[tuple(b)]
        step = np.linalg.norm(d, axis=-1)
        smooth = both & (step <= max_slope * np.maximum(footprint[tuple(b)], 1e-6) * 1.5 + 1e-9)
        fwd[tuple(b)], ok_f[tuple(b)] = d, smooth
        bwd[tuple(a)], ok_b[tuple(a)] = d, smooth
        out = np.where((ok_f & ok_b)[..., None], 0.5 * (fwd + bwd), np.where(ok_f[..., None], fwd, bwd))
        return out, ok_f | ok_b

    du, okx = diff(1)
    dv, oky = diff(0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ok = valid & okx & oky & (norm > 1e-12)
    n = n / np.maximum(norm, 1e-12)[..., None]
    to_cam = cam.position[None, None] - p
    n = np.where((np.einsum("hwc,hwc->hw", n, to_cam) < 0)[..., None], -n, n)
    return np.where(ok[..., None], n, 0.0), ok
