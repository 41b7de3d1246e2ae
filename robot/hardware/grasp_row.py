"""The grasp row the robot accepts: graspnetAPI's (N, 17) layout, parsed, validated, saved and loaded -- the one
definition every stage (proposals, ranking, viewer, motion planning, executors, benchmark) uses.

One row is ``[score, width, height, depth, R (9, row-major), t (3), object_id]`` (graspnetAPI's
``Grasp``/``GraspGroup`` arrays), so a ``GraspGroup(array)`` reads our grasps unchanged and every stage shares
one plain array instead of a class hierarchy. Rotation columns: x = approach (from the palm towards the object),
y = jaw closing axis, z = finger height; ``t`` = grasp centre (the midpoint of the contacts), ``width`` the
opening across the contacts, ``depth`` how far the fingertips reach beyond ``t``. The gripper's own shape (pads,
palm, what the grasp volume is) is :class:`robot.hardware.gripper.ParallelGripper`'s.

:meth:`GraspRow.from_array` / :func:`check_grasp_rows` are the validators of what an executor is handed (finite,
a rotation, non-negative sizes); :func:`check_grasps` only checks an array's shape and finiteness, for the
pipeline's own arrays. Files: :func:`save_grasps` writes ``grasps.npy`` and, beside it, ``grasps.json`` (the
caller's metadata: query, score parts, provenance, plus the layout), both first to temporary names in the same
folder and only then renamed, so an error never leaves a partial file behind.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
from jaxtyping import Float

from robot.hardware.transforms import orthonormalize

__all__ = [
    "COLUMNS",
    "GRASP_ROW_LENGTH",
    "GraspRow",
    "ROTATION_TOLERANCE",
    "check_grasp_rows",
    "load_grasp_rows",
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


GRASP_ROW_LENGTH = GRASP_ARRAY_LEN
ROTATION_TOLERANCE = 1e-3
"""Largest deviation of a grasp row's rotation from an orthonormal, right-handed matrix (``|R^T R - I|``
and ``|det R - 1|``) that is taken for float round-off (float32 files) and removed; anything larger is
not a rotation and the row is refused."""


@dataclass(frozen=True)
class GraspRow:
    """One row of the (N, 17) graspnetAPI layout, parsed and validated.

    :meth:`from_array` is the one validator every executor uses (the MuJoCo executor, the motion planner,
    ``lerftogo-execute`` and ``lerftogo-sim-execute``): 17 finite values, a rotation within
    :data:`ROTATION_TOLERANCE` of orthonormal (then orthonormalised), non-negative width, height and depth.
    """

    score: float
    width: float
    height: float
    depth: float
    rotation: Float[np.ndarray, "3 3"]
    """Columns: approach, jaw closing axis, finger height."""
    center: Float[np.ndarray, "3"]
    object_id: int

    @classmethod
    def from_array(cls, row: Float[np.ndarray, "17"]) -> "GraspRow":
        """Parse one row; ValueError with one sentence saying what is wrong with it."""
        row = np.asarray(row, dtype=float).reshape(-1)
        if row.shape != (GRASP_ROW_LENGTH,):
            raise ValueError(f"a grasp row has 17 values [score, width, height, depth, R(9), t(3), object_id], got {row.size}")
        if not np.all(np.isfinite(row)):
            raise ValueError("the grasp row has NaN or infinite values")
        rot = row[4:13].reshape(3, 3)
        drift = max(float(np.abs(rot.T @ rot - np.eye(3)).max()), abs(float(np.linalg.det(rot)) - 1.0))
        if drift > ROTATION_TOLERANCE:
            raise ValueError(f"the grasp rotation (values 4..12) is not a rotation matrix (off orthonormal by {drift:.3g})")
        if min(row[1], row[2], row[3]) < 0:
            raise ValueError("the grasp's width, height and depth (values 1..3) must not be negative")
        return cls(float(row[0]), float(row[1]), float(row[2]), float(row[3]), orthonormalize(rot), row[13:16].copy(),
                   int(row[16]))

    @property
    def approach(self) -> Float[np.ndarray, "3"]:
        return self.rotation[:, 0]

    @property
    def pose(self) -> Float[np.ndarray, "4 4"]:
        """World -> grasp frame."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation, self.center
        return T

    def to_array(self) -> Float[np.ndarray, "17"]:
        return np.concatenate([[self.score, self.width, self.height, self.depth], self.rotation.reshape(-1), self.center,
                               [self.object_id]])


def check_grasp_rows(grasps: np.ndarray, source: str = "grasps") -> Float[np.ndarray, "N 17"]:
    """A best-first (N, 17) grasp array as float64, every row passed through :meth:`GraspRow.from_array`;
    ValueError naming ``source`` and the first bad row otherwise. A single (17,) row is one grasp."""
    g = np.asarray(grasps)
    if g.dtype.kind not in "fiu":
        raise ValueError(f"{source} must hold numbers, got an array of {g.dtype}")
    g = g.astype(np.float64)
    if g.ndim == 1 and g.size == GRASP_ROW_LENGTH:
        g = g[None]
    if g.ndim != 2 or g.shape[1] != GRASP_ROW_LENGTH or len(g) == 0:
        raise ValueError(f"{source} must hold an (N, {GRASP_ROW_LENGTH}) grasp array, got shape {g.shape}")
    for i, row in enumerate(g):
        try:
            GraspRow.from_array(row)
        except ValueError as err:
            raise ValueError(f"{source}: grasp {i}: {err}") from None
    return g


def load_grasp_rows(path: "str | Path") -> Float[np.ndarray, "N 17"]:
    """The validated grasps of a ``.npy`` file (:func:`check_grasp_rows`); every error names the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"grasp file {path} does not exist" + (" (it is a directory)" if path.is_dir() else ""))
    try:
        grasps = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path} is not a readable .npy array ({err})") from None
    return check_grasp_rows(grasps, source=str(path))
