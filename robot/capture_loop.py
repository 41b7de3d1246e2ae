"""Real-robot capture (paper Sec. "Scene Reconstruction", appendix "Robot Capture"): sweep the wrist
camera along the hemispherical trajectory at 15 cm/s, grab frames at 3 Hz, pose each frame by the
arm's forward kinematics at grab time composed with the hand-eye calibration, drop blurry frames and
write an atomic nerfstudio dataset.

Motion: the trajectory's camera poses are turned into joint configurations by IK (no wrist flip: the
camera is not symmetric), following one IK branch continuously along the path sampled every 1 cm so
that no frame switches branch, checked against the table, and driven as one blended ``moveJ`` path. Its per-segment joint speeds are chosen so the camera
moves at the trajectory speed, capped by the driver's joint-speed limit (on the small top row the
wrist has to turn fast, so the camera slows down there; frames stay 1/3 s apart in time). A
``stop_and_go`` mode stops at every pose instead (sharper frames and exact poses, slower).

Hand-eye: ``T_flange_camera`` (4x4, OpenCV camera axes: x right, y down, z forward) maps camera
coordinates to the UR tool-flange frame (DH frame 6, ROS ``tool0``), independent of the gripper's TCP.
The nominal mount (:func:`nominal_hand_eye`) follows the paper's setup: the camera points
orthogonally to the gripper axis, 7 cm to the side of the flange, with the gripper pointing "down"
in the image; with it and the default base pose every frame of the default trajectory is reachable.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Protocol, Tuple

import numpy as np
from jaxtyping import Float, UInt8
from rich.console import Console

from robot.capture.blur import BlurFilterConfig, BlurReport
from robot.hardware.camera import CameraIntrinsics
from robot.capture.dataset_writer import NerfstudioDatasetWriter
from robot.capture.trajectory import HemisphereTrajectoryConfig
from robot.hardware.grasp_row import GraspRow
from robot.hardware.transforms import rigid_inverse
from robot.kinematics import RobotSetup
from robot.motion_planning import MotionPlannerConfig
from robot.ur_driver import URDriver

CONSOLE = Console(width=120)


class Camera(Protocol):
    """Anything that returns the latest RGB frame (uint8, H x W x 3)."""

    def read(self) -> UInt8[np.ndarray, "H W 3"]: ...
    def close(self) -> None: ...


class OpenCVCamera:
    """A ``cv2.VideoCapture`` device (e.g. the paper's Logitech BRIO) with its auto settings frozen.

    The paper freezes all camera settings before a capture so colours agree between frames; we turn
    off autofocus, auto exposure and auto white balance where the backend allows it (best effort —
    UVC drivers differ), and keep a one-frame buffer so a read returns a current frame.
    """

    def __init__(self, device: int | str, width: int, height: int, freeze_settings: bool = True) -> None:
        import cv2

        self._cv2 = cv2
        self.cap = cv2.VideoCapture(device)
        if not self.cap.isOpened():
            raise RuntimeError(f"cannot open camera {device!r}")
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        for _ in range(10):  # let exposure settle before freezing it
            self.cap.read()
        if freeze_settings:
            self.cap.set(cv2.CAP_PROP_AUTOFOCUS, 0)
            self.cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
            self.cap.set(cv2.CAP_PROP_AUTO_WB, 0)
        self.width, self.height = width, height

    def read(self) -> UInt8[np.ndarray, "H W 3"]:
        self.cap.grab()  # drop the buffered frame
        ok, frame = self.cap.read()
        if not ok or frame is None:
            raise RuntimeError("the camera returned no frame")
        if frame.shape[:2] != (self.height, self.width):
            raise RuntimeError(
                f"the camera delivers {frame.shape[1]}x{frame.shape[0]}, the intrinsics are for {self.width}x{self.height}")
        return self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.cap.release()


def nominal_hand_eye() -> Float[np.ndarray, "4 4"]:
    """Flange -> camera (OpenCV axes) of the nominal mount: optical axis along flange -y, image "down"
    along flange z (the gripper), camera 7 cm out along -y and 4 cm up along z from the flange centre."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    T[:3, 3] = (0.0, -0.07, 0.04)
    return T


def load_hand_eye(path: Path) -> Float[np.ndarray, "4 4"]:
    """Read ``T_flange_camera`` from ``.npy``, a whitespace text file, or JSON (a 4x4 list, or an object
    with ``T_flange_camera`` / ``matrix``); the rotation must be orthonormal and right-handed."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"hand-eye file {path} does not exist")
    try:
        if path.suffix == ".npy":
            T = np.load(path, allow_pickle=False)
        elif path.suffix == ".json":
            data = json.loads(path.read_text())
            if isinstance(data, dict):
                data = data.get("T_flange_camera", data.get("matrix"))
            T = np.asarray(data, float)
        else:
            T = np.loadtxt(path)
        T = np.asarray(T, float)
    except (ValueError, TypeError, OSError, EOFError) as err:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not a readable hand-eye calibration ({err})") from None
    if T.shape != (4, 4):
        raise ValueError(f"{path}: a hand-eye calibration is a 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{path}: the hand-eye matrix is not a rigid transform")
    return T


@dataclass
class CaptureLoopConfig:
    """How the arm sweeps the trajectory and which frames are kept."""

    _target: type = field(default_factory=lambda: RobotCaptureLoop)
    trajectory: HemisphereTrajectoryConfig = field(default_factory=HemisphereTrajectoryConfig)
    blur_filter: BlurFilterConfig = field(default_factory=BlurFilterConfig)
    mode: Literal["continuous", "stop_and_go"] = "continuous"
    max_joint_speed: float = 1.0
    """rad/s cap for the sweep (also capped by the driver's limit)."""
    joint_acceleration: float = 1.0
    blend_radius: float = 0.01
    """m, blend between sweep waypoints (shrunk where segments are short)."""
    settle_s: float = 0.3
    """stop_and_go: wait this long after each stop before grabbing."""
    dense_spacing: float = 0.01
    """m: the IK branch is followed along the path sampled this densely (frames may be far apart)..."""
    max_dense_jump: float = 0.6
    """...and a jump above this many rad between neighbouring samples is a branch switch: refused."""
    motion_timeout_factor: float = 2.0
    """Abort if the sweep takes this many times its expected duration (+5 s)."""
    check_table: bool = True
    """Check the arm and gripper stay clear of the table along the whole sweep."""

    def setup(self, driver: URDriver, camera: Optional[Camera], intrinsics: Optional[CameraIntrinsics],
              T_flange_camera: Float[np.ndarray, "4 4"], clock: Callable[[], float] = time.monotonic,
              sleep: Callable[[float], None] = time.sleep) -> "RobotCaptureLoop":
        return self._target(self, driver, camera, intrinsics, T_flange_camera, clock=clock, sleep=sleep)


@dataclass
class CapturePlan:
    q: Float[np.ndarray, "N 6"]
    """Joint configuration of every trajectory pose, in capture order."""
    c2w_planned: Float[np.ndarray, "N 4 4"]
    speeds: Float[np.ndarray, "N"]
    """Leading-joint speed of the move into each configuration (entry 0: the transit from the start)."""
    blends: Float[np.ndarray, "N"]
    duration_s: float
    """Expected sweep time (ignoring accelerations)."""
    max_jump: float
    """Largest joint change between neighbouring samples of the dense path (rad)."""


@dataclass
class CaptureResult:
    output: Optional[Path]
    num_grabbed: int
    num_kept: int
    blur: Optional[BlurReport]
    plan: CapturePlan
    seconds: float
    dry_run: bool = False


def plan_capture_configurations(robot: RobotSetup, c2w_opencv: Float[np.ndarray, "N 4 4"],
                                T_flange_camera: Float[np.ndarray, "4 4"], q_start: Float[np.ndarray, "6"]
                                ) -> Tuple[np.ndarray, List[int]]:
    """IK for every camera pose (no wrist flip), each nearest the previous; returns (N, 6) (NaN rows
    for unreachable poses) and the indices of the unreachable ones."""
    q_prev = np.asarray(q_start, float)
    T_inv = rigid_inverse(T_flange_camera)
    qs, bad = [], []
    for i, c2w in enumerate(c2w_opencv):
        q = robot.ik_nearest(c2w @ T_inv, q_prev, flip=False, tool=np.eye(4))
        if q is None:
            bad.append(i)
            qs.append(np.full(6, np.nan))
        else:
            qs.append(q)
            q_prev = q
    return np.array(qs), bad


class RobotCaptureLoop:
    def __init__(self, config: CaptureLoopConfig, driver: URDriver, camera: Optional[Camera],
                 intrinsics: Optional[CameraIntrinsics], T_flange_camera: Float[np.ndarray, "4 4"],
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 console: Console = CONSOLE) -> None:
        self.config, self.driver, self.camera, self.intrinsics = config, driver, camera, intrinsics
        self.robot = driver.robot
        self.T_flange_camera = np.asarray(T_flange_camera, float)
        self.clock, self.sleep, self.console = clock, sleep, console

    def camera_pose(self, q: Float[np.ndarray, "*batch 6"]) -> Float[np.ndarray, "*batch 4 4"]:
        """World camera-to-world (OpenCV axes) at joint angles q: FK to the flange, then the hand-eye."""
        return self.robot.fk_flange(q) @ self.T_flange_camera

    # -- planning ------------------------------------------------------------------------------------
    def plan(self, q_start: Float[np.ndarray, "6"]) -> CapturePlan:
        """Joint configurations, speeds and blends for the sweep; raises ValueError if it cannot be done."""
        cfg = self.config
        traj = cfg.trajectory.setup()
        # Follow one IK branch continuously along the densely sampled path, then take each frame's
        # solution nearest the dense chain at its arc length (frames may be far apart).
        _, arc = cfg.trajectory.path_points()
        n_dense = max(2, int(math.ceil(arc[-1] / cfg.dense_spacing)) + 1)
        dense = replace(cfg.trajectory, num_frames=n_dense).setup()
        q_dense, bad = plan_capture_configurations(self.robot, dense.c2w_opencv, self.T_flange_camera, q_start)
        if bad:
            where = sorted({int(round(dense.azimuth_deg[i])) for i in bad})[:8]
            raise ValueError(
                f"{len(bad)} of {n_dense} poses along the capture path are unreachable (azimuths {where} deg): move the base, "
                "shrink the trajectory or check the hand-eye calibration")
        jumps = np.abs(np.diff(q_dense, axis=0)).max(axis=1)
        max_jump = float(jumps.max())
        if max_jump > cfg.max_dense_jump:
            i = int(np.argmax(jumps))
            raise ValueError(f"the arm would have to reconfigure ({max_jump:.2f} rad) at azimuth {dense.azimuth_deg[i]:.0f} deg, "
                             f"inclination {dense.inclination_deg[i]:.0f} deg")
        stations = traj.timestamps * cfg.trajectory.speed
        seeds = q_dense[np.clip(np.round(stations / arc[-1] * (n_dense - 1)).astype(int), 0, n_dense - 1)]
        T_inv = rigid_inverse(self.T_flange_camera)
        qs = np.array([self.robot.ik_nearest(c2w @ T_inv, seed, flip=False, tool=np.eye(4))
                       for c2w, seed in zip(traj.c2w_opencv, seeds)])
        if cfg.check_table:
            planner = MotionPlannerConfig(robot=self.robot).setup()
            nominal = GraspRow(0.0, self.robot.gripper.max_opening, self.robot.gripper.finger_width, 0.03, np.eye(3), np.zeros(3), -1)
            chain = [qs[0]] + [planner.interpolate(qs[i], qs[i + 1])[1:] for i in range(len(qs) - 1)]
            reason = planner.check_configurations(np.vstack([c if c.ndim == 2 else c[None] for c in chain]), nominal,
                                                  "the capture sweep", None)
            if reason:
                raise ValueError(f"capture trajectory not safe: {reason}")
        cams = self.camera_pose(qs)[:, :3, 3]
        tcp = self.robot.fk_tcp(qs)[:, :3, 3]
        vmax = min(cfg.max_joint_speed, self.driver.limits.max_joint_speed)
        speeds = np.empty(len(qs))
        speeds[0] = self.driver.config.joint_speed
        durations = []
        for i in range(1, len(qs)):
            span = float(np.max(np.abs(qs[i] - qs[i - 1])))
            dist = float(np.linalg.norm(cams[i] - cams[i - 1]))
            wanted = span * cfg.trajectory.speed / max(dist, 1e-9)
            speeds[i] = float(np.clip(wanted, 1e-3, vmax))
            durations.append(span / speeds[i])
        seg = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
        blends = np.zeros(len(qs))
        for i in range(1, len(qs) - 1):
            blends[i] = min(cfg.blend_radius, 0.45 * seg[i - 1], 0.45 * seg[i])
        return CapturePlan(q=qs, c2w_planned=traj.c2w_opencv, speeds=speeds, blends=blends,
                           duration_s=float(sum(durations)), max_jump=max_jump)

    # -- capture ---------------------------------------------------------------------------------------
    def _grab(self) -> Tuple[np.ndarray, np.ndarray, float]:
        """One frame with the joint angles read just before and after it (averaged: ~mid-exposure)."""
        assert self.camera is not None
        q0 = self.driver.current_q()
        image = np.asarray(self.camera.read())
        q1 = self.driver.current_q()
        return image, (q0 + q1) / 2, self.clock()

    def run(self, output: Path, overwrite: bool = False) -> CaptureResult:
        t_begin = self.clock()
        cfg = self.config
        q_start = self.driver.current_q()
        plan = self.plan(q_start)
        # Validate the whole motion with the driver's limits before moving at all.
        self.driver.validate_joint_path([plan.q[0]], [plan.speeds[0]], [self.driver.config.joint_acceleration], q_from=q_start,
                                        what="move to the first capture pose")
        self.driver.validate_joint_path(list(plan.q[1:]), list(plan.speeds[1:]), [cfg.joint_acceleration] * (len(plan.q) - 1),
                                        q_from=plan.q[0], what="capture sweep")
        if self.driver.dry_run:
            self.console.print(
                f"[cyan]dry run[/cyan]: {len(plan.q)} capture poses reachable, largest IK step {plan.max_jump:.2f} rad per "
                f"{cfg.dense_spacing * 100:.0f} cm, "
                f"sweep ~{plan.duration_s:.0f} s; nothing moved, nothing written")
            return CaptureResult(None, 0, 0, None, plan, self.clock() - t_begin, dry_run=True)
        if self.camera is None or self.intrinsics is None:
            raise ValueError("a capture needs a camera and its intrinsics")
        self.driver.check_safe()
        self.driver.move_j(plan.q[0], speed=plan.speeds[0])
        frames: List[Tuple[np.ndarray, np.ndarray, float]] = []
        if cfg.mode == "stop_and_go":
            for i, q in enumerate(plan.q):
                if i:
                    self.driver.move_j(q, speed=plan.speeds[i], acceleration=cfg.joint_acceleration)
                self.sleep(cfg.settle_s)
                frames.append(self._grab())
        else:
            frames = self._sweep(plan)
        return self._write(output, overwrite, frames, plan, t_begin)

    def _sweep(self, plan: CapturePlan) -> List[Tuple[np.ndarray, np.ndarray, float]]:
        cfg = self.config
        period = 1.0 / cfg.trajectory.frame_rate
        frames = [self._grab()]
        n = len(plan.q) - 1
        self.driver.move_j_path(list(plan.q[1:]), list(plan.speeds[1:]), [cfg.joint_acceleration] * n,
                                list(plan.blends[1:]), asynchronous=True)
        t0 = self.clock()
        deadline = t0 + cfg.motion_timeout_factor * plan.duration_s + 5.0
        next_grab = t0 + period
        seen_running = False
        try:
            while True:
                now = self.clock()
                progress = self.driver.async_progress()
                seen_running |= progress >= 0
                if progress < 0 and (seen_running or now - t0 > 1.0):
                    break
                if now > deadline:
                    raise RuntimeError(f"the capture sweep did not finish within {deadline - t0:.0f} s")
                if now >= next_grab:
                    frames.append(self._grab())
                    next_grab += period
                    if next_grab < self.clock():  # fell behind (slow camera): do not burst
                        next_grab = self.clock() + period
                else:
                    self.sleep(min(0.01, next_grab - now))
        except BaseException:
            self.driver.stop()
            raise
        self.driver.check_safe()  # a protective stop also ends an async move: say so instead of writing
        frames.append(self._grab())  # at rest on the last pose
        return frames

    def _write(self, output: Path, overwrite: bool, frames: List[Tuple[np.ndarray, np.ndarray, float]],
               plan: CapturePlan, t_begin: float) -> CaptureResult:
        assert self.intrinsics is not None
        report = self.config.blur_filter.setup()([f[0] for f in frames])
        t0 = frames[0][2]
        metadata: Dict[str, Any] = {
            "robot_capture": {
                "mode": self.config.mode,
                "T_flange_camera": self.T_flange_camera.tolist(),
                "base_position": list(self.robot.base_position),
                "base_yaw_deg": self.robot.base_yaw_deg,
                "blur_threshold": report.threshold,
                "rejected_frames": report.rejected,
                "frames_grabbed": len(frames),
            }
        }
        with NerfstudioDatasetWriter(output, self.intrinsics, overwrite=overwrite, metadata=metadata) as writer:
            for i in report.kept:
                image, q, t = frames[i]
                writer.add_frame(image, self.camera_pose(q), extra={
                    "joint_positions": [float(x) for x in q], "timestamp": float(t - t0), "sharpness": report.scores[i]})
        return CaptureResult(Path(output), len(frames), len(report.kept), report, plan, self.clock() - t_begin)
