"""One gripper: the robot's description is what the simulator builds, what the planner and the sampler check."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from grasping.proposals.antipodal import AntipodalConfig
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper
from robot.hardware.grasp_row import GraspRow
from robot.kinematics import RobotSetup
from robot.motion_planning import MotionPlannerConfig, make_grasp_row
from robot.sim.mujoco_scene import build_world
from robot.sim.scene import load_scene

GEOM_OF_BOX = {"left finger pad": "finger_left_pad", "left finger": "finger_left_link", "right finger pad": "finger_right_pad",
               "right finger": "finger_right_link", "palm": "palm", "body": "gripper_body"}


@pytest.mark.parametrize("opening", [0.0, 0.031, DEFAULT_GRIPPER.max_opening])
def test_the_simulated_gripper_is_built_from_the_description(opening):
    world = build_world(load_scene("mugs"))
    m, d = world.model, world.data
    adr = world.joint_qpos_adr("palm")
    d.qpos[adr: adr + 3] = (0.1, -0.2, 0.5)  # fingertip frame at a known pose, axes = world axes
    d.qpos[adr + 3: adr + 7] = (1, 0, 0, 0)
    for side in ("left", "right"):
        d.qpos[world.joint_qpos_adr(f"finger_{side}")] = opening / 2
    mujoco.mj_forward(m, d)
    boxes = world.config.gripper.geometry.boxes(opening)
    assert {b.name for b in boxes} == set(GEOM_OF_BOX)
    for box in boxes:
        gid = m.geom(GEOM_OF_BOX[box.name]).id
        assert m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX
        np.testing.assert_allclose(d.geom_xpos[gid], box.center + (0.1, -0.2, 0.5), atol=1e-9)
        np.testing.assert_allclose(m.geom_size[gid], box.half, atol=1e-12)
        np.testing.assert_allclose(d.geom_xmat[gid].reshape(3, 3), np.eye(3), atol=1e-9)
    # every collision geom of the gripper is one of the description's boxes
    assert world.gripper_geoms == frozenset(m.geom(n).id for n in GEOM_OF_BOX.values())


def test_planner_sampler_and_simulator_share_the_robot_gripper():
    setup = RobotSetup()
    assert MotionPlannerConfig().robot.gripper == DEFAULT_GRIPPER == AntipodalConfig().gripper
    from robot.sim.mujoco_scene import MujocoSceneConfig
    assert MujocoSceneConfig().gripper.geometry == DEFAULT_GRIPPER
    assert setup.tcp_offset == DEFAULT_GRIPPER.flange_to_fingertips


@pytest.mark.parametrize("box_name", sorted(GEOM_OF_BOX))
def test_the_planner_rejects_a_point_in_any_gripper_box_and_not_just_outside(box_name):
    """A point inside each box of the open gripper (at the grasp pose) is a collision; just outside it is not."""
    row = make_grasp_row([0.0, 0.0, 0.25], approach=[0, 0, -1], jaw_axis=[0, 1, 0], width=0.03, depth=0.02)
    g = GraspRow.from_array(row)
    box = next(b for b in DEFAULT_GRIPPER.grasp_boxes(g.width, g.depth) if b.name == box_name)
    clearance = MotionPlannerConfig().protocol.gripper_clearance
    beside = box.center + np.array([0.0, 0.0, box.half[2] + clearance + 0.002])  # just past its face along z
    for local, expect_hit in ((box.center, True), (beside, False)):
        planner = MotionPlannerConfig().setup(np.array([g.rotation @ local + g.center]))
        reason = planner._check_gripper_at(g.pose, g, planner._excluded(g, lift=False, object_tree=None))
        if expect_hit:
            # (a link's centre lies within its pad's clearance: either may be named)
            assert reason is not None and reason.startswith(box_name.split()[0]) and "hits the scene point cloud" in reason, \
                (box_name, reason)
        else:
            assert reason is None, (box_name, reason)


def test_a_different_gripper_changes_every_stage():
    """A user with another gripper changes one description; the sampler, the planner and the TCP follow."""
    small = ParallelGripper(max_opening=0.05, finger_length=0.04, pad_length=0.02)
    setup = RobotSetup(gripper=small)
    assert setup.tcp_offset == pytest.approx(small.flange_to_fingertips)
    planner = MotionPlannerConfig(robot=setup).setup()
    row = make_grasp_row([0.0, 0.0, 0.05], approach=[0, 0, -1], jaw_axis=[0, 1, 0], width=0.06, depth=0.01)
    assert "exceeds the gripper's 0.050 m opening" in planner.plan_grasp(row, np.array(setup.home_q)).reason
    with pytest.raises(ValueError, match="depths must lie"):
        AntipodalConfig(gripper=small).setup()  # the default depths reach beyond its 2 cm pads
