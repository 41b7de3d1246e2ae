"""Grasps as (N, 17) arrays in graspnetAPI's row layout, and their files on disk.

One row is ``[score, width, height, depth, R (9, row-major), t (3), object_id]`` (graspnetAPI's
``Grasp``/``GraspGroup`` arrays), so a ``GraspGroup(array)`` reads our grasps unchanged and every stage
(ranking, viewer, robot) shares one plain array instead of a class hierarchy.

Gripper frame (graspnetAPI's, metres): rotation columns x = approach (from the palm towards the object),
y = jaw closing axis, z = finger height; ``t`` = grasp centre (the midpoint of the contacts), ``width`` the
opening across the contacts, ``depth`` how far the fingertips reach beyond ``t``. The gripper's own shape
(pads, palm, what the grasp volume is) is :class:`robot.hardware.gripper.ParallelGripper`'s.

Files: ``save_grasps`` writes ``grasps.npy`` and, beside it, ``grasps.json`` (the caller's metadata:
query, score parts, provenance, plus the layout). Both files are first written completely to temporary
names in the same folder and only then renamed over the targets, so an error (bad array, metadata that
is not JSON, a full disk) never leaves a partial file behind, and temporaries are removed.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
from jaxtyping import Float

__all__ = [
    "COLUMNS",
    "DEPTH",
    "GRASP_ARRAY_LEN",
    "HEIGHT",
    "OBJECT_ID",
    "ROTATION",
    "SCORE",
    "TRANSLATION",
    "WIDTH",
    "approaches",
    "check_grasps",
    "closing_axes",
    "depths",
    "empty_grasps",
    "grasp_poses",
    "heights",
    "load_grasps",
    "make_grasps",
    "object_ids",
    "rotation_about",
    "rotations",
    "save_grasps",
    "scores",
    "transform_grasps",
    "translations",
    "widths",
    "with_scores",
]

GRASP_ARRAY_LEN = 17
SCORE, WIDTH, HEIGHT, DEPTH = 0, 1, 2, 3
ROTATION = slice(4, 13)
TRANSLATION = slice(13, 16)
OBJECT_ID = 16
#: Column names, in order (written into ``grasps.json``).
COLUMNS = (
    ["score", "width", "height", "depth"]
    + [f"R{i}{j}" for i in range(3) for j in range(3)]
    + ["tx", "ty", "tz", "object_id"]
)

GraspArray = Float[np.ndarray, "N 17"]


def empty_grasps() -> GraspArray:
    return np.zeros((0, GRASP_ARRAY_LEN), dtype=np.float64)


def make_grasps(
    scores: Union[float, Float[np.ndarray, "N"]],
    widths: Union[float, Float[np.ndarray, "N"]],
    heights: Union[float, Float[np.ndarray, "N"]],
    depths: Union[float, Float[np.ndarray, "N"]],
    rotations: Float[np.ndarray, "N 3 3"],
    translations: Float[np.ndarray, "N 3"],
    object_ids: Union[int, float, Float[np.ndarray, "N"]] = -1,
) -> GraspArray:
    """Assemble rows; scalars broadcast over the N grasps given by ``rotations``."""
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    n = rotations.shape[0]
    translations = np.asarray(translations, dtype=np.float64).reshape(n, 3)
    out = np.empty((n, GRASP_ARRAY_LEN), dtype=np.float64)
    for col, value in ((SCORE, scores), (WIDTH, widths), (HEIGHT, heights), (DEPTH, depths), (OBJECT_ID, object_ids)):
        out[:, col] = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,))
    out[:, ROTATION] = rotations.reshape(n, 9)  # row-major, as graspnetAPI's reshape((3, 3))
    out[:, TRANSLATION] = translations
    return out


def check_grasps(grasps: np.ndarray) -> GraspArray:
    """The array as float64 (N, 17), or ValueError saying what is wrong."""
    g = np.asarray(grasps)
    if g.ndim != 2 or g.shape[1] != GRASP_ARRAY_LEN:
        raise ValueError(f"grasps must have shape (N, {GRASP_ARRAY_LEN}), got {g.shape}")
    g = g.astype(np.float64, copy=False)
    if not np.all(np.isfinite(g)):
        raise ValueError("grasps contain NaN or infinite values")
    return g


def scores(g: GraspArray) -> Float[np.ndarray, "N"]:
    return g[:, SCORE]


def widths(g: GraspArray) -> Float[np.ndarray, "N"]:
    return g[:, WIDTH]


def heights(g: GraspArray) -> Float[np.ndarray, "N"]:
    return g[:, HEIGHT]


def depths(g: GraspArray) -> Float[np.ndarray, "N"]:
    return g[:, DEPTH]


def rotations(g: GraspArray) -> Float[np.ndarray, "N 3 3"]:
    return g[:, ROTATION].reshape(-1, 3, 3)


def translations(g: GraspArray) -> Float[np.ndarray, "N 3"]:
    return g[:, TRANSLATION]


def object_ids(g: GraspArray) -> Float[np.ndarray, "N"]:
    return g[:, OBJECT_ID]


def approaches(g: GraspArray) -> Float[np.ndarray, "N 3"]:
    """Rotation column x: from the palm towards the object."""
    return rotations(g)[:, :, 0]


def closing_axes(g: GraspArray) -> Float[np.ndarray, "N 3"]:
    """Rotation column y: the line the jaws close along."""
    return rotations(g)[:, :, 1]


def with_scores(g: GraspArray, new_scores: Float[np.ndarray, "N"]) -> GraspArray:
    out = np.array(g, dtype=np.float64, copy=True)
    out[:, SCORE] = new_scores
    return out


def grasp_poses(g: GraspArray) -> Float[np.ndarray, "N 4 4"]:
    """Gripper-to-world 4x4 poses."""
    n = g.shape[0]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rotations(g)
    T[:, :3, 3] = translations(g)
    return T


def transform_grasps(g: GraspArray, transform: Float[np.ndarray, "4 4"]) -> GraspArray:
    """Grasps expressed in another frame: ``transform`` maps the current frame into the new one."""
    T = np.asarray(transform, dtype=np.float64)
    out = np.array(g, dtype=np.float64, copy=True)
    out[:, ROTATION] = np.einsum("ij,njk->nik", T[:3, :3], rotations(g)).reshape(-1, 9)
    out[:, TRANSLATION] = translations(g) @ T[:3, :3].T + T[:3, 3]
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON serialisable")


def _paths(path: Union[str, Path]) -> Tuple[Path, Path]:
    """``x.npy`` -> (x.npy, x.json); a folder -> (folder/grasps.npy, folder/grasps.json)."""
    path = Path(path)
    npy = path if path.suffix == ".npy" else path / "grasps.npy"
    return npy, npy.with_suffix(".json")


def _write_temp(folder: Path, stem: str, suffix: str, write) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=f"{suffix}.tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def save_grasps(path: Union[str, Path], grasps: GraspArray, meta: Optional[Dict[str, Any]] = None) -> Path:
    """Write ``grasps.npy`` + ``grasps.json``; returns the ``.npy`` path.

    ``path`` is the ``.npy`` file or a folder (then ``grasps.npy`` inside it). Everything that can fail
    (validation, JSON encoding, writing) happens before the renames, and temporaries are removed on error.
    """
    g = check_grasps(grasps)
    npy, js = _paths(path)
    doc = dict(meta or {})
    doc.setdefault("layout", "graspnetAPI")
    doc["columns"] = COLUMNS
    doc["num_grasps"] = int(g.shape[0])
    text = json.dumps(doc, indent=2, default=_json_default, allow_nan=False)  # raises before any write
    npy.parent.mkdir(parents=True, exist_ok=True)
    tmp_npy = _write_temp(npy.parent, npy.stem, ".npy", lambda f: np.save(f, g, allow_pickle=False))
    try:
        tmp_js = _write_temp(js.parent, js.stem, ".json", lambda f: f.write(text.encode("utf-8")))
    except BaseException:
        tmp_npy.unlink(missing_ok=True)
        raise
    try:
        os.replace(tmp_npy, npy)
        os.replace(tmp_js, js)
    except BaseException:
        tmp_npy.unlink(missing_ok=True)
        tmp_js.unlink(missing_ok=True)
        raise
    return npy


def load_grasps(path: Union[str, Path]) -> Tuple[GraspArray, Dict[str, Any]]:
    """Grasps and metadata (``{}`` if the JSON file is missing); ValueError naming the file otherwise."""
    npy, js = _paths(path)
    try:
        g = check_grasps(np.load(npy, allow_pickle=False))
    except (ValueError, OSError, EOFError) as err:  # unreadable, pickled, truncated, wrong shape
        raise ValueError(f"{npy}: not a grasp array ({err})") from None
    try:
        meta: Dict[str, Any] = json.loads(js.read_text()) if js.exists() else {}
    except (ValueError, OSError) as err:  # JSONDecodeError is a ValueError
        raise ValueError(f"{js} is not readable JSON ({err})") from None
    if meta.get("num_grasps", g.shape[0]) != g.shape[0]:
        raise ValueError(f"{js} describes {meta['num_grasps']} grasps but {npy} holds {g.shape[0]}")
    return g, meta


def rotation_about(axis: Float[np.ndarray, "3"], angle: float) -> Float[np.ndarray, "3 3"]:
    """Rodrigues' rotation matrix (a small helper the geometry modules and tests share)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
