"""Handle grasps in MuJoCo, per object kind: ``python -m benchmarks.bench_sim_grasps [--kinds mug teapot]``.

Every kind with a part named "handle" is placed alone on the table, five grasps on the handle are
placed by hand from its geometry (approach variations), executed with
:func:`robot.sim.mujoco_execute.execute_grasp`, and lift success and wall time are printed.

Grasps are built from the geometry, not from a grasp planner:

- loop handles (a chain of capsules: mugs, teacups, teapots): the fingers close across the tube
  of the loop's outermost segment, approaching from straight above, tilted 20°/45°/70° towards the
  body, and horizontally into the loop;
- bar handles (everything else): the fingers close across the bar's horizontal thin direction at
  the middle of its length, from above; then shifted a quarter of the half-length towards and away
  from the body, and tilted ±25° about the jaw axis. A section where another part (a corkscrew's
  screw under its crossbar) would sit between the open fingers moves to the nearest clear one.

The fingertips go 1.5 cm past the grasp centre, or less where that would put them into the table
(they stop 3 mm above it) or ram the palm into the object.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np

from robot.sim.mujoco_execute import (
    GraspExecutionConfig,
    GraspPose,
    execute_grasp,
    gripper_boxes,
    jaw_opening,
    lowest_gripper_point,
)
from robot.sim.mujoco_scene import build_world, settle
from robot.sim.objects import ObjectModel, build_object, known_kinds
from robot.sim.primitives import Primitive
from robot.sim.scene import Scene, SceneObject

TIP_CLEARANCE = 0.003
DEFAULT_DEPTH = 0.015
UP = np.array([0.0, 0.0, 1.0])
DOWN = -UP


def handle_kinds() -> List[str]:
    """Object kinds with a part named (or aliased) "handle"."""
    out = []
    for kind in known_kinds():
        try:
            build_object(kind).part("handle")
        except KeyError:
            continue
        out.append(kind)
    return out


def single_object_scene(kind: str, yaw_deg: float = 25.0) -> Scene:
    obj = SceneObject(id=kind, kind=kind, query=kind, color=(0.5, 0.5, 0.5), position=(0.0, 0.0), yaw_deg=yaw_deg)
    return Scene(name=f"bench_{kind}", objects=(obj,))


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation about a unit axis."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _frame(approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
    x = approach / np.linalg.norm(approach)
    y = closing - (closing @ x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _palm_hits(pose: GraspPose, object_pts: np.ndarray, config: GraspExecutionConfig, margin: float = 0.003) -> bool:
    boxes = gripper_boxes(pose.rotation, pose.fingertips(), jaw_opening(pose, config), config.physics.gripper.geometry)
    _, centre, half = next(b for b in boxes if b[0] == "palm")
    local = (object_pts - centre) @ pose.rotation
    return bool(np.any(np.all(np.abs(local) < half + margin, axis=1)))


def _fit_depth(rotation: np.ndarray, centre: np.ndarray, width: float, object_pts: np.ndarray,
               config: GraspExecutionConfig) -> float:
    """The largest depth up to DEFAULT_DEPTH whose open gripper stays TIP_CLEARANCE above the table
    and whose palm stays clear of the object (a hand-placed grasp would not ram it)."""
    depth = DEFAULT_DEPTH
    low, _, _ = lowest_gripper_point(GraspPose(rotation, centre, width, depth), config)
    descent = -rotation[2, 0]  # how far the gripper drops per metre of depth
    if low < TIP_CLEARANCE and descent > 0.05:
        depth -= (TIP_CLEARANCE - low) / descent
    shallowest = -config.physics.gripper.pad_length / 2  # the pads must still reach the centre
    while depth > shallowest and _palm_hits(GraspPose(rotation, centre, width, depth), object_pts, config):
        depth -= 0.002
    return float(depth)


def _is_loop(prims: Tuple[Primitive, ...]) -> bool:
    return len(prims) >= 4 and all(p.type == "capsule" for p in prims)


Candidate = Tuple[str, np.ndarray, np.ndarray, float]  # label, rotation, centre, width


def _loop_grasps(handle_prims: Tuple[Primitive, ...], body_xy: np.ndarray) -> List[Candidate]:
    outer = max(handle_prims, key=lambda p: float(np.linalg.norm(p.pose[:2, 3] - body_xy)))
    centre = outer.pose[:3, 3]
    radial = np.append(centre[:2] - body_xy, 0.0)
    radial /= np.linalg.norm(radial)
    closing = np.cross(UP, radial)
    out = []
    for deg in (0, 20, 45, 70, 90):
        approach = math.cos(math.radians(deg)) * DOWN - math.sin(math.radians(deg)) * radial  # tilt towards the body
        out.append((f"loop {deg:>2d}°", _frame(approach, closing), centre, 2 * outer.size[0]))
    return out


def _bar_grasps(
    handle_pts: np.ndarray, other_pts: np.ndarray, body_xy: np.ndarray, config: GraspExecutionConfig
) -> List[Candidate]:
    g = config.physics.gripper.geometry
    xy = handle_pts[:, :2] - handle_pts[:, :2].mean(0)
    axis = np.append(np.linalg.svd(xy, full_matrices=False)[2][0], 0.0)
    if (handle_pts[:, :2].mean(0) - body_xy) @ axis[:2] < 0:
        axis = -axis  # points away from the body
    closing = np.cross(UP, axis)
    proj = handle_pts @ axis
    mid, half_len = 0.5 * (proj.min() + proj.max()), 0.5 * (proj.max() - proj.min())
    pad = g.finger_width / 2

    def section(s: float) -> Tuple[np.ndarray, float]:
        near = handle_pts[np.abs(proj - s) < pad]
        across = near @ closing
        c = s * axis + 0.5 * (across.min() + across.max()) * closing
        c[2] = 0.5 * (near[:, 2].min() + near[:, 2].max())
        return c, float(across.max() - across.min())

    def clear(s: float) -> bool:
        """No other part inside the slab the open fingers sweep while closing at s."""
        centre, width = section(s)
        rel = other_pts - centre
        half_open = g.opening(width) / 2 + g.finger_thickness
        inside = (np.abs(rel @ axis) < pad + 0.004) & (np.abs(rel @ closing) < half_open)
        return not np.any(inside)

    def free(s: float) -> float:
        """s, or the nearest clear section within the handle."""
        for shift in np.arange(0.0, half_len, 0.004):
            for cand in (s + shift, s - shift):
                if abs(cand - mid) <= half_len - pad / 2 and clear(cand):
                    return float(cand)
        return s

    out = []
    for label, s, tilt in (
        ("bar middle", mid, 0),
        ("bar inner", mid - 0.25 * half_len, 0),
        ("bar outer", mid + 0.25 * half_len, 0),
        ("bar tilt +25°", mid, 25),
        ("bar tilt -25°", mid, -25),
    ):
        centre, width = section(free(s))
        out.append((label, _frame(_rot(closing, math.radians(tilt)) @ DOWN, closing), centre, width))
    return out


def handle_grasps(model: ObjectModel, config: GraspExecutionConfig) -> List[Tuple[str, GraspPose]]:
    """Five labelled handle grasps for a world-frame object model (see the module docstring)."""
    handle = model.part("handle")
    others = [p for part in model.parts if part.name != handle.name for p in part.primitives]
    body_xy = np.mean([p.pose[:2, 3] for p in others], axis=0)
    rng = np.random.default_rng(0)
    handle_pts = handle.mesh(16).area_weighted_samples(6000, rng)  # dense: box faces have no inner vertices
    other_pts = np.concatenate([p.mesh(16).area_weighted_samples(500, rng) for p in others])
    if _is_loop(handle.primitives):
        grasps = _loop_grasps(handle.primitives, body_xy)
    else:
        grasps = _bar_grasps(handle_pts, other_pts, body_xy, config)
    object_pts = np.concatenate([handle_pts, other_pts])
    return [
        (label, GraspPose(rot, np.asarray(c, float), w, _fit_depth(rot, c, w, object_pts, config)))
        for label, rot, c, w in grasps
    ]


@dataclass
class KindResult:
    kind: str
    lifted: int
    tried: int
    on_handle: int
    wall_times: List[float]
    notes: List[str]


def run_kind(kind: str, config: GraspExecutionConfig, verbose: bool = False) -> KindResult:
    scene = single_object_scene(kind)
    world = build_world(scene, config.physics)
    settle(world, config.settle_time)
    result = KindResult(kind, 0, 0, 0, [], [])
    for label, pose in handle_grasps(scene.models[kind], config):
        outcome = execute_grasp(scene, pose.row(), config, world=world)
        if outcome.rejected:
            result.notes.append(f"{label}: rejected ({outcome.reason})")
            continue
        result.tried += 1
        result.lifted += int(outcome.lifted)
        result.on_handle += int(outcome.part == "handle")
        result.wall_times.append(outcome.wall_time)
        if verbose or not outcome.lifted:
            parts = ", ".join(f"{t.part} {t.impulse:.0f} N·s" for t in outcome.touched_parts)
            result.notes.append(
                f"{label}: {'lifted' if outcome.lifted else 'FAILED'} — {outcome.reason}; opening "
                f"{jaw_opening(pose, config) * 100:.1f} cm, depth {pose.depth * 100:.1f} cm; "
                f"touched {parts or 'nothing'}"
            )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kinds", nargs="*", default=None, help="default: every kind with a handle part")
    parser.add_argument("--verbose", action="store_true", help="print every grasp, not only failures")
    parser.add_argument("--grip-force", type=float, default=None, help="squeeze per finger, N (default: the config's)")
    args = parser.parse_args()
    kinds = args.kinds or handle_kinds()
    config = GraspExecutionConfig()
    if args.grip_force is not None:
        config.physics.gripper.grip_force = args.grip_force
    print(f"grip force {config.physics.gripper.grip_force:.0f} N per finger, noslip {config.physics.noslip_iterations}")
    results: Dict[str, KindResult] = {}
    t0 = time.perf_counter()
    for kind in kinds:
        results[kind] = r = run_kind(kind, config, args.verbose)
        wt = f"{statistics.median(r.wall_times):.2f} s" if r.wall_times else "-"
        print(f"{kind:15s} lifted {r.lifted}/{r.tried}  on handle {r.on_handle}/{r.tried}  wall/grasp median {wt}")
        for note in r.notes:
            print(f"    {note}")
    times = [t for r in results.values() for t in r.wall_times]
    lifted = sum(r.lifted for r in results.values())
    tried = sum(r.tried for r in results.values())
    summary = f"total: lifted {lifted}/{tried} grasps over {len(kinds)} kinds in {time.perf_counter() - t0:.1f} s"
    if times:
        summary += f"; wall time per grasp median {statistics.median(times):.2f} s, max {max(times):.2f} s"
    print(summary)


if __name__ == "__main__":
    main()
