"""Real-robot capture loop against a fake arm (timed joint-space motion) and a fake camera."""

import json

import numpy as np
import pytest
from scipy import ndimage

from robot.hardware.camera import CameraIntrinsics
from robot.capture.trajectory import HemisphereTrajectoryConfig
from robot.hardware.transforms import opencv_to_opengl
from robot.capture_loop import CaptureLoopConfig, load_hand_eye, nominal_hand_eye, plan_capture_configurations
from robot.kinematics import RobotSetup
from robot.ur_driver import RobotStoppedError, URDriverConfig

SETUP = RobotSetup()
HOME = np.array(SETUP.home_q)


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += max(dt, 1e-4)


class FakeArm:
    """RTDEControl + RTDEReceive in one: moveJ moves at the commanded leading-joint speed in fake time."""

    def __init__(self, clock, q=HOME):
        self.clock, self.q0 = clock, np.array(q, float)
        self.segments = []  # (t_start, t_end, q_from, q_to)
        self.calls = []
        self.stop_at = None  # fake time of a protective stop
        self.protective = False

    # receive
    def _state(self):
        t = self.clock()
        if self.stop_at is not None and t >= self.stop_at:
            self.protective = True
            t = self.stop_at
        q = self.q0
        for t0, t1, qa, qb in self.segments:
            if t >= t1:
                q = qb
            elif t >= t0:
                return qa + (qb - qa) * (t - t0) / (t1 - t0), t < self.segments[-1][1]
        return q, bool(self.segments) and t < self.segments[-1][1]

    def getActualQ(self):
        return list(self._state()[0])

    def getActualTCPPose(self):
        from robot.ur_driver import pose_to_vector

        return pose_to_vector(SETUP.world_to_base(SETUP.fk_tcp(np.array(self.getActualQ()))))

    def getSafetyMode(self):
        return 3 if self.protective else 1

    def getRobotMode(self):
        return 7

    def isProtectiveStopped(self):
        self._state()
        return self.protective

    def isEmergencyStopped(self):
        return False

    # control
    def _queue(self, targets, speeds):
        q = np.array(self.getActualQ())
        t = max(self.clock(), self.segments[-1][1] if self.segments else 0.0)
        for target, v in zip(targets, speeds):
            target = np.asarray(target, float)
            dt = max(float(np.max(np.abs(target - q))) / v, 1e-3)
            self.segments.append((t, t + dt, q, target))
            t, q = t + dt, target

    def moveJ(self, *args):
        self.calls.append(("moveJ", args))
        if isinstance(args[0][0], list):
            path, asynchronous = args[0], args[1]
            self._queue([row[:6] for row in path], [row[6] for row in path])
            if not asynchronous:
                self.clock.t = self.segments[-1][1]
        else:
            q, v = args[0], args[1]
            self._queue([q], [v])
            self.clock.t = self.segments[-1][1]
        return True

    def getAsyncOperationProgress(self):
        q, moving = self._state()
        return 0 if moving and not self.protective else -1

    def setTcp(self, tcp):
        self.calls.append(("setTcp", tcp))
        return True

    def isProgramRunning(self):
        return True

    def stopJ(self, *args):
        self.calls.append(("stopJ", args))

    def stopScript(self):
        pass

    def disconnect(self):
        pass


class FakeCamera:
    """Random blocky textures (sharp edges); the frames listed in ``blurred`` are heavily smoothed."""

    def __init__(self, clock, intrinsics, blurred=(), seed=0):
        self.clock, self.k, self.blurred = clock, intrinsics, set(blurred)
        self.rng = np.random.default_rng(seed)
        self.reads = 0

    def read(self):
        self.clock.t += 0.01  # exposure + transfer
        h, w = self.k.height, self.k.width
        tex = self.rng.integers(0, 256, (h // 4, w // 4, 3)).astype(np.uint8)
        img = np.kron(tex, np.ones((4, 4, 1), np.uint8))
        if self.reads in self.blurred:
            img = ndimage.gaussian_filter(img.astype(float), sigma=(4, 4, 0)).astype(np.uint8)
        self.reads += 1
        return img

    def close(self):
        pass


def make_loop(tmp_path, blurred=(), trajectory=None, mode="continuous", dry_run=False, arm_kwargs=None):
    clock = FakeClock()
    arm = FakeArm(clock, **(arm_kwargs or {}))
    driver = URDriverConfig(robot_ip="fake", dry_run=dry_run).setup(control_factory=lambda ip: arm, receive_factory=lambda ip: arm)
    intrinsics = CameraIntrinsics.webcam(64, 36)
    camera = FakeCamera(clock, intrinsics, blurred)
    cfg = CaptureLoopConfig(mode=mode, trajectory=trajectory or HemisphereTrajectoryConfig())
    loop = cfg.setup(driver, camera, intrinsics, nominal_hand_eye(), clock=clock, sleep=clock.sleep)
    return loop, driver, arm, camera


def test_default_trajectory_is_reachable_with_the_nominal_mount():
    """Every frame of the paper's default sweep is reachable from the default base, without a branch switch."""
    traj = HemisphereTrajectoryConfig().setup()
    qs, bad = plan_capture_configurations(SETUP, traj.c2w_opencv, nominal_hand_eye(), HOME)
    assert bad == [] and len(qs) == len(traj) >= 55
    np.testing.assert_allclose(SETUP.fk_flange(qs) @ nominal_hand_eye(), traj.c2w_opencv, atol=1e-7)
    # The full plan also clears the table along the interpolated sweep and stays in the driver's box.
    loop, driver, _, _ = make_loop(None, dry_run=True)
    plan = loop.plan(HOME)
    assert plan.max_jump < 0.6 and 10 < plan.duration_s < 60
    result = loop.run(output=None)
    assert result.dry_run and result.output is None


def test_capture_writes_a_nerfstudio_dataset_with_fk_poses_and_rejects_the_blurred_frame(tmp_path):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    out = tmp_path / "capture"
    loop, driver, arm, camera = make_loop(tmp_path, blurred=(10,))
    with driver:
        result = loop.run(out)
    assert result.num_grabbed == camera.reads and result.num_grabbed > 50  # 3 Hz over a ~25 s sweep
    assert result.blur.rejected == [10]
    assert result.num_kept == result.num_grabbed - 1
    # The sweep was one asynchronous blended moveJ path through every planned configuration.
    paths = [c for c in arm.calls if c[0] == "moveJ" and isinstance(c[1][0][0], list)]
    assert len(paths) == 1 and paths[0][1][1] is True and len(paths[0][1][0]) == len(result.plan.q) - 1
    assert all(row[6] <= driver.limits.max_joint_speed for row in paths[0][1][0])

    meta = json.loads((out / "transforms.json").read_text())
    assert len(meta["frames"]) == result.num_kept
    assert meta["robot_capture"]["rejected_frames"] == [10]
    for frame in meta["frames"]:
        q = np.array(frame["joint_positions"])
        expected = opencv_to_opengl(SETUP.fk_flange(q) @ nominal_hand_eye())
        np.testing.assert_allclose(frame["transform_matrix"], expected, atol=1e-9)
        # ...and the camera is where the hemisphere puts it (joint-space blending bends the path a little).
        assert abs(np.linalg.norm(expected[:3, 3]) - 0.45) < 0.03
    times = [f["timestamp"] for f in meta["frames"]]
    assert np.all(np.diff(times) > 0)

    outputs = NerfstudioDataParserConfig(data=out, eval_mode="all").setup().get_dataparser_outputs("train")
    assert len(outputs.image_filenames) == result.num_kept
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no staging left behind


def test_stop_and_go_grabs_one_frame_per_pose(tmp_path):
    traj = HemisphereTrajectoryConfig(num_frames=8)
    loop, driver, arm, camera = make_loop(tmp_path, trajectory=traj, mode="stop_and_go")
    with driver:
        result = loop.run(tmp_path / "sg")
    assert result.num_grabbed == 8 == result.num_kept
    meta = json.loads((tmp_path / "sg" / "transforms.json").read_text())
    qs = np.array([f["joint_positions"] for f in meta["frames"]])
    np.testing.assert_allclose(qs, result.plan.q, atol=1e-9)  # at rest on each planned pose
    np.testing.assert_allclose(SETUP.fk_flange(qs) @ nominal_hand_eye(), traj.setup().c2w_opencv, atol=1e-7)


def test_protective_stop_mid_sweep_aborts_without_writing(tmp_path):
    loop, driver, arm, _ = make_loop(tmp_path, arm_kwargs={})
    arm.stop_at = 12.0
    with driver:
        with pytest.raises(RobotStoppedError, match="protective"):
            loop.run(tmp_path / "stopped")
    assert list(tmp_path.iterdir()) == []


def test_unreachable_trajectory_is_refused_before_moving(tmp_path):
    far = HemisphereTrajectoryConfig(center=(1.2, 0.0, 0.0))
    loop, driver, arm, _ = make_loop(tmp_path, trajectory=far)
    with driver:
        with pytest.raises(ValueError, match="unreachable"):
            loop.run(tmp_path / "far")
    assert [c for c in arm.calls if c[0] == "moveJ"] == []


def test_hand_eye_files(tmp_path):
    T = nominal_hand_eye()
    np.save(tmp_path / "he.npy", T)
    np.savetxt(tmp_path / "he.txt", T)
    (tmp_path / "he.json").write_text(json.dumps({"T_flange_camera": T.tolist()}))
    for name in ("he.npy", "he.txt", "he.json"):
        np.testing.assert_allclose(load_hand_eye(tmp_path / name), T)
    bad = T.copy()
    bad[:3, :3] *= 2
    np.save(tmp_path / "bad.npy", bad)
    with pytest.raises(ValueError, match="rigid"):
        load_hand_eye(tmp_path / "bad.npy")
    with pytest.raises(ValueError, match="does not exist"):
        load_hand_eye(tmp_path / "missing.npy")
    # The nominal mount: optical axis orthogonal to the gripper (flange z), gripper "down" in the image.
    assert abs(T[:3, 2] @ [0, 0, 1]) < 1e-12 and np.allclose(T[:3, 1], [0, 0, 1])


def test_capture_cli_dry_run_and_bad_input(tmp_path, capsys):
    from robot.capture_cli import CaptureCLIConfig, main

    cfg = CaptureCLIConfig(dry_run=True, output=tmp_path / "ds")
    cfg.capture.trajectory.num_frames = 10
    assert main(cfg) == 0
    assert "dry run ok" in capsys.readouterr().out and not (tmp_path / "ds").exists()
    assert main(CaptureCLIConfig(robot_ip="10.0.0.2", output=tmp_path / "ds")) == 2  # no hand-eye for a real capture
    assert "--hand-eye is required" in capsys.readouterr().out
