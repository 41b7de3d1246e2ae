"""The scene cloud: depth normals, the grazing and multi-view rules, and the cache beside the model.

All on an analytic scene (a table plane with a box on it, seen by four cameras), so each rule can be
checked against exact geometry in well under a second.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import pytest

from robot.hardware.transforms import look_at_opencv
from grasping.scene import SceneView, VirtualCamera
from grasping.view_normals import view_normals
from grasping.scene_cloud import (SceneCloudConfig, cached_scene_cloud, cloud_from_views, consistent_points,
                                  render_cloud_views)

BOX_LO, BOX_HI = np.array([-0.04, -0.04, 0.0]), np.array([0.04, 0.04, 0.12])


def _ray_box(origins: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origins) / dirs, (hi - origins) / dirs
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((far >= near) & (far > 0), np.maximum(near, 0), np.inf)


@dataclass
class BoxOnTable:
    """A 0.6 m table (z = 0) with an 8 x 8 x 12 cm box, exact depth; ``floater`` adds a 4 cm patch 5 cm above the
    table in front of camera 0 only (what a NeRF floater looks like to the other views: empty space)."""

    floater: bool = False
    name: str = "box-on-table"
    renders: int = 0
    cloud_cache_path: Optional[Path] = None
    cloud_source_path: Optional[Path] = None
    cams: List[VirtualCamera] = field(default_factory=list)

    def __post_init__(self) -> None:
        for az in (0.0, 90.0, 180.0, 270.0):
            a, el = math.radians(az), math.radians(50.0)
            eye = 0.45 * np.array([math.cos(el) * math.cos(a), math.cos(el) * math.sin(a), math.sin(el)])
            self.cams.append(VirtualCamera.from_fov(look_at_opencv(eye, np.zeros(3)), 96, 72, 50.0))

    def training_cameras(self) -> List[VirtualCamera]:
        return list(self.cams)

    def workspace(self):
        return np.array([-0.3, -0.3, -0.01]), np.array([0.3, 0.3, 0.3])

    def render(self, camera: VirtualCamera, phrases=(), with_dino: bool = True) -> SceneView:
        self.renders += 1
        h, w = camera.height, camera.width
        d = camera.pixel_directions().reshape(-1, 3)
        unit = d / np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(camera.position, unit.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = np.where(unit[:, 2] < 0, -o[:, 2] / unit[:, 2], np.inf)
        t_table = np.where(np.all(np.abs(o[:, :2] + t_table[:, None] * unit[:, :2]) <= 0.3, axis=1), t_table, np.inf)
        t = np.minimum(t_table, _ray_box(o, unit, BOX_LO, BOX_HI))
        if self.floater and np.allclose(camera.c2w, self.cams[0].c2w):
            patch = _ray_box(o, unit, np.array([0.11, -0.02, 0.05]), np.array([0.15, 0.02, 0.052]))
            t = np.minimum(t, patch)
        valid = np.isfinite(t)
        ts = np.where(valid, t, 0.0)
        points = (o + unit * ts[:, None]).reshape(h, w, 3)
        depth = (ts * (unit @ camera.c2w[:3, 2])).reshape(h, w)
        return SceneView(camera=camera, rgb=np.full((h, w, 3), 0.5, np.float32), depth=depth, points=points,
                         valid=valid.reshape(h, w))


def _surface_distance(p: np.ndarray) -> np.ndarray:
    """Distance of points to the table top or the cube (points on or above the table)."""
    table = np.abs(p[:, 2])
    q = np.maximum(np.maximum(BOX_LO - p, p - BOX_HI), 0.0)
    inside = np.all((p >= BOX_LO) & (p <= BOX_HI), axis=1)
    box = np.where(inside, 0.0, np.linalg.norm(q, axis=1))
    on_face = np.min(np.abs(np.concatenate([p - BOX_LO, BOX_HI - p], axis=1)), axis=1)
    box = np.where(inside, on_face, box)
    return np.minimum(table, box)


def test_depth_normals_are_the_surface_normals_facing_the_camera():
    scene = BoxOnTable()
    view = scene.render(scene.cams[0])
    n, has = view_normals(view, max_slope=math.inf)
    p = view.points

    def interior(m: np.ndarray) -> np.ndarray:  # the pixel and its 4 neighbours on the same face
        out = m.copy()
        out[1:] &= m[:-1]
        out[:-1] &= m[1:]
        out[:, 1:] &= m[:, :-1]
        out[:, :-1] &= m[:, 1:]
        return out

    on_table = has & interior(view.valid & (np.abs(p[..., 2]) < 1e-6))
    on_top = has & interior(view.valid & (np.abs(p[..., 2] - 0.12) < 1e-6))
    assert on_table.sum() > 100 and on_top.sum() > 5
    assert np.all(n[on_table] @ np.array([0, 0, 1.0]) > 0.999)
    assert np.all(n[on_top] @ np.array([0, 0, 1.0]) > 0.999)
    assert np.all(np.einsum("hwc,hwc->hw", n, scene.cams[0].position - p)[has] > 0)  # facing the camera


def _with_flying_pixels(view: SceneView) -> Tuple[SceneView, np.ndarray]:
    """The view with its depth blurred across silhouettes, as a NeRF's median depth is: each pixel right of
    a depth jump gets the mean depth of itself and its left neighbour (a point on neither surface)."""
    z = view.depth
    left = np.roll(z, 1, axis=1)
    edge = view.valid & np.roll(view.valid, 1, axis=1) & (np.abs(z - left) > 0.01)
    edge[:, 0] = False
    blurred = np.where(edge, 0.5 * (z + left), z)
    ray = view.points - view.camera.position
    points = np.where(edge[..., None], view.camera.position + ray * (blurred / np.where(z > 0, z, 1))[..., None], view.points)
    return replace(view, points=points, depth=blurred), edge


def test_grazing_and_consistency_rules_drop_flying_pixels_at_silhouettes():
    scene = BoxOnTable()
    views, edges = zip(*[_with_flying_pixels(v) for v in render_cloud_views(scene)])
    flying = np.concatenate([_surface_distance(v.points[e]) > 0.01 for v, e in zip(views, edges)])
    assert flying.sum() > 20
    plain = replace(SceneCloudConfig().cleanup, sor_k=0, radius_min_neighbors=0, voxel_size=0)
    off = cloud_from_views(scene, list(views), SceneCloudConfig(max_view_angle_deg=90.0, min_confirming_views=0, cleanup=plain))
    on = cloud_from_views(scene, list(views), SceneCloudConfig(cleanup=plain))
    off_surface = lambda c: int((_surface_distance(c.points) > 0.01).sum())  # noqa: E731  (the consistency tolerance)
    assert off_surface(off) >= flying.sum()
    assert off_surface(on) <= 0.05 * off_surface(off)
    assert len(on) > 0.8 * len(off)  # the surfaces themselves stay
    # Silhouettes with a large jump are caught by the grazing rule alone, in every single view.
    grazing = cloud_from_views(scene, list(views), SceneCloudConfig(min_confirming_views=0, cleanup=plain))
    assert off_surface(grazing) < 0.7 * off_surface(off)


def test_multi_view_consistency_removes_a_floater_seen_by_one_view():
    scene = BoxOnTable(floater=True)
    views = render_cloud_views(scene)
    raw = np.concatenate([v.points[v.valid] for v in views])
    source = np.concatenate([np.full(int(v.valid.sum()), i) for i, v in enumerate(views)])
    keep = consistent_points(raw, source, views, tolerance=0.01, min_confirming=1)
    floating = _surface_distance(raw) > 0.02
    assert floating.sum() > 20
    assert not keep[floating].any()
    assert keep[~floating].mean() > 0.9  # the real surfaces are confirmed by the other views
    cloud = cloud_from_views(scene, views)
    assert (_surface_distance(cloud.points) > 0.01).mean() < 0.01
    # The normals of the cleaned cloud face up on the table, out of the cube on its sides.
    table = cloud.points[:, 2] < 0.002
    assert np.median(cloud.normals[table, 2]) > 0.99


def test_cloud_is_cached_beside_its_source_and_rebuilt_when_stale(tmp_path: Path):
    source = tmp_path / "step-000000600.ckpt"
    source.write_bytes(b"weights")
    scene = BoxOnTable(cloud_cache_path=tmp_path / "scene_cloud.npz", cloud_source_path=source)
    first, loaded = cached_scene_cloud(scene)
    renders = scene.renders
    assert not loaded and renders == len(scene.cams) and scene.cloud_cache_path.is_file()
    second, loaded = cached_scene_cloud(scene)
    assert loaded and scene.renders == renders  # nothing rendered
    for a, b in ((first.points, second.points), (first.colors, second.colors), (first.normals, second.normals)):
        np.testing.assert_array_equal(a, b)
    # Other settings: rebuilt. A retrained model (the checkpoint rewritten): rebuilt.
    _, loaded = cached_scene_cloud(scene, SceneCloudConfig(consistency_tolerance=0.02))
    assert not loaded and scene.renders == 2 * renders
    source.write_bytes(b"new weights")
    os.utime(source, ns=(source.stat().st_atime_ns, source.stat().st_mtime_ns + 10**9))
    _, loaded = cached_scene_cloud(scene)
    assert not loaded and scene.renders == 3 * renders
    _, loaded = cached_scene_cloud(scene)
    assert loaded
    # The scene's own render settings (a NeRF's samples per ray): rebuilt when they change.
    scene.render_settings = {"samples_per_ray": [32, 16, 16]}
    _, loaded = cached_scene_cloud(scene)
    assert not loaded and scene.renders == 4 * renders
    _, loaded = cached_scene_cloud(scene)
    assert loaded
    scene.render_settings = {"samples_per_ray": [96, 48, 32]}
    _, loaded = cached_scene_cloud(scene)
    assert not loaded
    # The run folder copied elsewhere (new paths, new file times): its cloud is still read, not rebuilt.
    moved = tmp_path / "copied-run"
    moved.mkdir()
    shutil.copy(source, moved / source.name)
    shutil.copy(scene.cloud_cache_path, moved / scene.cloud_cache_path.name)
    copy = BoxOnTable(cloud_cache_path=moved / "scene_cloud.npz", cloud_source_path=moved / source.name)
    copy.render_settings = scene.render_settings
    _, loaded = cached_scene_cloud(copy)
    assert loaded and copy.renders == 0
    # A damaged cache file is rebuilt, not trusted.
    scene.cloud_cache_path.write_bytes(b"not a cloud")
    _, loaded = cached_scene_cloud(scene)
    assert not loaded and np.load(scene.cloud_cache_path)["points"].shape == first.points.shape


def test_unwritable_cache_folder_only_costs_a_rebuild(tmp_path: Path):
    source = tmp_path / "model.ckpt"
    source.write_bytes(b"w")
    scene = BoxOnTable(cloud_cache_path=tmp_path / "missing-folder" / "scene_cloud.npz", cloud_source_path=source)
    cloud, loaded = cached_scene_cloud(scene)
    assert not loaded and len(cloud) > 0 and not scene.cloud_cache_path.exists()


@dataclass
class HazyBoxOnTable(BoxOnTable):
    """The box scene as a briefly trained NeRF renders it: every pixel within 2 cm of the box's sides (seen from
    above the table) has its weight spread over 1.5 cm and its median depth 2 cm short of the surface (the haze
    a NeRF leaves around an object's base); elsewhere the weight is concentrated (2 mm)."""

    def render(self, camera: VirtualCamera, phrases=(), with_dino: bool = True) -> SceneView:
        view = super().render(camera, phrases, with_dino)
        p = view.points
        beside = view.valid & np.all(np.abs(p[..., :2]) < BOX_HI[:2] + 0.02, axis=-1) \
            & np.any(np.abs(p[..., :2]) > BOX_HI[:2], axis=-1) & (p[..., 2] < 0.06)
        ray = p - camera.position
        short = np.where(beside[..., None], ray * (1 - 0.02 / np.maximum(np.linalg.norm(ray, axis=-1, keepdims=True), 1e-9)), ray)
        depth = np.where(beside, view.depth * (1 - 0.02 / np.maximum(np.linalg.norm(ray, axis=-1), 1e-9)), view.depth)
        dino = np.zeros(view.valid.shape + (4,), np.float32) if with_dino else None
        return replace(view, points=camera.position + short, depth=depth, dino=dino,
                       depth_spread=np.where(beside, 0.015, 0.002))


def test_pixels_without_a_single_depth_give_no_point_in_either_cloud():
    from grasping.object_extraction import ObjectExtractionConfig, object_centric_cloud

    scene = HazyBoxOnTable()
    hazy = [v for v in render_cloud_views(scene)]
    assert sum(int((v.depth_spread > 0.01).sum()) for v in hazy) > 100
    plain = replace(SceneCloudConfig().cleanup, sor_k=0, radius_min_neighbors=0, voxel_size=0)
    loose = cloud_from_views(scene, hazy, SceneCloudConfig(max_depth_spread=0.02, min_confirming_views=0, cleanup=plain))
    cloud = cloud_from_views(scene, hazy, SceneCloudConfig(min_confirming_views=0, cleanup=plain))
    assert (_surface_distance(loose.points) > 0.01).sum() > 100  # the haze, when the spread rule is loosened
    assert (_surface_distance(cloud.points) > 0.005).sum() == 0
    assert len(cloud) > 0.5 * len(loose)
    points, _, _, _ = object_centric_cloud(scene, np.array([0.0, 0.0, 0.06]), ObjectExtractionConfig(voxel_size=0.0))
    assert len(points) > 100
    assert (_surface_distance(points) > 0.005).sum() == 0


class BoxWithDino(BoxOnTable):
    """The box scene with DINO: the rendered views' is zero, the field's at points (``dino_at``) one."""

    def render(self, camera: VirtualCamera, phrases=(), with_dino: bool = True) -> SceneView:
        view = super().render(camera, phrases, with_dino)
        return replace(view, dino=np.zeros(view.valid.shape + (4,), np.float32) if with_dino else None)

    def dino_at(self, points: np.ndarray) -> np.ndarray:
        return np.ones((len(points), 4), np.float32)


def test_the_scene_cloud_completes_the_object_centric_cloud_where_the_orbit_views_saw_nothing():
    """The orbit views look from the robot's side (-x): the box's far face (x = +4 cm) only the training views saw.
    Its scene-cloud points join the object-centric cloud with the scene cloud's normals and the field's DINO; a
    scene-cloud point on a surface the views did see adds nothing."""
    from grasping.object_extraction import SAME_SURFACE_RADIUS, ObjectExtractionConfig, object_centric_cloud

    scene = BoxWithDino()
    cloud = cloud_from_views(scene, render_cloud_views(scene), SceneCloudConfig(min_confirming_views=0))
    seed = np.array([0.0, 0.0, 0.12])
    cfg = ObjectExtractionConfig()
    far = lambda p: (np.abs(p[:, 0] - BOX_HI[0]) < 0.003) & (np.abs(p[:, 1]) < 0.035) & (p[:, 2] > 0.01) & (p[:, 2] < 0.11)  # noqa: E731
    alone, _, alone_dino, _ = object_centric_cloud(scene, seed, cfg)
    points, _, dino, normals = object_centric_cloud(scene, seed, cfg, scene_cloud=cloud)
    assert far(cloud.points).sum() > 50
    assert far(alone).sum() == 0
    assert far(points).sum() >= 0.9 * far(cloud.points).sum()
    added = np.arange(len(alone), len(points))
    assert len(added) and np.all(dino[added] == 1.0) and np.all(alone_dino == 0.0)
    assert np.all(normals[added][far(points[added]), 0] > 0.9)  # the scene cloud's normals, facing +x
    from scipy.spatial import cKDTree
    assert cKDTree(alone).query(points[added])[0].min() > SAME_SURFACE_RADIUS
    off, _, _, _ = object_centric_cloud(scene, seed, replace(cfg, scene_cloud_points=False), scene_cloud=cloud)
    assert len(off) == len(alone)


class CollapsedBoxOnTable(BoxOnTable):
    """The box scene as a collapsed training renders it: every ray stops 1 mm in front of its camera."""

    def render(self, camera: VirtualCamera, phrases=(), with_dino: bool = True) -> SceneView:
        view = super().render(camera, phrases, with_dino)
        ray = view.points - camera.position
        unit = ray / np.maximum(np.linalg.norm(ray, axis=-1, keepdims=True), 1e-9)
        return replace(view, points=camera.position + 0.001 * unit, depth=np.where(view.valid, 0.001, 0.0),
                       valid=np.ones_like(view.valid))


def test_a_model_with_its_density_at_the_cameras_is_named_in_the_error():
    scene = CollapsedBoxOnTable()
    with pytest.raises(ValueError, match="no points inside the workspace box.*collapsed training"):
        cloud_from_views(scene, render_cloud_views(scene), SceneCloudConfig(min_confirming_views=0))
    with pytest.raises(ValueError) as err:  # an empty box for another reason says only what it knows
        cloud_from_views(BoxOnTable(), render_cloud_views(BoxOnTable()), SceneCloudConfig(
            min_confirming_views=0, use_scene_workspace=False,
            cleanup=replace(SceneCloudConfig().cleanup, workspace_lower=(5.0, 5.0, 5.0), workspace_upper=(6.0, 6.0, 6.0))))
    assert "collapsed" not in str(err.value)


@pytest.mark.slow
def test_ground_truth_cloud_is_kept_beside_the_capture(mugs_capture: Path, tmp_path: Path):
    """``--scene-gt``: the capture's cloud is built once into ``ground_truth/scene_cloud.npz`` and read by the next
    query (a new process sets the scene up afresh); other cameras in ``transforms.json`` rebuild it."""
    import json

    from grasping.ground_truth_scene import GroundTruthSceneConfig

    capture = tmp_path / "mugs"
    shutil.copytree(mugs_capture, capture, ignore=shutil.ignore_patterns("scene_cloud.npz"))  # other tests' queries write one
    first, loaded = cached_scene_cloud(GroundTruthSceneConfig().setup(capture))
    assert not loaded and (capture / "ground_truth" / "scene_cloud.npz").is_file()
    again, loaded = cached_scene_cloud(GroundTruthSceneConfig().setup(capture))
    assert loaded
    np.testing.assert_array_equal(first.points, again.points)
    transforms = capture / "transforms.json"
    t = json.loads(transforms.read_text())
    t["frames"] = t["frames"][: len(t["frames"]) // 2]
    transforms.write_text(json.dumps(t))
    fewer, loaded = cached_scene_cloud(GroundTruthSceneConfig().setup(capture))
    assert not loaded and len(fewer.points) != len(first.points)
