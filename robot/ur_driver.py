"""A guarded UR5 driver over ``ur_rtde``: every command is checked against a world-frame workspace box
for the TCP, the joint limits and speed/acceleration caps *before* anything is sent, the safety
state (emergency stop, protective stop, safeguard stop, robot mode) is checked before each motion,
and a dry run validates and prints everything while sending nothing.

The ``ur_rtde`` interfaces are created through injected factories (tests pass fakes that record the
calls). Poses sent to ``moveL`` are the TCP in the controller's base frame as ``[x, y, z, rx, ry, rz]``
(rotation vector), which is the frame ``ur_analytic_ik`` works in (see ``robot/kinematics.py``); on
connecting, the driver sets the controller's TCP to ours and checks that the controller's reported
TCP pose equals our forward kinematics of its joint angles, so a base-frame or TCP mix-up stops the
session before the first motion.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from typing import Any, Callable, List, Literal, Optional, Protocol, Sequence, Tuple

import numpy as np
from jaxtyping import Float
from rich.console import Console
from scipy.spatial.transform import Rotation

from robot.hardware.gripper import DEFAULT_GRIPPER
from robot.kinematics import RobotSetup
from robot.motion_planning import GraspPlan
from robot.workspace import Workspace

CONSOLE = Console(width=120)

SAFETY_MODES = {
    1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
    10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
ROBOT_MODES = {
    -1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF", 4: "POWER_ON",
    5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE",
}
SAFETY_OK = (1, 2)
ROBOT_MODE_RUNNING = 7


class RobotStoppedError(RuntimeError):
    """The arm is stopped (e-stop, protective or safeguard stop, not running): no command was sent."""


class LimitViolation(ValueError):
    """A command would leave the workspace box, a joint limit or a speed cap: nothing was sent."""


class MotionFailed(RuntimeError):
    """The controller refused or aborted a motion without being in a stop state."""


# -- the ur_rtde surface we use (for type checking and for the test fakes) ------------------------
class ControlInterface(Protocol):
    def moveJ(self, *args: Any, **kwargs: Any) -> bool: ...
    def moveL(self, *args: Any, **kwargs: Any) -> bool: ...
    def stopJ(self, a: float = ..., asynchronous: bool = ...) -> None: ...
    def setTcp(self, tcp_offset: List[float]) -> bool: ...
    def isProgramRunning(self) -> bool: ...
    def getAsyncOperationProgress(self) -> int: ...
    def stopScript(self) -> None: ...
    def disconnect(self) -> None: ...


class ReceiveInterface(Protocol):
    def getActualQ(self) -> List[float]: ...
    def getActualTCPPose(self) -> List[float]: ...
    def getSafetyMode(self) -> int: ...
    def getRobotMode(self) -> int: ...
    def isProtectiveStopped(self) -> bool: ...
    def isEmergencyStopped(self) -> bool: ...
    def disconnect(self) -> None: ...


def _rtde_control(ip: str) -> ControlInterface:
    import rtde_control

    return rtde_control.RTDEControlInterface(ip)


def _rtde_receive(ip: str) -> ReceiveInterface:
    import rtde_receive

    return rtde_receive.RTDEReceiveInterface(ip)


# -- grippers ----------------------------------------------------------------------------------------
class Gripper(Protocol):
    """A parallel-jaw gripper: widths in metres between the finger pads."""

    max_width: float

    def open(self, width: Optional[float] = None) -> None: ...
    def close(self) -> None: ...
    def width(self) -> float: ...


class NoOpGripper:
    """Stands in when no gripper is attached (or in a dry run): remembers what it was told."""

    def __init__(self, max_width: float = DEFAULT_GRIPPER.max_opening) -> None:
        self.max_width = max_width
        self._width = max_width
        self.calls: List[Tuple[str, Optional[float]]] = []

    def open(self, width: Optional[float] = None) -> None:
        self._width = self.max_width if width is None else min(width, self.max_width)
        self.calls.append(("open", self._width))

    def close(self) -> None:
        self._width = 0.0
        self.calls.append(("close", None))

    def width(self) -> float:
        return self._width


class RobotiqURCapGripper:
    """A Robotiq 2F-85 through the Robotiq URCap's socket server on the robot controller (port 63352).

    The URCap speaks a line protocol: ``SET POS 128 SPE 255 FOR 50 GTO 1`` (answer ``ack``) and
    ``GET POS`` (answer ``POS 128``). POS runs 0 (open, 85 mm) .. 255 (closed); OBJ reports 0 while
    moving, 1/2 when the fingers stopped on an object, 3 at the requested position.
    """

    def __init__(self, host: str, port: int = 63352, max_width: float = DEFAULT_GRIPPER.max_opening, speed: int = 255, force: int = 100,
                 timeout_s: float = 5.0, socket_factory: Callable[..., Any] = socket.create_connection,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.max_width = max_width
        self.speed, self.force, self.timeout_s, self._sleep = speed, force, timeout_s, sleep
        self._sock = socket_factory((host, port), timeout=timeout_s)
        self._buf = b""

    def _request(self, line: str) -> str:
        self._sock.sendall((line + "\n").encode())
        while b"\n" not in self._buf:
            chunk = self._sock.recv(1024)
            if not chunk:
                raise ConnectionError("the Robotiq URCap closed the connection")
            self._buf += chunk
        reply, self._buf = self._buf.split(b"\n", 1)
        return reply.decode().strip()

    def _set(self, **values: int) -> None:
        cmd = "SET " + " ".join(f"{k.upper()} {int(v)}" for k, v in values.items())
        if self._request(cmd) != "ack":
            raise RuntimeError(f"Robotiq gripper did not acknowledge {cmd!r}")

    def _get(self, var: str) -> int:
        reply = self._request(f"GET {var}").split()
        if len(reply) != 2 or reply[0] != var:
            raise RuntimeError(f"unexpected reply from the Robotiq gripper to GET {var}: {' '.join(reply)!r}")
        return int(reply[1])

    def activate(self) -> None:
        if self._get("STA") == 3:
            return
        self._set(act=1)
        self._wait(lambda: self._get("STA") == 3, "activation")

    def _wait(self, done: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + self.timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise TimeoutError(f"Robotiq gripper {what} did not finish within {self.timeout_s:.0f} s")
            self._sleep(0.02)

    def _move(self, pos: int) -> None:
        self.activate()
        self._set(pos=pos, spe=self.speed, **{"for": self.force}, gto=1)
        self._wait(lambda: self._get("OBJ") != 0, "motion")

    def open(self, width: Optional[float] = None) -> None:
        w = self.max_width if width is None else float(np.clip(width, 0.0, self.max_width))
        self._move(int(round(255 * (1.0 - w / self.max_width))))

    def close(self) -> None:
        self._move(255)

    def width(self) -> float:
        return self.max_width * (1.0 - self._get("POS") / 255.0)


# -- configuration ------------------------------------------------------------------------------------
@dataclass
class SafetyLimits:
    """Hard limits checked before any command leaves the computer (world frame, metres, radians)."""

    workspace: Workspace = field(default_factory=Workspace)
    """Box the TCP must stay in at every checked point of every motion: the same definition (and, in
    ``lerftogo-execute``, the same object) the motion planner checks its grasps against."""
    max_joint_speed: float = 1.0
    max_joint_acceleration: float = 1.5
    max_linear_speed: float = 0.25
    max_linear_acceleration: float = 1.2


@dataclass
class URDriverConfig:
    _target: type = field(default_factory=lambda: URDriver)
    robot_ip: str = ""
    robot: RobotSetup = field(default_factory=RobotSetup)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    joint_speed: float = 0.5
    """rad/s, leading joint, for moves between waypoints."""
    joint_acceleration: float = 0.8
    linear_speed: float = 0.05
    """m/s for the approach and the lift (joint-space moves are slowed to about this TCP speed)."""
    linear_acceleration: float = 0.5
    approach: Literal["joint", "linear"] = "linear"
    """'linear': moveL to the planned TCP poses (a straight line: what the motion planner checks by default,
    ``MotionPlannerConfig.approach_path``); 'joint': moveJ to the planned configurations (for plans made with
    ``approach_path="joint"``)."""
    dry_run: bool = False
    """Validate and print every command, send none (no connection is made)."""
    dry_run_q: Optional[Tuple[float, ...]] = None
    """Joint angles the dry run pretends the arm is at (default: the robot's home)."""
    gripper: Literal["none", "robotiq"] = "none"
    set_tcp: bool = True
    """Set the controller's TCP to ``robot.tcp_offset`` on connecting (moveL poses and speeds refer to it)."""
    verify_kinematics: bool = True
    kinematics_tolerance: float = 0.005
    """Max disagreement (m) between the controller's TCP pose and our FK before we refuse to run."""
    start_tolerance: float = 0.05
    """A plan is executed only if the arm is within this (rad, any joint) of the plan's start."""
    hold_min_width: float = 0.003
    """After closing, a width above this means something is between the fingers."""

    def setup(self, control_factory: Optional[Callable[[str], ControlInterface]] = None,
              receive_factory: Optional[Callable[[str], ReceiveInterface]] = None,
              gripper: Optional[Gripper] = None) -> "URDriver":
        return self._target(self, control_factory=control_factory, receive_factory=receive_factory, gripper=gripper)


@dataclass
class ExecutionReport:
    steps: List[str]
    dry_run: bool
    width_after_close: Optional[float] = None
    holding: Optional[bool] = None
    """Whether the fingers stopped on something (None if unknown, e.g. dry run or no gripper)."""
    final_q: Optional[Float[np.ndarray, "6"]] = None


def pose_to_vector(T: Float[np.ndarray, "4 4"]) -> List[float]:
    """4x4 pose -> ur_rtde's [x, y, z, rx, ry, rz] (rotation vector)."""
    return [*map(float, T[:3, 3]), *map(float, Rotation.from_matrix(T[:3, :3]).as_rotvec())]


def vector_to_pose(v: Sequence[float]) -> Float[np.ndarray, "4 4"]:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(v[3:6], float)).as_matrix()
    T[:3, 3] = v[:3]
    return T


class URDriver:
    """Guarded motions for one UR5 session (use as a context manager, or call connect/close)."""

    def __init__(self, config: URDriverConfig, control_factory: Optional[Callable[[str], ControlInterface]] = None,
                 receive_factory: Optional[Callable[[str], ReceiveInterface]] = None,
                 gripper: Optional[Gripper] = None, console: Console = CONSOLE) -> None:
        self.config = config
        self.robot = config.robot
        self.limits = config.limits
        self._control_factory = control_factory or _rtde_control
        self._receive_factory = receive_factory or _rtde_receive
        self.control: Optional[ControlInterface] = None
        self.receive: Optional[ReceiveInterface] = None
        self.console = console
        self._gripper = gripper
        q0 = config.dry_run_q if config.dry_run_q is not None else self.robot.home_q
        self._dry_q = np.asarray(q0, float)
        self.commands: List[Tuple[str, Any]] = []
        """Dry run: every command that would have been sent, in order."""

    # -- session --------------------------------------------------------------------------------
    @property
    def dry_run(self) -> bool:
        return self.config.dry_run

    @property
    def gripper(self) -> Gripper:
        if self._gripper is None:
            if self.config.gripper == "robotiq" and not self.dry_run:
                g = RobotiqURCapGripper(self.config.robot_ip)
                g.activate()
                self._gripper = g
            else:
                self._gripper = NoOpGripper()
        return self._gripper

    def connect(self) -> "URDriver":
        if self.dry_run or self.receive is not None:
            return self
        if not self.config.robot_ip:
            raise ValueError("no robot IP given (use dry run to plan without a robot)")
        try:
            self.receive = self._receive_factory(self.config.robot_ip)
            self.check_safe()
            self.control = self._control_factory(self.config.robot_ip)
            if self.config.set_tcp:
                self.control.setTcp([0.0, 0.0, float(self.robot.tcp_offset), 0.0, 0.0, 0.0])
            if self.config.verify_kinematics:
                self.verify_kinematics()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        for iface in (self.control, self.receive):
            if iface is not None:
                try:
                    if iface is self.control:
                        self.control.stopScript()
                    iface.disconnect()
                except Exception:  # closing must not mask the error that brought us here
                    pass
        self.control = self.receive = None

    def __enter__(self) -> "URDriver":
        return self.connect()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _require(self) -> Tuple[ControlInterface, ReceiveInterface]:
        if self.control is None or self.receive is None:
            self.connect()
        assert self.control is not None and self.receive is not None
        return self.control, self.receive

    # -- state ------------------------------------------------------------------------------------
    def check_safe(self) -> None:
        """Raise :class:`RobotStoppedError` with what to do, unless the arm is running normally."""
        if self.dry_run:
            return
        if self.receive is None:
            self.connect()
        r = self.receive
        assert r is not None
        if r.isEmergencyStopped():
            raise RobotStoppedError("the robot is emergency-stopped: release the e-stop and re-enable the arm on the teach pendant")
        if r.isProtectiveStopped():
            raise RobotStoppedError("the robot is protective-stopped: remove the cause, then unlock the stop on the teach pendant")
        mode = int(r.getSafetyMode())
        if mode not in SAFETY_OK:
            raise RobotStoppedError(f"the robot's safety mode is {SAFETY_MODES.get(mode, mode)}: clear it on the teach pendant")
        robot_mode = int(r.getRobotMode())
        if robot_mode != ROBOT_MODE_RUNNING:
            raise RobotStoppedError(
                f"the robot is in mode {ROBOT_MODES.get(robot_mode, robot_mode)}, not RUNNING: power it on and release the brakes")
        if self.control is not None and not self.control.isProgramRunning():
            raise RobotStoppedError("the ur_rtde control script is not running on the robot (stopped from the pendant?): reconnect")

    def current_q(self) -> Float[np.ndarray, "6"]:
        if self.dry_run:
            return self._dry_q.copy()
        _, r = self._require()
        return np.asarray(r.getActualQ(), float)

    def verify_kinematics(self) -> None:
        """Compare the controller's TCP pose with our FK of its joint angles (frames and TCP agree?)."""
        _, r = self._require()
        q = np.asarray(r.getActualQ(), float)
        reported = vector_to_pose(r.getActualTCPPose())
        ours = self.robot.world_to_base(self.robot.fk_tcp(q))
        err = float(np.linalg.norm(reported[:3, 3] - ours[:3, 3]))
        ang = float(np.linalg.norm(Rotation.from_matrix(reported[:3, :3].T @ ours[:3, :3]).as_rotvec()))
        if err > self.config.kinematics_tolerance or ang > math.radians(1.0):
            raise RuntimeError(
                f"the controller's TCP pose differs from our kinematics by {err * 1000:.1f} mm / {math.degrees(ang):.1f} deg: "
                "check the TCP offset and that the robot is a UR5 with standard DH parameters")

    # -- validation (pure: nothing is sent) ----------------------------------------------------------
    def _check_tcp_points(self, points: np.ndarray, what: str) -> None:
        reason = self.limits.workspace.violation(points, what)
        if reason:
            raise LimitViolation(reason)

    def _check_speeds(self, speed: float, acceleration: float, linear: bool, what: str) -> None:
        vmax = self.limits.max_linear_speed if linear else self.limits.max_joint_speed
        amax = self.limits.max_linear_acceleration if linear else self.limits.max_joint_acceleration
        unit = "m/s" if linear else "rad/s"
        if not (0 < speed <= vmax + 1e-12):
            raise LimitViolation(f"{what}: speed {speed:.3f} {unit} is outside (0, {vmax}]")
        if not (0 < acceleration <= amax + 1e-12):
            raise LimitViolation(f"{what}: acceleration {acceleration:.3f} {unit}^2 is outside (0, {amax}]")

    def validate_joint_path(self, waypoints: Sequence[np.ndarray], speeds: Sequence[float], accelerations: Sequence[float],
                            q_from: Optional[np.ndarray] = None, what: str = "moveJ") -> None:
        """Joint limits at every waypoint, speed caps, and the TCP inside the box all along the
        joint-space straight lines q_from -> waypoint 1 -> ... (as the controller interpolates)."""
        q_prev = self.current_q() if q_from is None else np.asarray(q_from, float)
        chain = [q_prev]
        for i, (q, v, a) in enumerate(zip(waypoints, speeds, accelerations)):
            q = np.asarray(q, float).reshape(-1)
            label = f"{what} waypoint {i}"
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise LimitViolation(f"{label}: a joint target needs 6 finite angles")
            if not self.robot.within_limits(q):
                raise LimitViolation(f"{label}: joint target {np.round(q, 3).tolist()} is outside the joint limits")
            self._check_speeds(float(v), float(a), linear=False, what=label)
            chain.append(q)
        reason = self.limits.workspace.joint_path_violation(self.robot, chain, what)
        if reason:
            raise LimitViolation(reason)

    def validate_linear(self, targets: Sequence[np.ndarray], speed: float, acceleration: float,
                        q_from: Optional[np.ndarray] = None, what: str = "moveL") -> List[np.ndarray]:
        """Speed caps, the TCP inside the box along each straight segment, and every target reachable
        without an IK branch change. Returns the joint solutions the controller is expected to reach."""
        self._check_speeds(speed, acceleration, linear=True, what=what)
        q_prev = self.current_q() if q_from is None else np.asarray(q_from, float)
        p_prev = self.robot.fk_tcp(q_prev)[:3, 3]
        self._check_tcp_points(p_prev[None], f"{what} start")
        qs = []
        for i, T in enumerate(targets):
            T = np.asarray(T, float)
            self._check_tcp_points(T[:3, 3][None], f"{what} target {i}")  # a box is convex: ends inside = segment inside
            q = self.robot.ik_nearest(T, q_prev, flip=False)
            if q is None:
                raise LimitViolation(f"{what} target {i} is unreachable within the joint limits")
            qs.append(q)
            q_prev = q
        return qs

    # -- motion ---------------------------------------------------------------------------------------
    def _send(self, name: str, *args: Any, **kwargs: Any) -> Any:
        if self.dry_run:
            self.commands.append((name, args))
            self.console.print(f"[cyan]dry run[/cyan] would send {name}{_short(args)}")
            return True
        self.check_safe()
        control, _ = self._require()
        ok = getattr(control, name)(*args, **kwargs)
        if ok is False:
            self.check_safe()  # raises with the stop reason if that is why
            raise MotionFailed(f"the controller rejected or aborted {name} (no stop is active; see the pendant log)")
        return ok

    def move_j(self, q: Float[np.ndarray, "6"], speed: Optional[float] = None, acceleration: Optional[float] = None) -> None:
        """Joint-space move to ``q`` (the UR interpolates linearly in joint space)."""
        v = self.config.joint_speed if speed is None else speed
        a = self.config.joint_acceleration if acceleration is None else acceleration
        q = np.asarray(q, float)
        self.validate_joint_path([q], [v], [a])
        self._send("moveJ", [float(x) for x in q], float(v), float(a), False)
        if self.dry_run:
            self._dry_q = q.copy()

    def move_j_path(self, waypoints: Sequence[np.ndarray], speeds: Sequence[float], accelerations: Sequence[float],
                    blends: Sequence[float], asynchronous: bool = False) -> None:
        """Blended joint-space path (ur_rtde's ``moveJ(path)``: rows ``[q1..q6, speed, acc, blend]``)."""
        n = len(waypoints)
        if not (len(speeds) == len(accelerations) == len(blends) == n) or n == 0:
            raise ValueError("waypoints, speeds, accelerations and blends need the same non-zero length")
        self.validate_joint_path(waypoints, speeds, accelerations, what="moveJ path")
        if any(b < 0 for b in blends) or blends[-1] != 0:
            raise LimitViolation("moveJ path: blend radii must be >= 0 and the last one 0")
        path = [[*map(float, q), float(v), float(a), float(b)] for q, v, a, b in zip(waypoints, speeds, accelerations, blends)]
        self._send("moveJ", path, asynchronous)
        if self.dry_run:
            self._dry_q = np.asarray(waypoints[-1], float).copy()

    def move_l(self, T_world_tcp: Float[np.ndarray, "4 4"], speed: Optional[float] = None,
               acceleration: Optional[float] = None) -> None:
        """Straight-line TCP move to a world pose."""
        v = self.config.linear_speed if speed is None else speed
        a = self.config.linear_acceleration if acceleration is None else acceleration
        (q_expected,) = self.validate_linear([T_world_tcp], v, a)
        self._send("moveL", pose_to_vector(self.robot.world_to_base(np.asarray(T_world_tcp, float))), float(v), float(a), False)
        if self.dry_run:
            self._dry_q = q_expected

    def async_progress(self) -> int:
        """ur_rtde's progress of the running asynchronous move (< 0: none running)."""
        if self.dry_run:
            return -1
        control, _ = self._require()
        return int(control.getAsyncOperationProgress())

    def stop(self) -> None:
        if self.dry_run or self.control is None:
            return
        self.control.stopJ(2.0, False)

    # -- grasp execution ----------------------------------------------------------------------------------
    def _approach_joint_speed(self, q0: np.ndarray, q1: np.ndarray, distance: float) -> float:
        """Leading-joint speed that moves the TCP at about ``linear_speed`` over ``distance`` metres."""
        span = float(np.max(np.abs(q1 - q0)))
        if distance <= 1e-9 or span <= 1e-9:
            return self.config.joint_speed
        return float(min(self.config.joint_speed, span * self.config.linear_speed / distance))

    def execute_grasp_plan(self, plan: GraspPlan) -> ExecutionReport:
        """Open, moveJ to the pre-grasp, approach, close, lift. The whole sequence is validated first."""
        if not plan.feasible:
            raise ValueError(f"refusing to execute an infeasible plan: {plan.reason}")
        assert plan.q_pre is not None and plan.q_grasp is not None and plan.q_post is not None
        self.check_safe()
        q_now = self.current_q()
        if plan.q_start is not None and float(np.max(np.abs(q_now - plan.q_start))) > self.config.start_tolerance:
            raise LimitViolation("the arm is not where the plan starts (it moved since planning): plan again from the current joints")
        d_approach = float(np.linalg.norm(plan.T_grasp[:3, 3] - plan.T_pre[:3, 3]))
        d_lift = float(np.linalg.norm(plan.T_post[:3, 3] - plan.T_grasp[:3, 3]))
        v_app = self._approach_joint_speed(plan.q_pre, plan.q_grasp, d_approach)
        v_lift = self._approach_joint_speed(plan.q_grasp, plan.q_post, d_lift)
        a = self.config.joint_acceleration
        # Validate everything before the first command.
        self.validate_joint_path([plan.q_pre], [self.config.joint_speed], [a], q_from=q_now, what="transit to pre-grasp")
        if self.config.approach == "joint":
            self.validate_joint_path([plan.q_grasp, plan.q_post], [v_app, v_lift], [a, a], q_from=plan.q_pre,
                                     what="approach and lift")
        else:
            self.validate_linear([plan.T_grasp, plan.T_post], self.config.linear_speed, self.config.linear_acceleration,
                                 q_from=plan.q_pre, what="approach and lift")
        steps: List[str] = []
        gripper = self.gripper
        if self.dry_run:
            self.commands.append(("gripper.open", (plan.open_width,)))
            self.console.print(f"[cyan]dry run[/cyan] would open the gripper to {plan.open_width * 1000:.0f} mm")
        else:
            gripper.open(plan.open_width)
        steps.append("open")
        self.move_j(plan.q_pre)
        steps.append("pre-grasp")
        if self.config.approach == "joint":
            self.move_j(plan.q_grasp, speed=v_app)
        else:
            self.move_l(plan.T_grasp)
        steps.append("grasp")
        width = None
        if self.dry_run:
            self.commands.append(("gripper.close", ()))
            self.console.print("[cyan]dry run[/cyan] would close the gripper")
        else:
            gripper.close()
            width = float(gripper.width())
        steps.append("close")
        if self.config.approach == "joint":
            self.move_j(plan.q_post, speed=v_lift)
        else:
            self.move_l(plan.T_post)
        steps.append("lift")
        holding = None
        if width is not None and not isinstance(gripper, NoOpGripper):
            holding = width > self.config.hold_min_width
        return ExecutionReport(steps=steps, dry_run=self.dry_run, width_after_close=width, holding=holding,
                               final_q=self.current_q())


def _short(args: Tuple[Any, ...]) -> str:
    def fmt(x: Any) -> str:
        if isinstance(x, list) and x and isinstance(x[0], list):
            return f"[{len(x)} waypoints]"
        if isinstance(x, list):
            return "[" + ", ".join(f"{v:.3f}" for v in x) + "]"
        return repr(x)

    return "(" + ", ".join(fmt(a) for a in args) + ")"
