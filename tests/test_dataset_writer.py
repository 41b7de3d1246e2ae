"""The dataset writer's output goes through nerfstudio's own dataparser unchanged."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from robot.hardware.camera import CameraIntrinsics
from robot.capture.dataset_writer import DatasetExistsError, NerfstudioDatasetWriter
from robot.capture.trajectory import HemisphereTrajectoryConfig


def _write(out, n=10, depth=True, intrinsics=None):
    intrinsics = intrinsics or CameraIntrinsics.webcam(64, 36)
    traj = HemisphereTrajectoryConfig(num_frames=n).setup()
    rng = np.random.default_rng(0)
    with NerfstudioDatasetWriter(out, intrinsics) as writer:
        for pose in traj.c2w_opencv:
            rgb = rng.integers(0, 255, (intrinsics.height, intrinsics.width, 3), dtype=np.uint8)
            d = rng.uniform(0.2, 0.6, (intrinsics.height, intrinsics.width)) if depth else None
            writer.add_frame(rgb, pose, depth=d)
    return traj, intrinsics


def test_round_trip_through_nerfstudio_dataparser(tmp_path):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    out = tmp_path / "ds"
    intrinsics = CameraIntrinsics(64, 36, 50.0, 51.0, 31.0, 18.5, k1=0.01, k2=-0.002, p1=0.001, p2=-0.0005)
    traj, _ = _write(out, n=10, intrinsics=intrinsics)
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and len(meta["frames"]) == 10
    assert all("depth_file_path" in f for f in meta["frames"])

    parser = NerfstudioDataParserConfig(data=out, eval_mode="all").setup()
    outputs = parser.get_dataparser_outputs(split="train")
    cams = outputs.cameras
    assert len(outputs.image_filenames) == 10
    assert torch.allclose(cams.fx, torch.tensor(50.0)) and torch.allclose(cams.cy, torch.tensor(18.5))
    assert torch.allclose(cams.distortion_params[0, :4], torch.tensor([0.01, -0.002, 0.0, 0.0]))
    assert len(outputs.metadata["depth_filenames"]) == 10
    # Undo nerfstudio's orientation/centering/scaling and compare with our OpenGL poses.
    transform = outputs.dataparser_transform.numpy()
    scale = outputs.dataparser_scale
    ns = cams.camera_to_worlds.numpy()
    rot, trans = transform[:3, :3], transform[:3, 3]
    recovered_pos = (rot.T @ (ns[:, :3, 3] / scale - trans).T).T
    recovered_rot = np.einsum("ij,njk->nik", rot.T, ns[:, :3, :3])
    expected = traj.c2w_opengl
    assert np.allclose(recovered_pos, expected[:, :3, 3], atol=1e-5)
    assert np.allclose(recovered_rot, expected[:, :3, :3], atol=1e-5)


def test_depth_png_is_millimetres(tmp_path):
    out = tmp_path / "ds"
    intrinsics = CameraIntrinsics.webcam(16, 9)
    with NerfstudioDatasetWriter(out, intrinsics) as writer:
        depth = np.full((9, 16), 0.4321)
        depth[0, 0] = np.inf
        writer.add_frame(np.zeros((9, 16, 3), np.uint8), np.eye(4), depth=depth)
    png = np.array(Image.open(out / "depths" / "frame_00000.png"))
    assert png.dtype == np.uint16 and png[1, 1] == 432 and png[0, 0] == 0


def test_failed_capture_leaves_nothing(tmp_path):
    out = tmp_path / "ds"
    intrinsics = CameraIntrinsics.webcam(16, 9)
    with pytest.raises(RuntimeError):
        with NerfstudioDatasetWriter(out, intrinsics) as writer:
            writer.add_frame(np.zeros((9, 16, 3), np.uint8), np.eye(4))
            raise RuntimeError("camera unplugged")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError):
        with NerfstudioDatasetWriter(out, intrinsics) as writer:
            writer.add_frame(np.zeros((8, 16, 3), np.uint8), np.eye(4))
    assert list(tmp_path.iterdir()) == []


def test_existing_dataset_is_kept_unless_overwrite(tmp_path):
    out = tmp_path / "ds"
    _write(out, n=3, depth=False)
    with pytest.raises(DatasetExistsError):
        _write(out, n=4)
    assert len(json.loads((out / "transforms.json").read_text())["frames"]) == 3
    intrinsics = CameraIntrinsics.webcam(64, 36)
    with NerfstudioDatasetWriter(out, intrinsics, overwrite=True) as writer:
        writer.add_frame(np.zeros((36, 64, 3), np.uint8), np.eye(4))
    assert len(json.loads((out / "transforms.json").read_text())["frames"]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
