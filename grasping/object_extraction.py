"""3D object extraction: from an object phrase to the object's 3D points (paper: "3D Object Extraction").

1. Render a top-down view; the foreground is a threshold on the first principal component of its DINO
   features, oriented so that the table is background (:func:`grasping.foreground.foreground_mask`).
2. Query the object phrase at the surface points of the foreground pixels (so the scale search sees the
   foreground only); the most relevant one, averaged over the scales at which the query is present
   (:func:`seed_search`), is the 3D seed point. Only pixels with a single depth (:func:`single_depth`) are
   queried: a hazy pixel's point may float above the object it shows.
3. Render an object-centric point cloud from ``orbit_views`` cameras spaced over +-``orbit_half_span_deg``
   about the vertical axis through the seed (colour, depth and DINO per point).
4. Flood-fill from the seed over that cloud, adding neighbours within ``flood_fill.radius`` whose
   DINO, projected on the top-down view's first ``fill_components`` principal components, is close to
   the seed's -- and closer to it than to what else the top-down view shows: the table (its background) and
   the other foreground regions that look clearly different from the seed's. A fixed distance either cuts an
   object's parts off (a flower's stem, a glass's stem and base: DINO tells parts apart too) or lets the fill
   leak into a neighbour; "more like this object than like anything else here" does neither.
5. Bridge the gaps a trained field leaves in that cloud: the same rule run on the top-down view's pixels
   (:func:`plan_fill`, across its haze) starts the fill from further points, and of what they reach only the pieces
   the phrase describes join (:func:`own_pieces`).
6. Add the thin parts the fill missed because a trained field's DINO blurred them into the table
   (:mod:`grasping.thin_parts`): the cloud's points that are not the table by height, colour or DINO and
   join the mask, unless their DINO says they are another object.

All distances are metres in the world frame. When the object is absent (:func:`seed_search`: the best
activation is below ``min_relevancy``, or another of the scene's objects fits its best point better)
extraction fails with :class:`ObjectNotFoundError`. Several instances (separate
foreground regions whose best relevancy is within ``instance_margin`` of the best) can all be returned
(``all_instances``); by default only the best one is (the paper's stated behaviour).
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from jaxtyping import Bool, Float, Int
from scipy import ndimage
from scipy.spatial import cKDTree

from grasping.flood_fill import FloodFill, FloodFillConfig, radius_components, seeded_components
from grasping.foreground import ForegroundConfig, ForegroundProjection, foreground_mask
from robot.hardware.camera import CameraIntrinsics
from robot.hardware.transforms import look_at_opencv
from grasping.point_cloud import voxel_downsample
from grasping.scene import MAX_DEPTH_SPREAD, RELEVANCY_EVEN, GraspScene, PointRelevancy, SceneView, VirtualCamera
from grasping.thin_parts import TableAppearance, ThinPartCompletionConfig
from grasping.view_normals import view_normals

if TYPE_CHECKING:
    from grasping.scene_cloud import SceneCloud

__all__ = ["ExtractedObject", "ObjectExtractionConfig", "ObjectNotFoundError", "SceneCloudCheck", "SeedSearch", "competing_phrases",
           "confirmed_pixels", "confirmed_points", "extract_objects", "log_scale_weights", "orbit_cameras", "own_pieces",
           "plan_fill", "seed_search", "single_depth", "top_down_camera"]


SAME_SURFACE_RADIUS = 0.004
"""Two clouds' points (the scene cloud's, an object-centric cloud's) this close (m) are one surface's."""


class ObjectNotFoundError(RuntimeError):
    """The object phrase is not relevant enough anywhere in the scene's foreground."""


@dataclass
class ObjectExtractionConfig:
    top_down_height: float = 0.45
    """Camera height (m) above the workspace centre for the top-down view: the capture's radius, so the NeRF
    is rendered from a distance it was trained at (from 0.65 m a 600-step model shows the unobserved floor
    around the table and the DINO foreground breaks down)."""
    top_down_pixel_size: float = 0.004
    """Metres per top-down pixel on the table top. The view covers the whole workspace (every object on the table
    can be found, not only those near its centre), so this sets its resolution."""
    top_down_margin: float = 0.0
    """The top-down view reaches this far (m) beyond the workspace's edges."""
    foreground: ForegroundConfig = field(default_factory=lambda: ForegroundConfig(num_components=3))
    fill_components: int = 3
    """Principal components of the top-down DINO the flood fill compares. The paper uses the first only;
    on the simulated Kitchen scene one component put a dust brush's bristles level with the table (the
    fill from a bristle seed took the table top), three keep them apart."""
    min_relevancy: Optional[float] = None
    """Below this best foreground relevancy the object counts as absent; None: the scene's
    ``relevancy_floor`` (it depends on the features)."""
    instance_margin: float = 0.02
    """Other foreground regions whose best relevancy is within this of the best one are further instances."""
    all_instances: bool = False
    """Return every instance (best first) instead of only the best."""
    max_instances: int = 5
    orbit_views: int = 6
    orbit_half_span_deg: float = 90.0
    orbit_center_azimuth_deg: float = 180.0
    """Azimuth (about world z, from +x) the orbit is centred on: 180 = the robot's side of the table (-x)."""
    orbit_elevation_deg: float = 30.0
    orbit_radius: float = 0.32
    orbit_size: Tuple[int, int] = (128, 96)
    orbit_fov_deg: float = 55.0
    object_crop_radius: float = 0.25
    """Only orbit points within this distance (m) of the seed are kept for the fill: enough for a 30 cm object seeded
    near one end and what hangs off it (a power strip's cable and plug)."""
    voxel_size: float = 0.002
    scene_cloud_points: bool = True
    """Join to the object-centric cloud the scene cloud's points near the seed that no orbit point lies within
    :data:`SAME_SURFACE_RADIUS` of (their DINO from :meth:`GraspScene.dino_at`): what the orbit views saw only at
    grazing angles or not at all (a glass's stem-to-bowl junction, the far side of an object, the inside of a bowl)
    the training views did, and the fill, the thin-part completion and the grasps' lift check then see one surface."""
    scales: Optional[Tuple[float, ...]] = None
    """Scales (m) the object query searches (None: the scene's own grid)."""
    flood_fill: FloodFillConfig = field(default_factory=FloodFillConfig)
    """The fill (radius, method). Its threshold applies only when the top-down view shows no background; otherwise
    the cap below and the competitors decide."""
    same_object_fraction: float = 0.5
    """A point (or another top-down region) may look this fraction of the table's feature distance from the seed and
    still be the same object's: parts differ, objects differ more, the table most."""
    min_competitor_pixels: int = 20
    """Foreground regions of the top-down view smaller than this are noise, not objects to tell apart."""
    thin_parts: ThinPartCompletionConfig = field(default_factory=ThinPartCompletionConfig)
    """After the fill: the non-table points joined to the mask (a trained field's DINO blurs thin parts into the
    table; :mod:`grasping.thin_parts`)."""
    detached_parts: bool = True
    """Let the thin-part completion add the non-table pieces of the cloud that nothing joins to the mask, where the
    phrase describes them (:func:`own_pieces`): a plug beyond a cable that the views did not reconstruct."""
    plan_fill: bool = True
    """Start the fill over the cloud also from the points of the seed's region in the top-down view (:func:`plan_fill`):
    a gap in a trained field's surface then does not cut an object in two."""
    unclaimed_joins: bool = True
    """Keep of what the thin-part completion joins only the pieces no other of the scene's objects claims
    (:func:`own_pieces` with ``relevant=False``): a touching neighbour is not joined through the contact."""


@dataclass
class ExtractedObject:
    """One object instance: its 3D points and how they were found."""

    phrase: str
    points: Float[np.ndarray, "M 3"]
    colors: Float[np.ndarray, "M 3"]
    dino: Float[np.ndarray, "M C"]
    seed: Float[np.ndarray, "3"]
    seed_relevancy: float
    """The seed's relevancy averaged over the present scales (:attr:`SeedSearch.relevancy`)."""
    scale: float
    """Scale (m) the object query chose on the foreground."""
    instance_rank: int
    cloud_points: Float[np.ndarray, "K 3"]
    """The whole object-centric cloud the fill ran on (the object is ``cloud_points[mask]``)."""
    cloud_colors: Float[np.ndarray, "K 3"]
    cloud_normals: Float[np.ndarray, "K 3"]
    """Unit normals of the object-centric cloud from the views' depth (zero where a view had none)."""
    mask: Bool[np.ndarray, "K"]
    fill_mask: Bool[np.ndarray, "K"]
    """The DINO fill's own mask, before the thin-part completion added to it (``mask`` holds it)."""
    top_down: SceneView
    foreground: Bool[np.ndarray, "H W"]
    object_relevancy: Float[np.ndarray, "H W"]
    """The object phrase's relevancy on the top-down view at the chosen scale."""
    projection: ForegroundProjection
    timings: Dict[str, float] = field(default_factory=dict)


def top_down_camera(scene: GraspScene, config: ObjectExtractionConfig) -> VirtualCamera:
    lo, hi = scene.workspace()
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, max(lo[2], 0.0)])
    eye = centre + np.array([0.0, 0.0, config.top_down_height])
    # image x along world +x, image y along world -y (a plan view with the robot on the left), spanning the
    # workspace at the table top with square pixels of ``top_down_pixel_size``
    span = np.asarray(hi[:2], float) - np.asarray(lo[:2], float) + 2 * config.top_down_margin
    w, h = (int(math.ceil(v / config.top_down_pixel_size)) for v in span)
    f = config.top_down_height / config.top_down_pixel_size
    return VirtualCamera(look_at_opencv(eye, centre, up=(0.0, 1.0, 0.0)), CameraIntrinsics(w, h, f, f, w / 2.0, h / 2.0))


def orbit_cameras(seed: Float[np.ndarray, "3"], config: ObjectExtractionConfig) -> List[VirtualCamera]:
    """``orbit_views`` cameras over +-half span about the vertical through ``seed``, looking at it."""
    n = config.orbit_views
    offsets = np.linspace(-config.orbit_half_span_deg, config.orbit_half_span_deg, n) if n > 1 else np.zeros(1)
    el = math.radians(config.orbit_elevation_deg)
    w, h = config.orbit_size
    cams = []
    for off in offsets:
        az = math.radians(config.orbit_center_azimuth_deg + off)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(VirtualCamera.from_fov(look_at_opencv(seed + config.orbit_radius * d, seed), w, h, config.orbit_fov_deg))
    return cams


def _words(phrase: str) -> frozenset:
    return frozenset(re.findall(r"[a-z0-9]+", phrase.lower()))


def competing_phrases(phrase: str, object_names: Sequence[str]) -> List[str]:
    """The scene's object phrases that compete with ``phrase`` for its seed: all but those that refine it
    (hold every word of it, e.g. ``"black mug"`` for ``"mug"``, or the phrase itself), which describe the
    same thing more specifically."""
    words = _words(phrase)
    return [n for n in dict.fromkeys(object_names) if n.strip() and not words <= _words(n)]


@dataclass
class SeedSearch:
    """The object query over the top-down foreground's points: where the seed goes, and the scale search's choice."""

    relevancy: Float[np.ndarray, "N"]
    """Each point's relevancy averaged over ``seed_scales`` (log-scale weights): what the seed maximises
    (:func:`seed_search`)."""
    scale: float
    """The scale (m) LERF's search chose (its maximum activation)."""
    activation: float
    """The best relevancy at that scale."""
    seed_scales: Tuple[float, ...]
    """The scales ``relevancy`` averages: those at which the query reaches the relevancy floor somewhere on the
    foreground, or the chosen one alone when the identity test refused the seed of their average."""


def seed_search(scene: GraspScene, points: Float[np.ndarray, "N 3"], phrase: str,
                config: ObjectExtractionConfig) -> SeedSearch:
    """The phrase's relevancy over the top-down foreground's surface points (the scale search sees them only:
    the restriction of a masked search over a rendered relevancy image, at a fifth of the cost), or
    :class:`ObjectNotFoundError` when the object is absent.

    The seed is the point most relevant on average over every scale at which the query is present on the foreground
    (its best relevancy there reaches the floor; each scale weighted by its share of the log-scale axis,
    :func:`log_scale_weights`), not at the one scale LERF's search chose. An object phrase saturates at a part's
    scale too, so the chosen scale is often the smallest, where a trained field reads parts and its maximum can sit
    on a part unlike the rest of the object: on the cpu-fast Kitchen NeRF "dust brush" chose 1 cm and peaked on the
    bristles 2 mm above the table, whose DINO the fill cannot leave (a 60-point mask); averaged over its 20 present
    scales the seed is on the brush's back and the mask holds the brush (730 points). The coarse scales blend a
    neighbour into the embedding, and a neighbour of the same kind raises the phrase: on the ground-truth Kitchen the
    average put "dish scrub brush"'s seed at the end that touches the dust brush, where "dust brush" fits better. So
    where the scene knows its objects, a seed the identity test below refuses gives way to the chosen scale's best
    point, and the query is absent only when that one is refused too.

    Absent means either of:

    * the best relevancy is below the floor (``min_relevancy``, else the scene's ``relevancy_floor``):
      the phrase is no closer than the canonical negatives anywhere;
    * where the scene knows its objects (``object_names()``, simulated scenes), another object's phrase
      is more relevant than the query around the query's own best point (the mean over the foreground
      points within half the chosen scale), averaged over the scales at which the query reaches the floor
      there. This is what tells
      "red teapot" from the pink teacup it lands on: a saturating sentence encoder puts any object phrase
      far above the generic negatives (0.98 for that pair), but at the teacup "pink teacup" still beats
      "red teapot", while at a present object its own phrase beats every other object's. The comparison is
      a difference of the two phrases' scores at one point, so it needs no threshold. Phrases that refine
      the query (:func:`competing_phrases`) do not compete: "mug" stands for any of the scene's mugs.
    """
    search: PointRelevancy = scene.relevancy_at(points, phrase, scales=config.scales)
    floor = config.min_relevancy if config.min_relevancy is not None else float(getattr(scene, "relevancy_floor", 0.5))
    if search.activation < floor:
        raise ObjectNotFoundError(f"nothing in {scene.name!r} is relevant to {phrase!r} (best foreground relevancy "
                                  f"{search.activation:.2f} < {floor:.2f})")
    scales = np.asarray(config.scales or scene.query_scales, dtype=np.float64)
    present = _present_scales(np.asarray(search.per_scale_activation), floor, scales, search.scale)
    weights = log_scale_weights(scales)[np.isin(scales, present)]
    table = scene.per_scale_relevancy(points, [phrase], [float(s) for s in present])[phrase]
    candidates = [(table @ (weights / weights.sum()), tuple(float(s) for s in present)),
                  (np.asarray(search.relevancy, dtype=np.float64), (float(search.scale),))]
    rivals = competing_phrases(phrase, scene.object_names())
    refusal = None
    for relevancy, seed_scales in candidates:
        refusal = _rival_claim(scene, points, int(np.argmax(relevancy)), phrase, rivals, search.scale, scales, floor)
        if refusal is None:
            return SeedSearch(relevancy=relevancy, scale=float(search.scale), activation=float(search.activation),
                              seed_scales=seed_scales)
    raise ObjectNotFoundError(refusal)


def _rival_claim(scene: GraspScene, points: Float[np.ndarray, "N 3"], seed: int, phrase: str, rivals: Sequence[str],
                 scale: float, scales: Float[np.ndarray, "S"], floor: float) -> Optional[str]:
    """Why another of the scene's objects fits better than ``phrase`` around point ``seed``, or None when none does."""
    if not rivals:
        return None
    pts = np.asarray(points).reshape(-1, 3)
    # the seed's neighbourhood at the chosen scale (a ball of half the scale: the object the seed is on), one
    # scale for every phrase: the same embeddings are read. A single point is not enough on a trained field,
    # whose embeddings blur between neighbouring objects (0.998 vs 0.997 at one point of a 600-step model).
    near = pts[np.linalg.norm(pts - pts[seed], axis=1) <= scale / 2]
    # Identity over every scale at which the query is present there (relevancy at the floor or above), not at
    # the chosen one alone: an object phrase saturates (0.98) at a part's scale too, where a trained field reads
    # the part and two similar phrases differ by noise ("shiny black spoon" 0.979, "black matte spoon" 0.982 on
    # the shiny spoon's bowl at 1 cm, its own phrase ahead at 4-8 cm). Scales where the query is absent are the
    # neighbours' context (at 13-30 cm "bread knife" reads higher than "steak knife" on the steak knife).
    per_scale = {p: t.mean(axis=0) for p, t in
                 scene.per_scale_relevancy(near, [phrase, *rivals], [float(s) for s in scales]).items()}
    present_here = np.isin(scales, _present_scales(per_scale[phrase], floor, scales, scale))
    around = {p: float(v[present_here].mean()) for p, v in per_scale.items()}
    best = max(rivals, key=lambda p: around[p])
    if around[best] <= around[phrase]:
        return None
    return (f"{phrase!r} is not in {scene.name!r}: around its most relevant point the scene's {best!r} fits better "
            f"(mean relevancy {around[best]:.3f} > {around[phrase]:.3f} within {scale * 50:.0f} cm, over the "
            f"{int(present_here.sum())} scales at which the query reaches {floor:.2f})")


def log_scale_weights(scales: Float[np.ndarray, "S"]) -> Float[np.ndarray, "S"]:
    """Each scale's share of the log-scale axis (half the log distance between its neighbours; one scale: 1), so that
    an average over a grid of scales gives every octave the same say: on a trained model's linear 1-30 cm grid a plain
    mean would give the scales above 10 cm, where neighbours blend into the embedding, 20 of the 30 votes."""
    s = np.asarray(scales, dtype=np.float64)
    if len(s) < 2:
        return np.ones(len(s))
    order = np.argsort(s)
    logs = np.log(s[order])
    padded = np.concatenate([logs[:1], logs, logs[-1:]])
    weights = np.empty(len(s))
    weights[order] = (padded[2:] - padded[:-2]) / 2
    return weights


def _present_scales(best: Float[np.ndarray, "S"], floor: float, scales: Float[np.ndarray, "S"],
                    chosen: float) -> Float[np.ndarray, "P"]:
    """The scales whose ``best`` relevancy reaches ``floor`` (the query is present there), or the chosen one alone."""
    present = np.asarray(best) >= floor
    return scales[present] if present.any() else scales[np.isclose(scales, chosen)]


def single_depth(view: SceneView) -> Bool[np.ndarray, "H W"]:
    """The view's valid pixels whose ray has a single depth (:data:`grasping.scene.MAX_DEPTH_SPREAD`). Only these
    may seed an object: a hazy pixel's median depth can lie centimetres above the object it shows (a trained
    NeRF's haze over a glass's bowl put the seed 3 cm above the rim), so its 3D point is on nothing and the orbit
    views around it miss the object. Views without a spread (exact geometry) trust every valid pixel."""
    if view.depth_spread is None:
        return view.valid.copy()
    return view.valid & (view.depth_spread <= MAX_DEPTH_SPREAD)


def _instance_seeds(relevancy: np.ndarray, fg: np.ndarray, config: ObjectExtractionConfig) -> List[Tuple[int, float]]:
    """(flat pixel index, relevancy) of the best pixel of each foreground region, best first, within the margin."""
    regions, n = ndimage.label(fg)
    flat_rel, flat_reg = relevancy.ravel(), regions.ravel()
    seeds = []
    for r in range(1, n + 1):
        idx = np.flatnonzero(flat_reg == r)
        j = idx[int(np.argmax(flat_rel[idx]))]
        if np.isfinite(flat_rel[j]):  # a region none of whose pixels may seed (no single depth) gives no seed
            seeds.append((int(j), float(flat_rel[j])))
    seeds.sort(key=lambda s: -s[1])
    if not seeds:
        return []
    best = seeds[0][1]
    keep = [s for s in seeds if s[1] >= best - config.instance_margin] if config.all_instances else seeds[:1]
    return keep[: config.max_instances]


def _competitors(view: SceneView, fg: np.ndarray, pix: int, project, reference: np.ndarray,
                 config: ObjectExtractionConfig) -> Tuple[np.ndarray, int, Bool[np.ndarray, "R"], Optional[float]]:
    """What the object must look less like than its seed, how many of those are the table (0 or 1, first), which of
    the others are solid (most of their pixels have a single depth: an object, not a haze or the unseen floor past
    the table's edge), and how far its own parts may look from the seed.

    The competitors are the projected median features of the top-down view's background (the table) and of each other
    foreground region farther from ``reference`` than the cap. The cap is ``same_object_fraction`` of the
    background's distance from the reference: the table is the one thing in every view that is surely something
    else, so how different it looks sets the scale of "different" for this view and these features (a region closer
    than that may be a part of the same object that the view shows apart: a handle beyond a gap, a plug at the end
    of its cable). None when the view has no background (the fill's own threshold then applies)."""
    valid = view.valid
    out, solid = [], []
    cap = None
    bg = valid & ~fg
    single = single_depth(view)
    if bg.any():
        background = np.median(project(view.dino[bg]), axis=0)
        out.append(background)
        cap = config.same_object_fraction * float(np.linalg.norm(background - reference.reshape(-1)))
    regions, n = ndimage.label(fg)
    own = regions.ravel()[pix]
    for r in range(1, n + 1):
        sel = regions == r
        if r == own or sel.sum() < config.min_competitor_pixels:
            continue
        med = np.median(project(view.dino[sel]), axis=0)
        if cap is None or np.linalg.norm(med - reference.reshape(-1)) > cap:
            out.append(med)
            solid.append(bool(single[sel].mean() >= 0.5))
    return (np.stack(out) if out else np.zeros((0, reference.size), np.float32)), int(bg.any()), np.array(solid, bool), cap


def _seed_dino(dino: np.ndarray, fg: np.ndarray, pix: int) -> np.ndarray:
    """Median DINO of the foreground pixels in the 3x3 window around flat pixel ``pix``."""
    h, w = fg.shape
    y, x = divmod(int(pix), w)
    ys, xs = slice(max(0, y - 1), min(h, y + 2)), slice(max(0, x - 1), min(w, x + 2))
    win = dino[ys, xs][fg[ys, xs]]
    return np.median(win, axis=0)[None] if len(win) else dino[y, x][None]


def object_centric_cloud(scene: GraspScene, seed: np.ndarray, config: ObjectExtractionConfig,
                         top_down: Optional[SceneView] = None, scene_cloud: Optional["SceneCloud"] = None):
    """Points, colours, DINO and normals seen by the orbit cameras (and the top-down view, when given) within
    ``object_crop_radius`` of ``seed``. The top-down view is where the seed was found: without it a seed
    on a part the side views cannot see (a brush's bristles under its back) has no cloud around it. Normals
    come from each view's own depth (:func:`grasping.view_normals.view_normals`); points without one get
    zero normals. Pixels without a single depth (:data:`grasping.scene.MAX_DEPTH_SPREAD`) give no point.
    With ``scene_cloud`` (and ``config.scene_cloud_points``) its points within the crop that the views missed
    join, with the scene cloud's colours and normals."""
    pts, cols, feats, nrms = [], [], [], []
    views = [scene.render(cam, with_dino=True) for cam in orbit_cameras(seed, config)] + ([top_down] if top_down is not None else [])
    for view in views:
        m = single_depth(view) & (np.linalg.norm(view.points - seed, axis=-1) <= config.object_crop_radius)
        if view.dino is None:
            raise ValueError(f"scene {scene.name!r} renders no DINO features; object extraction needs them")
        n, _ = view_normals(view)
        pts.append(view.points[m])
        cols.append(view.rgb[m])
        feats.append(view.dino[m])
        nrms.append(n[m])
    points, colors, dino, normals = np.concatenate(pts), np.concatenate(cols), np.concatenate(feats), np.concatenate(nrms)
    if config.voxel_size > 0 and len(points):
        c = dino.shape[1]
        p, merged, _ = voxel_downsample(points, config.voxel_size, np.concatenate([colors, dino, normals], axis=1))
        colors, dino, normals, points = merged[:, :3], merged[:, 3:3 + c], merged[:, 3 + c:], p
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(length > 1e-6, normals / np.maximum(length, 1e-12), 0.0)
    if scene_cloud is not None and config.scene_cloud_points and len(scene_cloud):
        extra = np.flatnonzero(np.linalg.norm(scene_cloud.points - seed, axis=1) <= config.object_crop_radius)
        if len(points) and len(extra):
            d, _ = cKDTree(points).query(scene_cloud.points[extra], distance_upper_bound=SAME_SURFACE_RADIUS)
            extra = extra[~np.isfinite(d)]
        if len(extra):
            more = scene_cloud.points[extra]
            points = np.concatenate([points, more])
            colors = np.concatenate([colors, np.asarray(scene_cloud.colors[extra], dtype=colors.dtype)])
            dino = np.concatenate([dino, np.asarray(scene.dino_at(more), dtype=dino.dtype)])
            normals = np.concatenate([normals, scene_cloud.normals[extra]])
    return points, colors.astype(np.float32), dino.astype(np.float32), normals


def plan_fill(fill: FloodFill, view: SceneView, pix: int, reference: Float[np.ndarray, "K"],
              competitors: Float[np.ndarray, "C K"], project: Callable[[np.ndarray], np.ndarray],
              config: ObjectExtractionConfig) -> Bool[np.ndarray, "H W"]:
    """The fill's rule run on the top-down view itself: the pixels that pass the fill's feature test (``fill``'s
    :meth:`~grasping.flood_fill.FloodFill.matches`), joined to the seed pixel ``pix`` by steps of at most the fill's
    radius in plan (on the table plane), with or without a single depth.

    A trained field renders a step in height (a knife's handle above its blade, a brush's back above its bristles) as
    haze: the step's pixels have no single depth in any view, so the object-centric cloud has a gap there wider than
    the fill's radius, and a fill over the cloud alone stops at the step (on a cpu-fast Knives NeRF the bread knife's
    handle was 12 mm or more from the blade's cloud points, with a 14 mm band of haze between them in the top-down
    view; on a Kitchen NeRF the dust brush's seed sat on a seven-point island). A hazy pixel's depth is no surface, but
    its DINO still says what it shows, and in plan the two sides of the step are a pixel or two apart. The fill over
    the cloud then starts from every point of this region too (:func:`extract_objects`): it only bridges a gap in the
    rendered surface, the feature test that keeps objects apart is the same."""
    h, w = view.valid.shape
    rows, cols = np.divmod(np.arange(h * w), w)
    plan = np.stack([cols, rows, np.zeros_like(cols)], axis=1).astype(np.float64) * config.top_down_pixel_size
    near = np.linalg.norm(plan - plan[pix], axis=1) <= config.object_crop_radius
    nodes = np.flatnonzero(view.valid.ravel() & near)
    ok = fill.matches(project(view.dino.reshape(h * w, -1)[nodes]), reference, competitors)
    ok |= nodes == pix
    nodes = nodes[ok]
    out = np.zeros(h * w, dtype=bool)
    if len(nodes):
        out[nodes[seeded_components(plan[nodes], np.flatnonzero(nodes == pix), fill.config.radius)]] = True
    return out.reshape(h, w)


def own_pieces(scene: GraspScene, points: Float[np.ndarray, "K 3"], extra: Int[np.ndarray, "E"], phrase: str,
               search: SeedSearch, radius: float, config: ObjectExtractionConfig,
               max_points: int = 256, relevant: bool = True) -> Int[np.ndarray, "A"]:
    """Of the cloud points ``extra`` that the fill from the seed did not reach (what only the top-down region reaches,
    :func:`plan_fill`, or the thin-part candidates nothing links to the mask, :mod:`grasping.thin_parts`), those in
    pieces (``radius``-connected components) that the phrase describes: the piece's mean relevancy, averaged over
    the seed's scales as the seed's own is, is above :data:`grasping.scene.RELEVANCY_EVEN`, and no other of the scene's
    objects' phrases (:func:`competing_phrases`) scores higher there.

    A bridge over haze is a bridge over the feature test's blind spot too: a trained field renders haze between two
    objects that stand close, and their DINO may be alike. On a cpu-fast Kitchen NeRF the dish scrub brush's top-down
    region reached the dust brush beside it (its DINO 0.78 from the seed's, under the cap of 1.25); there the dust
    brush piece scored 0.30 for "dish scrub brush" and 0.72 for "dust brush", while the bread knife's handle, bridged
    to its blade, scored 0.77 for "bread knife" (the steak knife 0.56). ``max_points`` evenly spaced points of a piece
    stand for it.

    Where the scene does not know its objects (a real capture) no piece joins: the first test alone does not tell two
    objects of one kind apart (on a cpu-fast Fragile NeRF the blue sunglasses, bridged from the pink ones, scored 0.73
    for "pink sunglasses", 0.83 for their own phrase), and with it alone the paper suite's NeRF re-query fell from
    52 / 40 / 38 to 45 / 37 / 35 (neighbouring mugs, knives, spoons, lollipops merged).

    ``relevant=False`` drops the first test and keeps what the scene does not know (no object names: every piece):
    the pieces no other object claims, for what the cloud links to the mask anyway (the thin-part completion's
    joins), where a trained field reads a thin part of the object as table (an earhook 0.14) but a neighbour as
    itself (on a cpu-fast Kitchen NeRF the completion joined the touching dust brush, 1 347 points, to the dish scrub
    brush's 2 261, and the top grasp held the dust brush's handle)."""
    extra = np.asarray(extra, dtype=np.int64)
    if not len(extra) or not scene.object_names():
        return extra if not relevant else extra[:0]
    labels = radius_components(np.asarray(points)[extra], radius)
    rivals = competing_phrases(phrase, scene.object_names())
    grid = np.asarray(config.scales or scene.query_scales, dtype=np.float64)
    weights = log_scale_weights(grid)[np.isin(grid, search.seed_scales)]
    weights = weights / weights.sum()
    order = np.argsort(labels, kind="stable")
    pieces = np.split(order, np.cumsum(np.bincount(labels))[:-1])
    samples = [m[np.linspace(0, len(m) - 1, min(len(m), max_points)).astype(np.int64)] for m in pieces]
    flat = np.concatenate(samples)
    table = scene.per_scale_relevancy(np.asarray(points)[extra[flat]], [phrase, *rivals], list(search.seed_scales))
    score = {p: t @ weights for p, t in table.items()}
    keep = np.zeros(len(extra), dtype=bool)
    start = 0
    for c, sample in enumerate(samples):
        part = slice(start, start + len(sample))
        start += len(sample)
        own = float(score[phrase][part].mean())
        if (own > RELEVANCY_EVEN or not relevant) and all(own >= float(score[r][part].mean()) for r in rivals):
            keep[pieces[c]] = True
    return extra[keep]


def _render_top_down(scene: GraspScene, camera: VirtualCamera) -> SceneView:
    """The top-down view does not depend on the query: a scene that keeps such views beside its model (a
    trained NeRF: :meth:`grasping.nerf_scene.NerfScene.render_cached`) renders it once for all queries."""
    render = getattr(scene, "render_cached", None)
    return render(camera, with_dino=True) if render is not None else scene.render(camera, with_dino=True)


class SceneCloudCheck:
    """Whether points lie within :data:`MAX_DEPTH_SPREAD` of the scene cloud (which keeps only what other views see
    too), with one KD-tree over the cloud built for every check of a query (seeds, the top-down region's starts,
    detached pieces) rather than one per check. Without a cloud every point passes."""

    def __init__(self, confirmed: Optional[Float[np.ndarray, "M 3"]]) -> None:
        cloud = None if confirmed is None else np.asarray(confirmed, dtype=np.float64).reshape(-1, 3)
        self.tree = cKDTree(cloud) if cloud is not None and len(cloud) else None

    @classmethod
    def of(cls, confirmed: Union["SceneCloudCheck", Float[np.ndarray, "M 3"], None]) -> "SceneCloudCheck":
        return confirmed if isinstance(confirmed, SceneCloudCheck) else cls(confirmed)

    def points(self, points: Float[np.ndarray, "N 3"]) -> Bool[np.ndarray, "N"]:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.tree is None or not len(points):
            return np.ones(len(points), dtype=bool)
        d, _ = self.tree.query(points, distance_upper_bound=MAX_DEPTH_SPREAD)
        return np.isfinite(d)


def confirmed_pixels(view: SceneView, candidates: Bool[np.ndarray, "H W"],
                     confirmed: Union[SceneCloudCheck, Float[np.ndarray, "M 3"], None]) -> Bool[np.ndarray, "H W"]:
    """``candidates`` whose point lies within :data:`MAX_DEPTH_SPREAD` of a ``confirmed`` point (the scene cloud,
    which keeps only what other views see too), or all of them when none does. A floater can pass the single-depth
    test: on a cpu-fast Bottles NeRF the five best pixels for "purple cleaning spray" lay 26-28 mm above the
    bottle, on nothing, and the object mask was cut around them."""
    check = SceneCloudCheck.of(confirmed)
    if check.tree is None or not candidates.any():
        return candidates
    out = np.zeros_like(candidates)
    out[candidates] = check.points(view.points[candidates])
    return out if out.any() else candidates


def confirmed_points(points: Float[np.ndarray, "N 3"],
                     confirmed: Union[SceneCloudCheck, Float[np.ndarray, "M 3"], None]) -> Bool[np.ndarray, "N"]:
    """Which ``points`` lie within :data:`MAX_DEPTH_SPREAD` of a ``confirmed`` point (all of them when there are
    none to compare with)."""
    return SceneCloudCheck.of(confirmed).points(points)


def extract_objects(scene: GraspScene, phrase: str, config: Optional[ObjectExtractionConfig] = None,
                    confirmed: Union[SceneCloudCheck, Float[np.ndarray, "M 3"], None] = None,
                    scene_cloud: Optional["SceneCloud"] = None) -> List[ExtractedObject]:
    """The instance(s) of ``phrase`` in ``scene``, best first (one unless ``config.all_instances``). With
    ``confirmed`` (the scene cloud's points) only pixels that it confirms may seed (:func:`confirmed_pixels`);
    ``scene_cloud`` (the whole scene cloud; its points are ``confirmed`` when that is not given) also completes
    the object-centric cloud (``config.scene_cloud_points``)."""
    cfg = config or ObjectExtractionConfig()
    if not phrase or not phrase.strip():
        raise ValueError("the object phrase is empty")
    t0 = time.perf_counter()
    view = _render_top_down(scene, top_down_camera(scene, cfg))
    if view.dino is None:
        raise ValueError(f"scene {scene.name!r} renders no DINO features; object extraction needs them")
    t_render = time.perf_counter() - t0
    fg, projection = foreground_mask(view.dino, cfg.foreground, valid=view.valid)
    if not fg.any():
        raise ObjectNotFoundError(f"the top-down view of {scene.name!r} has no foreground (nothing stands out from the table)")
    seedable = fg & single_depth(view)
    if not seedable.any():
        raise ObjectNotFoundError(f"no foreground pixel of the top-down view of {scene.name!r} has a single depth "
                                  f"(every one spreads its ray's weight over more than {MAX_DEPTH_SPREAD * 100:.0f} cm)")
    if confirmed is None and scene_cloud is not None:
        confirmed = scene_cloud.points
    confirmed = SceneCloudCheck.of(confirmed)  # one KD-tree over the scene cloud for every check below
    seedable = confirmed_pixels(view, seedable, confirmed)
    search = seed_search(scene, view.points[seedable], phrase, cfg)
    rel_img = np.zeros(fg.shape)
    rel_img[seedable] = search.relevancy
    t_fg = time.perf_counter() - t0 - t_render
    results = []
    for rank, (pix, value) in enumerate(_instance_seeds(np.where(seedable, rel_img, -np.inf), fg, cfg)):
        t1 = time.perf_counter()
        seed = view.points.reshape(-1, 3)[pix].copy()
        points, colors, dino, normals = object_centric_cloud(scene, seed, cfg, top_down=view, scene_cloud=scene_cloud)
        if len(points) == 0:
            raise ObjectNotFoundError(f"the orbit views around the seed {seed.round(3).tolist()} for {phrase!r} saw nothing")
        t_orbit = time.perf_counter() - t1
        project = lambda f: projection.project(f, num_components=cfg.fill_components)  # noqa: E731
        reference = project(_seed_dino(view.dino, fg, pix))
        competitors, n_table, solid, cap = _competitors(view, fg, pix, project, reference, cfg)
        fill_cfg = cfg.flood_fill if cap is None else replace(cfg.flood_fill, threshold=cap, relative_threshold=False)
        fill = fill_cfg.setup(points, dino, projection=project)
        # The reference is the seed pixel's own DINO in the top-down render (median of its foreground 3x3
        # neighbourhood): the cloud point nearest the seed may be an off-surface rim point of a NeRF, or the
        # table beside a thin, low part.
        idx = fill.fill(seed, reference=reference, competitors=competitors)
        if cfg.plan_fill:
            region = plan_fill(fill, view, pix, reference, competitors, project, cfg)
            # the region's pixels start the fill as a seed would (a single depth, confirmed by the scene cloud: a
            # floater's pixel starts nothing); every top-down point near the seed went into the cloud, so its
            # voxel's point is the nearest one
            seen = view.points[confirmed_pixels(view, region & single_depth(view), confirmed)]
            seen = seen[np.linalg.norm(seen - seed, axis=1) <= cfg.object_crop_radius]
            if len(seen):
                bridged = fill.fill(seed, reference=reference, competitors=competitors, starts=fill.tree.query(seen)[1])
                idx = np.union1d(idx, own_pieces(scene, points, np.setdiff1d(bridged, idx), phrase, search,
                                                 fill_cfg.radius, cfg))
        fill_mask = np.zeros(len(points), dtype=bool)
        fill_mask[idx] = True
        table = TableAppearance.from_view(view, fg, project, cfg.thin_parts)
        describes = None
        if cfg.detached_parts:
            # a detached piece joins as a seed would: where the scene cloud confirms it (a floater's points never do)
            def describes(extra: np.ndarray) -> np.ndarray:
                extra = extra[confirmed_points(points[extra], confirmed)]
                return own_pieces(scene, points, extra, phrase, search, fill_cfg.radius, cfg)
        unclaimed = None
        if cfg.unclaimed_joins:
            def unclaimed(joined: np.ndarray) -> np.ndarray:
                return own_pieces(scene, points, joined, phrase, search, fill_cfg.radius, cfg, relevant=False)
        mask = cfg.thin_parts.setup().complete(points, colors, fill.features, fill_mask, reference, table,
                                               competitors[n_table:][solid], fill_cfg.radius, describes, unclaimed)
        t_fill = time.perf_counter() - t1 - t_orbit
        results.append(ExtractedObject(
            phrase=phrase, points=points[mask], colors=colors[mask], dino=dino[mask], seed=seed, seed_relevancy=value,
            scale=search.scale, instance_rank=rank, cloud_points=points, cloud_colors=colors, cloud_normals=normals, mask=mask,
            fill_mask=fill_mask, top_down=view,
            foreground=fg, object_relevancy=rel_img, projection=projection,
            timings={"top_down_render_s": t_render, "foreground_and_seed_s": t_fg, "orbit_render_s": t_orbit,
                     "flood_fill_s": t_fill}))
    return results
