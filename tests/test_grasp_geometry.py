"""Geometric core of the grasping stage on synthetic clouds with known answers (fast, CPU only)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from grasping.antipodal import AntipodalConfig, GripperConfig
from grasping.flood_fill import FloodFillConfig, flood_fill, flood_fill_instances
from grasping.foreground import ForegroundConfig, _pca, foreground_mask, otsu_threshold
from grasping.grasp_array import (
    COLUMNS,
    GRASP_ARRAY_LEN,
    load_grasps,
    make_grasps,
    rotation_about,
    rotations,
    save_grasps,
    transform_grasps,
    translations,
)
from grasping.nms import NMSConfig, grasp_nms, rotation_distance
from grasping.planner import (
    GraspNetUnavailableError,
    hemisphere_poses,
    look_at_opencv,
    make_planner,
    plan_from_hemisphere,
    planner_config,
)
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


# ---------------------------------------------------------------------------------------------------
# antipodal grasps


def check_grasps_geometry(res, pts, nrm, cfg: AntipodalConfig):
    """Independent re-check of the sampler's promises."""
    grasps, contacts = res.grasps, res.contacts
    g = cfg.gripper
    cone = math.cos(math.atan(cfg.friction_coef))
    R, t = rotations(grasps), translations(grasps)
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1)
    assert np.all(grasps[:, 1] <= g.max_width + 1e-12) and np.all((grasps[:, 0] >= 0) & (grasps[:, 0] <= 1))
    p1, p2 = pts[contacts[:, 0]], pts[contacts[:, 1]]
    line = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, :, 1], line, atol=1e-9)  # closing axis along the contact line
    # The centre is the contact midpoint, or backed off from it along the approach by a standoff.
    assert np.all(np.isin(np.round(res.standoff, 9), np.round(cfg.standoffs, 9)))
    np.testing.assert_allclose(t + res.standoff[:, None] * R[:, :, 0], 0.5 * (p1 + p2), atol=1e-12)
    assert np.all(grasps[:, 3] >= res.standoff - 1e-12)  # contacts never beyond the fingertips
    assert np.all(np.einsum("ij,ij->i", -nrm[contacts[:, 0]], line) >= cone - 1e-9)
    assert np.all(np.einsum("ij,ij->i", nrm[contacts[:, 1]], line) >= cone - 1e-9)
    assert np.all(np.einsum("ij,ij->i", nrm[contacts[:, 0]], nrm[contacts[:, 1]]) <= -math.cos(2 * math.atan(cfg.friction_coef)) + 1e-9)
    obstacles = pts[pts[:, 2] > cfg.table_band]
    for i in range(len(grasps)):
        local = (obstacles - t[i]) @ R[i]
        w, d, h = grasps[i, 1] / 2, grasps[i, 3], grasps[i, 2] / 2
        ay = np.abs(local[:, 1])
        finger = (local[:, 0] >= -g.finger_base) & (local[:, 0] <= d) & (ay >= w) & (ay <= w + g.finger_thickness) & (np.abs(local[:, 2]) <= h)
        palm = ((local[:, 0] >= -g.finger_base - g.palm_thickness) & (local[:, 0] < -g.finger_base)
                & (ay <= w + g.finger_thickness) & (np.abs(local[:, 2]) <= g.palm_height / 2))
        assert not finger.any() and not palm.any(), f"grasp {i} collides"
        lo, hi = g.boxes(2 * w, d)
        corners = np.array([[[x, y, z] for x in (l[0], u[0]) for y in (l[1], u[1]) for z in (l[2], u[2])] for l, u in zip(lo, hi)]).reshape(-1, 3)
        assert np.min(corners @ R[i].T[:, 2] + t[i, 2]) >= cfg.table_height + cfg.table_margin - 1e-9, f"grasp {i} hits the table"


def test_antipodal_box_on_table():
    obj = box_cloud((0.0, 0.0, 0.03), (0.02, 0.05, 0.03))  # 4 cm graspable side, 10 cm wider than the jaws
    pts, nrm, lab = scene(obj)
    cfg = AntipodalConfig(num_samples=600, seed=5)
    sampler = cfg.setup()
    res = sampler.sample(pts, nrm, subset=np.flatnonzero(lab == 1))
    assert len(res.grasps) > 50
    check_grasps_geometry(res, pts, nrm, cfg)
    y = rotations(res.grasps)[:, :, 1]
    assert np.all(np.abs(y[:, 0]) > math.cos(math.atan(0.4)))  # only across the 4 cm side
    np.testing.assert_allclose(res.grasps[:, 1], 0.04 + cfg.width_margin, atol=1e-3)
    # Grasps from above are preferred and exist; the object id is left to the caller.
    assert np.any(rotations(res.grasps)[:, 2, 0] < -0.99) and np.all(res.grasps[:, 16] == -1)
    # Deterministic with a seed.
    np.testing.assert_array_equal(cfg.setup().sample(pts, nrm, subset=np.flatnonzero(lab == 1)).grasps, res.grasps)


def test_antipodal_box_wider_than_the_gripper():
    obj = box_cloud((0.0, 0.0, 0.02), (0.05, 0.06, 0.02))  # 10 x 12 cm footprint, 4 cm tall
    pts, nrm, lab = scene(obj)
    cfg = AntipodalConfig(num_samples=600)
    res = cfg.setup().sample(pts, nrm, subset=np.flatnonzero(lab == 1))
    # The 4 cm height is graspable only from the side -- the bottom is on the table, so not at all.
    assert len(res.grasps) == 0
    narrow = AntipodalConfig(num_samples=600, gripper=GripperConfig(max_width=0.2))
    wide = narrow.setup().sample(pts, nrm, subset=np.flatnonzero(lab == 1))
    assert len(wide.grasps) > 0  # ...whereas a wider gripper does grasp it across


def test_antipodal_cylinder_on_table():
    obj = lying_cylinder_cloud((0.0, 0.0, 0.025), 0.025, 0.12)
    pts, nrm, lab = scene(obj)
    cfg = AntipodalConfig(num_samples=800, seed=1)
    res = cfg.setup().sample(pts, nrm, subset=np.flatnonzero(lab == 1))
    assert len(res.grasps) > 30
    check_grasps_geometry(res, pts, nrm, cfg)
    y = rotations(res.grasps)[:, :, 1]
    assert np.all(np.abs(y[:, 0]) < 0.1)  # across the diameter (up to ray_radius / d), never along the axis
    assert np.all(res.grasps[:, 1] <= 0.05 + cfg.width_margin + 2e-4)  # ray_radius slack
    mid = 0.5 * (pts[res.contacts[:, 0]] + pts[res.contacts[:, 1]])
    assert np.all(np.abs(mid[:, 2] - 0.025) < 0.012)  # contacts near the axis height
    # From above the palm would hit the top at the midpoint (r = 2.5 cm > finger_base): backed off.
    top = rotations(res.grasps)[:, 2, 0] < -0.99
    assert top.any() and np.all(res.standoff[top] > 0)
    # The documented confidence formula.
    wa, wc, wd = cfg.confidence_weights
    np.testing.assert_allclose(res.grasps[:, 0], wa * res.alignment + wc * res.centred + wd * res.deep, atol=1e-12)
    np.testing.assert_allclose(res.deep, (res.grasps[:, 3] - res.standoff) / cfg.gripper.finger_depth)
    assert np.all((res.alignment >= 0) & (res.alignment <= 1) & (res.centred >= 0) & (res.centred <= 1))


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


# ---------------------------------------------------------------------------------------------------
# ranking


def test_ranking_follows_the_formula():
    R = np.eye(3)  # approach +x, jaws along y, height along z
    g = make_grasps([0.8, 0.2, 1.0], [0.04, 0.04, 0.04], 0.02, 0.03, np.stack([R, R, R]),
                    [[0, 0, 0], [1, 1, 1], [0.5, 0, 0]])
    pts = np.array([
        [0.00, 0.00, 0.00], [0.02, 0.019, 0.0], [-0.019, -0.01, 0.009], [0.029, 0.0, -0.009],  # inside grasp 0
        [0.00, 0.03, 0.0], [-0.03, 0.0, 0.0], [0.04, 0.0, 0.0], [0.0, 0.0, 0.02],  # just outside its box
        [0.5, 0.0, 0.0], [0.51, 0.0, 0.0], [0.5, 0.01, 0.0],  # inside grasp 2
    ])
    rel = np.array([0.1, 0.5, 0.9, 0.3, 1.0, 1.0, 1.0, 1.0, 0.2, 0.6, 0.4])
    out = rank_grasps(g, pts, rel)
    sem = np.array([np.median([0.1, 0.5, 0.9, 0.3]), 0.0, np.median([0.2, 0.6, 0.4])])  # 0.4, 0 (no points), 0.4
    expect = 0.95 * sem + 0.05 * np.array([0.8, 0.2, 1.0])
    np.testing.assert_array_equal(out.order, [2, 0, 1])
    np.testing.assert_allclose(out.score, expect[[2, 0, 1]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.semantic, sem[[2, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(out.geometric, [1.0, 0.8, 0.2])
    np.testing.assert_array_equal(out.num_points, [3, 4, 0])
    np.testing.assert_allclose(out.grasps[:, 0], out.score)
    custom = rank_grasps(g, pts, rel, RankingConfig(semantic_weight=0.5, geometric_weight=0.5))
    np.testing.assert_allclose(custom.score, (0.5 * sem + 0.5 * np.array([0.8, 0.2, 1.0]))[custom.order])
    json.dumps(out.parts())


# ---------------------------------------------------------------------------------------------------
# planners


def test_planner_registry_and_graspnet_error(tmp_path: Path):
    assert planner_config().__class__.__name__ == "AntipodalPlannerConfig"
    with pytest.raises(ValueError, match="unknown grasp planner"):
        make_planner("nope")
    with pytest.raises(ValueError, match="no option"):
        make_planner("antipodal", nope=1)
    with pytest.raises(GraspNetUnavailableError, match="pip install graspnetAPI") as err:
        make_planner("graspnet", checkpoint=Path("/nonexistent/checkpoint-rs.tar"))
    assert "checkpoint" in str(err.value) and "antipodal" in str(err.value)
    ckpt = tmp_path / "checkpoint-rs.tar"
    ckpt.write_bytes(b"")
    with pytest.raises(GraspNetUnavailableError, match="cannot import GraspNet"):
        make_planner("graspnet", checkpoint=ckpt, baseline_dir=tmp_path)  # no graspnet-baseline there


def test_camera_frame_planning_matches_the_world():
    obj = box_cloud((0.0, 0.0, 0.03), (0.02, 0.05, 0.03))
    pts, nrm, lab = scene(obj)
    pts = pts + 1e-5 * np.random.default_rng(0).standard_normal(pts.shape)  # no exact ties on the grid
    cfg = AntipodalConfig(num_samples=300)
    pose = look_at_opencv([0.3, 0.2, 0.3], [0, 0, 0.03])
    planner = make_planner("antipodal", sampler=cfg, visibility="none")
    g = planner.plan(pts, nrm, None, pose, object_mask=lab == 1)
    direct = cfg.setup().sample(pts, nrm, subset=np.flatnonzero(lab == 1))
    assert len(g) == len(direct.grasps)
    np.testing.assert_allclose(g, direct.grasps, atol=1e-9)  # the same grasps, through the camera frame


def test_hemisphere_covers_more_than_one_view():
    bar = box_cloud((0.0, 0.0, 0.015), (0.1, 0.015, 0.015))  # 20 cm bar along x, 3 cm thick
    pts, nrm, lab = scene(bar)
    planner = make_planner("antipodal", sampler=AntipodalConfig(num_samples=300))
    end_view = look_at_opencv([0.45, 0.0, 0.1], [0, 0, 0.015])  # sees only the end face and the top
    single = planner.plan(pts, nrm, None, end_view, object_mask=lab == 1)
    poses = hemisphere_poses([0, 0, 0.015], 0.45, num_views=4, elevations_deg=(20.0, 50.0))
    assert poses.shape == (8, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(poses[:, :3, 3] - [0, 0, 0.015], axis=1), 0.45)
    forward = poses[:, :3, 2]
    np.testing.assert_allclose(np.einsum("ij,ij->i", forward, ([0, 0, 0.015] - poses[:, :3, 3]) / 0.45), 1.0)
    per_view = [planner.plan(pts, nrm, None, p, object_mask=lab == 1) for p in poses]
    merged = plan_from_hemisphere(planner, pts, nrm, None, [0, 0, 0.015], 0.45, num_views=4,
                                  elevations=(20.0, 50.0), object_mask=lab == 1)
    assert sum(len(v) > 0 for v in per_view) >= 4  # several views contribute
    assert len(merged) > max(len(grasp_nms(single)), 1) and len(merged) < sum(len(v) for v in per_view)
    span = np.ptp(translations(merged)[:, 0])
    assert span > 0.15  # grasps along the whole bar
    assert np.all(np.diff(merged[:, 0]) <= 0)  # best first
