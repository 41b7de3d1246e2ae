"""The simulated capture's ground truth agrees exactly with its images and poses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from PIL import Image

from robot.hardware.camera import CameraIntrinsics
from robot.hardware.transforms import opengl_to_opencv
from robot.sim.capture import SimCaptureConfig, run_sim_capture
from robot.sim.primitives import TriangleMesh


def _load_mesh(path: Path) -> o3d.t.geometry.TriangleMesh:
    return o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(path)))


def _frames(capture: Path):
    meta = json.loads((capture / "transforms.json").read_text())
    return meta, CameraIntrinsics.from_transforms_dict(meta)


def test_layout_and_manifest(mugs_capture: Path):
    meta, intr = _frames(mugs_capture)
    manifest = json.loads((mugs_capture / "ground_truth" / "manifest.json").read_text())
    assert (intr.width, intr.height) == (160, 90)
    assert len(meta["frames"]) == len(manifest["frames"]) == 24 - len(manifest["blur_filter"]["rejected_capture_indices"])
    queries = {i["query"] for i in manifest["instances"] if i["kind"] not in ("background", "table")}
    assert {"blue mug", "pink teacup", "white mug", "black mug"} <= queries
    for part in manifest["parts"][1:]:
        assert (mugs_capture / "ground_truth" / part["mesh"]).exists()
    for frame in meta["frames"]:
        name = Path(frame["file_path"]).stem
        for sub in ("depth/%s.npy", "instance/%s.png", "part/%s.png"):
            assert (mugs_capture / "ground_truth" / (sub % name)).exists()
    png = np.array(Image.open(mugs_capture / meta["frames"][0]["depth_file_path"])).astype(float) * 1e-3
    exact = np.load(mugs_capture / "ground_truth" / "depth" / "frame_00000.npy")
    assert np.abs(png - exact).max() <= 0.0005 + 1e-6


def test_deprojected_pixels_lie_on_their_labelled_part(mugs_capture: Path):
    """Pixel + depth + pose + intrinsics -> 3D point, which must lie on the part the part map names."""
    meta, intr = _frames(mugs_capture)
    manifest = json.loads((mugs_capture / "ground_truth" / "manifest.json").read_text())
    parts = {p["part_id"]: p for p in manifest["parts"] if p["part_id"] != 0}
    distance_fields = {}
    for pid, p in parts.items():
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(_load_mesh(mugs_capture / "ground_truth" / p["mesh"]))
        distance_fields[pid] = scene
    rays = intr.pixel_rays_opencv()
    for frame in meta["frames"][::5]:
        name = Path(frame["file_path"]).stem
        c2w = opengl_to_opencv(np.array(frame["transform_matrix"]))
        depth = np.load(mugs_capture / "ground_truth" / "depth" / f"{name}.npy")
        part = np.array(Image.open(mugs_capture / "ground_truth" / "part" / f"{name}.png"))
        instance = np.array(Image.open(mugs_capture / "ground_truth" / "instance" / f"{name}.png"))
        assert part.dtype == np.uint16 and (part[depth == 0] == 0).all()
        points = (rays * depth[..., None]) @ c2w[:3, :3].T + c2w[:3, 3]
        seen = set()
        for pid in np.unique(part):
            if pid == 0:
                continue
            mask = part == pid
            assert (instance[mask] == parts[pid]["instance_id"]).all()
            d = distance_fields[int(pid)].compute_distance(o3d.core.Tensor(points[mask].astype(np.float32))).numpy()
            assert np.percentile(d, 99) < 2e-4, f"part {parts[pid]['name']} of {parts[pid]['object_id']} is off by {d.max()} m"
            seen.add(int(pid))
        assert len(seen) >= 5


def test_projected_mesh_points_land_on_their_labels(mugs_capture: Path):
    """Sample each part's surface, project into frames; where visible, the maps must name that part."""
    meta, intr = _frames(mugs_capture)
    manifest = json.loads((mugs_capture / "ground_truth" / "manifest.json").read_text())
    rng = np.random.default_rng(0)
    agree = total = 0
    for frame in meta["frames"][::4]:
        name = Path(frame["file_path"]).stem
        w2c = np.linalg.inv(opengl_to_opencv(np.array(frame["transform_matrix"])))
        depth = np.load(mugs_capture / "ground_truth" / "depth" / f"{name}.npy")
        part = np.array(Image.open(mugs_capture / "ground_truth" / "part" / f"{name}.png"))
        for p in manifest["parts"]:
            if p["object_id"] in (None, "table"):
                continue
            mesh = o3d.io.read_triangle_mesh(str(mugs_capture / "ground_truth" / p["mesh"]))
            pts = TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles)).area_weighted_samples(300, rng)
            cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
            uv = intr.project(cam)
            u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            inside = (cam[:, 2] > 0) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
            u, v, z = u[inside], v[inside], cam[inside, 2]
            visible = np.abs(depth[v, u] - z) < 1e-3
            total += visible.sum()
            agree += (part[v[visible], u[visible]] == p["part_id"]).sum()
    assert total > 500
    assert agree / total > 0.97


def test_blurred_frames_are_rejected_and_reported(tmp_path: Path):
    out = tmp_path / "cap"
    result = run_sim_capture(SimCaptureConfig(scene="knives", output=out, width=160, height=90, num_frames=30, seed=1, progress=False))
    manifest = json.loads((out / "ground_truth" / "manifest.json").read_text())
    shaken = set(manifest["blur_filter"]["shaken_capture_indices"])
    rejected = set(manifest["blur_filter"]["rejected_capture_indices"])
    assert shaken, "seed 1 shakes at least one frame"
    assert rejected == shaken
    assert result.num_kept == 30 - len(rejected)


def test_cli_writes_dataset_and_rejects_bad_input(tmp_path: Path):
    exe = Path(sys.executable).with_name("lerftogo-sim-capture")
    ok = subprocess.run([str(exe), "--scene", "martinis", "--output", str(tmp_path / "m"), "--width", "96", "--height", "54",
                         "--num-frames", "8"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert (tmp_path / "m" / "transforms.json").exists()
    bad = subprocess.run([str(exe), "--scene", "no-such-scene", "--output", str(tmp_path / "x")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "no scene 'no-such-scene'" in bad.stdout
    assert not (tmp_path / "x").exists()
    again = subprocess.run([str(exe), "--scene", "martinis", "--output", str(tmp_path / "m"), "--num-frames", "8"],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "already exists" in again.stdout
