"""The grasping stage end to end: scene interface, ground-truth scene, object extraction, conditional part
query, grasp ranking, export and ``lerftogo-grasp`` -- judged against the simulated scenes' meshes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Sequence, Tuple

import numpy as np
import pytest
import torch

from robot.hardware.grasp_row import make_grasps
from grasping.ranking import grasp_volume_median, points_in_grasp_volumes
from grasping.scene import VirtualCamera, relevancy_scale_search
from lerftogo_method.query_text import parse_object_part as parse_query
from robot.hardware.gripper import DEFAULT_GRIPPER

# The paper's object/part queries (appendix table) for three scenes, with the object id and part name
# they mean in our simulated scenes.
PAPER_QUERIES = {
    "mugs": [("blue mug", "handle", "blue_mug"), ("pink teacup", "handle", "pink_teacup"),
             ("turquoise mug", "handle", "turquoise_mug"), ("white mug", "handle", "white_mug"),
             ("black mug", "handle", "black_mug")],
    "tools": [("measuring tape", "base", "measuring_tape"), ("screwdriver", "handle", "screwdriver"),
              ("wire cutters", "handle", "wire_cutters"), ("soldering iron", "handle", "soldering_iron"),
              ("hammer", "handle", "hammer")],
    "knives": [("bread knife", "handle", "bread_knife"), ("steak knife", "handle", "steak_knife"),
               ("box cutter", "handle", "box_cutter")],
}


# ------------------------------------------------------------------------------------------- unit tests


@pytest.mark.parametrize("text, expected", [("mug; handle", ("mug", "handle")), ("  blue mug ;handle ", ("blue mug", "handle")),
                                            ("wine; bottle neck", ("wine", "bottle neck"))])
def test_parse_query(text, expected):
    assert parse_query(text) == expected


@pytest.mark.parametrize("text, message", [("mug", "has no part"), ("mug;", "empty phrase"), ("; handle", "empty phrase"),
                                           ("a; b; c", "at most 2"), ("", "has no part")])
def test_parse_query_rejects_bad_queries(text, message):
    with pytest.raises(ValueError, match=message):
        parse_query(text)


def test_virtual_camera_rays_and_scaling():
    c2w = np.eye(4)
    c2w[:3, 3] = [0.1, 0.2, 0.5]
    cam = VirtualCamera.from_fov(c2w, 64, 48, 60.0)
    d = cam.pixel_directions()
    assert d.shape == (48, 64, 3) and np.allclose(d[..., 2], 1.0)
    assert abs(float(np.degrees(2 * np.arctan(d[:, 0, 1].max() + 0.5 / cam.fy)))) == pytest.approx(60.0, abs=0.1)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (32, 24) and half.fx == pytest.approx(cam.fx / 2)
    # the centre pixel's ray stays the optical axis
    assert np.allclose(half.pixel_directions()[12, 16], [(16.5 - 16) / half.fx, (12.5 - 12) / half.fy, 1.0])


def test_scale_search_respects_the_mask():
    per_scale = np.array([[0.9, 0.1], [0.2, 0.8], [0.3, 0.7]])
    all_points = relevancy_scale_search(per_scale, (0.01, 0.1))
    assert all_points.scale == 0.01 and all_points.activation == pytest.approx(0.9)
    masked = relevancy_scale_search(per_scale, (0.01, 0.1), mask=np.array([False, True, True]))
    assert masked.scale == 0.1 and np.allclose(masked.relevancy, [0.1, 0.8, 0.7])
    with pytest.raises(ValueError, match="selects no points"):
        relevancy_scale_search(per_scale, (0.01, 0.1), mask=np.zeros(3, bool))


def test_points_in_grasp_volumes_agree_with_the_ranking_counts():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (4000, 3))
    R = np.eye(3)[None].repeat(3, 0)
    g = make_grasps(scores=1.0, widths=np.array([0.04, 0.02, 0.04]), heights=0.02, depths=0.02, rotations=R,
                    translations=np.array([[0, 0, 0], [0.02, 0, 0], [1, 1, 1]]))
    inside = points_in_grasp_volumes(g, pts)
    _, counts = grasp_volume_median(g, pts, np.zeros(len(pts)))
    assert [len(i) for i in inside] == counts.tolist() and counts[2] == 0 and counts[0] > counts[1] > 0
    local = pts[inside[0]]
    pad = DEFAULT_GRIPPER.pad_length
    assert np.all(np.abs(local[:, 1]) <= 0.02 + 1e-9) and np.all((local[:, 0] >= 0.02 - pad - 1e-9) & (local[:, 0] <= 0.02 + 1e-9))
    assert np.all(np.abs(local[:, 2]) <= DEFAULT_GRIPPER.finger_width / 2 + 1e-9)


def test_conditional_part_query_normalises_over_the_object():
    from grasping.part_query import conditional_part_query
    from grasping.scene import PointRelevancy

    class Stub:
        name = "stub"

        def relevancy_at(self, points, phrase, mask=None, scales=None):
            r = 0.5 + 0.4 * (points[:, 2] > 0.05)  # the "part" is the upper half
            return PointRelevancy(r, 0.02, float(r.max()), np.array([r.max()]))

    pts = np.stack([np.zeros(10), np.zeros(10), np.linspace(0, 0.1, 10)], axis=1)
    part = conditional_part_query(Stub(), pts, "handle")
    assert part.relevancy.min() == 0.0 and part.relevancy.max() == 1.0
    assert np.all(part.relevancy[pts[:, 2] > 0.05] == 1.0) and np.all(part.relevancy[pts[:, 2] <= 0.05] == 0.0)
    with pytest.raises(ValueError, match="empty"):
        conditional_part_query(Stub(), pts, " ")


# ----------------------------------------------------------------------------- the ground-truth scenes


@pytest.fixture(scope="module")
def gt_scenes(tmp_path_factory: pytest.TempPathFactory) -> Dict[str, Tuple[object, object]]:
    """Mugs, Tools and Knives captured along the default trajectory (62 frames) at 160x90 as ground-truth
    scenes, with their clouds. With 24 frames the far-side handles of the turquoise and black mugs are
    seen by too few views for an antipodal pair (no grasp at all)."""
    from grasping.ground_truth_scene import GroundTruthSceneConfig
    from grasping.scene_cloud import scene_point_cloud
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    torch.set_num_threads(2)
    out = {}
    root = tmp_path_factory.mktemp("gt_scenes")
    for name in PAPER_QUERIES:
        run_sim_capture(SimCaptureConfig(scene=name, output=root / name, width=160, height=90, seed=0, progress=False))
        scene = GroundTruthSceneConfig().setup(root / name)
        out[name] = (scene, scene_point_cloud(scene))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scene_name, query", [(s, q) for s, qs in PAPER_QUERIES.items() for q in qs],
                         ids=[f"{s}-{q[0].replace(' ', '_')}-{q[1].replace(' ', '_')}" for s, qs in PAPER_QUERIES.items() for q in qs])
def test_top_grasp_lies_on_the_queried_part(gt_scenes, scene_name, query):
    from grasping.grasp_query import run_grasp_query

    obj, part, object_id = query
    scene, cloud = gt_scenes[scene_name]
    result = run_grasp_query(scene, obj, part, cloud=cloud)
    assert result.feature_source.startswith("oracle")
    # the extracted object is that object (flood fill stopped at its boundary)
    labels = scene.label_of_points(result.extracted.points)
    on_object = np.mean([scene.labels.object_ids[k] == object_id for k in labels])
    assert on_object > 0.95, on_object
    contents = scene.grasp_contents(result.grasps[:1])[0]
    assert contents.dominant_object == object_id, contents
    assert contents.object_fraction[object_id] > 0.5 and contents.part_fraction.get(part, 0.0) > 0.5, contents
    # the conditional query put its mass on the labelled part
    is_part = np.array([scene.labels.part_names[k] == part for k in labels])
    assert result.part.relevancy[is_part].mean() > result.part.relevancy[~is_part].mean() + 0.2


@pytest.mark.slow
def test_absent_object_fails_with_a_clear_message(gt_scenes):
    from grasping.object_extraction import ObjectNotFoundError, extract_objects

    scene, _ = gt_scenes["tools"]
    with pytest.raises(ObjectNotFoundError, match="nothing in 'tools' is relevant to 'lollipop'"):
        extract_objects(scene, "lollipop")


def test_the_seed_is_the_point_most_relevant_over_the_scales_at_which_the_query_is_present():
    """The scale search chooses the smallest scale, where the phrase saturates on a part (a trained field's dust brush
    at 1 cm: its bristles); the seed is where the phrase is most relevant over every scale at which it is present, so
    it lands on the body the part belongs to, and a scale at which the phrase is absent everywhere does not vote."""
    from grasping.object_extraction import ObjectExtractionConfig, seed_search

    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])  # bristles, the brush's back, the table beside it
    scales = (0.01, 0.04, 0.08, 0.3)
    scores = {"dust brush": [[0.70, 0.25, 0.20, 0.05], [0.66, 0.50, 0.45, 0.05], [0.30, 0.30, 0.30, 0.10]]}
    found = seed_search(_PhraseScene(scores, [], query_scales=scales), points, "dust brush", ObjectExtractionConfig())
    assert found.scale == 0.01 and found.activation == pytest.approx(1 / (1 + np.exp(-7.0)))
    assert found.seed_scales == (0.01, 0.04, 0.08)  # at 0.3 the best is sigmoid(1) = 0.73 < the 0.8 floor
    assert int(np.argmax(found.relevancy)) == 1
    # each scale weighted by half the log distance between its neighbours on the grid (0.3 is one of them)
    weights = np.array([np.log(4.0), np.log(8.0), np.log(7.5)]) / 2
    per_scale = 1 / (1 + np.exp(-10 * np.asarray(scores["dust brush"])[:, :3]))
    assert found.relevancy == pytest.approx(per_scale @ weights / weights.sum())
    # one scale searched: the seed is the best point at it, as LERF's query has it
    assert int(np.argmax(seed_search(_PhraseScene(scores, [], query_scales=scales), points, "dust brush",
                                     ObjectExtractionConfig(scales=(0.01,))).relevancy)) == 0


def test_a_seed_another_object_claims_gives_way_to_the_chosen_scales_best_point():
    """Averaged over the scales, the phrase peaks where a neighbour of the same kind blends in (the ground-truth
    Kitchen's dish scrub brush at the end touching the dust brush), and there the neighbour's own phrase fits better;
    the seed is then the chosen scale's best point, on the queried object, and the query is not refused."""
    from grasping.object_extraction import ObjectExtractionConfig, seed_search

    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])  # dish brush, its end at the dust brush, the dust brush
    scales = (0.01, 0.04, 0.08)
    scores = {"dish scrub brush": [[0.70, 0.40, 0.30], [0.68, 0.60, 0.60], [0.30, 0.50, 0.50]],
              "dust brush": [[0.20, 0.20, 0.20], [0.75, 0.70, 0.70], [0.80, 0.80, 0.80]]}
    scene = _PhraseScene(scores, list(scores), query_scales=scales)
    found = seed_search(scene, points, "dish scrub brush", ObjectExtractionConfig())
    assert int(np.argmax(found.relevancy)) == 0 and found.seed_scales == (0.01,)
    assert found.relevancy == pytest.approx(1 / (1 + np.exp(-10 * np.asarray(scores["dish scrub brush"])[:, 0])))
    # without known objects nothing claims the averaged seed
    assert int(np.argmax(seed_search(_PhraseScene(scores, [], query_scales=scales), points, "dish scrub brush",
                                     ObjectExtractionConfig()).relevancy)) == 1


class _HazeOver:
    """A ground-truth scene with a trained NeRF's haze over one object: on every other pixel of that object a render
    shows a point ``lift`` metres above the surface, with its ray's weight spread over ``lift``, and the object's phrase
    reads a little more relevant there than on the surface (the language field renders the ray, not the point).
    The bottles scene's cpu-fast NeRF put both spray bottles' best top-down pixels in such haze (spreads of
    10-37 cm), so each seed floated above its bottle and the orbit views around it saw nothing of it."""

    def __init__(self, inner, object_ids: Sequence[str], lift: float = 0.03, every_other: bool = True) -> None:
        self._inner, self._lift, self._every_other = inner, lift, every_other
        self._labels = [k for k, o in enumerate(inner.labels.object_ids) if o in object_ids]
        self._hazy: list = []

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def render(self, camera, phrases=(), with_dino=True):
        from dataclasses import replace

        view = self._inner.render(camera, phrases, with_dino)
        on = np.isin(self._inner.label_of_points(view.points.reshape(-1, 3)).reshape(view.valid.shape), self._labels)
        yy, xx = np.indices(on.shape)
        hazy = on & view.valid & (((yy + xx) % 2 == 0) | (not self._every_other))
        points = view.points.copy()
        points[hazy, 2] += self._lift
        self._hazy.append(points[hazy])
        return replace(view, points=points, depth_spread=np.where(hazy, self._lift, 0.001))

    def per_scale_relevancy(self, points, phrases, scales):
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        hazy = np.zeros(len(pts), dtype=bool)
        if self._hazy and len(np.concatenate(self._hazy)):
            hazy = cKDTree(np.concatenate(self._hazy)).query(pts)[0] < 1e-9
        ground = pts.copy()
        ground[hazy, 2] -= self._lift
        out = self._inner.per_scale_relevancy(ground, list(phrases), scales)
        for per in out.values():
            per[hazy] = np.minimum(per[hazy] + 0.01, 1.0)
        return out

    def relevancy_at(self, points, phrase, mask=None, scales=None):
        scales = tuple(scales or self._inner.query_scales)
        return relevancy_scale_search(self.per_scale_relevancy(points, [phrase], scales)[phrase], scales, mask)


@pytest.mark.slow
def test_the_seed_is_never_a_pixel_without_a_single_depth(gt_scenes):
    """The object's haze is its most relevant part of the top-down view, yet the seed is a pixel with a single depth,
    on the object's surface, and the mask is the object's."""
    from grasping.object_extraction import ObjectNotFoundError, extract_objects

    inner, _ = gt_scenes["mugs"]
    found = extract_objects(_HazeOver(inner, ["blue_mug"]), "blue mug")[0]
    seed_label = int(inner.label_of_points(found.seed[None], max_distance=0.004)[0])
    assert inner.labels.object_ids[seed_label] == "blue_mug", found.seed
    labels = inner.label_of_points(found.points)
    assert np.mean([inner.labels.object_ids[k] == "blue_mug" for k in labels]) > 0.95
    # haze over every object: nothing may seed, and the error says why
    everything = _HazeOver(inner, [o for o in inner.labels.object_ids if o], every_other=False)
    with pytest.raises(ObjectNotFoundError, match="no foreground pixel of the top-down view of 'mugs' has a single depth"):
        extract_objects(everything, "blue mug")


def test_only_pixels_the_scene_cloud_confirms_may_seed():
    """A floater that passes the single-depth test (a trained field's blob 27 mm over a bottle) may not seed when the
    scene cloud, which keeps only what several views see, has nothing there; with nothing confirmed the
    candidates stay as they were."""
    from types import SimpleNamespace

    from grasping.object_extraction import confirmed_pixels

    view = SimpleNamespace(points=np.array([[[0.0, 0, 0.10], [0.0, 0, 0.127], [0.05, 0, 0.104], [0.1, 0, 0.1]]]))
    candidates = np.array([[True, True, True, False]])
    cloud = np.array([[0.0, 0, 0.10], [0.05, 0, 0.10], [0.1, 0, 0.1]])
    assert confirmed_pixels(view, candidates, cloud).tolist() == [[True, False, True, False]]
    assert confirmed_pixels(view, candidates, cloud + [0.0, 0.0, 0.5]).tolist() == candidates.tolist()
    assert confirmed_pixels(view, candidates, None).tolist() == candidates.tolist()


@pytest.mark.slow
def test_one_kd_tree_over_the_scene_cloud_serves_every_check_of_a_query(gt_scenes, monkeypatch):
    """Seeds, the top-down region's starts and detached pieces are all checked against the scene cloud: one tree
    over it per query (it was built once per check), and a prebuilt check answers as the cloud itself does."""
    import grasping.object_extraction as extraction

    scene, cloud = gt_scenes["mugs"]
    sizes = []

    class CountingTree(extraction.cKDTree):
        def __init__(self, data, *args, **kwargs):
            sizes.append(len(data))
            super().__init__(data, *args, **kwargs)

    monkeypatch.setattr(extraction, "cKDTree", CountingTree)
    found = extraction.extract_objects(scene, "blue mug", confirmed=cloud.points)[0]
    assert sizes.count(len(cloud.points)) == 1, sizes
    check = extraction.SceneCloudCheck(cloud.points)
    probe = np.concatenate([found.points[:50], found.points[:50] + [0.0, 0.0, 0.05]])
    assert check.points(probe).tolist() == extraction.confirmed_points(probe, cloud.points).tolist()
    assert check.points(probe[:50]).all() and not check.points(probe[50:]).all()


def _plan_view():
    """A 5x30 top-down strip at 4 mm per pixel: a blade (columns 0-9), a 3-pixel band of haze over the step to its
    handle (10-12: valid, DINO between the two), the handle (13-20), the table (21-23), then a look-alike object."""
    from types import SimpleNamespace

    dino = np.zeros((5, 30, 2), np.float32)
    dino[:, :10] = [1.0, 0.0]
    dino[:, 10:13] = [0.9, 0.2]
    dino[:, 13:21] = [0.8, 0.3]
    dino[:, 21:24] = [-2.0, 0.0]
    dino[:, 24:] = [1.0, 0.0]
    return SimpleNamespace(valid=np.ones((5, 30), bool), dino=dino)


def test_the_top_down_region_crosses_haze_but_not_the_table():
    from grasping.flood_fill import FloodFillConfig
    from grasping.object_extraction import ObjectExtractionConfig, plan_fill

    view = _plan_view()
    fill = FloodFillConfig(threshold=1.0, relative_threshold=False).setup(np.zeros((1, 3)), np.zeros((1, 2)))
    table = np.array([[-2.0, 0.0]], np.float32)
    region = plan_fill(fill, view, 2 * 30 + 3, np.array([1.0, 0.0]), table, lambda f: f, ObjectExtractionConfig())
    assert region[:, :21].all() and not region[:, 21:].any()
    # steps of the fill's radius: a 3-pixel table band is wider (16 mm between the pixels on either side)
    wide = FloodFillConfig(radius=0.017, threshold=1.0, relative_threshold=False).setup(np.zeros((1, 3)),
                                                                                       np.zeros((1, 2)))
    assert plan_fill(wide, view, 63, np.array([1.0, 0.0]), table, lambda f: f, ObjectExtractionConfig())[:, 24:].all()
    # the feature test is the fill's own: with a tighter threshold the handle (0.36 from the blade) stays out
    tight = FloodFillConfig(threshold=0.3, relative_threshold=False).setup(np.zeros((1, 3)), np.zeros((1, 2)))
    region = plan_fill(tight, view, 63, np.array([1.0, 0.0]), table, lambda f: f, ObjectExtractionConfig())
    assert region[:, :13].all() and not region[:, 13:].any()


def test_a_bridged_piece_joins_only_where_the_phrase_describes_it():
    """Pieces the top-down region bridged to: kept where the phrase beats the canonical negatives and every other
    object's phrase the scene knows, none where it knows none (a trained Kitchen's dust brush, bridged from the dish
    scrub brush over haze: 0.30 for "dish scrub brush", 0.72 for "dust brush")."""
    from grasping.object_extraction import ObjectExtractionConfig, SeedSearch, own_pieces

    # three pieces, each two points 5 mm apart (one component at the 1 cm radius), 1 m apart; x picks the scores
    points = np.array([[0.0, 0, 0], [0.0, 0, 0.005], [1.0, 0, 0], [1.0, 0, 0.005], [2.0, 0, 0], [2.0, 0, 0.005]])
    scores = {"bread knife": [0.3, 0.2, -0.1], "steak knife": [0.1, 0.4, -0.3]}
    search = SeedSearch(relevancy=np.zeros(1), scale=0.05, activation=0.99, seed_scales=(0.05,))
    cfg = ObjectExtractionConfig()
    known = own_pieces(_PhraseScene(scores, list(scores)), points, np.arange(6), "bread knife", search, 0.01, cfg)
    assert known.tolist() == [0, 1]
    # without known objects nothing tells a look-alike neighbour apart: no piece joins
    assert own_pieces(_PhraseScene(scores, []), points, np.arange(6), "bread knife", search, 0.01, cfg).size == 0
    # only refinements of the phrase known: no rival, the 0.5 test decides
    alone = own_pieces(_PhraseScene(scores, ["bread knife"]), points, np.arange(6), "bread knife", search, 0.01, cfg)
    assert alone.tolist() == [0, 1, 2, 3]
    assert own_pieces(_PhraseScene(scores, []), points, np.arange(0), "bread knife", search, 0.01, cfg).size == 0
    # what the thin-part completion joined is vetted on the rivals alone (relevant=False): a piece read as table by the
    # field (the third, -0.1) stays, a neighbour's goes, and with no known objects everything stays
    kept = own_pieces(_PhraseScene(scores, list(scores)), points, np.arange(6), "bread knife", search, 0.01, cfg, relevant=False)
    assert kept.tolist() == [0, 1, 4, 5]
    assert own_pieces(_PhraseScene(scores, []), points, np.arange(6), "bread knife", search, 0.01, cfg,
                      relevant=False).tolist() == list(range(6))


class _HazeBand(_HazeOver):
    """A trained NeRF's haze over the step between two parts of one object: every pixel whose point lies within
    ``width`` of where the parts meet has no single depth in any view, so the object's cloud has a gap there."""

    def __init__(self, inner, cloud_points, object_id: str, width: float = 0.012) -> None:
        super().__init__(inner, [object_id], lift=0.03, every_other=False)
        from scipy.spatial import cKDTree

        labels = inner.label_of_points(cloud_points)
        mine = [k for k, o in enumerate(inner.labels.object_ids) if o == object_id]
        parts = sorted({inner.labels.part_names[k] for k in mine})
        sides = [cloud_points[np.isin(labels, [k for k in mine if inner.labels.part_names[k] == p])] for p in parts[:2]]
        near = cKDTree(sides[1]).query(sides[0])[0] <= width
        self._junction = cKDTree(sides[0][near])
        self._width = width

    def render(self, camera, phrases=(), with_dino=True):
        from dataclasses import replace

        view = self._inner.render(camera, phrases, with_dino)
        gap = self._junction.query(view.points.reshape(-1, 3))[0].reshape(view.valid.shape)
        hazy = view.valid & (gap <= self._width)
        points = view.points.copy()
        points[hazy, 2] += self._lift
        self._hazy.append(points[hazy])
        return replace(view, points=points, depth_spread=np.where(hazy, self._lift, 0.001))


@pytest.mark.slow
def test_haze_between_two_parts_does_not_cut_the_object_in_two(gt_scenes):
    """The cpu-fast Knives NeRF's case: haze over the bread knife's blade-handle step leaves a gap in the object's
    cloud wider than the fill's radius. The top-down region, which crosses the haze, bridges it: the mask holds both
    parts, and nothing of the knives beside it. (The detached-piece completion, off here, would also join the far
    side as a piece the phrase describes; the default runs both.)"""
    from dataclasses import replace

    from grasping.object_extraction import ObjectExtractionConfig, extract_objects

    inner, cloud = gt_scenes["knives"]
    hazy = _HazeBand(inner, cloud.points, "bread_knife")
    parts = {}
    for bridge in (False, True, "default"):
        cfg = ObjectExtractionConfig() if bridge == "default" else replace(ObjectExtractionConfig(), plan_fill=bridge,
                                                                            detached_parts=False)
        found = extract_objects(hazy, "bread knife", cfg)[0]
        labels = inner.label_of_points(found.points)
        assert np.mean([inner.labels.object_ids[k] == "bread_knife" for k in labels]) > 0.9
        names = [inner.labels.part_names[k] for k in labels if inner.labels.object_ids[k] == "bread_knife"]
        parts[bridge] = {p: names.count(p) for p in set(names)}
    # without the bridge the fill keeps the seed's side of the gap only
    assert min(parts[False].get("blade", 0), parts[False].get("handle", 0)) < 0.1 * max(parts[False].values()), parts
    for bridged in (True, "default"):
        both = min(parts[bridged].get("blade", 0), parts[bridged].get("handle", 0))
        assert both > 0.5 * max(parts[bridged].values()), parts


@pytest.mark.slow
def test_all_instances_returns_every_matching_object(gt_scenes):
    from grasping.object_extraction import ObjectExtractionConfig, extract_objects

    scene, _ = gt_scenes["mugs"]
    found = extract_objects(scene, "mug", ObjectExtractionConfig(all_instances=True, instance_margin=0.05))
    ids = [scene.labels.object_ids[np.bincount(scene.label_of_points(o.points)).argmax()] for o in found]
    assert len(found) >= 3 and len(set(ids)) == len(ids), ids
    assert [o.seed_relevancy for o in found] == sorted((o.seed_relevancy for o in found), reverse=True)
    assert len(extract_objects(scene, "mug")) == 1


@pytest.mark.slow
def test_geometric_only_ranks_by_planner_confidence(gt_scenes):
    from grasping.grasp_query import GraspQueryConfig, run_grasp_query

    scene, cloud = gt_scenes["tools"]
    result = run_grasp_query(scene, "hammer", "handle", GraspQueryConfig(semantics="geometric"), cloud=cloud)
    assert np.all(np.diff(result.ranked.geometric) <= 1e-12) and np.allclose(result.ranked.score, result.ranked.geometric)


# ------------------------------------------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def tools_capture(gt_scenes) -> Path:
    return gt_scenes["tools"][0].capture_dir


@pytest.mark.slow
def test_cli_writes_grasps_clouds_and_provenance(tools_capture: Path, tmp_path: Path):
    from robot.hardware.grasp_row import load_grasps
    from grasping.grasp_cli import GraspCliArgs, main

    out = tmp_path / "hammer"
    assert main(GraspCliArgs(output=out, scene_gt=tools_capture, query="hammer; handle")) == 0
    grasps, meta = load_grasps(out)
    assert grasps.shape[1] == 17 and len(grasps) == meta["num_grasps"] > 0
    assert np.all(np.diff(grasps[:, 0]) <= 1e-12)  # best first
    assert meta["query"] == "hammer; handle" and meta["feature_source"].startswith("oracle")
    assert {"score", "semantic", "geometric", "num_points_in_volume"} <= set(meta["scores"])
    assert {"scene_cloud_s", "object_extraction_s", "part_query_s", "grasp_planning_s"} <= set(meta["timings_s"])
    for name in ("scene_relevancy.ply", "object_mask.ply", "top_down.png"):
        assert (out / name).stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left behind
    assert main(GraspCliArgs(output=out, scene_gt=tools_capture, query="hammer; handle")) == 2  # exists: refuse


@pytest.mark.slow
def test_cli_errors_are_one_sentence_and_leave_nothing(tools_capture: Path, tmp_path: Path, capsys):
    from grasping.grasp_cli import GraspCliArgs, main

    assert main(GraspCliArgs(output=tmp_path / "a", scene_gt=tools_capture, query="hammer")) == 2
    assert "has no part" in capsys.readouterr().err
    assert main(GraspCliArgs(output=tmp_path / "b", scene_gt=tools_capture, query="lollipop; stick")) == 1
    assert "relevant to 'lollipop'" in capsys.readouterr().err
    assert main(GraspCliArgs(output=tmp_path / "c", scene_gt=tmp_path, query="hammer; handle")) == 2
    assert "lerftogo-sim-capture" in capsys.readouterr().err
    assert main(GraspCliArgs(output=tmp_path / "d", query="hammer; handle")) == 2
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_cli_queries_share_one_loaded_scene(tools_capture: Path, tmp_path: Path, monkeypatch, capsys):
    """--queries: the scene and its cloud load once; each query has its own folder; a bad line or an absent object
    is reported and the next line still runs."""
    import io

    from robot.hardware.grasp_row import load_grasps
    from grasping.grasp_cli import GraspCliArgs, main, query_folder

    listing = tmp_path / "queries.txt"
    listing.write_text("# tools\nlollipop; stick\nhammer; handle\n\nscrewdriver ;  handle  # the yellow one\n")
    out = tmp_path / "batch"
    assert main(GraspCliArgs(output=out, scene_gt=tools_capture, queries=listing)) == 1  # the lollipop is absent
    err = capsys.readouterr().err
    assert "relevant to 'lollipop'" in err and "2 of 3 queries gave grasps" in err
    folders = [query_folder(out, 2, "hammer", "handle"), query_folder(out, 3, "screwdriver", "handle")]
    assert sorted(p.name for p in out.iterdir()) == ["02-hammer-handle", "03-screwdriver-handle"]
    first, second = (load_grasps(f)[1] for f in folders)
    assert first["query"] == "hammer; handle" and second["query"] == "screwdriver; handle"
    assert len(load_grasps(folders[1])[0]) > 0
    # Paid once: written with the first result there is (the failed query before it wrote nothing).
    assert {"load_scene_s", "scene_cloud_s"} <= set(first["timings_s"])
    assert not {"load_scene_s", "scene_cloud_s"} & set(second["timings_s"])

    monkeypatch.setattr("sys.stdin", io.StringIO("hammer\n"))
    typed = tmp_path / "typed"
    assert main(GraspCliArgs(output=typed, scene_gt=tools_capture, queries=Path("-"))) == 2
    err = capsys.readouterr().err
    assert "has no part" in err and "0 of 1 queries gave grasps" in err
    assert not typed.exists()  # nothing written for queries without grasps
    assert main(GraspCliArgs(output=tmp_path / "both", scene_gt=tools_capture, queries=listing, query="hammer; handle")) == 2
    assert "exactly one of" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_task_asks_the_llm_for_object_and_part(tools_capture: Path, tmp_path: Path):
    from test_llm_planner import FakeLLM

    from grasping.grasp_cli import GraspCliArgs, main

    fake = FakeLLM()
    try:
        fake.push(*["Basic action: grasp\nSequence: 1. hammer 2. handle"] * 6, "Basic action: grasp\nSequence: 1. hammer 2. head")
        out = tmp_path / "task"
        assert main(GraspCliArgs(output=out, scene_gt=tools_capture, task="swing the hammer", llm_base_url=fake.base_url,
                                 llm_model="fake")) == 0
    finally:
        fake.close()
    meta = json.loads((out / "grasps.json").read_text())
    assert meta["query"] == "hammer; handle" and meta["provenance"]["llm"]["task"] == "swing the hammer"
    prompt = fake.requests[0]["json"]["messages"][-1]["content"]
    assert "hammer" in prompt and "measuring tape" in prompt  # the object list came from the scene manifest


# ------------------------------------------------------------------------------- from a trained model


@pytest.mark.slow
def test_grasps_from_a_trained_model(trained_mugs, tmp_path: Path):
    """The CPU preset with oracle features (the session's 600-step Mugs model): "blue mug; handle". The run folder
    copied elsewhere keeps its scene cloud and cached renders (they are keyed on the checkpoint's content)."""
    import shutil

    from grasping.ground_truth_scene import GroundTruthSceneConfig
    from grasping.grasp_query import GraspQueryConfig, run_grasp_query
    from grasping.nerf_scene import NerfSceneConfig
    from grasping.scene_cloud import cached_scene_cloud

    config_path, capture = trained_mugs
    scene = NerfSceneConfig().setup(config_path)
    assert scene.feature_source == "oracle-clip + oracle-dino"
    assert "blue mug" in scene.object_names()  # the simulated capture's manifest
    from grasping.grasp_cli import GraspCliArgs, _load_scene

    named = _load_scene(GraspCliArgs(output=tmp_path / "unused", load_config=config_path, objects="blue mug, ,teapot"))
    assert named.object_names() == ["blue mug", "teapot"]  # what the user lists (lerftogo-grasp --objects) wins
    config = GraspQueryConfig()
    config.cloud.max_views = 8
    config.extraction.top_down_pixel_size = 0.006
    config.extraction.orbit_size = (96, 72)
    cached = []
    render_cached = scene.render_cached
    scene.render_cached = lambda camera, with_dino=True: cached.append((camera, with_dino)) or render_cached(camera, with_dino)
    result = run_grasp_query(scene, "blue mug", "handle", config)

    assert cached, "the query-independent top-down view goes through the render cache"
    copied = tmp_path / "copied-run"
    shutil.copytree(config_path.parent, copied)  # new paths, new file times
    copy = NerfSceneConfig().setup(copied / "config.yml")
    assert cached_scene_cloud(copy, config.cloud)[1], "the copied run rebuilt its scene cloud"

    def no_render(*args, **kwargs):
        raise AssertionError("the copied run re-rendered a cached view")

    copy.render = no_render
    np.testing.assert_array_equal(copy.render_cached(*cached[0]).depth, render_cached(*cached[0]).depth)
    gt = GroundTruthSceneConfig().setup(capture)
    labels = gt.label_of_points(result.extracted.points)
    on_blue = np.mean([gt.labels.object_ids[k] == "blue_mug" for k in labels])
    assert on_blue > 0.8, on_blue
    best = gt.grasp_contents(result.grasps[:1])[0]
    assert best.dominant_object == "blue_mug", best
    # the conditional part query ranks the handle above the body (measured: 0.74 vs 0.07). The top grasp
    # itself lands on the body here: the 8-view cloud of this 25-frame 160x90 model holds too little of
    # the handle for an antipodal pair (see the closing note of issue 5).
    handle = np.array([gt.labels.part_names[k] == "handle" for k in labels])
    assert handle.any() and result.part.relevancy[handle].mean() > result.part.relevancy[~handle].mean() + 0.2


class _PhraseScene:
    """Relevancy from fixed per-phrase scores (a stand-in for the oracle's saturating encoder): point i's
    embedding matches ``scores[phrase][i]`` (or ``[i][k]`` at the k-th of ``query_scales``); the relevancy is
    LERF's against one generic negative at 0."""

    name, relevancy_floor = "stand-in", 0.8

    def __init__(self, scores, names, query_scales=(0.05,)):
        self.scores, self.names, self.query_scales = scores, names, tuple(query_scales)

    def object_names(self):
        return list(self.names)

    def per_scale_relevancy(self, points, phrases, scales):
        idx = np.asarray(points)[:, 0].astype(int)
        cols = [self.query_scales.index(s) for s in scales]
        out = {}
        for phrase in phrases:
            table = np.asarray(self.scores[phrase], float)
            table = table.reshape(len(table), -1) * np.ones((1, len(self.query_scales)))
            out[phrase] = 1 / (1 + np.exp(-10 * table[idx][:, cols]))
        return out

    def relevancy_at(self, points, phrase, mask=None, scales=None):
        from grasping.scene import relevancy_scale_search

        scales = tuple(scales or self.query_scales)
        return relevancy_scale_search(self.per_scale_relevancy(points, [phrase], scales)[phrase], scales, mask)


def test_absence_compares_the_query_with_the_scenes_other_objects():
    from grasping.object_extraction import ObjectExtractionConfig, ObjectNotFoundError, competing_phrases, seed_search

    points = np.array([[0.0, 0, 0], [1.0, 0, 0]])  # point 0 on the teacup, point 1 on the black mug
    scores = {"pink teacup": [0.69, 0.2], "black mug": [0.2, 0.65], "red teapot": [0.37, 0.1], "mug": [0.25, 0.51]}
    scene = _PhraseScene(scores, ["pink teacup", "black mug"])
    cfg = ObjectExtractionConfig()
    # "red teapot" saturates against the generic negatives (0.98 > the 0.8 floor) yet "pink teacup" fits its seed better
    with pytest.raises(ObjectNotFoundError, match=r"'red teapot' is not in 'stand-in': around its most relevant point the "
                                                  r"scene's 'pink teacup' fits better"):
        seed_search(scene, points, "red teapot", cfg)
    assert seed_search(scene, points, "pink teacup", cfg).activation == pytest.approx(1 / (1 + np.exp(-6.9)))
    # a phrase the scene's objects refine is not their rival: "mug" finds the black mug
    assert competing_phrases("mug", ["pink teacup", "black mug", "Black Mug"]) == ["pink teacup"]
    assert np.argmax(seed_search(scene, points, "mug", cfg).relevancy) == 1
    # without known objects (a real capture) only the floor decides
    assert seed_search(_PhraseScene(scores, []), points, "red teapot", cfg).activation > 0.8


def test_absence_is_judged_over_every_scale():
    """Two similar phrases saturate alike at a part's scale, where the query's best point is chosen; which object
    the point is on shows at the larger scales at which the query is still present (a trained field: "shiny black
    spoon" 0.979 vs "black matte spoon" 0.982 on the shiny spoon's bowl at 1 cm, its own phrase ahead from 4 cm)."""
    from grasping.object_extraction import ObjectExtractionConfig, ObjectNotFoundError, seed_search

    points = np.array([[0.0, 0, 0], [1.0, 0, 0]])  # point 0 on the shiny spoon, point 1 on the matte one
    scales = (0.01, 0.04, 0.08, 0.2)
    # at 0.2 the shiny spoon's phrase is absent at its own point (0.62 < the 0.8 floor) and the matte one's reads
    # higher (the neighbour in the crop): the query's absent scales are not compared
    scores = {"shiny black spoon": [[0.60, 0.40, 0.30, 0.05], [0.45, 0.10, 0.05, 0.0]],
              "black matte spoon": [[0.61, 0.30, 0.15, 0.30], [0.62, 0.40, 0.30, 0.30]]}
    scene = _PhraseScene(scores, list(scores), query_scales=scales)
    cfg = ObjectExtractionConfig()
    found = seed_search(scene, points, "shiny black spoon", cfg)
    assert found.scale == 0.01 and int(np.argmax(found.relevancy)) == 0
    assert int(np.argmax(seed_search(scene, points, "black matte spoon", cfg).relevancy)) == 1
    # judged at the chosen scale alone, the rival's 0.61 would win and refuse a present object
    with pytest.raises(ObjectNotFoundError, match="'black matte spoon' fits better"):
        seed_search(scene, points, "shiny black spoon", ObjectExtractionConfig(scales=(0.01,)))


@pytest.mark.slow
def test_absent_object_is_refused_although_the_encoder_saturates(gt_scenes):
    """The issue's case: on Mugs, "red teapot" lands on the pink teacup at 0.98 relevancy; it is refused,
    while every object of the scene, and "mug" for any of them, is found."""
    from grasping.object_extraction import ObjectNotFoundError, extract_objects

    scene, _ = gt_scenes["mugs"]
    with pytest.raises(ObjectNotFoundError, match="'red teapot' is not in 'mugs': around its most relevant point the "
                                                  "scene's 'pink teacup' fits better"):
        extract_objects(scene, "red teapot")
    for name in ["mug", *scene.object_names()]:
        assert extract_objects(scene, name)[0].seed_relevancy > scene.relevancy_floor, name
