"""Random tabletop scenes and their suite: the held-out test anyone can run (``lerftogo-sim-scenes``).

The paper's 13 scenes are what the pipeline was developed on; a method that is good on them may still be tuned to
them. This writes ``count`` new layouts from a seed -- each 4-6 objects drawn from every shipped kind, with random
positions, yaws, colours, scales (0.85-1.15) and, for the upright kinds that also lie on their side, random rest
poses -- and a suite with one query per part of every object: the object phrase is the colour and the kind
("teal wine bottle"), the part its name or one of its common synonyms ("bottle neck", "plant stem").

The layout region is the part of the table the capture's hemisphere is centred on and the arm reaches (a square
``layout_half_size`` about the table centre); objects never overlap (the scene files' own footprint check) and
stay on the table. The same seed gives the same files.

    lerftogo-sim-scenes --seed 0 --count 20 --output scenes/random0
    lerftogo-bench --suite scenes/random0/suite.json --field oracle --output runs/random0
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import tyro
from rich.console import Console

from robot.files import write_atomic
from robot.cli_exit import exit_with
from robot.sim.objects import build_object, known_kinds, rest_poses
from robot.sim.scene import Scene, SceneError

__all__ = ["COLOURS", "SceneGeneratorConfig", "entrypoint", "generate", "kind_phrase", "main"]

CONSOLE = Console(width=120)

COLOURS: Dict[str, Tuple[float, float, float]] = {
    "red": (0.80, 0.10, 0.10), "orange": (0.95, 0.50, 0.10), "yellow": (0.95, 0.85, 0.15),
    "green": (0.15, 0.60, 0.20), "blue": (0.15, 0.30, 0.85), "purple": (0.50, 0.20, 0.70),
    "pink": (0.95, 0.55, 0.70), "white": (0.93, 0.93, 0.92), "black": (0.08, 0.08, 0.09),
    "grey": (0.50, 0.50, 0.52), "brown": (0.45, 0.28, 0.15), "teal": (0.10, 0.55, 0.55),
}
"""Colour words and the RGB they paint an object's own-coloured parts with."""

_KIND_WORDS = {"estop": "e-stop", "wipes_canister": "wipes canister"}
"""Kinds whose id is not how people write them; the rest read as their id with spaces."""


def kind_phrase(kind: str) -> str:
    return _KIND_WORDS.get(kind, kind.replace("_", " "))


@dataclasses.dataclass
class SceneGeneratorConfig:
    output: Path
    """Folder for the scene files and ``suite.json`` (created; existing generated files are replaced)."""
    seed: int = 0
    count: int = 20
    min_objects: int = 4
    max_objects: int = 6
    min_scale: float = 0.85
    max_scale: float = 1.15
    layout_half_size: float = 0.25
    """Objects' footprint centres lie within +-this (m) of the table centre in x and y."""
    table_size: Tuple[float, float] = (0.9, 0.7)
    placement_tries: int = 300
    """Random placements tried per object before a smaller scene is accepted."""


def _scene_dict(name: str, objects: List[Dict[str, Any]], table_size, table_rgb) -> Dict[str, Any]:
    return {"name": name, "description": "random layout (lerftogo-sim-scenes)",
            "table": {"size": list(table_size), "color": list(table_rgb)}, "objects": objects}


def _one_scene(name: str, rng: np.random.Generator, cfg: SceneGeneratorConfig) -> Dict[str, Any]:
    kinds = known_kinds()
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    table_rgb = tuple(float(v) for v in rng.uniform([0.45, 0.30, 0.18], [0.75, 0.58, 0.40]))
    placed: List[Dict[str, Any]] = []
    used_phrases = set()
    for kind in rng.choice(kinds, size=n * 3):  # with repeats (two mugs of different colours); spares if one does not fit
        if len(placed) == n:
            break
        colour = str(rng.choice([c for c in COLOURS if f"{c} {kind_phrase(kind)}" not in used_phrases]))
        phrase = f"{colour} {kind_phrase(kind)}"
        obj = {"id": phrase.replace(" ", "_").replace("-", ""), "kind": str(kind), "query": phrase,
               "color": list(COLOURS[colour]), "scale": round(float(rng.uniform(cfg.min_scale, cfg.max_scale)), 3),
               "rest": str(rng.choice(rest_poses(str(kind))))}
        for _ in range(cfg.placement_tries):
            obj["position"] = [round(float(v), 4) for v in rng.uniform(-cfg.layout_half_size, cfg.layout_half_size, 2)]
            obj["yaw_deg"] = round(float(rng.uniform(0.0, 360.0)), 1)
            try:
                Scene.from_dict(_scene_dict(name, placed + [obj], cfg.table_size, table_rgb), name)
            except SceneError:
                continue
            placed.append(dict(obj))
            used_phrases.add(phrase)
            break
    if len(placed) < cfg.min_objects:
        raise RuntimeError(f"could place only {len(placed)} objects in {name}; widen --layout-half-size")
    for o in placed:
        if o["rest"] == "standing":
            del o["rest"]
    return _scene_dict(name, placed, cfg.table_size, table_rgb)


def _queries(scene: Dict[str, Any], rng: np.random.Generator) -> List[Dict[str, Any]]:
    """One query per part of every object: the part's name or, at random, one of its synonyms."""
    out = []
    for o in scene["objects"]:
        model = build_object(o["kind"], o["scale"], o.get("rest", "standing"))
        for part in model.parts:
            words = [part.name] + list(part.aliases)
            out.append({"scene": scene["name"], "object": o["query"], "part": str(rng.choice(words)).replace("_", " "),
                        "expect_object": o["id"], "expect_part": part.name})
    return out


def generate(cfg: SceneGeneratorConfig) -> Tuple[List[Dict[str, Any]], Dict[str, Any]]:
    """The scenes and the suite for ``cfg`` (nothing written)."""
    if cfg.count < 1 or not 1 <= cfg.min_objects <= cfg.max_objects:
        raise ValueError("--count must be positive and 1 <= --min-objects <= --max-objects")
    if not 0 < cfg.min_scale <= cfg.max_scale:
        raise ValueError("--min-scale and --max-scale must be positive, min <= max")
    rng = np.random.default_rng(cfg.seed)
    width = max(2, int(math.ceil(math.log10(cfg.count + 1))))
    scenes, queries = [], []
    for i in range(cfg.count):
        scene = _one_scene(f"random{cfg.seed}_{i:0{width}d}", rng, cfg)
        scenes.append(scene)
        queries += _queries(scene, rng)
    suite = {"name": f"random{cfg.seed}", "description": f"{cfg.count} random layouts from seed {cfg.seed} "
             "(lerftogo-sim-scenes); one query per part of every object",
             "scenes": [f"{s['name']}.json" for s in scenes], "queries": queries}
    return scenes, suite


def main(cfg: SceneGeneratorConfig, console: Console = CONSOLE) -> int:
    try:
        scenes, suite = generate(cfg)
    except ValueError as err:
        console.print(f"[bold red]error:[/bold red] {err}")
        return 2
    if cfg.output.exists() and not cfg.output.is_dir():
        console.print(f"[bold red]error:[/bold red] --output {cfg.output} exists and is not a folder")
        return 2
    cfg.output.mkdir(parents=True, exist_ok=True)
    for scene in scenes:
        write_atomic(cfg.output / f"{scene['name']}.json", (json.dumps(scene, indent=2) + "\n").encode())
    write_atomic(cfg.output / "suite.json", (json.dumps(suite, indent=2) + "\n").encode())
    n_obj = sum(len(s["objects"]) for s in scenes)
    console.print(f"wrote {len(scenes)} scenes ({n_obj} objects, {len(suite['queries'])} queries) and "
                  f"{cfg.output / 'suite.json'}")
    return 0


def entrypoint() -> None:
    exit_with(lambda: main(tyro.cli(SceneGeneratorConfig, description=__doc__)))  # Ctrl-C: 130, no traceback


if __name__ == "__main__":
    entrypoint()
