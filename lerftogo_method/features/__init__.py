"""Image features that supervise LERF-TOGO's language field: a multi-scale CLIP pyramid and PCA-128 DINO.

* :mod:`.pyramid` -- crop pyramid geometry and the per-ray lookup (bilinear in space, linear in scale).
* :mod:`.openclip`, :mod:`.dino` -- the paper's models (OpenCLIP ViT-B/16, DINO ViT-S/8).
* :mod:`.oracle` -- synthetic CLIP / DINO from a simulated capture's ground truth (offline tests).
* :mod:`.pca` -- the dataset-wide 128-d PCA of DINO.
* :mod:`.extraction` -- cached extraction of a whole dataset, ready for training.
"""

from lerftogo_method.features.base import ClipExtractor, DinoExtractor, FrameContext, MissingWeightsError
from lerftogo_method.features.extraction import DatasetFeatures, FeatureExtractionOptions, extract_dataset_features, sample_patch_grid
from lerftogo_method.features.pca import PCAProjection, fit_pca
from lerftogo_method.features.pyramid import PackedPyramids, PyramidConfig, PyramidGeometry, pixel_centers
from lerftogo_method.features.registry import clip_config, dino_config, make_clip_extractor, make_dino_extractor

__all__ = [
    "ClipExtractor", "DatasetFeatures", "DinoExtractor", "FeatureExtractionOptions", "FrameContext", "MissingWeightsError",
    "PCAProjection", "PackedPyramids", "PyramidConfig", "PyramidGeometry", "clip_config", "dino_config",
    "extract_dataset_features", "fit_pca", "make_clip_extractor", "make_dino_extractor", "pixel_centers", "sample_patch_grid",
]
