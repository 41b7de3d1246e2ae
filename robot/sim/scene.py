"""Tabletop scene files: a table and objects resting on it.

A scene file is JSON::

    {"name": "mugs", "description": "...",
     "table": {"size": [0.9, 0.7], "color": "#b08a5a"},
     "objects": [{"id": "blue_mug", "kind": "mug", "query": "blue mug", "color": "#2a4fd0",
                  "position": [0.05, -0.1], "yaw_deg": 30, "scale": 1.0}]}

World frame: metres, z up, origin at the centre of the table top (the top surface is z = 0), robot
base towards negative x. ``position`` is the object's footprint centre on the table, ``yaw_deg`` a
rotation about z, ``scale`` a uniform scale of the kind's real-world size, ``rest`` (optional) ``standing`` or
``lying`` on its side for the upright kinds that have both (bottles, a martini glass). Kinds are matched as
people write them (``"wire cutters"``, ``"Wire-Cutters"`` -> ``wire_cutters``). Colours are ``#rrggbb``
or ``[r, g, b]`` in [0, 1]. Each problem in a file raises one :class:`SceneError` naming the file,
the object and the field.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple, Union

import numpy as np

from robot.sim.objects import ObjectModel, build_object, known_kinds, rest_poses
from robot.sim.primitives import pose_from, rot_z

RGB = Tuple[float, float, float]

#: Objects closer than this in their footprints count as overlapping (metres).
FOOTPRINT_CLEARANCE = 0.002
_FOOTPRINT_CELL = 0.002


class SceneError(ValueError):
    """A scene file is malformed; the message says where and why."""


def parse_color(value: Any, where: str) -> RGB:
    if isinstance(value, str):
        s = value.strip().lstrip("#")
        if len(s) == 6:
            try:
                return tuple(int(s[i : i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]
            except ValueError:
                pass
        raise SceneError(f"{where}: colour {value!r} is not '#rrggbb' or [r, g, b]")
    if isinstance(value, (list, tuple)) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value):
        if all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in value):
            return tuple(float(v) for v in value)  # type: ignore[return-value]
    raise SceneError(f"{where}: colour {value!r} is not '#rrggbb' or [r, g, b] with values in [0, 1]")


def _number(value: Any, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(f"{where} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise SceneError(f"{where} must be positive, got {value!r}")
    return float(value)


def _pair(value: Any, where: str, positive: bool = False) -> Tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SceneError(f"{where} must be a list of two numbers, got {value!r}")
    return (_number(value[0], where, positive), _number(value[1], where, positive))


def normalize_kind(text: str) -> str:
    """An object kind as people write it -> its registered name: ``"Wire-Cutters"``, ``"wire cutters"`` ->
    ``"wire_cutters"`` (case, spaces, hyphens and underscores do not tell kinds apart)."""
    return re.sub(r"[\s_-]+", "_", text.strip().lower()).strip("_")


def _require(d: Dict[str, Any], key: str, where: str) -> Any:
    if not isinstance(d, dict):
        raise SceneError(f"{where} must be a JSON object")
    if key not in d:
        raise SceneError(f"{where} is missing the field {key!r}")
    return d[key]


@dataclass(frozen=True)
class TableSpec:
    size: Tuple[float, float] = (0.9, 0.7)
    color: RGB = (0.69, 0.54, 0.35)
    thickness: float = 0.03


@dataclass(frozen=True)
class SceneObject:
    id: str
    kind: str
    query: str
    color: RGB
    position: Tuple[float, float]
    yaw_deg: float = 0.0
    scale: float = 1.0
    rest: str = "standing"
    """``standing`` (the kind's built pose) or ``lying`` on its side, where the kind has it (:func:`rest_poses`)."""

    @property
    def pose(self) -> np.ndarray:
        """Object frame -> world frame."""
        return pose_from((self.position[0], self.position[1], 0.0), rot_z(math.radians(self.yaw_deg)))

    def model(self) -> ObjectModel:
        """The object's parts placed in the world frame."""
        return build_object(self.kind, self.scale, self.rest).transformed(self.pose)

    def to_dict(self) -> Dict[str, Any]:
        out = {
            "id": self.id, "kind": self.kind, "query": self.query, "color": list(self.color),
            "position": list(self.position), "yaw_deg": self.yaw_deg, "scale": self.scale,
        }
        if self.rest != "standing":
            out["rest"] = self.rest
        return out


@dataclass(frozen=True)
class Scene:
    name: str
    objects: Tuple[SceneObject, ...]
    table: TableSpec = field(default_factory=TableSpec)
    description: str = ""

    @cached_property
    def models(self) -> Dict[str, ObjectModel]:
        """World-frame object models by object id."""
        return {o.id: o.model() for o in self.objects}

    def object(self, object_id: str) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"scene {self.name!r} has no object {object_id!r}")

    def to_dict(self) -> Dict[str, Any]:
        return {
            "name": self.name, "description": self.description,
            "table": {"size": list(self.table.size), "color": list(self.table.color), "thickness": self.table.thickness},
            "objects": [o.to_dict() for o in self.objects],
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "scene") -> "Scene":
        if not isinstance(data, dict):
            raise SceneError(f"{source}: a scene must be a JSON object")
        name = _require(data, "name", source)
        if not isinstance(name, str) or not name:
            raise SceneError(f"{source}: 'name' must be a non-empty string")
        table_d = data.get("table", {})
        if not isinstance(table_d, dict):
            raise SceneError(f"{source}: 'table' must be a JSON object")
        table = TableSpec(
            size=_pair(table_d.get("size", TableSpec.size), f"{source}: table.size", positive=True),
            color=parse_color(table_d.get("color", "#b08a5a"), f"{source}: table.color"),
            thickness=_number(table_d.get("thickness", TableSpec.thickness), f"{source}: table.thickness", positive=True),
        )
        raw_objects = _require(data, "objects", source)
        if not isinstance(raw_objects, list) or not raw_objects:
            raise SceneError(f"{source}: 'objects' must be a non-empty list")
        kinds = set(known_kinds())
        objects: List[SceneObject] = []
        for i, od in enumerate(raw_objects):
            where = f"{source}: objects[{i}]"
            oid = _require(od, "id", where)
            if not isinstance(oid, str) or not oid:
                raise SceneError(f"{where}: 'id' must be a non-empty string")
            where = f"{source}: object {oid!r}"
            written = _require(od, "kind", where)
            kind = normalize_kind(written) if isinstance(written, str) else written
            if kind not in kinds:
                raise SceneError(f"{where}: unknown kind {written!r}; known kinds: {', '.join(sorted(kinds))}")
            query = _require(od, "query", where)
            if not isinstance(query, str) or not query.strip():
                raise SceneError(f"{where}: 'query' must be a non-empty string")
            rest = od.get("rest", "standing")
            if rest not in rest_poses(kind):
                raise SceneError(f"{where}: a {kind} cannot rest {rest!r}; it rests {' or '.join(rest_poses(kind))}")
            objects.append(
                SceneObject(
                    id=oid, kind=kind, query=query.strip(),
                    color=parse_color(_require(od, "color", where), f"{where}: color"),
                    position=_pair(_require(od, "position", where), f"{where}: position"),
                    yaw_deg=_number(od.get("yaw_deg", 0.0), f"{where}: yaw_deg"),
                    scale=_number(od.get("scale", 1.0), f"{where}: scale", positive=True),
                    rest=rest,
                )
            )
        ids = [o.id for o in objects]
        dupes = sorted({x for x in ids if ids.count(x) > 1})
        if dupes:
            raise SceneError(f"{source}: object ids must be unique; repeated: {', '.join(dupes)}")
        scene = cls(name=name, objects=tuple(objects), table=table, description=str(data.get("description", "")))
        _check_layout(scene, source)
        return scene


def _footprint_mask(model: ObjectModel, origin: np.ndarray, shape: Tuple[int, int]) -> np.ndarray:
    """Rasterise the xy convex hull of every primitive of ``model`` onto a grid."""
    mask = np.zeros(shape, dtype=bool)
    for part in model.parts:
        for prim in part.primitives:
            xy = prim.mesh(segments=16).vertices[:, :2]
            hull = _convex_hull_2d(xy)
            lo = np.floor((xy.min(0) - origin) / _FOOTPRINT_CELL).astype(int)
            hi = np.ceil((xy.max(0) - origin) / _FOOTPRINT_CELL).astype(int) + 1
            lo, hi = np.clip(lo, 0, shape), np.clip(hi, 0, shape)
            if np.any(hi <= lo):
                continue
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
            pts = origin + (np.stack([gx, gy], -1) + 0.5) * _FOOTPRINT_CELL
            mask[lo[0] : hi[0], lo[1] : hi[1]] |= _inside_convex(pts, hull)
    return mask


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain; counter-clockwise hull vertices."""
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) < 3:
        return pts
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: List[np.ndarray] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: List[np.ndarray] = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _inside_convex(points: np.ndarray, hull: np.ndarray, margin: float = 0.0) -> np.ndarray:
    if len(hull) < 3:
        return np.zeros(points.shape[:-1], dtype=bool)
    a, b = hull, np.roll(hull, -1, axis=0)
    edge = b - a
    rel = points[..., None, :] - a
    cross = edge[:, 0] * rel[..., 1] - edge[:, 1] * rel[..., 0]
    lengths = np.linalg.norm(edge, axis=1)
    return np.all(cross >= -margin * lengths, axis=-1)


def _check_layout(scene: Scene, source: str) -> None:
    hx, hy = scene.table.size[0] / 2, scene.table.size[1] / 2
    origin = np.array([-hx, -hy])
    shape = (int(math.ceil(2 * hx / _FOOTPRINT_CELL)), int(math.ceil(2 * hy / _FOOTPRINT_CELL)))
    dilate = int(math.ceil(FOOTPRINT_CLEARANCE / _FOOTPRINT_CELL))
    masks: Dict[str, np.ndarray] = {}
    for obj in scene.objects:
        model = scene.models[obj.id]
        lo, hi = model.bounds()
        if lo[0] < -hx or hi[0] > hx or lo[1] < -hy or hi[1] > hy:
            raise SceneError(
                f"{source}: object {obj.id!r} extends past the table edge "
                f"(its footprint spans x {lo[0]:.3f}..{hi[0]:.3f}, y {lo[1]:.3f}..{hi[1]:.3f} m; "
                f"the table spans ±{hx:.3f} x ±{hy:.3f} m)"
            )
        mask = _footprint_mask(model, origin, shape)
        if dilate:
            from scipy.ndimage import binary_dilation

            mask = binary_dilation(mask, iterations=dilate)
        for other_id, other in masks.items():
            overlap = np.count_nonzero(mask & other)
            if overlap:
                raise SceneError(
                    f"{source}: objects {other_id!r} and {obj.id!r} overlap on the table "
                    f"(~{overlap * _FOOTPRINT_CELL**2 * 1e4:.1f} cm² in common); move them apart"
                )
        masks[obj.id] = mask


# -- loading ---------------------------------------------------------------------------------


def shipped_scene_names() -> List[str]:
    folder = resources.files("robot.sim") / "scenes"
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def shipped_scene_path(name: str) -> Path:
    return Path(str(resources.files("robot.sim") / "scenes" / f"{name.lower()}.json"))


def load_scene(name_or_path: Union[str, Path]) -> Scene:
    """A shipped scene by name (``mugs``), a scene file, or a simulated capture's directory."""
    path = Path(name_or_path)
    if path.is_dir():
        candidate = path / "ground_truth" / "scene.json"
        if not candidate.exists():
            raise SceneError(f"{path} is a directory but not a simulated capture (no ground_truth/scene.json)")
        path = candidate
    elif not path.exists():
        shipped = shipped_scene_path(str(name_or_path))
        if shipped.exists() and "/" not in str(name_or_path):
            path = shipped
        else:
            raise SceneError(
                f"no scene {str(name_or_path)!r}: not a file, and not a shipped scene ({', '.join(shipped_scene_names())})"
            )
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SceneError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    return Scene.from_dict(data, source=str(path))


def scene_surface_points(scene: Scene, per_object: int = 1500, seed: int = 0) -> np.ndarray:
    """World-frame surface samples of every object (area-weighted, seeded): a clean stand-in for a perceived point
    cloud, for the motion planner when a scene is executed without one."""
    rng = np.random.default_rng(seed)
    return np.concatenate([m.mesh(16).area_weighted_samples(per_object, rng) for m in scene.models.values()])
