"""The ``lerftogo`` model: Nerfacto with our hash encoding, depth-ranking regularization on a staged
schedule, and metric near-camera gradient scaling (paper: Appendix A, "NeRF Regularization").

What differs from Nerfacto, and why:

* every hash grid (the field's and the proposal networks') is :class:`lerftogo_method.hash_encoding.HashEncoding`,
  a pure-torch grid with a sparse-friendly backward, so no tiny-cuda-nn is needed and the CPU is usable;
* the scene contraction computes its L-inf norm as ``abs().amax`` (:mod:`lerftogo_method.contraction`): the same
  values, without ``torch.linalg.norm``'s slow CPU reduction;
* optional wider density/colour/transient heads (``large_heads``), which the paper found converge faster
  and cope better with specularities and robot shadows;
* the SparseNeRF local depth-ranking loss against a monocular depth prior, off while poses settle and
  then ramped in (:class:`lerftogo_method.schedule.StagedScheduleConfig`);
* gradient scaling by squared camera distance with a *metric* reference distance;
* image metrics are built on first use and LPIPS is never downloaded (:mod:`lerftogo_method.lazy_metrics`);
* building the model keeps large freed CPU blocks in glibc's heap (:mod:`lerftogo_method.cpu_memory`;
  ``LERFTOGO_KEEP_FREED_MEMORY=0`` turns it off);
* an optional language-only tail (``schedule.geometry_steps``): geometry frozen, each training pixel's samples
  cached (:mod:`lerftogo_method.language_tail`), only the language field trains;
* with a language field, a viewer query box (``object; part``) and a stable ``dino_pca`` colour output
  (:mod:`lerftogo_method.viewer_query`).

Inference renders geometry first and language only where asked (:class:`RenderRequest`): ``forward``
in eval mode (``ns-export``) and a camera render without a request give rgb, depth and accumulation
only; a request adds DINO and/or relevancy for the rays that hit something (or a given mask), from each
ray's ``query_samples_per_ray`` heaviest samples, with the scale search on a ray subsample
(:func:`lerftogo_method.relevancy.subsampled_scale_search`).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Literal, Optional, Sequence, Tuple, Type

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.field_components.encodings import HashEncoding as NerfstudioHashEncoding
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.model_components.ray_samplers import ProposalNetworkSampler
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from jaxtyping import Bool, Float
from torch import Tensor, nn

from lerftogo_method.dataparser import SCENE_UNITS_PER_METRE
from lerftogo_method.depth_ranking import depth_ranking_loss
from lerftogo_method.language_field import (LanguageField, LanguageFieldConfig,
                                            top_weight_samples)
from lerftogo_method.relevancy import (CANONICAL_NEGATIVES, DEFAULT_MAX_SEARCH_POINTS, ScaleSearchResult,
                                       relevancy_from_cosines, subsampled_scale_search)
from lerftogo_method.gradient_scaling import scale_gradients_by_distance
from lerftogo_method.hash_encoding import HashEncoding
from lerftogo_method.contraction import replace_scene_contractions
from lerftogo_method.cpu_memory import keep_freed_memory
from lerftogo_method.language_tail import PIXEL_ID, TRAIN_PIXELS, FrozenSampleCache, Samples
from lerftogo_method.lazy_metrics import lazy_image_metrics
from lerftogo_method.schedule import StagedScheduleConfig
from lerftogo_method.viewer_query import StableDinoPca, ViewerQuery, object_region_in_view

LARGE_HEAD_WIDTH = 128
CLIP_EMBED_DIM = "clip_embed_dim"  # metadata keys written by LerfTogoDataManager
CLIP_TEXT_ENCODER = "clip_text_encoder"
LANGUAGE_RAY = "language_ray"
"""Ray-bundle metadata (``[*rays, 1]``, bool): the rays whose batch carries language targets (all when absent)."""
DEFAULT_QUERY_SCALES_M: Tuple[float, ...] = tuple(round(0.01 + i * 0.01, 3) for i in range(30))
"""LERF-style scale search grid: 1 cm to 30 cm."""
_SAMPLE_POSITIONS = "_language_sample_positions"  # geometry-pass outputs the language pass reads (never returned)
_SAMPLE_WEIGHTS = "_language_sample_weights"


@dataclass(frozen=True)
class RenderRequest:
    """What a camera render computes beyond rgb / depth / accumulation (the default: nothing)."""

    depth_spread: bool = False
    """``depth_spread``: the distance between the 25 % and 75 % quantiles of the ray's weight distribution
    (scene units); a ray whose weight is spread over a floater and a surface has no single depth."""

    dino: bool = False
    """``dino``: the rendered 128-d DINO feature per pixel."""
    dino_pca: bool = False
    """``dino_pca``: DINO as RGB through the model's stable PCA (:class:`~lerftogo_method.viewer_query.StableDinoPca`)."""
    phrases: Tuple[str, ...] = ()
    """``relevancy_<i>`` (H, W, 1) of each phrase at the scale its search chose over the view."""
    per_scale: bool = False
    """Also ``relevancy_scales_<i>`` (H, W, S) at every query scale, for callers that search with their own mask."""
    part_of_object: bool = False
    """With two phrases ``(object, part)``: ``relevancy_1`` is the part's relevancy on the object only (the
    paper's conditional part query; see :func:`~lerftogo_method.viewer_query.object_region_in_view`)."""
    min_accumulation: float = 0.05
    """Rays below this opacity hit nothing and get no language (zeros)."""
    ray_mask: Optional[Tensor] = None
    """(H, W) bool: further restricts the rays that get language."""
    samples_per_ray: Optional[Tuple[int, ...]] = None
    """Samples per ray of each proposal pass and of the field, e.g. ``(32, 16, 16)`` (None: the counts the model
    was trained with). Geometry's cost is nearly linear in them (:meth:`LerfTogoModel.sampler_for`)."""

    @property
    def wants_language(self) -> bool:
        return self.dino or self.dino_pca or bool(self.phrases)


@dataclass(frozen=True)
class _Query:
    """The current positives and their text embeddings, swapped as one object (renders run in other threads)."""

    phrases: Tuple[str, ...]
    positives: Optional[Tensor]
    part_of_object: bool = False


def weight_quantile_spread(weights: Float[Tensor, "*rays S 1"], ray_samples, low: float = 0.25,
                           high: float = 0.75) -> Float[Tensor, "*rays 1"]:
    """Distance along each ray between the ``low`` and ``high`` quantiles of its normalised weight distribution."""
    steps = ((ray_samples.frustums.starts + ray_samples.frustums.ends) / 2)[..., 0]
    cdf = torch.cumsum(weights[..., 0], dim=-1)
    cdf = cdf / cdf[..., -1:].clamp_min(1e-10)
    q = torch.tensor([low, high], device=weights.device).expand(*cdf.shape[:-1], 2).contiguous()
    idx = torch.searchsorted(cdf.contiguous(), q, side="left").clamp(0, steps.shape[-1] - 1)
    depths = torch.gather(steps, -1, idx)
    return depths[..., 1:2] - depths[..., 0:1]


class PerRayDirectionEncoding(nn.Module):
    """A direction encoding evaluated once per ray instead of once per sample (inference only).

    Nerfacto encodes the view direction of every sample although all samples of a ray share it; spherical
    harmonics of 32 samples x the rays of a view were a tenth of a CPU render. While ``samples_per_ray`` is
    set (the model sets it around its field call in eval mode) the input, (rays * samples, 3) in ray-major
    order, is encoded from its first sample per ray and broadcast: the same values, fewer evaluations.
    """

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.samples_per_ray = 0

    def get_out_dim(self) -> int:
        return self.inner.get_out_dim()

    def forward(self, directions: Float[Tensor, "N 3"]) -> Tensor:
        s = self.samples_per_ray
        if s > 1 and directions.shape[0] % s == 0:
            encoded = self.inner(directions.view(-1, s, directions.shape[-1])[:, 0])
            return encoded[:, None].expand(-1, s, -1).reshape(directions.shape[0], -1)
        return self.inner(directions)


def replace_hash_encodings(module: nn.Module) -> int:
    """Swap every nerfstudio ``HashEncoding`` below ``module`` for ours with the same grid; returns how many.

    A grid referenced from two places (nerfstudio keeps ``encoding`` and ``mlp_base[0]``) stays one object.
    """
    replacements: Dict[int, HashEncoding] = {}
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, NerfstudioHashEncoding):
                if id(child) not in replacements:
                    max_res = int(round(child.min_res * float(child.growth_factor) ** (child.num_levels - 1)))
                    replacements[id(child)] = HashEncoding(
                        num_levels=child.num_levels, min_res=child.min_res, max_res=max_res,
                        log2_hashmap_size=child.log2_hashmap_size, features_per_level=child.features_per_level,
                        hash_init_scale=child.hash_init_scale,
                    )
                setattr(parent, name, replacements[id(child)])
    return len(replacements)


TABLETOP_FAR_PLANE_M = 2.0
"""The profiles' far plane (m). A tabletop capture sees its workspace within about a metre. With Nerfacto's far
plane (1000 scene units) the first steps explain every pixel by a far-away "sky" of huge sample intervals; the
depth ranking then pulls that density towards the cameras, and most seeds ended in a fog there (Tools,
cpu-fast, seeds 0-3: 4 of 4 collapsed; at 2 m none did)."""


INFERENCE_SAMPLES_PER_RAY: Tuple[int, int, int] = (32, 16, 16)
"""Samples per ray of the two proposal passes and of the field for the renders that serve a user (the grasping
stage's views, the viewer), against 96, 48 and 32 in training (both profiles). Measured on the demo's Mugs model,
six orbit views around the white mug against the meshes: median depth error 2.77 mm and 6.8 % of the pixels more
than 1 cm off with the trained counts, 2.80 mm and 7.0 % with these, 1.8x faster; (16, 8, 8): 3.01 mm and 8.4 %."""


@dataclass
class LerfTogoModelConfig(NerfactoModelConfig):
    _target: Type = field(default_factory=lambda: LerfTogoModel)
    implementation: Literal["tcnn", "torch"] = "torch"
    """Kept for nerfstudio compatibility; every hash grid is replaced by our pure-torch one regardless."""
    large_heads: bool = True
    """Widen the density, colour and transient MLPs to 128 (Nerfacto: 64), as the paper does."""
    schedule: StagedScheduleConfig = field(default_factory=StagedScheduleConfig)
    depth_ranking_mult: float = 0.2
    """Full weight of the depth-ranking loss (reached at the end of the schedule's ramp)."""
    depth_ranking_margin: float = 1e-4
    """Metres by which the farther pixel of a pair must render farther."""
    depth_ranking_min_mono_gap: float = 0.0
    """Ignore pairs whose monocular depths differ by less than this (in the prior's own units)."""
    use_metric_gradient_scaling: bool = True
    """Scale density/colour gradients by min(1, (d / d0)^2), d = distance to the camera."""
    gradient_scaling_distance: float = 0.15
    """d0 in metres: samples closer than this to a camera get damped gradients."""
    far_plane_m: Optional[float] = None
    """Metres from the camera beyond which rays are not sampled; None keeps Nerfacto's ``far_plane`` (scene
    units), which is what a ``config.yml`` written before this setting existed was trained with. Both
    ``lerftogo`` profiles set :data:`TABLETOP_FAR_PLANE_M`."""
    language: LanguageFieldConfig = field(default_factory=LanguageFieldConfig)
    """The language field, built when the datamanager supplies CLIP features (``clip_embed_dim``)."""
    clip_loss_mult: float = 0.1
    """Huber (delta 1.25) CLIP loss weight, as LERF."""
    dino_loss_mult: float = 1.0
    """MSE DINO loss weight."""
    query_scales_m: Tuple[float, ...] = DEFAULT_QUERY_SCALES_M
    """Physical scales (metres) searched for a query's relevancy."""
    query_samples_per_ray: int = 8
    """At query time the language heads run on each ray's this many highest-weight samples only (0 = all)."""
    scale_search_rays: int = DEFAULT_MAX_SEARCH_POINTS
    """A rendered relevancy searches every scale on an even subsample of this many rays (points, for a
    relevancy at 3D points), then renders the chosen scale on every ray."""
    scale_search_samples_per_ray: int = 2
    """A rendered relevancy's scale search reads each ray's this many heaviest samples (0 = all of
    ``query_samples_per_ray``); the chosen scale is rendered from all of them. The search (30 scales x
    ``scale_search_rays`` rays) made about three quarters of a 256x144 render's CLIP-head evaluations, and a
    ray's heaviest samples are where its relevancy peaks."""
    language_chunk: int = 1 << 13
    """Rays (or points) per batch through the language heads at inference."""
    language_samples_per_ray: int = 8
    """In training, the language field runs on each ray's this many highest-weight samples only (0 = all)."""
    language_tail_cache_mib: float = 1024.0
    """The language-only tail keeps each training pixel's samples once found, up to this many MiB (20 bytes a
    sample: 44 MiB for a 20-frame 160x90 capture, about 7 million pixels in 1 GiB); pixels beyond it are rendered
    under the frozen geometry at every visit (a rendered ray costs about 0.7 of a language step's, a cached one 0.3,
    on 2 cores)."""
    viewer_samples_per_ray: Optional[Tuple[int, ...]] = INFERENCE_SAMPLES_PER_RAY
    """Samples per ray of the viewer's renders (its frames and the query box); None: the trained counts. Eval
    images and ``ns-render`` keep the trained counts."""


class LerfTogoModel(NerfactoModel):
    config: LerfTogoModelConfig

    def populate_modules(self) -> None:
        keep_freed_memory()  # fewer page faults on the CPU; LERFTOGO_KEEP_FREED_MEMORY=0 turns it off
        cfg = self.config
        cfg.implementation = "torch"  # nerfstudio's torch grids are built, then replaced below
        if cfg.large_heads:
            cfg.hidden_dim = max(cfg.hidden_dim, LARGE_HEAD_WIDTH)
            cfg.hidden_dim_color = max(cfg.hidden_dim_color, LARGE_HEAD_WIDTH)
            cfg.hidden_dim_transient = max(cfg.hidden_dim_transient, LARGE_HEAD_WIDTH)
        with lazy_image_metrics():
            super().populate_modules()
        replace_hash_encodings(self)
        replace_scene_contractions(self)
        self.field.direction_encoding = PerRayDirectionEncoding(self.field.direction_encoding)  # no parameters: same checkpoint
        metadata = self.kwargs.get("metadata") or {}
        self.scene_units_per_metre = float(metadata.get(SCENE_UNITS_PER_METRE, 1.0))
        if cfg.far_plane_m is not None:
            if cfg.far_plane_m <= 0:
                raise ValueError(f"far_plane_m must be positive (got {cfg.far_plane_m})")
            self.collider.far_plane = cfg.far_plane_m * self.scene_units_per_metre
        self.step = 0
        self._train_pixels = int(metadata.get(TRAIN_PIXELS, 0))
        self._tail_cache: Optional[FrozenSampleCache] = None
        self.clip_embed_dim: Optional[int] = metadata.get(CLIP_EMBED_DIM)
        self.text_encoder: Optional[Callable[[List[str]], Tensor]] = metadata.get(CLIP_TEXT_ENCODER)
        self.language_field: Optional[LanguageField] = None
        if self.clip_embed_dim:
            self.language_field = LanguageField(cfg.language, int(self.clip_embed_dim), self.scene_box.aabb,
                                                spatial_distortion=self.field.spatial_distortion)
        self._query = _Query((), None)
        self._text_cache: Dict[str, Tensor] = {}
        self._text_lock = threading.Lock()
        self.chosen_scales: Dict[str, float] = {}
        self.last_render: Optional[Dict[str, float]] = None
        """Size and seconds of the latest camera render (the viewer's status line reads it)."""
        self.dino_pca = StableDinoPca()
        self._samplers: Dict[Tuple[int, ...], ProposalNetworkSampler] = {}
        self.viewer_query: Optional[ViewerQuery] = None
        if self.language_field is not None:  # the viewer collects ViewerElement attributes of the model
            self.viewer_query = ViewerQuery(self)
            self.query_box, self.query_button, self.query_status = self.viewer_query.elements
            self.viewer_control = self.viewer_query.control  # the viewer sets it up (used to interrupt a render)

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        groups = super().get_param_groups()
        if self.language_field is not None:
            groups["language"] = list(self.language_field.parameters())
        return groups

    # -- language queries -----------------------------------------------------------------
    def _encode(self, phrases: Sequence[str]) -> Tensor:
        """Text embeddings (N, D) on the model's device, each phrase encoded once per model."""
        if self.text_encoder is None:
            raise RuntimeError("no CLIP text encoder: the model was built without language features")
        with self._text_lock:
            todo = [p for p in dict.fromkeys(phrases) if p not in self._text_cache]
            if todo:
                for p, e in zip(todo, self.text_encoder(list(todo)).float().to(self.device)):
                    self._text_cache[p] = e
            if not phrases:
                return torch.zeros(0, int(self.clip_embed_dim or 0), device=self.device)
            return torch.stack([self._text_cache[p] for p in phrases])

    @property
    def positives(self) -> List[str]:
        return list(self._query.phrases)

    @property
    def _positive_embeds(self) -> Optional[Tensor]:
        return self._query.positives

    def set_positives(self, phrases: Sequence[str], part_of_object: bool = False) -> None:
        """Phrases whose relevancy camera renders produce (``relevancy_<i>``), against the canonical negatives.

        ``part_of_object`` (two phrases, ``object; part``): ``relevancy_1`` is the part on the object only.
        """
        phrases = tuple(phrases)
        if part_of_object and len(phrases) != 2:
            raise ValueError(f"a part conditioned on an object needs two phrases (object, part), got {len(phrases)}")
        embeds = self._encode(list(phrases)) if phrases else None
        if phrases:
            self._negatives()
        self._query = _Query(phrases, embeds, part_of_object)
        self.chosen_scales = {}

    def _negatives(self) -> Tensor:
        return self._encode(list(CANONICAL_NEGATIVES))

    @torch.no_grad()
    def language_at_points(self, points: Tensor, scale_m: float) -> Tuple[Tensor, Tensor]:
        """CLIP (N, D) at physical scale ``scale_m`` and DINO (N, 128) at scene-space points."""
        assert self.language_field is not None, "no language field"
        feats = self.language_field.grid_features(points.to(self.device).float())
        scale = torch.full((*feats.shape[:-1], 1), float(scale_m), device=feats.device)
        return self.language_field.clip(feats, scale), self.language_field.dino(feats)

    @torch.no_grad()
    def dino_at_points(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, "N 128"]:
        """DINO at scene-space points (the CLIP head is not run)."""
        assert self.language_field is not None, "no language field"
        lf = self.language_field
        pts = points.to(self.device).float()
        return torch.cat([lf.dino(lf.grid_features(c)) for c in pts.split(self.config.language_chunk)]) if len(pts) \
            else torch.zeros(0, lf.config.dino_dim, device=self.device)

    def _relevancy_fn(self, feats: Tensor, weights: Optional[Tensor], positives: Tensor) -> Callable[[float, Optional[Tensor]], Tensor]:
        """``(scale, index) -> relevancy`` of the rays (features (R, k, F) and weights (R, k, 1)) or points
        (features (N, F), ``weights`` None) ``index`` (all when None), in batches of ``language_chunk``: (n,) for one
        positive embedding (D,), (P, n) for several (P, D), which share each batch's CLIP head. The head's last
        layer is folded with the positives and negatives (:class:`ClipReadout`): only their cosines are formed."""
        lf = self.language_field
        assert lf is not None
        single = positives.dim() == 1
        pos = positives[None] if single else positives
        readout = lf.clip_readout(torch.cat([pos, self._negatives().to(pos.device)]))
        num_pos = len(pos)

        def at(scale: float, index: Optional[Tensor]) -> Tensor:
            f = feats if index is None else feats[index.to(feats.device)]
            w = None if weights is None else (weights if index is None else weights[index.to(weights.device)])
            out = []
            for i in range(0, f.shape[0], self.config.language_chunk):
                fc = f[i: i + self.config.language_chunk]
                cos = readout.cosines(lf.clip_hidden(fc, scale), None if w is None else w[i: i + self.config.language_chunk]).float()
                out.append(relevancy_from_cosines(cos[..., :num_pos].movedim(-1, 0), cos[..., num_pos:].unsqueeze(0)))
            rel = torch.cat(out, dim=1) if out else torch.zeros(len(pos), 0, device=feats.device)
            return rel[0] if single else rel

        return at

    @torch.no_grad()
    def point_relevancy(self, points: Tensor, phrase: str, mask: Optional[Tensor] = None,
                        scales: Optional[Sequence[float]] = None,
                        max_search_points: Optional[int] = -1) -> ScaleSearchResult:
        """Relevancy of ``phrase`` at 3D points, at the scale that activates most (within ``mask``, if given).

        Every scale is tried on an even subsample of ``max_search_points`` of the considered points (-1: the
        config's ``scale_search_rays``; None: all of them), the chosen one on every point.
        """
        assert self.language_field is not None, "no language field"
        lf = self.language_field
        pts = points.to(self.device).float().reshape(-1, 3)
        feats = torch.cat([lf.grid_features(c) for c in pts.split(self.config.language_chunk)]) if len(pts) \
            else torch.zeros(0, lf.grid_dim, device=self.device)
        limit = self.config.scale_search_rays if max_search_points == -1 else max_search_points
        return subsampled_scale_search(self._relevancy_fn(feats, None, self._encode([phrase])[0]), len(pts),
                                       list(scales or self.config.query_scales_m),
                                       mask=None if mask is None else mask.reshape(-1).to(feats.device), max_search_points=limit)

    @torch.no_grad()
    def point_relevancy_per_scale(self, points: Tensor, phrases: Sequence[str], scales: Sequence[float]) -> Tensor:
        """Relevancy (P, N, S) of each of ``phrases`` at 3D points and every one of ``scales``: one pass over the
        grid and one CLIP head evaluation per scale, shared by the phrases."""
        assert self.language_field is not None, "no language field"
        lf = self.language_field
        pts = points.to(self.device).float().reshape(-1, 3)
        out = torch.zeros(len(phrases), len(pts), len(scales), device=self.device)
        if len(pts) == 0 or not len(phrases) or not len(scales):
            return out
        feats = torch.cat([lf.grid_features(c) for c in pts.split(self.config.language_chunk)])
        at = self._relevancy_fn(feats, None, self._encode(list(phrases)))
        return torch.stack([at(float(scale), None) for scale in scales], dim=-1)

    def language_active(self) -> bool:
        return self.language_field is not None and (not self.training or self.config.schedule.language_active(self.step))

    def geometry_frozen(self) -> bool:
        """Training in the language-only tail: past ``schedule.geometry_steps`` with the language field on (a model
        without one, or before its language starts, keeps training geometry)."""
        return self.training and self.config.schedule.geometry_frozen(self.step) and self.language_active()

    @property
    def tail_rays_rendered(self) -> int:
        """Rays whose frozen samples the language-only tail has rendered so far (a pixel found in its cache is not
        counted): what the logs, the benchmarks and the tests read of the cache."""
        return 0 if self._tail_cache is None else int(self._tail_cache.rendered)

    def _heaviest_samples(self, ray_samples, weights: Tensor) -> Samples:
        """Each ray's ``language_samples_per_ray`` heaviest samples (weights kept to the ray's total), detached:
        what the language field trains on, in a tail step or not."""
        positions = ray_samples.frustums.get_positions().detach()
        dist = ((ray_samples.frustums.starts + ray_samples.frustums.ends) / 2).detach()
        return top_weight_samples(self.config.language_samples_per_ray, weights.detach(), positions, dist, keep_total=True)

    def _frozen_samples(self, ray_bundle: RayBundle) -> Samples:
        """The rays' heaviest samples under the frozen geometry (proposal sampler and density only)."""
        with torch.no_grad():
            ray_samples, _, _ = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
            density, _ = self.field.get_density(ray_samples)
            return self._heaviest_samples(ray_samples, ray_samples.get_weights(density))

    def _language_tail_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor]:
        """A tail step: the language field on each language ray's frozen samples, cached by training pixel."""
        meta = ray_bundle.metadata or {}
        if LANGUAGE_RAY in meta:  # the datamanager supervises a subset of the batch's rays
            ray_bundle = ray_bundle[meta[LANGUAGE_RAY][..., 0].nonzero()[:, 0]]
            meta = ray_bundle.metadata or {}
        if PIXEL_ID in meta and self._train_pixels:
            if self._tail_cache is None:
                k = min(self.config.language_samples_per_ray or self.config.num_nerf_samples_per_ray,
                        self.config.num_nerf_samples_per_ray)
                self._tail_cache = FrozenSampleCache(self._train_pixels, k, int(self.config.language_tail_cache_mib * 2**20))
            samples = self._tail_cache.lookup(meta[PIXEL_ID][..., 0], lambda rows: self._frozen_samples(ray_bundle[rows]))
        else:  # rays without a training pixel to key on: the frozen geometry rendered again
            samples = self._frozen_samples(ray_bundle)
        return self._render_training_language(*samples, meta.get("clip_crop_angle"))

    def _render_training_language(self, weights: Tensor, positions: Tensor, dist: Tensor, angle: Optional[Tensor]) -> Dict[str, Tensor]:
        """DINO, and CLIP at each ray's supervising crop scale, rendered from the given samples."""
        lf = self.language_field
        assert lf is not None
        feats = lf.grid_features(positions)
        outputs = {"dino": lf.render_dino(weights, feats)}
        if angle is not None:
            scale_m = angle[..., None, :] * dist / self.scene_units_per_metre
            outputs["clip"] = lf.render_clip(weights, feats, scale_m)
        return outputs

    def _language_outputs(self, ray_bundle: RayBundle, ray_samples, weights: Tensor) -> Dict[str, Tensor]:
        """Training: the language field rendered for every ray (CLIP at the supervising crop's scale, DINO)."""
        meta = ray_bundle.metadata or {}
        if self.training:
            angle = meta.get("clip_crop_angle")
            if LANGUAGE_RAY in meta:  # the datamanager supervises a subset of the batch's rays
                rows = meta[LANGUAGE_RAY][..., 0].nonzero()[:, 0]
                ray_samples, weights = ray_samples[rows], weights[rows]
                angle = None if angle is None else angle[rows]
            return self._render_training_language(*self._heaviest_samples(ray_samples, weights), angle)
        raise RuntimeError("inference renders language through render_camera, not per ray batch")

    def _language_samples(self, ray_samples, weights: Tensor) -> Dict[str, Tensor]:
        """Inference: each ray's ``query_samples_per_ray`` heaviest samples (positions, weights), for the
        language pass that runs after the geometry of the whole view is known."""
        weights = weights.detach()
        positions = ray_samples.frustums.get_positions().detach()
        k = self.config.query_samples_per_ray
        if k and k < weights.shape[-2]:
            top = torch.topk(weights[..., 0], k, dim=-1).indices
            weights = torch.gather(weights, -2, top[..., None])
            positions = torch.gather(positions, -2, top[..., None].expand(*top.shape, 3))
        return {_SAMPLE_POSITIONS: positions, _SAMPLE_WEIGHTS: weights}

    # -- camera renders -------------------------------------------------------------------
    def viewer_attached(self) -> bool:
        """True once ``ns-viewer`` (or ``ns-train --vis viewer``) has installed the query box."""
        return self.viewer_query is not None and self.viewer_query.installed

    def default_language_request(self) -> RenderRequest:
        """What a nerfstudio camera render (viewer, ``ns-render``, eval images) adds: the current query's
        relevancy, and the DINO colours while a viewer shows them; geometry only otherwise."""
        q = self._query
        viewer = self.viewer_attached()
        return RenderRequest(dino_pca=self.language_field is not None and viewer, phrases=q.phrases,
                             part_of_object=q.part_of_object,
                             samples_per_ray=self.config.viewer_samples_per_ray if viewer else None)

    @torch.no_grad()
    def get_outputs_for_camera_ray_bundle(self, camera_ray_bundle: RayBundle) -> Dict[str, Tensor]:
        request = self.default_language_request()
        viewer = self.viewer_query if self.viewer_attached() and request.phrases else None
        if viewer is not None:
            viewer.render_started(*camera_ray_bundle.origins.shape[:2])
        outputs = self.render_camera(camera_ray_bundle, request)
        if viewer is not None:
            viewer.render_finished(self.last_render or {})
        return outputs

    def sampler_for(self, samples_per_ray: Optional[Tuple[int, ...]]) -> ProposalNetworkSampler:
        """The proposal sampler with these per-pass counts (the trained one for None or its own counts). It shares
        the trained sampler's parts and annealing; a separate object, so that renders in other threads (the viewer)
        keep their counts."""
        own = self.proposal_sampler
        counts = None if samples_per_ray is None else tuple(int(c) for c in samples_per_ray)
        if counts is None or counts == (*own.num_proposal_samples_per_ray, own.num_nerf_samples_per_ray):
            return own
        if len(counts) != own.num_proposal_network_iterations + 1 or min(counts) < 1:
            raise ValueError(f"samples_per_ray needs {own.num_proposal_network_iterations + 1} positive counts "
                             f"(one per proposal pass, then the field's), got {samples_per_ray}")
        sampler = self._samplers.get(counts)
        if sampler is None:
            sampler = ProposalNetworkSampler(num_proposal_samples_per_ray=counts[:-1], num_nerf_samples_per_ray=counts[-1],
                                             num_proposal_network_iterations=own.num_proposal_network_iterations,
                                             update_sched=own.update_sched, initial_sampler=own.initial_sampler,
                                             pdf_sampler=own.pdf_sampler)
            self._samplers[counts] = sampler
        sampler._anneal, sampler._step = own._anneal, own._step
        sampler.train(own.training)
        return sampler

    @torch.no_grad()
    def render_camera(self, camera_ray_bundle: RayBundle, request: RenderRequest = RenderRequest()) -> Dict[str, Tensor]:
        """Render an (H, W) ray bundle: geometry for every ray, then the language ``request`` asks for.

        Returns (H, W, C) tensors: ``rgb``, ``depth``, ``accumulation`` (and ``normals`` when predicted), plus
        ``dino``, ``dino_pca``, ``relevancy_<i>``, ``relevancy_scales_<i>`` as requested (zeros on rays without
        language). Relevancy is of ``request.phrases`` (encoded on first use), independent of ``set_positives``.
        """
        t0 = time.perf_counter()
        h, w = camera_ray_bundle.origins.shape[:2]
        n = h * w
        input_device = camera_ray_bundle.directions.device
        language = request.wants_language and self.language_field is not None
        lists: Dict[str, List[Tensor]] = defaultdict(list)
        sampler = self.sampler_for(request.samples_per_ray)
        for start in range(0, n, self.config.eval_num_rays_per_chunk):
            bundle = camera_ray_bundle.get_row_major_sliced_ray_bundle(start, start + self.config.eval_num_rays_per_chunk)
            bundle = bundle.to(self.device)
            if self.collider is not None:
                bundle = self.collider(bundle)
            for key, value in self.get_outputs(bundle, language_samples=language, depth_spread=request.depth_spread,
                                               sampler=sampler).items():
                if isinstance(value, Tensor):
                    lists[key].append(value if key.startswith("_") else value.to(input_device))
        flat = {key: torch.cat(values) for key, values in lists.items()}
        positions, weights = flat.pop(_SAMPLE_POSITIONS, None), flat.pop(_SAMPLE_WEIGHTS, None)
        outputs = {key: value.view(h, w, -1) for key, value in flat.items()}
        t_geometry = time.perf_counter() - t0
        if language and positions is not None:
            hit = flat["accumulation"][:, 0] > request.min_accumulation
            if request.ray_mask is not None:
                hit &= request.ray_mask.reshape(-1).to(hit.device)
            rays = torch.nonzero(hit).reshape(-1)
            surface = origin = None
            if request.part_of_object:
                origins = camera_ray_bundle.origins.reshape(-1, 3).to(flat["depth"].device)
                surface = (origins + camera_ray_bundle.directions.reshape(-1, 3).to(origins.device) * flat["depth"]).view(h, w, 3)
                origin = origins[0]
            for key, value in self._render_language(positions[rays.to(positions.device)], weights[rays.to(weights.device)],
                                                    rays, (h, w), request, surface=surface, origin=origin).items():
                outputs[key] = value.to(input_device)
        self.last_render = {"height": float(h), "width": float(w), "seconds": time.perf_counter() - t0,
                            "geometry_seconds": t_geometry}
        return outputs

    def _render_language(self, positions: Float[Tensor, "R k 3"], weights: Float[Tensor, "R k 1"], rays: Tensor,
                         size: Tuple[int, int], request: RenderRequest, surface: Optional[Tensor] = None,
                         origin: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """Language outputs of the rays ``rays`` (flat indices into the (H, W) view), as (H, W, C) images.
        ``surface`` (H, W, 3) and the camera ``origin`` keep a conditioning object region on one surface."""
        lf = self.language_field
        assert lf is not None
        h, w = size
        n = h * w
        rays = rays.to(self.device)

        def image(values: Tensor) -> Tensor:
            full = torch.zeros(n, *values.shape[1:], dtype=values.dtype, device=values.device)
            full[rays.to(values.device)] = values
            return full.view(h, w, -1)

        chunk = self.config.language_chunk
        feats = torch.cat([lf.grid_features(p) for p in positions.split(chunk)]) if len(positions) else \
            torch.zeros(0, *positions.shape[1:-1], lf.grid_dim, device=self.device)
        out: Dict[str, Tensor] = {}
        if request.dino or request.dino_pca:
            dino = torch.cat([lf.render_dino(wc, fc) for fc, wc in zip(feats.split(chunk), weights.split(chunk))]) \
                if len(feats) else torch.zeros(0, lf.config.dino_dim, device=self.device)
            dino_image = image(dino)
            if request.dino:
                out["dino"] = dino_image
            if request.dino_pca:
                out["dino_pca"] = self.dino_pca(dino_image) if len(dino) else torch.zeros(h, w, 3, device=self.device)
        scales = list(self.config.query_scales_m)
        if not request.phrases or len(rays) == 0:  # nothing hit (e.g. an early model): the same keys, all zeros
            for i, _ in enumerate(request.phrases):
                out[f"relevancy_{i}"] = torch.zeros(h, w, 1, device=self.device)
                if request.per_scale:
                    out[f"relevancy_scales_{i}"] = torch.zeros(h, w, len(scales), device=self.device)
            return out
        embeds = self._encode(list(request.phrases))
        m = self.config.scale_search_samples_per_ray
        search_feats = search_weights = None
        if m and m < weights.shape[-2]:
            top = torch.topk(weights[..., 0], m, dim=-1).indices[..., None]
            search_feats = torch.gather(feats, -2, top.expand(*top.shape[:-1], feats.shape[-1]))
            search_weights = torch.gather(weights, -2, top)

        def search_fn(embed: Tensor, index: Optional[Tensor] = None):
            if search_feats is None:
                return None
            if index is None:
                return self._relevancy_fn(search_feats, search_weights, embed)
            return self._relevancy_fn(search_feats[index], search_weights[index], embed)

        object_region: Optional[Tensor] = None
        for i, phrase in enumerate(request.phrases):
            rel_fn = self._relevancy_fn(feats, weights, embeds[i])
            conditioned = request.part_of_object and i == 1 and object_region is not None
            if conditioned and not bool(object_region.any()):  # the object is not in this view: no part on it
                out[f"relevancy_{i}"] = torch.zeros(h, w, 1, device=self.device)
                continue
            if conditioned:
                # The part is shown on the object's pixels only, so its heads run on those rays alone: the same
                # search (the same thinning of the same rays) and the same values there, for a fraction of the cost.
                inside = torch.nonzero(object_region).reshape(-1).to(feats.device)
                result = subsampled_scale_search(self._relevancy_fn(feats[inside], weights[inside], embeds[i]), len(inside),
                                                 scales, max_search_points=self.config.scale_search_rays,
                                                 search_relevancy_at_scale=search_fn(embeds[i], inside))
                rel = torch.zeros(len(rays), dtype=result.relevancy.dtype, device=result.relevancy.device)
                rel[inside.to(rel.device)] = result.relevancy
            else:
                result = subsampled_scale_search(rel_fn, len(rays), scales, max_search_points=self.config.scale_search_rays,
                                                 search_relevancy_at_scale=search_fn(embeds[i]))
                rel = result.relevancy
            self.chosen_scales[phrase] = result.scale
            out[f"relevancy_{i}"] = image(rel[:, None])
            if request.per_scale:
                out[f"relevancy_scales_{i}"] = image(torch.stack([rel_fn(float(s), None) for s in scales], dim=-1))
            if request.part_of_object and i == 0:
                hit = image(torch.ones(len(rays), 1, dtype=torch.bool, device=self.device))[..., 0]
                region = object_region_in_view(out["relevancy_0"][..., 0], hit, points=surface, origin=origin)
                object_region = region.reshape(-1)[rays.to(region.device)]
        return out

    # -- schedule -------------------------------------------------------------------------
    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(training_callback_attributes)

        def track_step(step: int) -> None:
            self.step = step

        callbacks.append(TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], track_step, update_every_num_iters=1))
        return callbacks

    def depth_ranking_weight(self, step: int) -> float:
        return self.config.depth_ranking_mult * self.config.schedule.depth_weight(step)

    # -- forward --------------------------------------------------------------------------
    def get_outputs(self, ray_bundle: RayBundle, language_samples: bool = False, depth_spread: bool = False,
                    sampler: Optional[ProposalNetworkSampler] = None) -> Dict[str, Tensor]:
        """Nerfacto's outputs (+ the language field while training). In eval mode only rgb, depth and
        accumulation; ``language_samples`` adds each ray's heaviest samples for :meth:`render_camera`,
        ``depth_spread`` the interquartile range of its weight distribution; ``sampler`` replaces the trained
        proposal sampler (:meth:`sampler_for`)."""
        if self.training:
            if self.geometry_frozen():
                with torch.no_grad():
                    self.camera_optimizer.apply_to_raybundle(ray_bundle)
                return self._language_tail_outputs(ray_bundle)
            self.camera_optimizer.apply_to_raybundle(ray_bundle)
        sampler = sampler if sampler is not None else self.proposal_sampler
        ray_samples, weights_list, ray_samples_list = sampler(ray_bundle, density_fns=self.density_fns)
        per_ray = self.field.direction_encoding
        per_ray.samples_per_ray = 0 if self.training else int(ray_samples.shape[-1])  # inference: one encoding per ray
        try:
            field_outputs = self.field.forward(ray_samples, compute_normals=self.config.predict_normals)
        finally:
            per_ray.samples_per_ray = 0
        if self.config.use_metric_gradient_scaling:
            d0 = self.config.gradient_scaling_distance * self.scene_units_per_metre
            field_outputs = scale_gradients_by_distance(field_outputs, ray_samples, d0)
        elif self.config.use_gradient_scaling:
            from nerfstudio.model_components.losses import scale_gradients_by_distance_squared

            field_outputs = scale_gradients_by_distance_squared(field_outputs, ray_samples)
        weights = ray_samples.get_weights(field_outputs[FieldHeadNames.DENSITY])
        weights_list.append(weights)
        ray_samples_list.append(ray_samples)

        outputs: Dict[str, Tensor] = {
            "rgb": self.renderer_rgb(rgb=field_outputs[FieldHeadNames.RGB], weights=weights),
            "accumulation": self.renderer_accumulation(weights=weights),
        }
        if self.training:  # the depth-ranking loss's depth; not an inference output
            outputs["expected_depth"] = self.renderer_expected_depth(weights=weights, ray_samples=ray_samples)
        with torch.no_grad():
            outputs["depth"] = self.renderer_depth(weights=weights, ray_samples=ray_samples)
        if self.config.predict_normals:
            from nerfstudio.model_components.losses import orientation_loss, pred_normal_loss

            normals = self.renderer_normals(normals=field_outputs[FieldHeadNames.NORMALS], weights=weights)
            pred_normals = self.renderer_normals(field_outputs[FieldHeadNames.PRED_NORMALS], weights=weights)
            outputs["normals"] = self.normals_shader(normals)
            outputs["pred_normals"] = self.normals_shader(pred_normals)
            if self.training:
                outputs["rendered_orientation_loss"] = orientation_loss(
                    weights.detach(), field_outputs[FieldHeadNames.NORMALS], ray_bundle.directions
                )
                outputs["rendered_pred_normal_loss"] = pred_normal_loss(
                    weights.detach(), field_outputs[FieldHeadNames.NORMALS].detach(), field_outputs[FieldHeadNames.PRED_NORMALS]
                )
        if self.training:
            outputs["weights_list"] = weights_list  # type: ignore[assignment]
            outputs["ray_samples_list"] = ray_samples_list  # type: ignore[assignment]
            if ray_bundle.metadata is not None and "directions_norm" in ray_bundle.metadata:
                outputs["directions_norm"] = ray_bundle.metadata["directions_norm"]
        if self.training:
            if self.language_active():
                outputs.update(self._language_outputs(ray_bundle, ray_samples, weights))
            for i in range(self.config.num_proposal_iterations):
                outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
        else:
            if language_samples:
                outputs.update(self._language_samples(ray_samples, weights))
            if depth_spread:
                outputs["depth_spread"] = weight_quantile_spread(weights, ray_samples)
        return outputs

    # -- losses ---------------------------------------------------------------------------
    def _ranking_loss(self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]) -> Tensor:
        depth = outputs["expected_depth"][..., 0]
        if "directions_norm" in outputs:
            depth = depth / outputs["directions_norm"][..., 0]  # distance along the ray -> z-depth, like the prior
        mono = batch["mono_depth"].to(depth.device)[..., 0]
        pairs = batch["depth_ranking_pairs"].to(depth.device)
        return depth_ranking_loss(depth, mono, pairs, margin=self.config.depth_ranking_margin * self.scene_units_per_metre,
                                  min_mono_gap=self.config.depth_ranking_min_mono_gap)

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        frozen = self.geometry_frozen()
        loss_dict = {} if frozen else super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and not frozen and "mono_depth" in batch and "depth_ranking_pairs" in batch:
            weight = self.depth_ranking_weight(self.step)
            if weight > 0:
                loss_dict["depth_ranking_loss"] = weight * self._ranking_loss(outputs, batch)
        if self.training and "clip" in outputs and "clip" in batch:
            target = batch["clip"].to(outputs["clip"].device)
            huber = torch.nn.functional.huber_loss(outputs["clip"], target, delta=1.25, reduction="none")
            loss_dict["clip_loss"] = self.config.clip_loss_mult * huber.sum(dim=-1).mean()
        if self.training and "dino" in outputs and "dino" in batch:
            target = batch["dino"].to(outputs["dino"].device)
            loss_dict["dino_loss"] = self.config.dino_loss_mult * torch.nn.functional.mse_loss(outputs["dino"], target)
        return loss_dict

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        if self.geometry_frozen():  # a tail step renders no colour
            return {"language_tail_rendered_rays": torch.tensor(float(self.tail_rays_rendered))}
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training:
            metrics["depth_ranking_weight"] = torch.tensor(self.depth_ranking_weight(self.step))
        return metrics
