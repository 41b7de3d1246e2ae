"""MuJoCo grasp execution: the scene model, the lift test, the table pre-check and the CLI."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from robot.sim.execute_cli import SimExecuteConfig, main
from robot.sim.mujoco_execute import GraspExecutionConfig, GraspPose, execute_grasp
from robot.sim.mujoco_scene import build_world, settle
from robot.sim.scene import load_scene, shipped_scene_names

MUG = "blue_mug"


def _frame(approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
    x = approach / np.linalg.norm(approach)
    y = closing - (closing @ x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def mug_handle_grasp(scene, object_id: str = MUG, tilt_deg: float = 45.0) -> GraspPose:
    """Close across the tube of the handle loop's outermost segment (its thin direction),
    approaching from above, tilted towards the mug's body."""
    obj, model = scene.object(object_id), scene.models[object_id]
    axis_xy = obj.pose[:2, 3]
    outer = max(model.part("handle").primitives, key=lambda p: np.linalg.norm(p.pose[:2, 3] - axis_xy))
    centre = outer.pose[:3, 3]
    radial = np.append(centre[:2] - axis_xy, 0.0)
    radial /= np.linalg.norm(radial)
    t = math.radians(tilt_deg)
    approach = math.cos(t) * np.array([0.0, 0.0, -1.0]) - math.sin(t) * radial
    closing = np.cross([0.0, 0.0, 1.0], radial)
    return GraspPose(_frame(approach, closing), centre, 2 * outer.size[0], 0.015)


TOP_DOWN = _frame(np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]))


def air_grasp() -> GraspPose:
    return GraspPose(TOP_DOWN, np.array([0.3, -0.25, 0.08]), 0.03, 0.02)


def table_grasp() -> GraspPose:
    """Top-down, centre 1 cm above the table, fingertips 3 cm past it: 2 cm into the table."""
    return GraspPose(TOP_DOWN, np.array([0.3, -0.25, 0.01]), 0.03, 0.03)


@pytest.fixture(scope="module")
def mugs():
    return load_scene("mugs")


@pytest.fixture(scope="module")
def mugs_world(mugs):
    world = build_world(mugs, GraspExecutionConfig().physics)
    settle(world)
    return world


def test_mug_handle_grasp_lifts_by_the_handle(mugs, mugs_world):
    outcome = execute_grasp(mugs, mug_handle_grasp(mugs).row(), world=mugs_world)
    assert not outcome.rejected
    assert outcome.lifted, outcome.reason
    assert outcome.object_id == MUG
    assert outcome.part == "handle"
    assert [(t.object_id, t.part) for t in outcome.touched_parts] == [(MUG, "handle")]
    assert outcome.touched_parts[0].fingers == ["left", "right"]
    assert outcome.both_fingers_in_contact
    assert outcome.lift_height >= 0.095
    assert outcome.start_overlap == ""
    assert outcome.wall_time < 5.0
    # Geom lookup on the final (held) state: both fingers touch the mug's handle.
    contacts = mugs_world.finger_contacts()
    assert {(side, oid, part) for side, oid, part, _ in contacts} == {(0, MUG, "handle"), (1, MUG, "handle")}
    assert all(force > 0 for *_, force in contacts)


def saucepan_handle_side_grasp(scene) -> GraspPose:
    """Approach the long handle horizontally from the side and close vertically across it: the jaw carries
    the pan's weight along its closing axis."""
    model = scene.models["saucepan"]
    bar = max(model.part("handle").primitives, key=lambda p: p.pose[0, 3])  # the sloping capsule
    axis = bar.pose[:3, 2]
    approach = np.cross([0.0, 0.0, 1.0], axis)
    return GraspPose(_frame(approach, np.cross(axis, approach)), bar.pose[:3, 3], 2 * bar.size[0], 0.015)


def test_a_jaw_closed_vertically_carries_the_weight_only_with_coupled_fingers():
    """The 2F-85's fingers move as one. Two independent force-capped servos both sit at the force limit, so
    nothing carries the weight along the closing axis: the pan sinks in the jaws until a finger hits its stop."""
    pasta = load_scene("pasta")
    pose = saucepan_handle_side_grasp(pasta)
    assert abs(pose.rotation[2, 1]) > 0.95  # the closing axis is (nearly) vertical
    coupled = execute_grasp(pasta, pose.row())
    assert coupled.lifted and (coupled.object_id, coupled.part) == ("saucepan", "handle"), coupled.reason
    assert coupled.lift_height > 0.098  # no more than 2 mm of sag for a 0.8 kg pan
    config = GraspExecutionConfig()
    config.physics.gripper.coupled_fingers = False
    independent = execute_grasp(pasta, pose.row(), config)
    assert independent.lift_height < coupled.lift_height - 0.008, (independent.lift_height, coupled.lift_height)


def test_execute_builds_its_own_world(mugs):
    """Without a prebuilt world, execute_grasp builds and settles one (what the CLI's first call does)."""
    outcome = execute_grasp(mugs, mug_handle_grasp(mugs, "white_mug", tilt_deg=0.0).row())
    assert outcome.lifted and (outcome.object_id, outcome.part) == ("white_mug", "handle"), outcome.reason


def test_grasp_in_empty_air_lifts_nothing(mugs, mugs_world):
    outcome = execute_grasp(mugs, air_grasp().row(), world=mugs_world)
    assert not outcome.rejected
    assert not outcome.lifted
    assert outcome.object_id is None and outcome.part is None and outcome.touched_parts == []
    assert "nothing" in outcome.reason
    assert outcome.final_opening < 0.002  # the jaw closed all the way


def test_fingers_into_the_table_are_rejected_before_simulating(mugs, mugs_world):
    before = mugs_world.data.time
    outcome = execute_grasp(mugs, table_grasp().row(), world=mugs_world)
    assert outcome.rejected and not outcome.lifted
    assert "table" in outcome.reason
    assert outcome.sim_time == 0.0 and mugs_world.data.time == before


def test_gripper_starting_inside_an_object_is_reported(mugs, mugs_world):
    centre = mugs.object(MUG).pose[:3, 3] + np.array([0.0, 0.0, 0.02])
    pose = GraspPose(TOP_DOWN, centre, 0.02, 0.0)
    outcome = execute_grasp(mugs, pose.row(), world=mugs_world)
    assert f"{MUG}/body" in outcome.start_overlap
    assert np.all(np.isfinite(mugs_world.data.qpos))


def test_malformed_rows_raise():
    with pytest.raises(ValueError, match="17"):
        GraspPose.from_row(np.zeros(16))
    row = air_grasp().row()
    row[4:13] = 2 * np.eye(3).ravel()
    with pytest.raises(ValueError, match="rotation"):
        GraspPose.from_row(row)


@pytest.mark.parametrize("name", shipped_scene_names())
def test_every_shipped_scene_builds_and_settles(name):
    scene = load_scene(name)
    world = build_world(scene)
    start = {oid: (world.data.xpos[b].copy(), world.data.xquat[b].copy()) for oid, b in world.object_bodies.items()}
    settle(world, 0.5)
    for oid, body in world.object_bodies.items():
        pos, quat = start[oid]
        assert np.all(np.isfinite(world.data.xpos[body]))
        assert np.linalg.norm(world.data.xpos[body] - pos) < 0.003, f"{name}: {oid} moved while settling"
        turn = 2 * math.degrees(math.acos(min(1.0, abs(float(quat @ world.data.xquat[body])))))
        assert turn < 3.0, f"{name}: {oid} turned {turn:.1f} deg while settling"


def test_geom_lookup_covers_every_primitive(mugs):
    world = build_world(mugs)
    for obj in mugs.objects:
        model = mugs.models[obj.id]
        ids = [g for g, (oid, _) in world.geom_parts.items() if oid == obj.id]
        assert len(ids) == len(model.primitives)
        for g in ids:
            oid, part = world.geom_parts[g]
            assert world.model.geom(g).name.startswith(f"{oid}/{part}/")
            assert world.model.geom_bodyid[g] == world.object_bodies[oid]
        assert {world.geom_parts[g][1] for g in ids} == set(model.part_names)
        mass = world.model.body_subtreemass[world.object_bodies[obj.id]]
        assert mass == pytest.approx(0.30 if obj.kind == "mug" else 0.15, rel=1e-6)
    assert not (world.gripper_geoms & set(world.geom_parts))


def _write_grasps(tmp_path: Path, poses) -> Path:
    path = tmp_path / "grasps.npy"
    np.save(path, np.stack([p.row(score=1.0 - 0.1 * i) for i, p in enumerate(poses)]))
    return path


def test_cli_tries_the_next_grasp_until_one_lifts(tmp_path, mugs, capsys):
    """--max-tries 2: the air grasp is executed (nothing held), the grasp through the table is refused, the handle
    grasp lifts the mug -- through the one execution path the benchmark and lerftogo-execute share."""
    reachable_air = GraspPose(TOP_DOWN, np.array([0.0, -0.3, 0.12]), 0.03, 0.02)  # nothing there, within reach
    grasps = _write_grasps(tmp_path, [reachable_air, table_grasp(), mug_handle_grasp(mugs)])
    out = tmp_path / "outcome.json"
    assert main(SimExecuteConfig(scene="mugs", grasps=grasps, output=out, max_tries=2)) == 0
    record = json.loads(out.read_text())
    assert "motion planner" in record["feasibility"] and "motion planner" in capsys.readouterr().out
    assert [a["index"] for a in record["attempts"]] == [0, 2]
    assert not record["attempts"][0]["outcome"]["lifted"]
    assert [s["index"] for s in record["skipped"]] == [1] and "table" in record["skipped"][0]["reason"]
    assert record["executed_index"] == 2 and record["lifted"]
    assert (record["object_id"], record["part"]) == (MUG, "handle")


def test_cli_with_the_motion_planner(tmp_path, mugs):
    """The planner skips the grasp through the table and accepts the handle grasp, which lifts the mug."""
    grasps = _write_grasps(tmp_path, [table_grasp(), mug_handle_grasp(mugs)])
    out = tmp_path / "outcome.json"
    assert main(SimExecuteConfig(scene="mugs", grasps=grasps, output=out)) == 0
    record = json.loads(out.read_text())
    assert "motion planner" in record["feasibility"]
    assert [s["index"] for s in record["skipped"]] == [0] and "table" in record["skipped"][0]["reason"]
    assert record["executed_index"] == 1 and record["lifted"] and record["part"] == "handle"


def test_cli_rejects_bad_grasp_files(tmp_path):
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 5)))
    out = tmp_path / "outcome.json"
    assert main(SimExecuteConfig(scene="mugs", grasps=bad, output=out)) == 2
    assert main(SimExecuteConfig(scene="no_such_scene", grasps=bad, output=out)) == 2
    assert not out.exists() and not list(tmp_path.glob(".outcome.json.*"))
