"""Scene files: every shipped scene loads; each kind of mistake gives one clear error."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from robot.sim.scene import SceneError, load_scene, shipped_scene_names

PAPER_SCENES = ["kitchen", "flowers", "mugs", "tools", "knives", "martinis", "fragile", "cords", "messy", "pasta",
                "cleaning", "bottles", "electronics"]


def test_all_paper_scenes_are_shipped_and_load():
    assert set(PAPER_SCENES) <= set(shipped_scene_names())
    for name in PAPER_SCENES:
        scene = load_scene(name)
        assert scene.name == name and scene.objects


def _valid() -> dict:
    return {"name": "t", "table": {"size": [0.8, 0.6], "color": "#aa8855"},
            "objects": [{"id": "a", "kind": "mug", "query": "blue mug", "color": "#2040c0", "position": [0.1, 0.0], "yaw_deg": 0, "scale": 1.0},
                        {"id": "b", "kind": "mug", "query": "red mug", "color": [0.8, 0.1, 0.1], "position": [-0.1, 0.0], "yaw_deg": 90, "scale": 1.0}]}


def _load(tmp_path: Path, data):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return load_scene(path)


def test_valid_scene_loads(tmp_path: Path):
    scene = _load(tmp_path, _valid())
    assert scene.name == "t"
    assert [(o.id, o.kind, o.query) for o in scene.objects] == [("a", "mug", "blue mug"), ("b", "mug", "red mug")]
    a, b = scene.objects
    assert tuple(a.position) == (0.1, 0.0) and b.yaw_deg == 90
    assert set(scene.models) == {"a", "b"}


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["objects"][0].update(kind="toaster"), "unknown kind 'toaster'"),
        (lambda d: d["objects"][1].pop("position"), "object 'b' is missing the field 'position'"),
        (lambda d: d["objects"][1].update(position=[0.12, 0.01]), "objects 'a' and 'b' overlap"),
        (lambda d: d["objects"][0].update(scale=math.nan), "object 'a': scale must be a finite number"),
        (lambda d: d["objects"][1].update(position=[0.39, 0.0]), "extends past the table edge"),
        (lambda d: d["objects"][1].update(id="a"), "repeated: a"),
        (lambda d: d["objects"][0].update(color="blue"), "colour 'blue'"),
        (lambda d: d.pop("objects"), "missing the field 'objects'"),
    ],
)
def test_bad_scene_gives_one_clear_error(tmp_path: Path, mutate, message):
    data = _valid()
    mutate(data)
    with pytest.raises(SceneError, match=message.replace("(", r"\(").replace("[", r"\[")) as info:
        _load(tmp_path, data)
    assert "\n" not in str(info.value)


def test_nan_literal_and_bad_json(tmp_path: Path):
    text = json.dumps(_valid()).replace('"yaw_deg": 0', '"yaw_deg": NaN')
    with pytest.raises(SceneError, match="yaw_deg must be a finite number"):
        _load(tmp_path, text)
    with pytest.raises(SceneError, match="not valid JSON"):
        _load(tmp_path, "{")
    with pytest.raises(SceneError, match="no scene"):
        load_scene("definitely-not-a-scene")


@pytest.mark.parametrize("written", ["wire cutters", "Wire-Cutters", " WIRE_cutters ", "wire  -  cutters"])
def test_kinds_are_normalised_as_people_write_them(tmp_path: Path, written: str):
    data = _valid()
    data["objects"][0].update(kind=written, position=[0.2, 0.0])
    scene = _load(tmp_path, data)
    assert scene.objects[0].kind == "wire_cutters"
    assert scene.to_dict()["objects"][0]["kind"] == "wire_cutters"  # written back canonical (ground truth, manifests)


def test_unknown_kind_is_reported_as_written(tmp_path: Path):
    data = _valid()
    data["objects"][0].update(kind="Wire Strippers")
    with pytest.raises(SceneError, match="unknown kind 'Wire Strippers'"):
        _load(tmp_path, data)
