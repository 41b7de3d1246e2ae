"""Absence decisions of object extraction's seed step on the paper's 13 scenes (ground-truth field).

For every scene of a suite: a small simulated capture, its ground-truth scene, one top-down render and
DINO foreground; then :func:`grasping.object_extraction.seed_search` for

* every object query of the suite in that scene (present: must be found), and
* absent phrases: every other scene's object queries whose kind this scene lacks, plus a few objects no
  scene has (must be refused).

Queries whose object kind is in the scene under another description (e.g. "red teapot" where the scene
has a "teapot") are neither: they are counted apart. Prints the counts and every wrong decision; writes
the decisions as JSON with ``--output``. 636 phrases; 66 minutes measured on 2 cores shared at load ~14.

    python -m benchmarks.bench_absence [--suite paper] [--output absence.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

NEVER_IN_A_SCENE = ("red teapot", "banana", "lollipop", "hairdryer", "violin")


def _kind_word(name: str) -> str:
    return name.replace("_", " ").split()[-1].lower()


def main() -> int:
    import torch

    from lerftogo_eval.suite import load_suite
    from grasping.foreground import foreground_mask
    from grasping.ground_truth_scene import GroundTruthSceneConfig
    from grasping.object_extraction import ObjectExtractionConfig, ObjectNotFoundError, seed_search, top_down_camera
    from robot.sim.capture import SimCaptureConfig, run_sim_capture
    from robot.sim.scene import load_scene

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="paper")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--work-dir", type=Path, default=None, help="captures go here (default: a temporary folder)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    suite = load_suite(args.suite)
    scenes = list(dict.fromkeys(q.scene for q in suite.queries))
    objects = {s: load_scene(s).objects for s in scenes}
    every_query = {o.query: o.kind for s in scenes for o in objects[s]}
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="bench-absence-"))
    cfg = ObjectExtractionConfig()
    records: List[Dict] = []
    t0 = time.perf_counter()
    for s in scenes:
        capture = work / s
        if not (capture / "transforms.json").is_file():
            run_sim_capture(SimCaptureConfig(scene=s, output=capture, width=160, height=90, seed=0, progress=False))
        scene = GroundTruthSceneConfig().setup(capture)
        view = scene.render(top_down_camera(scene, cfg), with_dino=True)
        fg, _ = foreground_mask(view.dino, cfg.foreground, valid=view.valid)
        points = view.points[fg]
        kinds = {_kind_word(o.kind) for o in objects[s]}
        names = {o.query for o in objects[s]}
        present = list(dict.fromkeys(q.object for q in suite.queries if q.scene == s))
        others = [q for q in dict.fromkeys([*every_query, *NEVER_IN_A_SCENE]) if q not in names]
        cases = [(p, "present") for p in present]
        cases += [(p, "other description" if _kind_word(every_query.get(p, p)) in kinds else "absent") for p in others]
        for phrase, truth in cases:
            try:
                found = seed_search(scene, points, phrase, cfg)
                records.append({"scene": s, "phrase": phrase, "truth": truth, "found": True, "activation": found.activation})
            except ObjectNotFoundError as err:
                records.append({"scene": s, "phrase": phrase, "truth": truth, "found": False, "reason": str(err)})
        print(f"{s}: {sum(r['scene'] == s for r in records)} phrases", flush=True)
    elapsed = time.perf_counter() - t0
    print()
    for truth, want in (("present", True), ("absent", False), ("other description", None)):
        rows = [r for r in records if r["truth"] == truth]
        found = sum(r["found"] for r in rows)
        print(f"{truth:18s} {len(rows):4d} phrases: {found} found, {len(rows) - found} refused")
        if want is not None:
            for r in rows:
                if r["found"] != want:
                    print(f"  WRONG {r['scene']}: {r['phrase']!r} {'found' if r['found'] else 'refused: ' + r['reason']}")
    print(f"({elapsed:.0f} s)")
    if args.output:
        args.output.write_text(json.dumps(records, indent=1))
    bad = [r for r in records if (r["truth"] == "present") != r["found"] and r["truth"] != "other description"]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
