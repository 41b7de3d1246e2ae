"""The guarded ur_rtde driver against recording fakes of RTDEControlInterface / RTDEReceiveInterface."""

import math

import numpy as np
import pytest

from robot.kinematics import RobotSetup
from robot.motion_planning import MotionPlannerConfig, make_grasp_row, plan_grasp
from robot.ur_driver import (
    LimitViolation,
    MotionFailed,
    NoOpGripper,
    RobotiqURCapGripper,
    RobotStoppedError,
    URDriverConfig,
    pose_to_vector,
    vector_to_pose,
)
from robot.workspace import Workspace

SETUP = RobotSetup()
HOME = np.array(SETUP.home_q)


class FakeReceive:
    def __init__(self, q=HOME, setup=SETUP):
        self.q = np.array(q, float)
        self.setup = setup
        self.safety_mode, self.robot_mode = 1, 7
        self.protective = self.estop = False
        self.tcp_error = np.zeros(3)

    def getActualQ(self):
        return list(self.q)

    def getActualTCPPose(self):
        T = self.setup.world_to_base(self.setup.fk_tcp(self.q))
        T[:3, 3] += self.tcp_error
        return pose_to_vector(T)

    def getSafetyMode(self):
        return self.safety_mode

    def getRobotMode(self):
        return self.robot_mode

    def isProtectiveStopped(self):
        return self.protective

    def isEmergencyStopped(self):
        return self.estop

    def disconnect(self):
        pass


class FakeControl:
    """Records every call; motions complete instantly by moving the fake receive's joints."""

    def __init__(self, receive):
        self.receive = receive
        self.calls = []
        self.fail_next_move = False

    def _move(self, name, args, q_final):
        self.calls.append((name, args))
        if self.fail_next_move:
            self.receive.protective = True
            return False
        self.receive.q = np.asarray(q_final, float)
        return True

    def moveJ(self, *args):
        target = args[0][-1][:6] if isinstance(args[0][0], list) else args[0]
        return self._move("moveJ", args, target)

    def moveL(self, *args):
        T = SETUP.T_world_base @ vector_to_pose(args[0])
        return self._move("moveL", args, SETUP.ik_nearest(T, self.receive.q, flip=False))

    def setTcp(self, tcp):
        self.calls.append(("setTcp", (tcp,)))
        return True

    def isProgramRunning(self):
        return True

    def getAsyncOperationProgress(self):
        return -1

    def stopJ(self, *args):
        self.calls.append(("stopJ", args))

    def stopScript(self):
        self.calls.append(("stopScript", ()))

    def disconnect(self):
        pass

    def motions(self):
        return [c for c in self.calls if c[0] in ("moveJ", "moveL")]


def make_driver(q=HOME, **cfg):
    receive = FakeReceive(q)
    control = FakeControl(receive)
    gripper = NoOpGripper()
    driver = URDriverConfig(robot_ip="10.0.0.2", **cfg).setup(
        control_factory=lambda ip: control, receive_factory=lambda ip: receive, gripper=gripper)
    return driver, control, receive, gripper


def top_down_plan(q_start=HOME):
    plan = plan_grasp(make_grasp_row([0.0, 0.0, 0.03], [0, 0, -1], [0, 1, 0]), q_start)
    assert plan.feasible, plan.reason
    return plan


def test_connect_sets_the_tcp_and_verifies_kinematics():
    driver, control, receive, _ = make_driver()
    with driver:
        assert control.calls[0] == ("setTcp", ([0.0, 0.0, SETUP.gripper.flange_to_fingertips, 0.0, 0.0, 0.0],))
    receive = FakeReceive()
    receive.tcp_error = np.array([0.0, 0.01, 0.0])  # the controller disagrees with our FK by 1 cm
    bad = URDriverConfig(robot_ip="x").setup(control_factory=lambda ip: FakeControl(receive), receive_factory=lambda ip: receive)
    with pytest.raises(RuntimeError, match="differs from our kinematics"):
        bad.connect()


def test_joint_approach_sends_movej_in_order_with_the_planned_targets():
    driver, control, receive, gripper = make_driver(approach="joint")
    plan = top_down_plan()
    with driver:
        report = driver.execute_grasp_plan(plan)
    moves = control.motions()
    assert [m[0] for m in moves] == ["moveJ", "moveJ", "moveJ"]
    for (name, args), q in zip(moves, [plan.q_pre, plan.q_grasp, plan.q_post]):
        np.testing.assert_allclose(args[0], q)
        assert args[1] <= driver.limits.max_joint_speed and args[2] <= driver.limits.max_joint_acceleration
    assert moves[1][1][1] < driver.config.joint_speed  # approach slowed to ~linear_speed
    assert [c[0] for c in gripper.calls] == ["open", "close"]
    assert gripper.calls[0][1] == pytest.approx(plan.open_width)
    assert report.steps == ["open", "pre-grasp", "grasp", "close", "lift"] and not report.dry_run
    np.testing.assert_allclose(report.final_q, plan.q_post)


def test_linear_approach_sends_movel_poses_in_the_base_frame():
    driver, control, _, _ = make_driver(approach="linear")
    plan = top_down_plan()
    with driver:
        driver.execute_grasp_plan(plan)
    moves = control.motions()
    assert [m[0] for m in moves] == ["moveJ", "moveL", "moveL"]
    np.testing.assert_allclose(moves[0][1][0], plan.q_pre)
    for (_, args), T in zip(moves[1:], [plan.T_grasp, plan.T_post]):
        np.testing.assert_allclose(vector_to_pose(args[0]), SETUP.world_to_base(T), atol=1e-9)
        assert args[1] == pytest.approx(driver.config.linear_speed)


def test_out_of_workspace_target_is_refused_and_nothing_sent():
    driver, control, _, _ = make_driver()
    up = np.array([math.pi, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0])  # arm straight up: TCP ~1 m high
    assert SETUP.fk_tcp(up)[2, 3] > driver.limits.workspace.upper[2]
    with driver:
        with pytest.raises(LimitViolation, match="workspace"):
            driver.move_j(up)
        T = SETUP.fk_tcp(HOME)
        T[2, 3] = 0.9
        with pytest.raises(LimitViolation, match="workspace"):
            driver.move_l(T)
    assert control.motions() == []


def test_joint_path_leaving_the_box_midway_is_refused():
    """Both ends inside the box, but the shoulder turns the long way round, behind the base."""
    driver, control, receive, _ = make_driver()
    a, b = HOME.copy(), HOME.copy()
    a[0], b[0] = math.pi + 1.4 - 2 * math.pi, math.pi - 1.4  # facing +-80 deg off the table, q1 = -1.74 / +1.74
    for q in (a, b):
        p = SETUP.fk_tcp(q)[:3, 3]
        assert np.all(p >= driver.limits.workspace.lower) and np.all(p <= driver.limits.workspace.upper), p
    assert SETUP.fk_tcp((a + b) / 2)[0, 3] < driver.limits.workspace.lower[0]  # q1 = 0: arm behind the base
    receive.q = a
    with driver:
        with pytest.raises(LimitViolation, match="workspace"):
            driver.move_j(b)
    assert control.motions() == []


def test_over_speed_and_joint_limit_commands_are_refused():
    driver, control, _, _ = make_driver()
    with driver:
        with pytest.raises(LimitViolation, match="speed"):
            driver.move_j(HOME + 0.05, speed=3.0)
        with pytest.raises(LimitViolation, match="acceleration"):
            driver.move_j(HOME + 0.05, acceleration=10.0)
        with pytest.raises(LimitViolation, match="speed"):
            driver.move_l(SETUP.fk_tcp(HOME), speed=1.0)
        beyond = HOME.copy()
        beyond[2] = 3.5  # elbow past +-pi
        with pytest.raises(LimitViolation, match="joint limits"):
            driver.move_j(beyond)
        with pytest.raises(LimitViolation, match="speed"):
            driver.move_j_path([HOME + 0.05, HOME + 0.1], [0.5, 2.0], [0.5, 0.5], [0.01, 0.0])
    assert control.motions() == []


def test_dry_run_connects_to_nothing_and_sends_nothing():
    def refuse(ip):
        raise AssertionError("a dry run must not connect")

    gripper = NoOpGripper()
    driver = URDriverConfig(dry_run=True).setup(control_factory=refuse, receive_factory=refuse, gripper=gripper)
    plan = top_down_plan()
    with driver:
        report = driver.execute_grasp_plan(plan)
    assert report.dry_run and report.steps[-1] == "lift"
    assert gripper.calls == []
    names = [c[0] for c in driver.commands]
    # the default approach: moveJ to the pre-grasp, then straight moveL in and up (what the planner checked)
    assert names == ["gripper.open", "moveJ", "moveL", "gripper.close", "moveL"]
    # Limits still apply in a dry run.
    with pytest.raises(LimitViolation):
        driver.move_j(HOME, speed=5.0)


def test_protective_stop_raises_a_clear_error_before_anything_is_sent():
    driver, control, receive, gripper = make_driver()
    receive.protective = True
    with pytest.raises(RobotStoppedError, match="protective-stopped"):
        driver.connect()
    receive.protective, receive.estop = False, True
    with pytest.raises(RobotStoppedError, match="emergency"):
        driver.connect()
    receive.estop, receive.safety_mode = False, 5
    with pytest.raises(RobotStoppedError, match="SAFEGUARD_STOP"):
        driver.connect()
    receive.safety_mode, receive.robot_mode = 1, 3
    with pytest.raises(RobotStoppedError, match="POWER_OFF"):
        driver.connect()
    assert control.motions() == [] and gripper.calls == []


def test_stop_during_execution_is_reported_as_a_stop():
    driver, control, receive, _ = make_driver()
    plan = top_down_plan()
    with driver:
        driver.move_j(HOME + 0.01)  # fine
        receive.protective = True
        with pytest.raises(RobotStoppedError, match="protective"):
            driver.execute_grasp_plan(plan)
        receive.protective = False
        receive.q = HOME.copy()
        control.fail_next_move = True
        with pytest.raises(RobotStoppedError, match="protective"):
            driver.move_j(HOME + 0.02)
        receive.protective = False
        control.fail_next_move = False
    # A refused move without a stop is a MotionFailed.
    driver, control, receive, _ = make_driver()
    with driver:
        control._move = lambda name, args, q: control.calls.append((name, args)) or False
        with pytest.raises(MotionFailed):
            driver.move_j(HOME + 0.02)


def test_plan_from_another_start_or_infeasible_plan_is_refused():
    driver, control, receive, _ = make_driver(q=HOME + 0.2)
    with driver:
        with pytest.raises(LimitViolation, match="plan again"):
            driver.execute_grasp_plan(top_down_plan())
        infeasible = plan_grasp(make_grasp_row([2.0, 0, 0.1], [0, 0, -1], [0, 1, 0]), HOME)
        with pytest.raises(ValueError, match="infeasible"):
            driver.execute_grasp_plan(infeasible)
    assert control.motions() == []


class FakeURCapSocket:
    """The Robotiq URCap's line protocol, simulated."""

    def __init__(self):
        self.vars = {"ACT": 0, "STA": 0, "POS": 0, "OBJ": 3, "GTO": 0}
        self.sent = []
        self._out = b""

    def sendall(self, data):
        line = data.decode().strip()
        self.sent.append(line)
        words = line.split()
        if words[0] == "SET":
            for k, v in zip(words[1::2], words[2::2]):
                self.vars[k] = int(v)
            if self.vars.get("ACT") == 1:
                self.vars["STA"] = 3
            if self.vars.get("GTO") == 1:
                target = self.vars.get("POS", 0)
                # closing on a 30 mm object stops at its width
                self.vars["POS"] = min(target, int(255 * (1 - 0.03 / 0.085)))
                self.vars["OBJ"] = 2 if target > self.vars["POS"] else 3
            self._out += b"ack\n"
        else:
            self._out += f"{words[1]} {self.vars[words[1]]}\n".encode()

    def recv(self, n):
        out, self._out = self._out[:n], self._out[n:]
        return out


def test_robotiq_urcap_gripper_protocol():
    sock = FakeURCapSocket()
    g = RobotiqURCapGripper("10.0.0.2", socket_factory=lambda addr, timeout: sock, sleep=lambda s: None)
    g.open(0.05)
    assert "SET ACT 1" in sock.sent
    assert any(s.startswith("SET POS 105 SPE 255 FOR 100 GTO 1") for s in sock.sent)
    g.close()
    assert g.width() == pytest.approx(0.03, abs=0.001)


def test_execute_cli_dry_run(tmp_path, capsys):
    from robot.execute_cli import ExecuteCLIConfig, main

    grasps = np.stack([make_grasp_row([2.0, 0, 0.1], [0, 0, -1], [0, 1, 0]), make_grasp_row([0.0, 0, 0.03], [0, 0, -1], [0, 1, 0])])
    np.save(tmp_path / "g.npy", grasps)
    np.save(tmp_path / "cloud.npy", np.random.default_rng(0).uniform([0.2, 0.2, 0.0], [0.3, 0.3, 0.1], (500, 3)))
    assert main(ExecuteCLIConfig(grasps=tmp_path / "g.npy", scene_points=tmp_path / "cloud.npy", dry_run=True)) == 0
    out = capsys.readouterr().out
    assert "unreachable" in out and "would send moveJ" in out and "done (dry run)" in out
    np.save(tmp_path / "bad.npy", grasps[:1])
    assert main(ExecuteCLIConfig(grasps=tmp_path / "bad.npy", dry_run=True)) == 1  # nothing feasible
    np.save(tmp_path / "wrong.npy", np.zeros((3, 16)))
    assert main(ExecuteCLIConfig(grasps=tmp_path / "wrong.npy", dry_run=True)) == 2
    assert main(ExecuteCLIConfig(grasps=tmp_path / "g.npy")) == 2  # no robot IP and no dry run


@pytest.mark.parametrize("mangle, message", [
    (lambda r: r.__setitem__(slice(4, 13), (np.eye(3) * [1.0, 1.0, 1.3]).ravel()), "not a rotation matrix"),
    (lambda r: r.__setitem__(slice(4, 13), np.diag([1.0, -1.0, 1.0]).ravel()), "not a rotation matrix"),  # a mirror
    (lambda r: r.__setitem__(1, -0.01), "must not be negative"),
    (lambda r: r.__setitem__(14, np.nan), "NaN"),
])
def test_every_executor_refuses_the_same_bad_grasp(tmp_path, capsys, mangle, message):
    """One validator (robot.hardware.grasp_row.GraspRow): lerftogo-execute --dry-run refuses what lerftogo-sim-execute
    refuses, with the same sentence naming the file and the row, exit 2, and nothing sent or written."""
    from robot.execute_cli import ExecuteCLIConfig, main as execute_main
    from robot.sim.execute_cli import SimExecuteConfig, main as sim_main

    good = make_grasp_row([0.0, 0, 0.03], [0, 0, -1], [0, 1, 0])
    bad = good.copy()
    mangle(bad)
    path = tmp_path / "g.npy"
    np.save(path, np.stack([good, bad]))
    assert execute_main(ExecuteCLIConfig(grasps=path, dry_run=True)) == 2
    dry = capsys.readouterr().out
    assert sim_main(SimExecuteConfig(scene="mugs", grasps=path, output=tmp_path / "out.json")) == 2
    sim = capsys.readouterr().out
    for out in (" ".join(dry.split()), " ".join(sim.split())):
        assert f"{path}: grasp 1:" in out and message in out
    assert "would send" not in dry and not (tmp_path / "out.json").exists()


# A grasp whose joint-space transit from home swings the TCP over the workspace box's 0.75 m ceiling
# (found by sampling; before the planner shared the driver's workspace it was called feasible).
OVER_THE_TOP = make_grasp_row([0.36, -0.302, 0.162], [0.133, -0.963, 0.234], [0.337, -1.084, -0.746])


def test_planner_refuses_what_the_driver_workspace_guard_refuses():
    plan = plan_grasp(OVER_THE_TOP, HOME)
    assert not plan.feasible and "workspace box" in plan.reason and "transit to pre-grasp" in plan.reason
    # the driver's guard, on the branch the planner would otherwise have picked, says the same
    driver, control, _, _ = make_driver()
    loose = plan_grasp(OVER_THE_TOP, HOME, config=MotionPlannerConfig(workspace=Workspace(upper=(0.65, 0.65, 5.0))))
    assert loose.feasible, loose.reason
    with driver, pytest.raises(LimitViolation, match="workspace box"):
        driver.execute_grasp_plan(loose)
    assert control.motions() == []


def test_execute_cli_tries_the_next_grasp_after_a_workspace_refusal(tmp_path, capsys):
    from robot.execute_cli import ExecuteCLIConfig, main

    np.save(tmp_path / "g.npy", np.stack([OVER_THE_TOP, make_grasp_row([0.0, 0, 0.03], [0, 0, -1], [0, 1, 0])]))
    assert main(ExecuteCLIConfig(grasps=tmp_path / "g.npy", dry_run=True)) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "workspace box" in out and "executing grasp 1" in out and "done (dry run)" in out
