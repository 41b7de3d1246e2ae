"""The ``lerftogo`` model: Nerfacto with our hash encoding, depth-ranking regularization on a staged
schedule, and metric near-camera gradient scaling (paper: Appendix A, "NeRF Regularization").

What differs from Nerfacto, and why:

* every hash grid (the field's and the proposal networks') is :class:`lerftogo_method.hash_encoding.HashEncoding`,
  a pure-torch grid with a sparse-friendly backward, so no tiny-cuda-nn is needed and the CPU is usable;
* optional wider density/colour/transient heads (``large_heads``), which the paper found converge faster
  and cope better with specularities and robot shadows;
* the SparseNeRF local depth-ranking loss against a monocular depth prior, off while poses settle and
  then ramped in (:class:`lerftogo_method.schedule.StagedScheduleConfig`);
* gradient scaling by squared camera distance with a *metric* reference distance;
* LPIPS is never downloaded (:mod:`lerftogo_method.lazy_lpips`);
* with a language field, a viewer query box (``object; part``) and a stable ``dino_pca`` colour output
  (:mod:`lerftogo_method.viewer_query`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Literal, Optional, Sequence, Tuple, Type

import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.field_components.encodings import HashEncoding as NerfstudioHashEncoding
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from torch import Tensor, nn

from lerftogo_method.dataparser import SCENE_UNITS_PER_METRE
from lerftogo_method.depth_ranking import depth_ranking_loss
from lerftogo_method.language_field import (LanguageField, LanguageFieldConfig, render_clip, render_features,
                                            top_weight_samples)
from lerftogo_method.relevancy import CANONICAL_NEGATIVES, ScaleSearchResult, relevancy, scale_search
from lerftogo_method.gradient_scaling import scale_gradients_by_distance
from lerftogo_method.hash_encoding import HashEncoding
from lerftogo_method.lazy_lpips import lpips_without_download
from lerftogo_method.schedule import StagedScheduleConfig
from lerftogo_method.viewer_query import StableDinoPca, ViewerQuery

LARGE_HEAD_WIDTH = 128
CLIP_EMBED_DIM = "clip_embed_dim"  # metadata keys written by LerfTogoDataManager
CLIP_TEXT_ENCODER = "clip_text_encoder"
LANGUAGE_RAY = "language_ray"
"""Ray-bundle metadata (``[*rays, 1]``, bool): the rays whose batch carries language targets (all when absent)."""
DEFAULT_QUERY_SCALES_M: Tuple[float, ...] = tuple(round(0.01 + i * 0.01, 3) for i in range(30))
"""LERF-style scale search grid: 1 cm to 30 cm."""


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
    language: LanguageFieldConfig = field(default_factory=LanguageFieldConfig)
    """The language field, built when the datamanager supplies CLIP features (``clip_embed_dim``)."""
    clip_loss_mult: float = 0.1
    """Huber (delta 1.25) CLIP loss weight, as LERF."""
    dino_loss_mult: float = 1.0
    """MSE DINO loss weight."""
    query_scales_m: Tuple[float, ...] = DEFAULT_QUERY_SCALES_M
    """Physical scales (metres) searched for a query's relevancy."""
    query_samples_per_ray: int = 8
    """At query time the CLIP head runs on each ray's this many highest-weight samples only (0 = all)."""
    language_samples_per_ray: int = 8
    """In training, the language field runs on each ray's this many highest-weight samples only (0 = all)."""


class LerfTogoModel(NerfactoModel):
    config: LerfTogoModelConfig

    def populate_modules(self) -> None:
        cfg = self.config
        cfg.implementation = "torch"  # nerfstudio's torch grids are built, then replaced below
        if cfg.large_heads:
            cfg.hidden_dim = max(cfg.hidden_dim, LARGE_HEAD_WIDTH)
            cfg.hidden_dim_color = max(cfg.hidden_dim_color, LARGE_HEAD_WIDTH)
            cfg.hidden_dim_transient = max(cfg.hidden_dim_transient, LARGE_HEAD_WIDTH)
        with lpips_without_download():
            super().populate_modules()
        replace_hash_encodings(self)
        metadata = self.kwargs.get("metadata") or {}
        self.scene_units_per_metre = float(metadata.get(SCENE_UNITS_PER_METRE, 1.0))
        self.step = 0
        self.clip_embed_dim: Optional[int] = metadata.get(CLIP_EMBED_DIM)
        self.text_encoder: Optional[Callable[[List[str]], Tensor]] = metadata.get(CLIP_TEXT_ENCODER)
        self.language_field: Optional[LanguageField] = None
        if self.clip_embed_dim:
            self.language_field = LanguageField(cfg.language, int(self.clip_embed_dim), self.scene_box.aabb,
                                                spatial_distortion=self.field.spatial_distortion)
        self.positives: List[str] = []
        self._positive_embeds: Optional[Tensor] = None
        self._negative_embeds: Optional[Tensor] = None
        self.chosen_scales: Dict[str, float] = {}
        self.dino_pca = StableDinoPca()
        self.viewer_query: Optional[ViewerQuery] = None
        if self.language_field is not None:  # the viewer collects ViewerElement attributes of the model
            self.viewer_query = ViewerQuery(self)
            self.query_box, self.query_button, self.query_status = self.viewer_query.elements

    def get_param_groups(self) -> Dict[str, List[nn.Parameter]]:
        groups = super().get_param_groups()
        if self.language_field is not None:
            groups["language"] = list(self.language_field.parameters())
        return groups

    # -- language queries -----------------------------------------------------------------
    def _encode(self, phrases: List[str]) -> Tensor:
        if self.text_encoder is None:
            raise RuntimeError("no CLIP text encoder: the model was built without language features")
        return self.text_encoder(list(phrases)).float().to(self.device)

    def set_positives(self, phrases: Sequence[str]) -> None:
        """Phrases whose relevancy eval / viewer renders produce (``relevancy_<i>``), against the canonical negatives."""
        self.positives = list(phrases)
        self.chosen_scales = {}
        if not self.positives:
            self._positive_embeds = None
            return
        emb = self._encode(self.positives + list(CANONICAL_NEGATIVES))
        self._positive_embeds, self._negative_embeds = emb[: len(self.positives)], emb[len(self.positives):]

    def _negatives(self) -> Tensor:
        if self._negative_embeds is None:
            self._negative_embeds = self._encode(list(CANONICAL_NEGATIVES))
        return self._negative_embeds

    @torch.no_grad()
    def language_at_points(self, points: Tensor, scale_m: float) -> Tuple[Tensor, Tensor]:
        """CLIP (N, D) at physical scale ``scale_m`` and DINO (N, 128) at scene-space points."""
        assert self.language_field is not None, "no language field"
        feats = self.language_field.grid_features(points.to(self.device).float())
        scale = torch.full((*feats.shape[:-1], 1), float(scale_m), device=feats.device)
        return self.language_field.clip(feats, scale), self.language_field.dino(feats)

    @torch.no_grad()
    def point_relevancy(self, points: Tensor, phrase: str, mask: Optional[Tensor] = None,
                        scales: Optional[Sequence[float]] = None) -> ScaleSearchResult:
        """Relevancy of ``phrase`` at 3D points, at the scale that activates most (within ``mask``, if given)."""
        assert self.language_field is not None, "no language field"
        feats = self.language_field.grid_features(points.to(self.device).float())
        positive = self._encode([phrase])[0]

        def embed(s: float) -> Tensor:
            return self.language_field.clip(feats, torch.full((*feats.shape[:-1], 1), s, device=feats.device))

        return scale_search(embed, positive, self._negatives(), list(scales or self.config.query_scales_m),
                            mask=None if mask is None else mask.to(feats.device))

    def language_active(self) -> bool:
        return self.language_field is not None and (not self.training or self.config.schedule.language_active(self.step))

    def _language_outputs(self, ray_bundle: RayBundle, ray_samples, weights: Tensor) -> Dict[str, Tensor]:
        lf = self.language_field
        assert lf is not None
        weights = weights.detach()
        positions = ray_samples.frustums.get_positions().detach()
        outputs: Dict[str, Tensor] = {}
        meta = ray_bundle.metadata or {}
        if self.training:
            dist = ((ray_samples.frustums.starts + ray_samples.frustums.ends) / 2).detach()
            angle = meta.get("clip_crop_angle")
            if LANGUAGE_RAY in meta:  # the datamanager supervises a subset of the batch's rays
                rows = meta[LANGUAGE_RAY][..., 0].nonzero()[:, 0]
                weights, positions, dist = weights[rows], positions[rows], dist[rows]
                angle = None if angle is None else angle[rows]
            weights, positions, dist = top_weight_samples(self.config.language_samples_per_ray, weights, positions, dist,
                                                          keep_total=True)
            feats = lf.grid_features(positions)
            outputs["dino"] = render_features(weights, lf.dino(feats))
            if angle is not None:
                scale_m = angle[..., None, :] * dist / self.scene_units_per_metre
                outputs["clip"] = render_clip(weights, lf.clip(feats, scale_m))
            return outputs
        k = self.config.query_samples_per_ray
        if k and k < weights.shape[-2]:  # queries: only the samples that carry the rendering
            top = torch.topk(weights[..., 0], k, dim=-1).indices
            weights = torch.gather(weights, -2, top[..., None])
            positions = torch.gather(positions, -2, top[..., None].expand(*top.shape, 3))
        feats = lf.grid_features(positions)
        outputs["dino"] = render_features(weights, lf.dino(feats))
        if self._positive_embeds is not None:
            scales = list(self.config.query_scales_m)
            rendered = torch.stack([render_clip(weights, lf.clip(feats, torch.full((*feats.shape[:-1], 1), s, device=feats.device)))
                                    for s in scales], dim=-2)  # (R, n_scales, D)
            for i, positive in enumerate(self._positive_embeds):
                outputs[f"relevancy_scales_{i}"] = relevancy(rendered, positive, self._negative_embeds)
        return outputs

    @torch.no_grad()
    def get_outputs_for_camera_ray_bundle(self, camera_ray_bundle: RayBundle) -> Dict[str, Tensor]:
        outputs = super().get_outputs_for_camera_ray_bundle(camera_ray_bundle)
        for i, phrase in enumerate(self.positives):
            key = f"relevancy_scales_{i}"
            if key not in outputs:
                continue
            per_scale = outputs[key]  # (H, W, n_scales)
            best = int(per_scale.reshape(-1, per_scale.shape[-1]).max(dim=0).values.argmax())
            outputs[f"relevancy_{i}"] = per_scale[..., best: best + 1]
            self.chosen_scales[phrase] = float(self.config.query_scales_m[best])
        if "dino" in outputs:
            outputs["dino_pca"] = self.dino_pca(outputs["dino"])
        return outputs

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
    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor]:
        if self.training:
            self.camera_optimizer.apply_to_raybundle(ray_bundle)
        ray_samples, weights_list, ray_samples_list = self.proposal_sampler(ray_bundle, density_fns=self.density_fns)
        field_outputs = self.field.forward(ray_samples, compute_normals=self.config.predict_normals)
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
            "expected_depth": self.renderer_expected_depth(weights=weights, ray_samples=ray_samples),
        }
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
        if self.language_active():
            outputs.update(self._language_outputs(ray_bundle, ray_samples, weights))
        for i in range(self.config.num_proposal_iterations):
            outputs[f"prop_depth_{i}"] = self.renderer_depth(weights=weights_list[i], ray_samples=ray_samples_list[i])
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
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and "mono_depth" in batch and "depth_ranking_pairs" in batch:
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
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training:
            metrics["depth_ranking_weight"] = torch.tensor(self.depth_ranking_weight(self.step))
        return metrics
