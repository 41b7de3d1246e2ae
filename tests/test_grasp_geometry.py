"""Geometric core of the grasping stage on synthetic clouds with known answers (fast, CPU only)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from dataclasses import replace

import numpy as np
import pytest

from grasping.flood_fill import FloodFillConfig, flood_fill, flood_fill_instances
from grasping.foreground import ForegroundConfig, _pca, foreground_mask, otsu_threshold
from robot.hardware.grasp_row import (
    COLUMNS,
    GRASP_ARRAY_LEN,
    load_grasps,
    make_grasps,
    rotations,
    save_grasps,
    transform_grasps,
    translations,
)
from robot.hardware.transforms import rotation_about
from grasping.proposals import make_proposer, proposer_config
from grasping.proposals.antipodal import AntipodalConfig
from grasping.proposals.graspnet import GraspNetUnavailableError
from grasping.proposals.hemisphere import hemisphere_poses, plan_from_hemisphere
from robot.hardware.transforms import look_at_opencv
from grasping.proposals.nms import NMSConfig, grasp_nms, nms_indices, rotation_distance
from grasping.point_cloud import (
    PointCloudConfig,
    clean_point_cloud,
    crop_box,
    estimate_normals,
    radius_outlier_removal,
    statistical_outlier_removal,
    voxel_downsample,
)
from grasping.ranking import RankingConfig, rank_grasps
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper

# ---------------------------------------------------------------------------------------------------
# synthetic clouds (points on a regular grid, exact outward normals)


def box_cloud(center, half, spacing=0.003, bottom=False):
    c, h = np.asarray(center, float), np.asarray(half, float)
    pts, nrm = [], []
    for ax in range(3):
        o = [i for i in range(3) if i != ax]
        u = np.arange(-h[o[0]], h[o[0]] + 1e-9, spacing)
        v = np.arange(-h[o[1]], h[o[1]] + 1e-9, spacing)
        U, V = np.meshgrid(u, v, indexing="ij")
        for sign in (1.0, -1.0):
            if ax == 2 and sign < 0 and not bottom:
                continue  # resting on the table: the bottom face is not seen
            p = np.zeros((U.size, 3))
            p[:, o[0]], p[:, o[1]], p[:, ax] = U.ravel(), V.ravel(), sign * h[ax]
            n = np.zeros_like(p)
            n[:, ax] = sign
            pts.append(p + c)
            nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


def table_cloud(half=0.2, spacing=0.004, z=0.0):
    u = np.arange(-half, half + 1e-9, spacing)
    U, V = np.meshgrid(u, u, indexing="ij")
    p = np.stack([U.ravel(), V.ravel(), np.full(U.size, z)], axis=1)
    return p, np.tile([0.0, 0.0, 1.0], (len(p), 1))


def lying_cylinder_cloud(center, radius, length, spacing=0.003):
    """Axis along world x, resting on the table (z of the axis = radius)."""
    c = np.asarray(center, float)
    th = np.linspace(0, 2 * np.pi, int(2 * np.pi * radius / spacing), endpoint=False)
    xs = np.arange(-length / 2, length / 2 + 1e-9, spacing)
    T, X = np.meshgrid(th, xs, indexing="ij")
    n = np.stack([np.zeros(T.size), np.cos(T.ravel()), np.sin(T.ravel())], axis=1)
    pts, nrm = [n * radius + np.column_stack([X.ravel(), np.zeros((T.size, 2))]) + c], [n]
    g = np.arange(-radius, radius + 1e-9, spacing)
    G1, G2 = np.meshgrid(g, g)
    inside = G1**2 + G2**2 <= radius**2
    for sign in (1.0, -1.0):
        pts.append(np.column_stack([np.full(inside.sum(), sign * length / 2), G1[inside], G2[inside]]) + c)
        nrm.append(np.tile([sign, 0.0, 0.0], (inside.sum(), 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def scene(*objects):
    """Table + objects: points, normals, label per point (0 = table, i = i-th object)."""
    tp, tn = table_cloud()
    pts, nrm, lab = [tp], [tn], [np.zeros(len(tp), int)]
    for i, (p, n) in enumerate(objects, start=1):
        pts.append(p)
        nrm.append(n)
        lab.append(np.full(len(p), i))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(lab)


# ---------------------------------------------------------------------------------------------------
# grasp arrays

# graspnetAPI's documented row (Grasp docstring / docs "Grasp and GraspGroup"):
#   "the format of numpy array is [score, width, height, depth, rotation_matrix(9), translation(3), object_id]"
#   "the length of the numpy array is 17", and rotation_matrix = array[4:13].reshape((3, 3)) (row-major).
GRASPNETAPI_ROW = ["score", "width", "height", "depth"] + ["rotation_matrix"] * 9 + ["translation"] * 3 + ["object_id"]


def test_layout_matches_graspnetapi():
    assert GRASP_ARRAY_LEN == len(GRASPNETAPI_ROW) == 17
    assert COLUMNS[:4] == GRASPNETAPI_ROW[:4] and COLUMNS[-1] == "object_id"
    R = rotation_about([1, 2, 3], 0.7)
    g = make_grasps(0.9, 0.05, 0.02, 0.03, R[None], [[0.1, 0.2, 0.3]], 7)
    assert g.shape == (1, 17)
    np.testing.assert_allclose(g[0, :4], [0.9, 0.05, 0.02, 0.03])
    np.testing.assert_allclose(g[0, 4:13].reshape((3, 3)), R)  # graspnetAPI's rotation_matrix
    assert g[0, 5] == R[0, 1]  # row-major
    np.testing.assert_allclose(g[0, 13:16], [0.1, 0.2, 0.3])
    assert g[0, 16] == 7
    np.testing.assert_allclose(rotations(g)[0], R)
    # A rigid transform moves the pose, not the gripper parameters.
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation_about([0, 0, 1], 0.3), [1, 0, 0]
    moved = transform_grasps(g, T)
    np.testing.assert_allclose(rotations(moved)[0], T[:3, :3] @ R)
    np.testing.assert_allclose(translations(moved)[0], T[:3, :3] @ [0.1, 0.2, 0.3] + T[:3, 3])
    np.testing.assert_allclose(moved[:, :4], g[:, :4])


def test_save_load_roundtrip_and_no_partial_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    R = np.stack([rotation_about([0, 1, 0], a) for a in (0.1, 0.2)])
    g = make_grasps([0.3, 0.8], 0.04, 0.02, 0.02, R, [[0, 0, 0.1], [0.1, 0, 0.1]], -1)
    path = save_grasps(tmp_path / "out", g, {"query": "mug;handle", "semantic": np.array([0.1, 0.2])})
    assert path == tmp_path / "out" / "grasps.npy"
    loaded, meta = load_grasps(tmp_path / "out")
    np.testing.assert_array_equal(loaded, g)
    assert meta["query"] == "mug;handle" and meta["semantic"] == [0.1, 0.2] and meta["num_grasps"] == 2
    assert json.loads((tmp_path / "out" / "grasps.json").read_text())["columns"] == COLUMNS
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    with pytest.raises(TypeError):
        save_grasps(tmp_path / "out", g[:1], {"bad": object()})  # metadata that is not JSON
    with pytest.raises(ValueError):
        save_grasps(tmp_path / "out", np.full((2, 17), np.nan))
    with pytest.raises(ValueError):
        save_grasps(tmp_path / "out", np.zeros((2, 16)))
    after = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    assert after == before  # untouched, and no temporaries left
    with pytest.raises(TypeError):
        save_grasps(tmp_path / "fresh", g, {"bad": object()})
    assert not (tmp_path / "fresh").exists() or not any((tmp_path / "fresh").iterdir())

    def failing_save(f, arr, allow_pickle=False):  # the disk fills up half-way through the array
        f.write(b"\x93NUMPY partial")
        raise OSError("No space left on device")

    monkeypatch.setattr(np, "save", failing_save)
    with pytest.raises(OSError):
        save_grasps(tmp_path / "out", g[:1], {"query": "x"})
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == before


# ---------------------------------------------------------------------------------------------------
# point clouds


def test_point_cloud_filters_and_normals():
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-0.1, 0.1, (4000, 2)), 0.001 * rng.standard_normal(4000)])
    outliers = rng.uniform(-0.1, 0.1, (20, 3)) + [0, 0, 0.3]
    pts = np.vstack([plane, outliers])
    keep = statistical_outlier_removal(pts, k=10, std_ratio=2.0)
    assert not keep[-20:].any() and keep[:-20].mean() > 0.97
    keep_r = radius_outlier_removal(pts, radius=0.01, min_neighbors=3)
    assert not keep_r[-20:].any() and keep_r[:-20].all()
    assert crop_box(pts, (-1, -1, -0.01), (1, 1, 0.01)).sum() == 4000
    down, _, _ = voxel_downsample(plane, 0.01)
    assert 300 <= len(down) <= 441  # one point per occupied 1 cm cell of a 20 cm square
    n = estimate_normals(plane, k=15, up=(0, 0, 1))
    assert np.mean(n[:, 2] > 0.95) > 0.98
    v = rng.normal(size=(3000, 3))
    sphere = 0.05 * v / np.linalg.norm(v, axis=1, keepdims=True)
    n = estimate_normals(sphere, k=15, viewpoint=np.zeros(3))  # towards the centre
    assert np.all(np.einsum("ij,ij->i", n, -sphere / 0.05) > 0.9)
    n = estimate_normals(sphere, k=15, center=np.zeros(3))  # outward
    assert np.all(np.einsum("ij,ij->i", n, sphere / 0.05) > 0.9)


def test_clean_point_cloud_pipeline():
    rng = np.random.default_rng(5)
    plane = np.column_stack([rng.uniform(-0.1, 0.1, (6000, 2)), 0.0005 * rng.standard_normal(6000)])
    floaters = rng.uniform(-0.1, 0.1, (30, 3)) + [0, 0, 0.2]
    far = np.array([[2.0, 0.0, 0.0]])  # outside the workspace
    pts = np.vstack([plane, floaters, far])
    colors = np.tile([0.5, 0.4, 0.3], (len(pts), 1))
    views = np.tile([0.0, 0.0, -0.5], (len(pts), 1))  # seen from below: normals must face down
    cfg = PointCloudConfig(voxel_size=0.005, radius=0.01, radius_min_neighbors=3)
    p, c, n = clean_point_cloud(pts, colors, cfg, viewpoints=views)
    assert np.all(np.abs(p[:, 2]) < 0.01) and len(p) < 6000 and c.shape == p.shape
    assert np.mean(n[:, 2] < -0.95) > 0.97
    np.testing.assert_allclose(c, np.tile([0.5, 0.4, 0.3], (len(c), 1)))  # averaged per voxel


# ---------------------------------------------------------------------------------------------------
# foreground


def _top_down_features(rng, h=96, w=128, c=16):
    """Table cluster everywhere (incl. the border), three object blobs of their own clusters."""
    centres = rng.normal(size=(4, c)) * 2.0
    labels = np.zeros((h, w), int)
    yy, xx = np.mgrid[:h, :w]
    labels[(yy - 30) ** 2 + (xx - 35) ** 2 < 12**2] = 1
    labels[(yy > 50) & (yy < 75) & (xx > 60) & (xx < 80)] = 2
    labels[(yy - 40) ** 2 + (xx - 100) ** 2 < 10**2] = 3
    # Objects differ from the table along a shared direction (DINO's foreground/background split).
    u = rng.normal(size=c)
    centres[1:] = centres[0] + 4.0 * u / np.linalg.norm(u) + 0.3 * rng.normal(size=(3, c))
    feats = centres[labels] + 0.2 * rng.normal(size=(h, w, c))
    return feats.astype(np.float32), labels


def test_foreground_recovers_objects_and_sign_rule():
    rng = np.random.default_rng(1)
    feats, labels = _top_down_features(rng)
    truth = labels > 0
    raw_table_signs = []
    for f in (feats, -feats):  # negating the features flips the principal component's raw sign
        mean, comps = _pca(f.reshape(-1, f.shape[-1]), 1)
        raw_table_signs.append(np.sign(np.median((f[labels == 0] - mean) @ comps[0])))
        mask, proj = foreground_mask(f)
        assert proj.sign_rule == "border"
        assert (mask == truth).mean() > 0.995
        assert np.median(proj.first(f[labels == 0])) < proj.threshold < np.median(proj.first(f[labels > 0]))
        assert proj.project(f.reshape(-1, f.shape[-1])).shape == (f.shape[0] * f.shape[1], 1)
    assert sorted(raw_table_signs) == [-1.0, 1.0]  # one of the two cases had the table positive


def test_foreground_largest_region_fallback_and_fixed_threshold():
    rng = np.random.default_rng(2)
    feats, labels = _top_down_features(rng)
    valid = np.zeros(labels.shape, bool)
    valid[10:-10, 10:-10] = True  # the border band holds no valid pixel: the size rule decides
    mask, proj = foreground_mask(-feats, valid=valid)
    assert proj.sign_rule == "largest-region"
    assert ((mask == (labels > 0)) | ~valid).mean() > 0.995 and not mask[~valid].any()
    _, otsu_proj = foreground_mask(feats)
    fixed, fixed_proj = foreground_mask(feats, ForegroundConfig(threshold=otsu_proj.threshold))
    assert fixed_proj.threshold == otsu_proj.threshold and (fixed == (labels > 0)).mean() > 0.995
    assert abs(otsu_threshold(np.r_[np.zeros(100), np.ones(50)]) - 0.5) < 0.01


# ---------------------------------------------------------------------------------------------------
# flood fill


def _features_for(labels, rng, centres):
    return (centres[labels] + 0.05 * rng.normal(size=(len(labels), centres.shape[1]))).astype(np.float32)


@pytest.mark.parametrize("method", ["graph", "frontier"])
def test_flood_fill_stops_at_object_boundaries(method):
    rng = np.random.default_rng(3)
    # Two boxes 2 mm apart (closer than the radius) with different DINO features, on a table.
    a = box_cloud((0.0, 0.0, 0.03), (0.02, 0.02, 0.03), spacing=0.002)
    b = box_cloud((0.042, 0.0, 0.02), (0.02, 0.02, 0.02), spacing=0.002)
    pts, _, lab = scene(a, b)
    centres = np.array([[0.0, 0.0], [3.0, 0.5], [1.5, 2.0]])
    feats = _features_for(lab, rng, centres)
    # The projection the pipeline would use: the top-down foreground PCA.
    img = centres[np.array([[0, 0, 1, 2, 0]] * 5)] + 0.05 * rng.normal(size=(5, 5, 2))
    _, proj = foreground_mask(img.astype(np.float32), ForegroundConfig(num_components=2, border_fraction=0.2))
    cfg = FloodFillConfig(radius=0.006, threshold=0.6, relative_threshold=False, method=method)
    seed = int(np.flatnonzero(lab == 1)[len(a[0]) // 2])
    got = flood_fill(pts, feats, seed, cfg, projection=proj.project)
    hit = np.zeros(len(pts), bool)
    hit[got] = True
    assert hit[lab == 1].mean() >= 0.98
    assert not hit[lab != 1].any()
    # A seed given as a 3D position works the same.
    np.testing.assert_array_equal(flood_fill(pts, feats, pts[seed] + 1e-4, cfg, projection=proj.project), got)
    # Both objects at once.
    regions = flood_fill_instances(pts, feats, [seed, int(np.flatnonzero(lab == 2)[0])], cfg, projection=proj.project)
    assert set(np.unique(lab[regions[1]])) == {2} and (lab == 2).sum() - len(regions[1]) <= 0.02 * (lab == 2).sum()


def test_flood_fill_stops_at_a_radius_gap():
    rng = np.random.default_rng(4)
    a = box_cloud((0.0, 0.0, 0.03), (0.02, 0.02, 0.03), spacing=0.002)
    b = box_cloud((0.052, 0.0, 0.03), (0.02, 0.02, 0.03), spacing=0.002)  # 12 mm gap, same features
    pts, _, lab = scene(a, b)
    feats = _features_for(np.minimum(lab, 1), rng, np.array([[0.0], [3.0]]))
    seed = int(np.flatnonzero(lab == 1)[np.argmin(pts[lab == 1, 0])])  # on the far side of box a
    for radius, expect in ((0.006, {1}), (0.015, {1, 2})):
        got = flood_fill(pts, feats, seed, FloodFillConfig(radius=radius, threshold=0.5, relative_threshold=False))
        assert set(np.unique(lab[got])) == expect
    got = flood_fill(pts, feats, seed, FloodFillConfig(radius=0.015, threshold=0.5, relative_threshold=False, max_distance=0.05))
    assert set(np.unique(lab[got])) == {1}


def test_flood_fill_also_fills_from_the_given_starts():
    """Starts on the far side of a gap (the points a top-down region bridges to) add their component; a start that
    fails the feature test adds nothing."""
    rng = np.random.default_rng(5)
    a = box_cloud((0.0, 0.0, 0.03), (0.02, 0.02, 0.03), spacing=0.002)
    b = box_cloud((0.052, 0.0, 0.03), (0.02, 0.02, 0.03), spacing=0.002)  # 12 mm gap, same features
    pts, _, lab = scene(a, b)
    feats = _features_for(np.minimum(lab, 1), rng, np.array([[0.0], [3.0]]))
    cfg = FloodFillConfig(radius=0.006, threshold=0.5, relative_threshold=False)
    fill = cfg.setup(pts, feats)
    seed = int(np.flatnonzero(lab == 1)[0])
    assert set(np.unique(lab[fill.fill(seed)])) == {1}
    for method in ("graph", "frontier"):
        fill = FloodFillConfig(radius=0.006, threshold=0.5, relative_threshold=False, method=method).setup(pts, feats)
        got = fill.fill(seed, starts=np.flatnonzero(lab == 2)[:1])
        missed = (lab == 2).sum() - np.isin(got, np.flatnonzero(lab == 2)).sum()
        assert set(np.unique(lab[got])) == {1, 2} and missed <= 2
        # a table point as a start fails the test (its feature is 3 from the seed's): nothing of the table joins
        assert set(np.unique(lab[fill.fill(seed, starts=np.flatnonzero(lab == 0)[:5])])) == {1}


# ---------------------------------------------------------------------------------------------------
# NMS


def test_nms_merges_duplicates_and_flipped_twins():
    R0 = look_at_opencv([0, 0, 0.3], [0, 0, 0])[:3, :3][:, [2, 0, 1]]  # approach straight down
    flip = R0 @ np.diag([1.0, -1.0, -1.0])
    near = rotation_about(R0[:, 0], math.radians(10)) @ R0
    quarter = rotation_about(R0[:, 0], math.radians(90)) @ R0
    Rs = np.stack([R0, near, flip, quarter, R0])
    ts = np.array([[0, 0, 0.1], [0.005, 0, 0.1], [0, 0.004, 0.1], [0, 0, 0.1], [0.06, 0, 0.1]])
    g = make_grasps([0.5, 0.4, 0.9, 0.3, 0.2], 0.04, 0.02, 0.02, Rs, ts)
    assert rotation_distance(R0[None], flip[None])[0] < 1e-7
    assert abs(rotation_distance(R0[None], flip[None], symmetric=False)[0] - math.pi) < 1e-6
    kept = grasp_nms(g, NMSConfig(0.02, 30.0))
    # The flipped twin (best score) absorbs the original and the 10-deg one; quarter turn and far one stay.
    np.testing.assert_allclose(kept[:, 0], [0.9, 0.3, 0.2])
    assert len(grasp_nms(g, NMSConfig(0.001, 30.0))) == 5  # 1 mm: nothing is that close but R0/quarter (90 deg apart)
    assert len(grasp_nms(g[:0])) == 0
    # the same centre and rotation at another depth is another grasp: the fingertips are 3 cm apart
    deep = make_grasps([0.5, 0.4], 0.04, 0.02, np.array([0.01, 0.04]), np.stack([R0, R0]), np.array([[0, 0, 0.1]] * 2))
    assert len(grasp_nms(deep, NMSConfig(0.02, 30.0))) == 2


def test_nms_never_lets_a_less_trusted_grasp_merge_away_a_trusted_duplicate():
    """Face-contact-only grasps (priority 0) may score higher than the normal-confirmed grasp (priority 1) beside
    them; the trusted one is kept and suppresses its duplicates, the rest keep their order by score."""
    R0 = look_at_opencv([0, 0, 0.3], [0, 0, 0])[:3, :3][:, [2, 0, 1]]
    ts = np.array([[0, 0, 0.1], [0.004, 0, 0.1], [0.08, 0, 0.1]])
    g = make_grasps([0.9, 0.6, 0.8], 0.04, 0.02, 0.02, np.stack([R0] * 3), ts)
    np.testing.assert_array_equal(nms_indices(g, NMSConfig(0.02, 30.0)), [0, 2])  # by score: 0.9 absorbs 0.6
    np.testing.assert_array_equal(nms_indices(g, NMSConfig(0.02, 30.0), priority=np.array([0, 1, 0])), [1, 2])


# ---------------------------------------------------------------------------------------------------
# ranking


def test_ranking_follows_the_formula():
    R = np.eye(3)  # approach +x, jaws along y, height along z
    g = make_grasps([0.8, 0.2, 1.0], [0.04, 0.04, 0.04], 0.02, 0.03, np.stack([R, R, R]),
                    [[0, 0, 0], [1, 1, 1], [0.5, 0, 0]])
    # The grasp volume is the space between the pads: x in [depth - pad_length, depth] = [-0.01, 0.03],
    # |y| <= width / 2 = 0.02, |z| <= finger_width / 2 = 0.011 (robot.hardware.gripper).
    pts = np.array([
        [0.00, 0.00, 0.00], [0.02, 0.019, 0.0], [-0.009, -0.01, 0.009], [0.029, 0.0, -0.010],  # inside grasp 0
        [0.00, 0.021, 0.0], [-0.011, 0.0, 0.0], [0.031, 0.0, 0.0], [0.0, 0.0, 0.012],  # just outside its box
        [0.5, 0.0, 0.0], [0.51, 0.0, 0.0], [0.5, 0.01, 0.0],  # inside grasp 2
    ])
    rel = np.array([0.1, 0.5, 0.9, 0.3, 1.0, 1.0, 1.0, 1.0, 0.2, 0.6, 0.4])
    out = rank_grasps(g, pts, rel)
    med = np.array([np.median([0.1, 0.5, 0.9, 0.3]), 0.0, np.median([0.2, 0.6, 0.4])])  # 0.4, 0 (no points), 0.4
    mean = np.array([np.mean([0.1, 0.5, 0.9, 0.3]), 0.0, np.mean([0.2, 0.6, 0.4])])  # 0.45, 0, 0.4
    w = RankingConfig().semantic_mean_weight
    sem = (1 - w) * med + w * mean
    expect = 0.95 * sem + 0.05 * np.array([0.8, 0.2, 1.0])
    np.testing.assert_array_equal(out.order, [0, 2, 1])  # the mean breaks the medians' tie
    np.testing.assert_allclose(out.score, expect[[0, 2, 1]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.semantic, sem[[0, 2, 1]], atol=1e-12)
    np.testing.assert_allclose(out.semantic_median, med[[0, 2, 1]], atol=1e-12)
    np.testing.assert_allclose(out.geometric, [0.8, 1.0, 0.2])
    np.testing.assert_array_equal(out.num_points, [4, 3, 0])
    np.testing.assert_allclose(out.grasps[:, 0], out.score)
    paper = rank_grasps(g, pts, rel, RankingConfig(semantic_mean_weight=0.0))  # the paper's median alone
    np.testing.assert_array_equal(paper.order, [2, 0, 1])
    np.testing.assert_allclose(paper.score, (0.95 * med + 0.05 * np.array([0.8, 0.2, 1.0]))[[2, 0, 1]], atol=1e-12)
    custom = rank_grasps(g, pts, rel, RankingConfig(semantic_weight=0.5, geometric_weight=0.5))
    np.testing.assert_allclose(custom.score, (0.5 * sem + 0.5 * np.array([0.8, 0.2, 1.0]))[custom.order])
    json.dumps(out.parts())


# ---------------------------------------------------------------------------------------------------
# grasp proposals (the antipodal cross-section sampler)


def vertical_cylinder_cloud(center_xy, radius, z0, z1, spacing=0.003, caps=True):
    th = np.linspace(0, 2 * np.pi, max(8, int(2 * np.pi * radius / spacing)), endpoint=False)
    zs = np.arange(z0, z1 + 1e-9, spacing)
    T, Z = np.meshgrid(th, zs, indexing="ij")
    n = np.stack([np.cos(T.ravel()), np.sin(T.ravel()), np.zeros(T.size)], axis=1)
    pts = [n * radius + np.column_stack([np.full(T.size, center_xy[0]), np.full(T.size, center_xy[1]), Z.ravel()])]
    nrm = [n]
    if caps:
        g = np.arange(-radius, radius + 1e-9, spacing)
        G1, G2 = np.meshgrid(g, g)
        inside = G1**2 + G2**2 <= radius**2
        for z, sign in ((z1, 1.0), (z0, -1.0)):
            if z <= 1e-9:
                continue  # standing on the table
            pts.append(np.column_stack([G1[inside] + center_xy[0], G2[inside] + center_xy[1], np.full(inside.sum(), z)]))
            nrm.append(np.tile([0.0, 0.0, sign], (inside.sum(), 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def assert_clear_of_the_cloud(grasps, pts, margin=0.0):
    """Independent re-check with the robot's gripper boxes: no point above the table in any box, no corner below."""
    g = DEFAULT_GRIPPER
    obstacles = pts[pts[:, 2] > 0.003]
    R, t = rotations(grasps), translations(grasps)
    for i in range(len(grasps)):
        local = (obstacles - t[i]) @ R[i]
        for box in g.grasp_boxes(grasps[i, 1], grasps[i, 3]):
            inside = np.all((local > box.lo + margin) & (local < box.hi - margin), axis=1)
            assert not inside.any(), f"grasp {i}: {inside.sum()} points in its {box.name}"
            assert np.min(box.corners() @ R[i][2] + t[i, 2]) >= 0.0, f"grasp {i}: {box.name} below the table"


def test_proposals_on_a_box_close_across_its_narrow_side():
    obj = box_cloud((0.0, 0.0, 0.03), (0.02, 0.05, 0.03))  # 4 cm graspable side, 10 cm wider than the jaws
    pts, nrm, lab = scene(obj)
    cfg = AntipodalConfig()
    res = cfg.setup().propose_detailed(pts, nrm, lab == 1)
    assert len(res.grasps) > 10
    assert_clear_of_the_cloud(res.grasps, pts)
    R = rotations(res.grasps)
    np.testing.assert_allclose(np.einsum("nij,nij->n", R, R), 3.0)  # orthonormal
    assert np.all(np.abs(R[:, 0, 1]) >= math.cos(math.atan(cfg.friction_coef)) - 1e-9)  # across the 4 cm side, in the cone
    straight = np.abs(R[:, 0, 1]) > 0.999
    assert straight.sum() > 5
    assert res.confirmed[straight].all()  # exact normals on the walls confirm the pads' push
    w = res.grasps[straight, 1] - cfg.width_margin  # the contacts' distance: never under the true 4 cm (bins round out)
    assert np.all((w >= 0.04 - 1e-9) & (w <= 0.04 + 4 * cfg.bin_size + 1e-9))
    np.testing.assert_allclose(res.grasps[:, 2], DEFAULT_GRIPPER.finger_width)
    assert np.all((res.grasps[:, 3] >= 0) & (res.grasps[:, 3] <= DEFAULT_GRIPPER.max_depth))
    assert np.any(R[:, 2, 0] < -0.99)  # grasps from above exist
    assert np.all(res.grasps[:, 16] == -1) and np.all(np.diff(res.grasps[:, 0]) <= 0)  # best first
    wa, wc = cfg.confidence_weights
    bw = cfg.balance_weight
    np.testing.assert_allclose(res.grasps[:, 0], (1 - bw) * (wa * res.alignment + wc * res.contact) + bw * res.balance,
                               atol=1e-12)
    assert np.all(res.alignment >= math.cos(math.atan(cfg.friction_coef)) - 1e-9)
    np.testing.assert_array_equal(cfg.setup().propose_detailed(pts, nrm, lab == 1).grasps, res.grasps)  # seeded
    for workers in (1, 3):  # the seeds' threads change nothing
        other = replace(cfg, workers=workers).setup().propose_detailed(pts, nrm, lab == 1)
        np.testing.assert_array_equal(other.grasps, res.grasps)
        np.testing.assert_array_equal(other.seed_index, res.seed_index)


def test_the_confidence_prefers_grasps_that_balance_the_object():
    """A long bar with a heavy block at one end: across the bar, the grasp nearest the centroid has the best balance,
    one at the far end none; a closing axis through the centroid (or vertical) has no lever at all."""
    from grasping.proposals.antipodal import AntipodalProposer

    prop = AntipodalConfig(lever_scale=0.1).setup()
    up, centroid = np.array([0.0, 0, 1]), np.array([0.0, 0, 0.02])
    across = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])  # columns: approach x, closing y, z
    R = np.stack([np.stack([-across[:, 2], across[:, 1], across[:, 0]], axis=1)] * 3)  # from above, closing along y
    t = np.array([[0.02, 0, 0.02], [0.08, 0, 0.02], [0.15, 0, 0.02]])
    np.testing.assert_allclose(AntipodalProposer._balance(prop, R, t, centroid, up), [0.8, 0.2, 0.0], atol=1e-12)
    along = R.copy()
    along[:, :, 1] = [1.0, 0, 0]  # closing along the bar: the axis passes over the centroid
    np.testing.assert_allclose(AntipodalProposer._balance(prop, along, t, centroid, up), 1.0)
    vertical = R.copy()
    vertical[:, :, 1] = [0, 0, 1.0]
    np.testing.assert_allclose(AntipodalProposer._balance(prop, vertical, t, centroid, up), 1.0)


def test_proposals_reject_what_the_gripper_cannot_hold():
    obj = box_cloud((0.0, 0.0, 0.02), (0.05, 0.06, 0.02))  # 10 x 12 cm footprint, 4 cm tall
    pts, nrm, lab = scene(obj)
    assert len(AntipodalConfig().setup().propose(pts, nrm, None, lab == 1)) == 0  # the 4 cm sides stand on the table
    wide = AntipodalConfig(gripper=ParallelGripper(max_opening=0.2, palm_half_width=0.11))
    assert len(wide.setup().propose(pts, nrm, None, lab == 1)) > 0  # ...a wider gripper grasps it across


def cone_cloud(r0, r1, z0, z1, spacing=0.003):
    """A cone's side (radius r0 at z0 to r1 at z1) with the open top's rim."""
    pts, nrm = [], []
    slope = (r1 - r0) / (z1 - z0)
    for z in np.arange(z0, z1 + 1e-9, spacing):
        r = r0 + slope * (z - z0)
        th = np.linspace(0, 2 * np.pi, max(8, int(2 * np.pi * r / spacing)), endpoint=False)
        n = np.stack([np.cos(th), np.sin(th), np.full(len(th), -slope)], axis=1)
        pts.append(np.stack([r * np.cos(th), r * np.sin(th), np.full(len(th), z)], axis=1))
        nrm.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    return np.concatenate(pts), np.concatenate(nrm)


def test_a_thin_stem_under_a_wide_bowl_gets_side_grasps():
    """A martini glass: the bowl is too wide and the base too flat; the 9 mm stem between them is the handle."""
    stem = vertical_cylinder_cloud((0, 0), 0.0045, 0.005, 0.092, caps=False)
    bowl = cone_cloud(0.006, 0.056, 0.092, 0.165)
    base = vertical_cylinder_cloud((0, 0), 0.036, 0.0, 0.005)
    pts, nrm, lab = scene(stem, bowl, base)
    res = AntipodalConfig().setup().propose_detailed(pts, nrm, lab >= 1)
    assert_clear_of_the_cloud(res.grasps, pts)
    t = translations(res.grasps)
    on_stem = (t[:, 2] > 0.02) & (t[:, 2] < 0.085)
    assert on_stem.sum() >= 5
    x = rotations(res.grasps)[on_stem][:, :, 0]
    assert np.all(np.abs(x[:, 2]) < 0.75)  # from the side: the bowl blocks every approach from above
    cfg = AntipodalConfig()
    w = res.grasps[on_stem, 1] - cfg.width_margin  # across the stem, the closing axis within the friction cone of it
    assert np.all((w >= 0.009 - 1e-9) & (w <= 0.009 / math.cos(math.atan(cfg.friction_coef)) + 4 * cfg.bin_size))


def test_a_cork_above_a_wider_lip_gets_a_pinch_of_its_own():
    """A wine bottle's top: a 2.1 cm cork stands 1.3 cm above a 3.2 cm lip. The deepest clear grasp from above
    closes on the lip; the tip rule keeps the shallower one whose pads hold the cork alone (fingertips above the lip)."""
    neck = vertical_cylinder_cloud((0, 0), 0.016, 0.20, 0.292)
    cork = vertical_cylinder_cloud((0, 0), 0.0105, 0.292, 0.305)
    pts, nrm, lab = scene(neck, cork)

    def cork_pinches(cfg):
        g = cfg.setup().propose_detailed(pts, nrm, lab >= 1).grasps
        R, t = rotations(g), translations(g)
        tips = t + g[:, 3, None] * R[:, :, 0]
        from_above = R[:, 2, 0] < -0.9
        return g[from_above & (tips[:, 2] > 0.292 + 1e-3) & (g[:, 1] - cfg.width_margin < 0.025)], pts

    cfg = AntipodalConfig()
    pinches, _ = cork_pinches(cfg)
    assert len(pinches) >= 1
    assert_clear_of_the_cloud(pinches, pts)
    none, _ = cork_pinches(replace(cfg, tip_width_step=None))
    assert len(none) == 0  # deepest only: every grasp from above reaches the lip


def test_a_flat_handle_is_pinched_from_above_near_the_fingertips():
    handle = box_cloud((0.0, 0.0, 0.0075), (0.06, 0.01, 0.0075))  # 1.5 cm tall, 2 cm wide, lying on the table
    pts, nrm, lab = scene(handle)
    cfg = AntipodalConfig()
    res = cfg.setup().propose_detailed(pts, nrm, lab == 1)
    R = rotations(res.grasps)
    top = R[:, 2, 0] < -0.95
    assert top.sum() >= 5
    assert_clear_of_the_cloud(res.grasps, pts)
    # the fingertips stay above the table: depth <= the centre's height minus the margin
    tips = translations(res.grasps)[top, 2] - res.grasps[top, 3]
    assert np.all(tips >= cfg.finger_table_margin - 1e-9)


def test_proposals_only_approach_the_way_the_arm_can_come():
    obj = lying_cylinder_cloud((0.1, 0.0, 0.02), 0.02, 0.1)
    pts, nrm, lab = scene(obj)
    cfg = AntipodalConfig()
    res = cfg.setup().propose(pts, nrm, None, lab == 1)
    assert len(res) > 0
    x = rotations(res)[:, :, 0]
    u = translations(res) - cfg.mount.shoulder
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", x, u) >= cfg.min_reach_alignment - 1e-9)
    assert np.all(x[:, 2] <= cfg.max_approach_up + 1e-9)


def test_proposals_are_clear_for_the_motion_planner_too():
    """The sampler and the arm's planner check the same gripper: a proposal never fails the planner's gripper test."""
    from robot.hardware.grasp_row import GraspRow
    from robot.motion_planning import MotionPlannerConfig

    stem = vertical_cylinder_cloud((0.0, 0.0), 0.0045, 0.005, 0.092, caps=False)
    bowl = cone_cloud(0.006, 0.056, 0.092, 0.165)
    mug = vertical_cylinder_cloud((0.12, 0.05), 0.04, 0.0, 0.095)
    pts, nrm, lab = scene(stem, bowl, mug)
    grasps = AntipodalConfig().setup().propose(pts, nrm, None, lab == 1)
    assert len(grasps) > 3
    planner = MotionPlannerConfig().setup(pts)
    for row in grasps:
        g = GraspRow.from_array(row)
        assert planner._check_gripper_at(g.pose, g, planner._excluded(g, lift=False, object_tree=None)) is None


def test_proposer_registry_and_graspnet_error(tmp_path: Path):
    assert type(proposer_config()).__name__ == "AntipodalConfig"
    with pytest.raises(ValueError, match="unknown grasp planner"):
        make_proposer("nope")
    with pytest.raises(ValueError, match="no option"):
        make_proposer("antipodal", nope=1)
    with pytest.raises(GraspNetUnavailableError, match="pip install graspnetAPI") as err:
        make_proposer("graspnet", checkpoint=Path("/nonexistent/checkpoint-rs.tar"))
    assert "checkpoint" in str(err.value) and "antipodal" in str(err.value)
    ckpt = tmp_path / "checkpoint-rs.tar"
    ckpt.write_bytes(b"")
    with pytest.raises(GraspNetUnavailableError, match="cannot import GraspNet"):
        make_proposer("graspnet", checkpoint=ckpt, baseline_dir=tmp_path)  # no graspnet-baseline there
    from grasping.proposals.contact_graspnet import ContactGraspNetUnavailableError

    with pytest.raises(ContactGraspNetUnavailableError, match="does not exist"):
        make_proposer("contact-graspnet", checkpoint=tmp_path / "missing.pth")


def test_hemisphere_views_look_at_the_centre_and_merge():
    """View-based planners get the cloud once per virtual camera; the views' grasps merge by NMS."""
    poses = hemisphere_poses([0, 0, 0.015], 0.45, num_views=4, elevations_deg=(20.0, 50.0))
    assert poses.shape == (8, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(poses[:, :3, 3] - [0, 0, 0.015], axis=1), 0.45)
    forward = poses[:, :3, 2]
    np.testing.assert_allclose(np.einsum("ij,ij->i", forward, ([0, 0, 0.015] - poses[:, :3, 3]) / 0.45), 1.0)

    class OneGraspPerView:
        seen = []

        def plan(self, points, normals, colors, camera_pose, object_mask=None):
            self.seen.append(camera_pose)
            k = len(self.seen)
            # every view proposes the same grasp (a duplicate) and one of its own 5 cm further along x
            return make_grasps([0.5, 0.1 * k / 8], 0.04, 0.02, 0.02, np.stack([np.eye(3)] * 2), [[0, 0, 0], [0.05 * k, 0, 0]])

    planner = OneGraspPerView()
    merged = plan_from_hemisphere(planner, np.zeros((1, 3)), None, None, [0, 0, 0.015], 0.45, num_views=4,
                                  elevations=(20.0, 50.0))
    assert len(planner.seen) == 8
    assert len(merged) == 1 + 8 and np.all(np.diff(merged[:, 0]) <= 0)


def test_a_cylinder_seen_only_from_above_with_smoothed_normals_is_pinched_across():
    """A NeRF's view of a 2.8 cm handle lying on the table: the upper half only (the lower one faces the table, no
    training view sees it), and normals smoothed towards up (45 deg off at the equator). No point normal lies in the
    friction cone of a horizontal pinch; the pads still close on the cylinder's support points, which the face-contact
    rule recognises from the cross-section alone."""
    p, n = lying_cylinder_cloud((0.0, 0.0, 0.014), 0.014, 0.12)
    seen = p[:, 2] >= 0.014 - 0.002
    p, n = p[seen], n[seen]
    smooth = n + np.array([0.0, 0.0, 1.0])
    smooth /= np.linalg.norm(smooth, axis=1, keepdims=True)
    cfg = AntipodalConfig()
    assert np.all(np.abs(smooth[:, 1]) < math.cos(math.atan(cfg.friction_coef)))  # every normal outside the cone
    pts, nrm, lab = scene((p, smooth))
    res = cfg.setup().propose_detailed(pts, nrm, lab == 1)
    assert_clear_of_the_cloud(res.grasps, pts)
    y = rotations(res.grasps)[:, :, 1]
    across = np.abs(y[:, 1]) > 0.99  # closing along world y: across the cylinder, horizontally
    assert across.sum() >= 5
    assert not res.confirmed[across].any()  # the face contacts' grasps: no normal passes
    w = res.grasps[across, 1] - cfg.width_margin
    assert np.all(np.abs(w - 0.028) <= 0.004)


def test_a_pad_edge_on_a_steep_flank_still_slips():
    """A ridge (triangular prism, 45 deg flanks, widest on the table): a horizontal pinch across it would touch the
    flanks with the pads' edges only, normals 45 deg from the push (outside the 35 deg cone): no such grasp."""
    half, height, spacing = 0.03, 0.03, 0.002
    xs = np.arange(-0.06, 0.06 + 1e-9, spacing)
    s = np.arange(0.0, height + 1e-9, spacing)
    X, S = np.meshgrid(xs, s, indexing="ij")
    pts, nrm = [], []
    for sign in (1.0, -1.0):
        pts.append(np.stack([X.ravel(), sign * (half - S.ravel() * half / height), S.ravel()], axis=1))
        nrm.append(np.tile([0.0, sign / math.sqrt(2), 1 / math.sqrt(2)], (X.size, 1)))
    pts, nrm, lab = scene((np.concatenate(pts), np.concatenate(nrm)))
    res = AntipodalConfig().setup().propose_detailed(pts, nrm, lab == 1)
    y = rotations(res.grasps)[:, :, 1] if len(res.grasps) else np.zeros((0, 3))
    assert not np.any(np.abs(y[:, 1]) > 0.99)
