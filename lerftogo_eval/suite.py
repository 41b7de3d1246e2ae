"""Benchmark suites: which simulated scenes to capture and which ``object; part`` queries to judge on them.

A suite is a JSON file::

    {"name": "smoke", "scenes": ["mugs", "my_scene.json"],
     "queries": [{"scene": "mugs", "object": "blue mug", "part": "handle",
                  "expect_object": "blue_mug", "expect_part": "handle", "task": "grab the blue mug"}]}

``scenes`` are shipped scene names or scene JSON files (relative to the suite file); a query's ``scene`` is
the scene's ``name``. ``expect_object`` is an object id of that scene and ``expect_part`` a part of that
object's kind in :mod:`robot.sim.objects` (a canonical name or an alias; stored canonical). ``task`` is
the LLM variant's input. A query with a ``reason`` has no counterpart in our scenes: it is listed for
the record and never run. ``paper`` and ``note`` are free text.

Everything is validated when loading, so a typo fails before minutes of capture and training, with one
sentence naming the query.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from robot.sim.objects import build_object
from robot.sim.scene import Scene, SceneError, load_scene

__all__ = ["BenchQuery", "BenchSuite", "SuiteError", "load_suite", "shipped_suite_names"]

REQUIRED_KEYS = ("scene", "object", "part", "expect_object", "expect_part")
OPTIONAL_KEYS = ("task", "reason", "paper", "note")


class SuiteError(ValueError):
    """A suite file that cannot be run as written."""


@dataclass(frozen=True)
class BenchQuery:
    scene: str
    object: str
    part: str
    expect_object: Optional[str]
    """Object id the grasp must be on (None: not judged, e.g. a free demo query)."""
    expect_part: Optional[str]
    """Canonical part name of ``expect_object``'s kind."""
    task: Optional[str] = None
    reason: Optional[str] = None
    """Why the query is not run (no counterpart in our scenes); None for a runnable query."""
    paper: Optional[str] = None

    @property
    def phrase(self) -> str:
        return f"{self.object}; {self.part}"

    def to_dict(self) -> Dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class BenchSuite:
    name: str
    scenes: Dict[str, Scene]
    """By scene name, in the suite's order."""
    queries: List[BenchQuery]
    source: Optional[Path] = None
    description: str = ""
    notes: List[str] = field(default_factory=list)

    def runnable(self, scene: Optional[str] = None) -> List[BenchQuery]:
        return [q for q in self.queries if q.reason is None and (scene is None or q.scene == scene)]

    def skipped(self) -> List[BenchQuery]:
        return [q for q in self.queries if q.reason is not None]

    def select(self, scene_names: Optional[Sequence[str]]) -> "BenchSuite":
        """The suite restricted to ``scene_names`` (all scenes when None or empty)."""
        if not scene_names:
            return self
        unknown = [s for s in scene_names if s not in self.scenes]
        if unknown:
            raise SuiteError(f"suite {self.name!r} has no scene {unknown[0]!r}; its scenes are {', '.join(self.scenes)}")
        keep = [s for s in self.scenes if s in scene_names]
        return replace(self, scenes={s: self.scenes[s] for s in keep}, queries=[q for q in self.queries if q.scene in keep])


SUITES_DIR = Path(__file__).resolve().parent / "suites"
"""The shipped suites (package data, beside this module)."""


def shipped_suite_names() -> List[str]:
    return sorted(p.stem for p in SUITES_DIR.glob("*.json"))


def _suite_path(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.is_file():
        return path
    if "/" not in name_or_path and not name_or_path.endswith(".json"):
        shipped = SUITES_DIR / f"{name_or_path}.json"
        if shipped.is_file():
            return shipped
    raise SuiteError(f"no suite {name_or_path!r}: not a file, and not a shipped suite ({', '.join(shipped_suite_names())})")


def _text(value: Any, where: str, key: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise SuiteError(f"{where}: {key!r} must be a non-empty string, got {value!r}")
    return value.strip()


def canonical_part(scene: Scene, object_id: str, part: str) -> str:
    """The canonical name of ``part`` (name or alias) on the scene object ``object_id``; raises KeyError."""
    obj = scene.object(object_id)
    return build_object(obj.kind, obj.scale).part(part).name


def _query(raw: Any, index: int, scenes: Dict[str, Scene], where: str) -> BenchQuery:
    here = f"{where}: query {index}"
    if not isinstance(raw, dict):
        raise SuiteError(f"{here} must be a JSON object, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise SuiteError(f"{here} has unknown key {unknown[0]!r} (allowed: {', '.join(REQUIRED_KEYS + OPTIONAL_KEYS)})")
    reason = raw.get("reason")
    needed = REQUIRED_KEYS[:3] if reason is not None else REQUIRED_KEYS
    missing = [k for k in needed if k not in raw]
    if missing:
        raise SuiteError(f"{here} lacks {missing[0]!r} (a runnable query needs {', '.join(REQUIRED_KEYS)})")
    scene_name = _text(raw["scene"], here, "scene")
    obj, part = _text(raw["object"], here, "object"), _text(raw["part"], here, "part")
    here = f"{where}: query {index} ({scene_name}: '{obj}; {part}')"
    if scene_name not in scenes:
        raise SuiteError(f"{here} names scene {scene_name!r}, which is not among the suite's scenes ({', '.join(scenes)})")
    optional = {k: _text(raw[k], here, k) for k in ("task", "paper") if raw.get(k) is not None}
    if reason is not None:
        return BenchQuery(scene_name, obj, part, raw.get("expect_object"), raw.get("expect_part"),
                          reason=_text(reason, here, "reason"), **optional)
    scene = scenes[scene_name]
    expect_object = _text(raw["expect_object"], here, "expect_object")
    try:
        scene.object(expect_object)
    except KeyError:
        raise SuiteError(f"{here} expects object {expect_object!r}, but scene {scene_name!r} has only "
                         f"{', '.join(o.id for o in scene.objects)}") from None
    expect_part = _text(raw["expect_part"], here, "expect_part")
    try:
        expect_part = canonical_part(scene, expect_object, expect_part)
    except KeyError:
        kind = scene.object(expect_object).kind
        raise SuiteError(f"{here} expects part {expect_part!r}, which a {kind} does not have "
                         f"({', '.join(build_object(kind).part_names)})") from None
    return BenchQuery(scene_name, obj, part, expect_object, expect_part, **optional)


def load_suite(name_or_path: str) -> BenchSuite:
    """A shipped suite by name (``paper``, ``smoke``) or a suite JSON file, validated."""
    path = _suite_path(str(name_or_path))
    where = f"suite {path.name}"
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SuiteError(f"{where} is not valid JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(data, dict):
        raise SuiteError(f"{where} must be a JSON object with 'scenes' and 'queries'")
    for key in ("scenes", "queries"):
        if not isinstance(data.get(key), list) or not data[key]:
            raise SuiteError(f"{where} needs a non-empty list {key!r}")
    scenes: Dict[str, Scene] = {}
    for entry in data["scenes"]:
        if not isinstance(entry, str) or not entry.strip():
            raise SuiteError(f"{where}: every scene must be a shipped scene name or a scene file, got {entry!r}")
        source = path.parent / entry if entry.endswith(".json") and not Path(entry).is_absolute() else entry
        try:
            scene = load_scene(source)
        except SceneError as err:
            raise SuiteError(f"{where}: {err}") from None
        if scene.name in scenes:
            raise SuiteError(f"{where} lists scene {scene.name!r} twice")
        scenes[scene.name] = scene
    queries = [_query(q, i, scenes, where) for i, q in enumerate(data["queries"])]
    empty = [s for s in scenes if not any(q.scene == s and q.reason is None for q in queries)]
    if empty:
        raise SuiteError(f"{where}: scene {empty[0]!r} has no runnable query")
    notes = data.get("notes", [])
    return BenchSuite(name=str(data.get("name") or path.stem), scenes=scenes, queries=queries, source=path,
                      description=str(data.get("description", "")), notes=list(notes) if isinstance(notes, list) else [str(notes)])
