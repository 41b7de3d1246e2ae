import numpy as np
import pytest

from robot.capture.trajectory import HemisphereTrajectoryConfig
from robot.hardware.transforms import look_at_opencv, opencv_to_opengl, opengl_to_opencv


def test_default_matches_paper_geometry():
    cfg = HemisphereTrajectoryConfig(center=(0.1, -0.05, 0.02))
    traj = cfg.setup()
    center = np.array(cfg.center)
    offsets = traj.positions - center
    assert np.allclose(np.linalg.norm(offsets, axis=1), 0.45, atol=1e-9)
    # About 60 frames at 15 cm/s and 3 Hz.
    assert 50 <= len(traj) <= 70
    elevation = np.degrees(np.arcsin(offsets[:, 2] / 0.45))
    assert elevation.min() == pytest.approx(30.0, abs=1e-6)
    assert elevation.max() == pytest.approx(75.0, abs=1e-6)
    azimuth = np.degrees(np.arctan2(offsets[:, 1], offsets[:, 0])) % 360.0
    assert azimuth.min() == pytest.approx(80.0, abs=1e-6)
    assert azimuth.max() == pytest.approx(280.0, abs=1e-6)
    # Frame spacing follows the arm speed / frame rate (5 cm of path; chords are never longer).
    steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
    assert steps.max() <= 0.05 + 1e-9 and steps.min() > 0.02
    assert np.allclose(np.diff(traj.timestamps), 1 / 3.0)


def test_every_camera_looks_at_the_center_without_roll():
    cfg = HemisphereTrajectoryConfig(center=(0.0, 0.2, 0.0), num_frames=40)
    traj = cfg.setup()
    for pose in traj.c2w_opencv:
        rot = pose[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        forward = rot[:, 2]
        to_center = np.array(cfg.center) - pose[:3, 3]
        assert np.allclose(forward, to_center / np.linalg.norm(to_center), atol=1e-9)
        assert abs(rot[2, 0]) < 1e-9  # x axis (image right) is horizontal: no roll
        assert rot[2, 1] < 0  # image "down" points down in the world


def test_serpentine_order_keeps_neighbours_close():
    traj = HemisphereTrajectoryConfig(num_frames=90).setup()
    inc = traj.inclination_deg
    assert np.all(np.diff(inc) >= -1e-9), "rows are visited from low to high"
    steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
    assert steps.max() < 1.5 * np.median(steps)


def test_num_frames_override_and_validation():
    assert len(HemisphereTrajectoryConfig(num_frames=17).setup()) == 17
    with pytest.raises(ValueError):
        HemisphereTrajectoryConfig(inclination_range_deg=(50, 95)).setup()
    with pytest.raises(ValueError):
        HemisphereTrajectoryConfig(radius=-1).setup()


def test_opencv_opengl_conversion_flips_y_and_z():
    pose = look_at_opencv(np.array([0.3, 0.0, 0.3]), np.zeros(3))
    gl = opencv_to_opengl(pose)
    assert np.allclose(gl[:3, 0], pose[:3, 0])
    assert np.allclose(gl[:3, 1], -pose[:3, 1])
    assert np.allclose(gl[:3, 2], -pose[:3, 2])  # OpenGL cameras look down -z
    assert np.allclose(opengl_to_opencv(gl), pose)
