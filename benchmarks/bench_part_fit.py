"""Can the robot's parallel gripper hold this part at all? Geometry of a suite's parts against the gripper.

For every query of a suite (or the kind / part cells named with ``--parts``), from the scene's meshes:

* ``narrowest``: the part's narrowest caliper width (mm) over closing directions (a fibonacci hemisphere of them,
  and every half degree in the horizontal plane): the least the jaws must open to close on the part alone;
  ``level``: the same over horizontal closing directions only (a lid on a pot can only be closed on across). Above ``max_opening - width_margin`` (the antipodal sampler's
  row width) no grasp can hold the part between the pads from any direction (a 16 cm pot, a lid on it).
* ``standing``: how far (mm) the part rises above everything else of the object within a finger's reach of it
  (the part's footprint widened by a finger's thickness plus the open clearance): the pad length a top-down pinch of
  the part alone can use before the fingertips meet the object (a scroll wheel in a mouse's shell, a button flush with
  a gamepad). Below the sampler's collision margin plus ~2 mm of pad there is nothing to pinch.
* the query's outcome in a bench run (``--run``), for reading the two side by side.

Prints one row per query; it measures geometry only (no rendering, no planning), a few seconds per scene.

    python -m benchmarks.bench_part_fit --suite /work/runs/random0/suite.json --run /work/runs/random0_s12 \
        --parts saucepan/pot,saucepan/lid,teapot/body
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np


def _directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread over a hemisphere (a caliper width is the same for d and -d)."""
    k = np.arange(n) + 0.5
    z = k / n
    phi = math.pi * (1 + 5 ** 0.5) * k
    r = np.sqrt(1 - z ** 2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _level_directions(step_deg: float = 0.5) -> np.ndarray:
    a = np.radians(np.arange(0.0, 180.0, step_deg))
    return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)


def narrowest_width(points: np.ndarray, directions: np.ndarray) -> float:
    """Least extent of ``points`` along any of ``directions`` (m)."""
    proj = points @ directions.T
    return float((proj.max(axis=0) - proj.min(axis=0)).min())


def standing_height(part: np.ndarray, rest: np.ndarray, reach: float) -> float:
    """Height (m) of the part's top above the highest other point of the object within ``reach`` (horizontally) of
    any of the part's points; the part's full height when nothing else is that close."""
    from scipy.spatial import cKDTree

    if len(rest) == 0:
        return float(part[:, 2].max() - part[:, 2].min())
    near = cKDTree(part[:, :2]).query(rest[:, :2], distance_upper_bound=reach)[0]
    below = rest[np.isfinite(near), 2]
    floor = float(below.max()) if len(below) else float(part[:, 2].min())
    return float(part[:, 2].max() - max(floor, float(part[:, 2].min())))


def main(argv: Optional[list] = None) -> int:
    from lerftogo_eval.suite import load_suite
    from robot.hardware.gripper import DEFAULT_GRIPPER
    from grasping.proposals.antipodal import AntipodalConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", required=True)
    ap.add_argument("--run", type=Path, default=None, help="a lerftogo-bench output folder: adds each query's outcome")
    ap.add_argument("--parts", default="", help="comma-separated kind/part cells (default: every query)")
    ap.add_argument("--samples", type=int, default=4000, help="surface samples per part")
    args = ap.parse_args(argv)

    g, sampler = DEFAULT_GRIPPER, AntipodalConfig().setup().config  # setup() resolves the collision margin
    usable = g.max_opening - sampler.width_margin
    reach = g.finger_thickness + g.open_clearance / 2
    margin = sampler.collision_margin
    wanted = {tuple(c.split("/", 1)) for c in args.parts.split(",") if c.strip()}
    suite = load_suite(args.suite)
    outcomes: Dict[Tuple[str, str, str], dict] = {}
    if args.run is not None:
        for f in sorted((args.run / "scenes").glob("*/result.json")):
            for q in json.loads(f.read_text())["queries"]:
                if q.get("variant") == "lerftogo":
                    outcomes[(f.parent.name, q["expect_object"], q["expect_part"])] = q
    level = _level_directions()
    dirs = np.concatenate([_directions(3000), level])
    rng = np.random.default_rng(0)
    print(f"gripper: opening {g.max_opening * 1000:.0f} mm, usable row width {usable * 1000:.0f} mm; a finger's reach "
          f"{reach * 1000:.0f} mm; collision margin {margin * 1000:.1f} mm")
    print(f"{'scene':12s} {'object':26s} {'part':14s} {'scale':>5s} {'rest':8s} {'narrowest':>9s} {'level':>8s} "
          f"{'standing':>8s}  outcome")
    for q in suite.queries:
        if q.expect_object is None or q.expect_part is None:
            continue
        scene = suite.scenes[q.scene]
        obj = scene.object(q.expect_object)
        part_name = q.expect_part
        if wanted and (obj.kind, part_name) not in wanted:
            continue
        model = scene.models[obj.id]
        spec = next((p for p in model.parts if p.name == part_name or part_name in p.names()), None)
        if spec is None:
            continue
        part = spec.mesh(16).area_weighted_samples(args.samples, rng)
        rest = [p.mesh(16).area_weighted_samples(args.samples, rng) for p in model.parts if p is not spec]
        rest_pts = np.concatenate(rest) if rest else np.zeros((0, 3))
        w, w_level = narrowest_width(part, dirs), narrowest_width(part, level)
        h = standing_height(part, rest_pts, reach)
        o = outcomes.get((q.scene, q.expect_object, q.expect_part))
        told = "" if o is None else ("lifted" if o.get("success") else "part, not lifted" if o.get("correct_part")
                                     else f"lost at {(o.get('funnel') or {}).get('stage')}")
        flag = "  [wider than the usable opening]" if w > usable else ""
        print(f"{q.scene:12s} {obj.id:26s} {part_name:14s} {obj.scale:5.2f} {obj.rest:8s} {w * 1000:7.1f}mm "
              f"{w_level * 1000:6.1f}mm {h * 1000:6.1f}mm  {told}{flag}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
