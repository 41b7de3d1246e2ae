"""UR5 kinematics: our DH table vs ur_analytic_ik, FK/IK round trips, branch choice and the wrist flip."""

import math

import numpy as np
import pytest
import ur_analytic_ik

from robot.hardware.grasp_row import GraspRow
from robot.hardware.transforms import rot_z, translation
from robot.kinematics import RobotSetup, angles_equal_mod_2pi, dh_frames, fk_flange_base
from robot.motion_planning import make_grasp_row


def _random_q(rng, n, setup=None):
    """Joint vectors away from the arm's singularities (wrist, elbow stretched, shoulder over the base)."""
    setup = setup or RobotSetup()
    out = []
    while len(out) < n:
        q = rng.uniform(setup.lower, setup.upper)
        if abs(math.sin(q[4])) < 0.1 or abs(math.sin(q[2])) < 0.1:
            continue
        wrist = fk_flange_base(q) @ translation((0, 0, -0.0823))
        if np.linalg.norm(wrist[:2, 3]) < 0.15:
            continue
        out.append(q)
    return np.array(out)


def test_dh_table_matches_ur_analytic_ik_exactly():
    """ur_analytic_ik's FK is base (DH frame 0) -> flange (DH frame 6), no tool offset, no extra rotation."""
    rng = np.random.default_rng(0)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, (50, 6)):
        np.testing.assert_allclose(fk_flange_base(q), ur_analytic_ik.ur5.forward_kinematics(*q), atol=1e-12)
    # Its TCP variant right-multiplies the flange pose by the flange -> TCP transform.
    T_tcp = translation((0.01, -0.02, 0.15)) @ rot_z(0.3)
    q = rng.uniform(-np.pi, np.pi, 6)
    np.testing.assert_allclose(ur_analytic_ik.ur5.forward_kinematics_with_tcp(*q, T_tcp), fk_flange_base(q) @ T_tcp, atol=1e-12)
    # At q = 0 the arm is stretched along base -x (UR's controller base frame, not ROS base_link).
    T0 = fk_flange_base(np.zeros(6))
    np.testing.assert_allclose(T0[:3, 3], [-0.425 - 0.39225, -(0.10915 + 0.0823), 0.089159 - 0.09465], atol=1e-9)


def test_batched_frames_match_single():
    q = np.random.default_rng(1).uniform(-3, 3, (4, 3, 6))
    frames = dh_frames(q)
    assert frames.shape == (4, 3, 7, 4, 4)
    np.testing.assert_allclose(frames[2, 1], dh_frames(q[2, 1]), atol=1e-12)


def test_fk_ik_round_trip_200_random_poses():
    setup = RobotSetup(base_position=(-0.55, 0.1, 0.02), base_yaw_deg=20.0)
    rng = np.random.default_rng(2)
    for q in _random_q(rng, 200, setup):
        T = setup.fk_tcp(q)
        sols = setup.ik_all(T, flip=False)
        assert 1 <= len(sols) <= 8
        np.testing.assert_allclose(setup.fk_tcp(sols), np.broadcast_to(T, sols.shape[:1] + (4, 4)), atol=1e-7)
        assert any(angles_equal_mod_2pi(s, q, tol=1e-6) for s in sols), q


def test_world_base_transform():
    q = np.array([0.3, -1.2, 1.0, -0.5, 1.4, 0.7])
    moved = RobotSetup(base_position=(0.1, 0.2, 0.3), base_yaw_deg=90.0)
    expected = translation((0.1, 0.2, 0.3)) @ rot_z(math.pi / 2) @ fk_flange_base(q) @ translation((0, 0, moved.gripper.flange_to_fingertips))
    np.testing.assert_allclose(moved.fk_tcp(q), expected, atol=1e-12)


def test_ik_nearest_picks_branch_and_wrap_closest_to_current():
    setup = RobotSetup()
    rng = np.random.default_rng(3)
    for q in _random_q(rng, 30):
        T = setup.fk_tcp(q)
        near = setup.ik_nearest(T, q + rng.normal(0, 0.05, 6), flip=False)
        np.testing.assert_allclose(near, q, atol=1e-6)
    # The same pose asked from q1 - 2 pi returns the wrapped solution (no needless full turn).
    q = _random_q(rng, 1)[0]
    q_wrapped = q.copy()
    q_wrapped[0] += -2 * np.pi if q[0] > 0 else 2 * np.pi
    near = setup.ik_nearest(setup.fk_tcp(q), q_wrapped + 0.01, flip=False)
    np.testing.assert_allclose(near, q_wrapped, atol=1e-6)


def test_wrist_flip_adds_the_q6_plus_pi_solutions():
    setup = RobotSetup()
    q = _random_q(np.random.default_rng(4), 1)[0]
    T = setup.fk_tcp(q)
    direct = setup.ik_all(T, flip=False)
    both = setup.ik_all(T, flip=True)
    assert len(both) == 2 * len(direct)
    # Each extra solution reaches the pose rotated 180 deg about the TCP z (= grasp approach).
    flipped = [s for s in both if not any(angles_equal_mod_2pi(s, d) for d in direct)]
    np.testing.assert_allclose(setup.fk_tcp(np.array(flipped)), np.broadcast_to(T @ rot_z(math.pi), (len(flipped), 4, 4)), atol=1e-7)


def test_flipped_solution_found_when_direct_one_is_outside_the_wrist_limit():
    lim = math.pi / 2
    setup = RobotSetup(joint_lower=(-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -lim),
                       joint_upper=(2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, lim))
    q = np.array([np.pi, -1.3, 1.6, -1.9, -1.571, 2.5])  # q6 = 2.5 is outside +-pi/2
    T = RobotSetup().fk_tcp(q)
    without = setup.ik_all(T, flip=False)
    assert not any(np.allclose(s[:5], q[:5], atol=1e-6) for s in without)
    near = setup.ik_nearest(T, q, flip=True)
    assert near is not None
    np.testing.assert_allclose(near[:5], q[:5], atol=1e-6)
    assert abs(near[5] - (2.5 - np.pi)) < 1e-6


def test_unreachable_pose_has_no_solution():
    setup = RobotSetup()
    assert len(setup.ik_all(translation((2.0, 0.0, 0.1)))) == 0
    assert setup.ik_nearest(translation((2.0, 0.0, 0.1)), np.zeros(6)) is None


def test_grasp_frame_to_tcp_convention():
    """tcp z = grasp approach, tcp y = jaw axis, TCP between the fingertips (``depth`` beyond the grasp centre)
    at the gripper's flange-to-fingertip offset; the row round-trips."""
    setup = RobotSetup()
    row = make_grasp_row([0.05, -0.1, 0.04], approach=[0.3, 0.1, -1.0], jaw_axis=[0, 1, 0], width=0.03)
    grasp = GraspRow.from_array(row)
    np.testing.assert_allclose(grasp.to_array(), row, atol=1e-12)
    T_tcp = setup.tcp_from_grasp(grasp.pose, grasp.depth)
    np.testing.assert_allclose(T_tcp[:3, 2], grasp.approach, atol=1e-12)
    np.testing.assert_allclose(T_tcp[:3, 1], grasp.rotation[:, 1], atol=1e-12)
    np.testing.assert_allclose(T_tcp[:3, 3], grasp.center + grasp.depth * grasp.approach, atol=1e-12)
    assert setup.tcp_offset == pytest.approx(setup.gripper.flange_to_fingertips)
    q = setup.ik_nearest(T_tcp, np.array(setup.home_q), flip=False)
    np.testing.assert_allclose(setup.fk_grasp(q, grasp.depth), grasp.pose, atol=1e-7)
    flange = setup.fk_flange(q)
    np.testing.assert_allclose(np.linalg.norm(flange[:3, 3] - T_tcp[:3, 3]), setup.tcp_offset, atol=1e-7)


def test_grasp_row_validation_and_orthonormalisation():
    with pytest.raises(ValueError, match="17"):
        GraspRow.from_array(np.zeros(16))
    row = make_grasp_row([0, 0, 0.1], [0, 0, -1], [1, 0, 0]).astype(np.float32)
    row[4:13] *= 1.0001  # float32 drift
    R = GraspRow.from_array(row).rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
