"""Per-dataset feature extraction for training: CLIP pyramids and PCA-128 DINO maps, cached on disk.

Everything goes through :class:`~lerftogo_method.feature_cache.FeatureCache` beside the dataset
(``<data>/.lerftogo_cache``), keyed by frame content (oracles add their ground truth), extractor name
and identity. A fully cached dataset loads no model. Entries that are truncated or foreign (the
cache's own check) or that no longer fit (wrong level count, grid, width or non-finite values: a
stale entry from other settings) are recomputed and overwritten. The PCA projection is cached too,
keyed by the *set* of the dataset's DINO frame keys, the DINO identity and the PCA settings, so the
same capture reuses it and any changed image refits it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from jaxtyping import Float
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from torch import Tensor

from lerftogo_method.feature_cache import CACHE_DIR_NAME, FeatureCache
from lerftogo_method.features.base import ClipExtractor, DinoExtractor, ExtractorConfig, FrameContext, load_rgb
from lerftogo_method.features.pca import PCAProjection, fit_pca
from lerftogo_method.features.pyramid import PackedPyramids, PyramidGeometry
from lerftogo_method.features.registry import CLIP_EXTRACTORS, DINO_EXTRACTORS, split_options


@dataclass
class FeatureExtractionOptions:
    clip: Dict[str, Any] = field(default_factory=dict)
    """Options of the CLIP extractor (its config fields, e.g. ``pyramid``, ``batch_size``)."""
    dino: Dict[str, Any] = field(default_factory=dict)
    """Options of the DINO extractor."""
    pca_dims: int = 128
    """DINO is compressed to this many PCA dimensions (the paper: 128), not normalised."""
    pca_max_samples: int = 100_000
    """Feature vectors (over all images) the PCA is fitted on."""
    pca_seed: int = 0
    progress: bool = True


@dataclass
class DatasetFeatures:
    """What training consumes, on the CPU (move with :meth:`pack_clip` / ``.to``)."""

    clip_name: Optional[str]
    clip_identity: Optional[dict]
    embed_dim: int
    geometries: List[PyramidGeometry]
    clip_pyramids: List[List[Tensor]]
    """Per image, per level: (R_l, C_l, D) float16 unit embeddings."""
    dino_name: Optional[str]
    dino: List[Tensor]
    """Per image: (h, w, pca_dims) float32 PCA projections of DINO on its patch grid (unnormalised)."""
    dino_pca: Optional[PCAProjection]
    stats: Dict[str, Dict[str, int]]
    """Per stage (clip, dino, pca): cache hits, misses, rebuilt entries and computed items."""

    @property
    def geometry(self) -> PyramidGeometry:
        """The pyramid geometry shared by all images (nerfstudio datasets have one image size)."""
        if not self.geometries:
            raise ValueError("no CLIP pyramids were extracted")
        first = self.geometries[0]
        if any((g.height, g.width) != (first.height, first.width) for g in self.geometries):
            raise ValueError("images have different sizes; use geometries[i] per image")
        return first

    def dino_stack(self, device: Optional[Union[str, torch.device]] = None) -> Float[Tensor, "B h w K"]:
        """All DINO maps in one tensor (for :func:`sample_patch_grid` with image indices)."""
        return torch.stack(self.dino).to(device) if device is not None else torch.stack(self.dino)

    def pack_clip(self, device: Optional[Union[str, torch.device]] = None) -> PackedPyramids:
        """All pyramids in one lookup table (for :meth:`PyramidGeometry.interpolate` with image indices)."""
        return PackedPyramids.pack(self.geometry, self.clip_pyramids, device=device)


class _Stage:
    """An extractor given by name (set up lazily, only on a cache miss) or as an instance."""

    def __init__(self, spec: Union[str, ExtractorConfig, ClipExtractor, DinoExtractor], table: Dict[str, type],
                 options: Dict[str, Any], device: str) -> None:
        self.device = device
        self._setup_kw: Dict[str, Any] = {}
        if isinstance(spec, ExtractorConfig):
            self.config, self.name, self._extractor = spec, spec.name, None
        elif isinstance(spec, str):
            if spec not in table:
                raise ValueError(f"unknown extractor {spec!r}; choose one of {', '.join(sorted(table))}")
            config_kw, self._setup_kw = split_options(table[spec], options)
            self.config: ExtractorConfig = table[spec](**config_kw)
            self.name = spec
            self._extractor = None
            if self._setup_kw:  # injected weights change the identity: build now
                self._extractor = self.config.setup(device=device, **self._setup_kw)
        else:
            self.config = spec.config
            self.name = spec.name
            self._extractor = spec
        self.computed = 0

    def identity(self) -> dict:
        return self._extractor.identity() if self._extractor is not None else self.config.identity()

    def frame_key(self, image: np.ndarray, frame: FrameContext) -> str:
        return self.config.frame_key(image, frame)

    def get(self):
        if self._extractor is None:
            self._extractor = self.config.setup(device=self.device, **self._setup_kw)
        self.computed += 1
        return self._extractor


def _stats(cache: FeatureCache, computed: int, stale: int) -> Dict[str, int]:
    return {"hits": cache.hits - stale, "misses": cache.misses + stale, "rebuilt": cache.rebuilt + stale, "computed": computed}


def _valid_pyramid(entry: Dict[str, np.ndarray], geometry: PyramidGeometry, dim: Optional[int]) -> bool:
    levels = [entry.get(f"level_{l}") for l in range(geometry.num_levels)]
    if len(entry) != geometry.num_levels or any(a is None for a in levels):
        return False
    d = dim or levels[0].shape[-1]
    return all(a.ndim == 3 and a.shape == (*lv.shape, d) and np.isfinite(a).all() for a, lv in zip(levels, geometry.levels))


def _set_key(keys: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(sorted(keys)).encode()).hexdigest()


def extract_dataset_features(
    clip: Optional[Union[str, ExtractorConfig, ClipExtractor]],
    dino: Optional[Union[str, ExtractorConfig, DinoExtractor]],
    image_paths: Sequence[Path],
    data_dir: Path,
    options: Optional[FeatureExtractionOptions] = None,
    cache_dir: Optional[Path] = None,
    device: str = "cpu",
    load_image: Callable[[Path], np.ndarray] = load_rgb,
) -> DatasetFeatures:
    """CLIP pyramid and PCA-128 DINO map of every image, from the cache where possible.

    ``clip`` / ``dino`` are extractor names (configured by ``options.clip`` / ``options.dino``), extractor
    configs (e.g. ``OpenClipConfig(...)``) -- both set up only when something must be computed -- or
    ready extractors; None skips that stage.
    """
    options = options or FeatureExtractionOptions()
    data_dir = Path(data_dir)
    root = Path(cache_dir) if cache_dir is not None else data_dir / CACHE_DIR_NAME
    clip_stage = _Stage(clip, CLIP_EXTRACTORS, options.clip, device) if clip is not None else None
    dino_stage = _Stage(dino, DINO_EXTRACTORS, options.dino, device) if dino is not None else None
    clip_cache = FeatureCache(root, f"clip-{clip_stage.name}", clip_stage.identity()) if clip_stage else None
    dino_cache = FeatureCache(root, f"dino-{dino_stage.name}", dino_stage.identity()) if dino_stage else None

    geometries: List[PyramidGeometry] = []
    pyramids: List[List[Tensor]] = []
    raw_dino: List[np.ndarray] = []
    dino_keys: List[str] = []
    embed_dim: Optional[int] = None
    dino_dim: Optional[int] = None
    stale = {"clip": 0, "dino": 0}
    columns = (TextColumn("[bold blue]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeRemainingColumn())
    with Progress(*columns, disable=not options.progress, transient=True) as bar:
        clip_task = bar.add_task(f"CLIP pyramids ({clip_stage.name})", total=len(image_paths)) if clip_stage else None
        dino_task = bar.add_task(f"DINO features ({dino_stage.name})", total=len(image_paths)) if dino_stage else None
        for i, path in enumerate(image_paths):
            image = load_image(Path(path))
            frame = FrameContext(i, Path(path), data_dir)
            if clip_stage is not None:
                geometry = PyramidGeometry.for_image(image.shape[0], image.shape[1], clip_stage.config.pyramid)  # type: ignore[attr-defined]
                key = clip_stage.frame_key(image, frame)
                entry = clip_cache.get(key)
                if entry is not None and not _valid_pyramid(entry, geometry, embed_dim):
                    entry, stale["clip"] = None, stale["clip"] + 1
                if entry is None:
                    levels = clip_stage.get().pyramid(image, frame)
                    entry = {f"level_{l}": np.asarray(a, np.float16) for l, a in enumerate(levels)}
                    if not _valid_pyramid(entry, geometry, embed_dim):
                        raise ValueError(f"{clip_stage.name} returned a pyramid that does not fit the geometry for image {path}")
                    clip_cache.put(key, entry)
                embed_dim = int(entry["level_0"].shape[-1])
                geometries.append(geometry)
                pyramids.append([torch.from_numpy(entry[f"level_{l}"]) for l in range(geometry.num_levels)])
                bar.advance(clip_task)
            if dino_stage is not None:
                key = dino_stage.frame_key(image, frame)
                entry = dino_cache.get(key)
                ok = entry is not None and "features" in entry and entry["features"].ndim == 3 and np.isfinite(entry["features"]).all()
                if entry is not None and (not ok or (dino_dim is not None and entry["features"].shape[-1] != dino_dim)):
                    entry, stale["dino"] = None, stale["dino"] + 1
                if entry is None:
                    feats = np.asarray(dino_stage.get().raw_features(image, frame), np.float32)
                    if feats.ndim != 3:
                        raise ValueError(f"{dino_stage.name} returned features of shape {feats.shape} for image {path}")
                    entry = {"features": feats.astype(np.float16)}
                    dino_cache.put(key, entry)
                dino_dim = int(entry["features"].shape[-1])
                raw_dino.append(entry["features"])
                dino_keys.append(key)
                bar.advance(dino_task)

    stats: Dict[str, Dict[str, int]] = {}
    if clip_cache is not None:
        stats["clip"] = _stats(clip_cache, clip_stage.computed, stale["clip"])
    dino_maps: List[Tensor] = []
    pca: Optional[PCAProjection] = None
    if dino_stage is not None and raw_dino:
        stats["dino"] = _stats(dino_cache, dino_stage.computed, stale["dino"])
        pca_cache = FeatureCache(root, f"dinopca-{dino_stage.name}", {
            "dino": dino_stage.identity(), "dims": options.pca_dims, "max_samples": options.pca_max_samples, "seed": options.pca_seed})
        set_key = _set_key(dino_keys)
        arrays = pca_cache.get(set_key)
        pca_stale = 0
        if arrays is not None:
            try:
                pca = PCAProjection.from_arrays(arrays)
                if pca.components.shape != (options.pca_dims, dino_dim):
                    raise ValueError("PCA of other dimensions")
            except (KeyError, ValueError):
                pca, pca_stale = None, 1
        computed = 0
        if pca is None:
            pca = fit_pca([f.astype(np.float32) for f in raw_dino], options.pca_dims, options.pca_max_samples, options.pca_seed)
            pca_cache.put(set_key, pca.to_arrays())
            computed = 1
        stats["pca"] = _stats(pca_cache, computed, pca_stale)
        dino_maps = [torch.from_numpy(pca.project(f.astype(np.float32))) for f in raw_dino]

    return DatasetFeatures(
        clip_name=clip_stage.name if clip_stage else None,
        clip_identity=clip_stage.identity() if clip_stage else None,
        embed_dim=embed_dim or 0,
        geometries=geometries,
        clip_pyramids=pyramids,
        dino_name=dino_stage.name if dino_stage else None,
        dino=dino_maps,
        dino_pca=pca,
        stats=stats,
    )


def sample_patch_grid(maps: Float[Tensor, "B h w C"], pixels: Float[Tensor, "N 2"], image_hw: tuple,
                      image_indices: Optional[Tensor] = None) -> Float[Tensor, "N C"]:
    """Bilinear lookup of per-image patch-grid features (e.g. DINO) at continuous pixel positions.

    The grid spans the whole image, so patch (i, j) is centred at ((j + 0.5) W / w, (i + 0.5) H / h);
    positions beyond the outermost patch centres are clamped to them.
    """
    b, gh, gw, c = maps.shape
    height, width = image_hw
    n = pixels.shape[0]
    img = torch.zeros(n, dtype=torch.long, device=maps.device) if image_indices is None else image_indices.to(maps.device).long()
    u = (pixels[:, 0].to(maps.device).float() * gw / width - 0.5).clamp(0, gw - 1)
    v = (pixels[:, 1].to(maps.device).float() * gh / height - 0.5).clamp(0, gh - 1)
    c0, r0 = u.floor().long(), v.floor().long()
    c1, r1 = (c0 + 1).clamp(max=gw - 1), (r0 + 1).clamp(max=gh - 1)
    fu, fv = (u - c0)[:, None], (v - r0)[:, None]
    flat = maps.reshape(b * gh * gw, c)
    base = img * gh * gw

    def at(r: Tensor, col: Tensor) -> Tensor:
        return flat[base + r * gw + col].float()

    return (at(r0, c0) * (1 - fu) * (1 - fv) + at(r0, c1) * fu * (1 - fv) + at(r1, c0) * (1 - fu) * fv + at(r1, c1) * fu * fv)
