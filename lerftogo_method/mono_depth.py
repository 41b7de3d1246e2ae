"""Monocular depth priors for the depth-ranking loss, computed once per image and cached.

Extractors (chosen by name, ``MonoDepthConfig.extractor``):

* ``zoedepth`` — ZoeDepth (Bhat et al. 2023), the paper's choice, through ``transformers``
  (``Intel/zoedepth-nyu-kitti`` by default). Weights download on first use on a connected machine;
  offline without them it stops with :class:`MissingWeightsError` saying how to supply them.
* ``dataset`` — the depth files the dataset already carries (``depth_file_path`` in transforms.json).
* ``oracle-depth`` — the dataset's (simulated, exact) depth passed through a random monotone
  distortion per image plus per-pixel noise, so that, like a real monocular model, only the local
  ordering is trustworthy. For offline tests on simulated captures.
* ``none`` — no depth prior (the ranking loss is off).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, List, Literal, Optional, Sequence

import numpy as np
from jaxtyping import Float, UInt8
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from lerftogo_method.feature_cache import FeatureCache, image_content_key

ExtractorName = Literal["zoedepth", "dataset", "oracle-depth", "none"]


class MissingWeightsError(RuntimeError):
    """Pretrained weights are not available (offline, not cached)."""


@dataclass
class MonoDepthConfig:
    extractor: ExtractorName = "zoedepth"
    """Where the monocular depth prior comes from (see module docstring)."""
    zoedepth_model: str = "Intel/zoedepth-nyu-kitti"
    """Hugging Face model id (or a local directory) for ``zoedepth``."""
    local_files_only: bool = False
    """Never contact the Hugging Face hub; use only weights already cached (or a local directory)."""
    oracle_noise: float = 0.02
    """``oracle-depth``: relative per-pixel noise (standard deviation)."""
    oracle_seed: int = 0
    cache_dir: Optional[Path] = None
    """Where cached depth lives; None = ``<data>/.lerftogo_cache``."""

    def cache_identity(self) -> dict:
        """The settings that change the output (the cache key)."""
        d = asdict(self)
        d.pop("cache_dir")
        d.pop("local_files_only")
        if self.extractor != "zoedepth":
            d.pop("zoedepth_model")
        if self.extractor != "oracle-depth":
            d.pop("oracle_noise")
            d.pop("oracle_seed")
        return d


DepthFn = Callable[[UInt8[np.ndarray, "H W 3"], int], Float[np.ndarray, "H W"]]


def load_depth_png(path: Path, unit_scale: float) -> Float[np.ndarray, "H W"]:
    from PIL import Image

    return np.asarray(Image.open(path), dtype=np.float32) * unit_scale


def oracle_distort(depth: Float[np.ndarray, "H W"], noise: float, rng: np.random.Generator) -> Float[np.ndarray, "H W"]:
    """A random monotone remap ``s * d**g + t`` (order kept, scale lost) plus relative noise; 0 stays 0."""
    gamma = rng.uniform(0.6, 1.4)
    scale = rng.uniform(0.5, 2.0)
    shift = rng.uniform(0.0, 0.5)
    valid = depth > 0
    out = np.zeros_like(depth, dtype=np.float32)
    d = depth[valid].astype(np.float64)
    out[valid] = (scale * d**gamma + shift) * (1.0 + noise * rng.standard_normal(d.shape))
    return np.clip(out, 1e-6, None) * valid


class ZoeDepthEstimator:
    """ZoeDepth through transformers; ``model``/``processor`` may be injected (tests use random weights)."""

    def __init__(self, model_name: str, device: str = "cpu", model=None, processor=None, local_files_only: bool = False) -> None:
        import torch
        from transformers import ZoeDepthForDepthEstimation, ZoeDepthImageProcessor

        if model is None:
            try:
                model = ZoeDepthForDepthEstimation.from_pretrained(model_name, local_files_only=local_files_only)
                processor = ZoeDepthImageProcessor.from_pretrained(model_name, local_files_only=local_files_only)
            except (OSError, ValueError) as err:
                raise MissingWeightsError(
                    f"ZoeDepth weights '{model_name}' are not available ({type(err).__name__}). On a connected machine run "
                    f"`huggingface-cli download {model_name}` once (they are cached under $HF_HOME, default ~/.cache/huggingface), "
                    f"or pass a local directory as --pipeline.datamanager.mono-depth.zoedepth-model; to train without it use "
                    f"--pipeline.datamanager.mono-depth.extractor dataset (depth files in the dataset) or none."
                ) from None
        self.torch = torch
        self.model = model.to(device).eval()
        self.processor = processor or ZoeDepthImageProcessor()
        self.device = device

    def __call__(self, image: UInt8[np.ndarray, "H W 3"]) -> Float[np.ndarray, "H W"]:
        inputs = self.processor(images=image, return_tensors="pt").to(self.device)
        with self.torch.no_grad():
            outputs = self.model(**inputs)
        post = self.processor.post_process_depth_estimation(outputs, source_sizes=[image.shape[:2]])
        return post[0]["predicted_depth"].float().cpu().numpy()


def build_depth_fn(config: MonoDepthConfig, depth_filenames: Optional[Sequence[Path]], depth_unit_scale: float,
                   device: str = "cpu") -> Optional[DepthFn]:
    """A function (image, index) -> depth for the configured extractor; None for ``none``."""
    if config.extractor == "none":
        return None
    if config.extractor in ("dataset", "oracle-depth"):
        if not depth_filenames:
            raise ValueError(
                f"mono depth extractor '{config.extractor}' needs depth files in the dataset (depth_file_path in transforms.json), "
                "and this dataset has none; use zoedepth or none"
            )
        if config.extractor == "dataset":
            return lambda image, i: load_depth_png(depth_filenames[i], depth_unit_scale)

        def oracle(image: np.ndarray, i: int) -> np.ndarray:
            seed = int(image_content_key(image)[:8], 16) ^ config.oracle_seed
            return oracle_distort(load_depth_png(depth_filenames[i], depth_unit_scale), config.oracle_noise, np.random.default_rng(seed))

        return oracle
    if config.extractor == "zoedepth":
        estimator = ZoeDepthEstimator(config.zoedepth_model, device=device, local_files_only=config.local_files_only)
        return lambda image, i: estimator(image)
    raise ValueError(f"unknown mono depth extractor {config.extractor!r}")


def compute_mono_depths(
    config: MonoDepthConfig,
    images: Sequence[Callable[[], np.ndarray]],
    data_dir: Path,
    depth_filenames: Optional[Sequence[Path]] = None,
    depth_unit_scale: float = 1e-3,
    device: str = "cpu",
    progress: bool = True,
) -> Optional[List[np.ndarray]]:
    """Depth prior for every image (loaded lazily through ``images[i]()``), from the cache where possible."""
    if config.extractor == "none":
        return None
    root = config.cache_dir if config.cache_dir is not None else Path(data_dir) / ".lerftogo_cache"
    cache = FeatureCache(root, f"depth-{config.extractor}", config.cache_identity())
    depth_fn: Optional[DepthFn] = None
    out: List[np.ndarray] = []
    columns = (TextColumn(f"[bold blue]mono depth ({config.extractor})"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeRemainingColumn())
    with Progress(*columns, disable=not progress, transient=True) as bar:
        task = bar.add_task("depth", total=len(images))
        for i, load in enumerate(images):
            image = load()
            # The dataset extractors depend on the depth file too, not only the image.
            key = image_content_key(image)
            if depth_filenames and config.extractor in ("dataset", "oracle-depth"):
                key = image_content_key(np.frombuffer(Path(depth_filenames[i]).read_bytes() + key.encode(), dtype=np.uint8))
            entry = cache.get(key)
            if entry is None:
                if depth_fn is None:
                    depth_fn = build_depth_fn(config, depth_filenames, depth_unit_scale, device)
                assert depth_fn is not None
                depth = depth_fn(image, i).astype(np.float32)
                if depth.ndim != 2:
                    raise ValueError(f"depth for image {i} has shape {depth.shape}, expected a 2D map")
                cache.put(key, {"depth": depth})
            else:
                depth = entry["depth"]
            out.append(depth)
            bar.advance(task)
    return out
