"""The random scene generator: deterministic, non-overlapping, every kind reachable, a suite that loads."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerftogo_eval.scene_generator import COLOURS, SceneGeneratorConfig, generate, kind_phrase, main
from lerftogo_eval.suite import load_suite
from robot.sim.objects import build_object, known_kinds, rest_poses
from robot.sim.scene import load_scene


def test_same_seed_same_files_other_seed_other_files(tmp_path: Path):
    cfg = SceneGeneratorConfig(output=tmp_path / "a", seed=7, count=4)
    assert main(cfg) == 0
    assert main(SceneGeneratorConfig(output=tmp_path / "b", seed=7, count=4)) == 0
    assert main(SceneGeneratorConfig(output=tmp_path / "c", seed=8, count=4)) == 0
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "b").iterdir()) and "suite.json" in files and len(files) == 5
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "suite.json").read_bytes() != (tmp_path / "c" / "suite.json").read_bytes()


def test_layouts_are_valid_and_within_the_ranges(tmp_path: Path):
    cfg = SceneGeneratorConfig(output=tmp_path, seed=1, count=6)
    assert main(cfg) == 0
    suite = load_suite(str(tmp_path / "suite.json"))  # every scene validated: no overlap, on the table
    assert len(suite.scenes) == 6
    for name, scene in suite.scenes.items():
        reloaded = load_scene(tmp_path / f"{name}.json")
        assert cfg.min_objects <= len(reloaded.objects) <= cfg.max_objects
        phrases = [o.query for o in reloaded.objects]
        assert len(set(phrases)) == len(phrases)  # every object phrase names one object
        for o in reloaded.objects:
            assert cfg.min_scale <= o.scale <= cfg.max_scale
            assert abs(o.position[0]) <= cfg.layout_half_size and abs(o.position[1]) <= cfg.layout_half_size
            assert o.rest in rest_poses(o.kind)
            colour, kind_words = o.query.split(" ", 1)
            assert colour in COLOURS and kind_words == kind_phrase(o.kind)
            # one query per part, expecting that part of that object
            mine = [q for q in suite.queries if q.scene == name and q.expect_object == o.id]
            assert sorted(q.expect_part for q in mine) == sorted(build_object(o.kind).part_names)
            for q in mine:  # the phrase is the part's name or a synonym of it
                assert build_object(o.kind).part(q.part).name == q.expect_part


def test_many_scenes_cover_the_kinds_and_both_rest_poses():
    scenes, suite = generate(SceneGeneratorConfig(output=Path("unused"), seed=0, count=20))
    kinds = {o["kind"] for s in scenes for o in s["objects"]}
    assert len(kinds) >= 0.8 * len(known_kinds())
    lying = [o for s in scenes for o in s["objects"] if o.get("rest") == "lying"]
    assert lying and all("lying" in rest_poses(o["kind"]) for o in lying)
    assert len(suite["queries"]) == sum(len(build_object(o["kind"]).parts) for s in scenes for o in s["objects"])


def test_bad_arguments_are_one_sentence(tmp_path: Path, capsys):
    assert main(SceneGeneratorConfig(output=tmp_path, count=0)) == 2
    assert "--count must be positive" in capsys.readouterr().out
    (tmp_path / "file").write_text("x")
    assert main(SceneGeneratorConfig(output=tmp_path / "file", count=1)) == 2
