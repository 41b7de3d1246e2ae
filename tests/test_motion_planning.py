"""Grasp feasibility: waypoint geometry, the wrist flip, table/scene collisions, reachability, selection."""

import math

import numpy as np
import pytest

from robot.hardware.grasp_row import GraspRow
from robot.kinematics import RobotSetup
from robot.motion_planning import MotionPlanner, MotionPlannerConfig, make_grasp_row, plan_grasp, select_grasp

HOME = np.array(RobotSetup().home_q)
# Robot-side start for the wall scenes: TCP 35 cm up, pointing down, 25 cm in front of the base.
_SIDE_GRASP = GraspRow.from_array(make_grasp_row([-0.3, 0.0, 0.35], [0, 0, -1], [0, 1, 0]))
ROBOT_SIDE = RobotSetup().ik_nearest(RobotSetup().tcp_from_grasp(_SIDE_GRASP.pose, _SIDE_GRASP.depth), HOME)
WALL_X = -0.12


def top_down(x=0.0, y=0.0, z=0.03, jaw=(0.0, 1.0, 0.0), **kw):
    return make_grasp_row([x, y, z], approach=[0, 0, -1], jaw_axis=jaw, **kw)


def wall_points(x=WALL_X, half_width=0.4, height=0.6, spacing=0.01):
    """A dense vertical sheet of points across the table between the robot base and the workspace."""
    ys, zs = np.meshgrid(np.arange(-half_width, half_width, spacing), np.arange(0.0, height, spacing))
    return np.stack([np.full(ys.size, x), ys.ravel(), zs.ravel()], axis=1)


def box_points(lo, hi, spacing=0.005):
    axes = [np.arange(a, b + 1e-9, spacing) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def test_top_down_grasp_at_table_centre_is_feasible():
    plan = plan_grasp(top_down(), HOME)
    assert plan.feasible, plan.reason
    assert plan.reason == "ok"
    assert plan.waypoints.shape == (3, 6)
    assert plan.open_width == pytest.approx(0.04 + RobotSetup().gripper.open_clearance)


def test_pre_and_post_grasp_geometry():
    row = make_grasp_row([0.05, 0.1, 0.06], approach=[0.4, 0.2, -1.0], jaw_axis=[0, 1, 0])
    plan = plan_grasp(row, HOME)
    assert plan.feasible, plan.reason
    g = GraspRow.from_array(row)
    setup = RobotSetup()
    tcp = setup.fk_tcp(plan.waypoints)
    tips = g.center + g.depth * g.approach  # the TCP is midway between the fingertips
    np.testing.assert_allclose(tcp[1, :3, 3], tips, atol=1e-7)
    np.testing.assert_allclose(tcp[0, :3, 3], tips - 0.05 * g.approach, atol=1e-7)  # 5 cm back along the approach
    np.testing.assert_allclose(tcp[2, :3, 3], tips + [0, 0, 0.10], atol=1e-7)  # 10 cm up in world z
    for T in tcp:  # same orientation throughout; the TCP z is the approach
        np.testing.assert_allclose(T[:3, 2], g.approach, atol=1e-7)
    # By default the checked path follows the straight TCP lines (moveL): approach along the approach, lift up z.
    path, k = plan.path, plan.grasp_index_in_path
    np.testing.assert_allclose(path[0], plan.q_pre)
    np.testing.assert_allclose(path[k], plan.q_grasp)
    np.testing.assert_allclose(path[-1], plan.q_post)
    assert np.abs(np.diff(path, axis=0)).max() <= MotionPlannerConfig().max_joint_step + 1e-12
    p = setup.fk_tcp(path)[:, :3, 3]
    on_approach = p[: k + 1] - tips
    lateral = on_approach - np.outer(on_approach @ g.approach, g.approach)
    assert np.abs(lateral).max() < 1e-3  # within a millimetre of the straight approach line
    assert np.abs(p[k:, :2] - tips[:2]).max() < 1e-3  # the lift goes straight up
    # The paper's variant: one joint-space straight line through the three configurations (moveJ).
    joint = plan_grasp(row, HOME, config=MotionPlannerConfig(approach_path="joint"))
    assert joint.feasible, joint.reason
    steps = np.diff(joint.path[: joint.grasp_index_in_path + 1], axis=0)
    np.testing.assert_allclose(steps, np.broadcast_to(steps[0], steps.shape), atol=1e-12)


def test_wrist_flip_gives_the_same_plan_set():
    """A parallel-jaw grasp rotated 180 deg about its approach is the same grasp."""
    row = top_down(x=0.1, y=-0.1, jaw=(1.0, 1.0, 0.0))
    g = GraspRow.from_array(row)
    flipped = GraspRow(g.score, g.width, g.height, g.depth, g.rotation @ np.diag([1.0, -1.0, -1.0]), g.center, g.object_id)
    setup = RobotSetup()
    a = setup.ik_all(setup.tcp_from_grasp(g.pose, g.depth))
    b = setup.ik_all(setup.tcp_from_grasp(flipped.pose, flipped.depth))
    assert len(a) == len(b) == 16
    key = lambda s: tuple(np.round(np.mod(s + 1e-7, 2 * np.pi), 5))  # noqa: E731
    assert sorted(map(key, a)) == sorted(map(key, b))
    pa, pb = plan_grasp(row, HOME), plan_grasp(flipped.to_array(), HOME)
    assert pa.feasible and pb.feasible
    np.testing.assert_allclose(pa.waypoints, pb.waypoints, atol=1e-9)
    assert pa.flipped != pb.flipped


def test_flip_rescues_a_grasp_whose_direct_solution_breaks_the_wrist_limit():
    # Shoulder facing the table, wrist 2 kept on one side (q5 in [-pi, 0]) and wrist 3 within +-pi/2: no
    # other IK branch can stand in for the 180 deg turn, so only the flip can fix a q6 outside +-pi/2.
    lim = math.pi / 2
    limits = dict(joint_lower=(np.pi / 2, -2 * np.pi, -np.pi, -2 * np.pi, -np.pi, -lim),
                  joint_upper=(3 * np.pi / 2, 2 * np.pi, np.pi, 2 * np.pi, 0.0, lim))
    home = HOME.copy()
    for angle in np.linspace(0, np.pi, 13):
        row = top_down(jaw=(math.cos(angle), math.sin(angle), 0.0))
        no_flip = plan_grasp(row, home, config=MotionPlannerConfig(robot=RobotSetup(allow_wrist_flip=False, **limits)))
        if not no_flip.feasible:
            break
    else:
        pytest.fail("no jaw angle puts the direct solution outside the wrist limit")
    assert "joint limits" in no_flip.reason
    plan = plan_grasp(row, home, config=MotionPlannerConfig(robot=RobotSetup(allow_wrist_flip=True, **limits)))
    assert plan.feasible, plan.reason
    assert plan.flipped and abs(plan.q_grasp[5]) <= lim


def test_fingers_through_the_table_are_rejected():
    plan = plan_grasp(top_down(z=0.005, depth=0.03), HOME)
    assert not plan.feasible
    assert "table" in plan.reason and "finger" in plan.reason


def test_grasp_behind_a_wall_of_points_is_rejected():
    row = top_down(x=0.1)
    assert plan_grasp(row, ROBOT_SIDE).feasible  # clear without the wall
    assert plan_grasp(row, ROBOT_SIDE, scene_points=wall_points(x=0.35)).feasible  # and with it out of the way
    plan = plan_grasp(row, ROBOT_SIDE, scene_points=wall_points())
    assert not plan.feasible
    assert "point cloud" in plan.reason


def test_grasped_object_inside_the_jaws_does_not_block_the_grasp():
    obj = box_points([-0.015, -0.015, 0.0], [0.015, 0.015, 0.05])  # a 3 cm block, grasped 1 cm below its top
    row = top_down(z=0.04, width=0.03, depth=0.02)
    plan = plan_grasp(row, HOME, scene_points=obj)
    assert plan.feasible, plan.reason
    # ...but a neighbour where the right finger comes down is a collision.
    neighbour = box_points([-0.01, -0.045, 0.0], [0.01, -0.03, 0.05])
    plan = plan_grasp(row, HOME, scene_points=np.vstack([obj, neighbour]))
    assert not plan.feasible and "finger" in plan.reason and "point cloud" in plan.reason


def test_grasp_at_the_far_table_edge_below_the_top_is_rejected():
    # Approaching horizontally at table height at the far edge (x = +0.45): fingers and palm under the top.
    row = make_grasp_row([0.45, 0.0, 0.0], approach=[1, 0, 0], jaw_axis=[0, 1, 0])
    plan = plan_grasp(row, HOME)
    assert not plan.feasible
    assert "table" in plan.reason


def test_unreachable_grasp_is_rejected_as_unreachable():
    plan = plan_grasp(top_down(x=2.0, z=0.1), HOME)
    assert not plan.feasible
    assert plan.reason.startswith("unreachable")


def test_too_wide_grasp_is_rejected():
    plan = plan_grasp(top_down(width=0.12), HOME)
    assert not plan.feasible and "width" in plan.reason


def test_select_grasp_returns_first_feasible_and_the_reasons_for_the_better_ones():
    grasps = np.stack([
        top_down(z=0.005, depth=0.03, score=0.9),  # fingers in the table
        top_down(x=2.0, z=0.1, score=0.8),  # out of reach
        top_down(x=0.1, score=0.7),  # behind the wall
        top_down(x=0.05, y=0.2, score=0.6),  # behind the wall too
        make_grasp_row([-0.33, 0.05, 0.05], [0, 0, -1], [0, 1, 0], score=0.5),  # on the robot's side of the wall
        top_down(x=-0.3, score=0.4),
    ])
    index, plans = select_grasp(grasps, ROBOT_SIDE, scene_points=wall_points())
    assert index == 4, [p.reason for p in plans]
    assert len(plans) == 5
    assert "table" in plans[0].reason
    assert plans[1].reason.startswith("unreachable")
    assert "point cloud" in plans[2].reason and "point cloud" in plans[3].reason
    assert plans[4].feasible and plans[4].reason == "ok"
    assert all(not p.feasible for p in plans[:4])
    # No feasible grasp: None and every plan.
    index, plans = select_grasp(grasps[:2], HOME)
    assert index is None and len(plans) == 2


def test_select_grasp_validates_shape_and_planner_reuses_the_scene():
    with pytest.raises(ValueError, match="17"):
        select_grasp(np.zeros((3, 16)), HOME)
    planner = MotionPlannerConfig().setup(wall_points())
    assert isinstance(planner, MotionPlanner) and planner.tree is not None
    # Table points (within the band above the table) are dropped: the plane handles the table.
    planner = MotionPlannerConfig().setup(box_points([-0.3, -0.3, 0.0], [0.3, 0.3, 0.005], spacing=0.02))
    assert planner.tree is None
    assert planner.plan_grasp(top_down(), HOME).feasible


def test_lift_ignores_the_object_that_moves_with_the_gripper():
    """A part of the grasped object overhanging a finger would be hit by the lift if it stood still; it
    moves with the gripper, so points near the grasp (or the given object points) are ignored then."""
    row = make_grasp_row([-0.03, 0.0, 0.08], approach=[1, 0, 0], jaw_axis=[0, 1, 0], width=0.03, depth=0.03)
    core = box_points([-0.045, -0.012, 0.07], [-0.015, 0.012, 0.09])  # between the fingers
    overhang = box_points([-0.045, 0.02, 0.095], [-0.015, 0.03, 0.105])  # just above the left finger
    cloud = np.vstack([core, overhang])
    # (The joint-space transit from HOME swings the fingers over the overhang: a real collision, but not
    # the subject here.)
    lenient = MotionPlannerConfig(check_transit=False)
    assert "transit" in plan_grasp(row, HOME, scene_points=cloud).reason
    assert plan_grasp(row, HOME, scene_points=cloud, config=lenient).feasible
    strict = MotionPlannerConfig(lift_ignore_radius=0.0, check_transit=False)
    plan = plan_grasp(row, HOME, scene_points=cloud, config=strict)
    assert not plan.feasible and "lift" in plan.reason and "point cloud" in plan.reason
    assert plan_grasp(row, HOME, scene_points=cloud, config=strict, object_points=cloud).feasible
