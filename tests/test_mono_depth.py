"""Depth priors and the feature cache they are stored in."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from lerftogo_method.feature_cache import FeatureCache, image_content_key
from lerftogo_method.mono_depth import MissingWeightsError, MonoDepthConfig, ZoeDepthEstimator, compute_mono_depths, oracle_distort


def test_cache_hit_miss_and_corruption(tmp_path):
    cache = FeatureCache(tmp_path, "x", {"a": 1})
    img = np.arange(12, dtype=np.uint8).reshape(2, 2, 3)
    key = image_content_key(img)
    assert cache.get(key) is None and cache.misses == 1
    cache.put(key, {"v": np.ones(3)})
    assert np.array_equal(cache.get(key)["v"], np.ones(3)) and cache.hits == 1
    # Another config is another directory; another image another key.
    assert FeatureCache(tmp_path, "x", {"a": 2}).directory != cache.directory
    assert image_content_key(img + 1) != key
    # Truncated file: detected, removed, reported as a miss.
    path = cache.directory / f"{key}.npz"
    path.write_bytes(path.read_bytes()[:20])
    assert cache.get(key) is None and cache.rebuilt == 1 and not path.exists()
    # A file holding another key's entry is not served.
    other = image_content_key(img + 2)
    cache.put(other, {"v": np.zeros(1)})
    (cache.directory / f"{other}.npz").rename(path)
    assert cache.get(key) is None and cache.rebuilt == 2


def test_oracle_depth_keeps_local_order_but_not_scale():
    rng = np.random.default_rng(0)
    depth = np.linspace(0.3, 0.9, 400, dtype=np.float32).reshape(20, 20)
    depth[0, 0] = 0.0
    out = oracle_distort(depth, noise=0.02, rng=rng)
    assert out[0, 0] == 0.0
    d, o = depth.ravel()[1:], out.ravel()[1:]
    pairs = rng.integers(0, len(d), (2000, 2))
    far_apart = np.abs(d[pairs[:, 0]] - d[pairs[:, 1]]) > 0.1
    agree = np.sign(d[pairs[:, 0]] - d[pairs[:, 1]]) == np.sign(o[pairs[:, 0]] - o[pairs[:, 1]])
    assert agree[far_apart].mean() > 0.99
    assert not np.allclose(o, d, rtol=0.1)


def _depth_files(tmp_path, n=3):
    files = []
    for i in range(n):
        p = tmp_path / f"d{i}.png"
        Image.fromarray(np.full((6, 8), 400 + 100 * i, np.uint16)).save(p)
        files.append(p)
    return files


def test_dataset_and_oracle_extractors_use_cache(tmp_path):
    files = _depth_files(tmp_path)
    images = [lambda i=i: np.full((6, 8, 3), i, np.uint8) for i in range(3)]
    got = compute_mono_depths(MonoDepthConfig(extractor="dataset"), images, tmp_path, files, 1e-3, progress=False)
    assert [float(g[0, 0]) for g in got] == pytest.approx([0.4, 0.5, 0.6])
    oracle = MonoDepthConfig(extractor="oracle-depth")
    first = compute_mono_depths(oracle, images, tmp_path, files, 1e-3, progress=False)
    again = compute_mono_depths(oracle, images, tmp_path, files, 1e-3, progress=False)
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert len(list((tmp_path / ".lerftogo_cache").iterdir())) == 2
    assert compute_mono_depths(MonoDepthConfig(extractor="none"), images, tmp_path, progress=False) is None
    with pytest.raises(ValueError, match="needs depth files"):
        compute_mono_depths(oracle, images, tmp_path, None, progress=False)


def test_zoedepth_offline_error_names_the_weights(tmp_path):
    with pytest.raises(MissingWeightsError, match="Intel/zoedepth-nyu-kitti") as info:
        ZoeDepthEstimator("Intel/zoedepth-nyu-kitti", local_files_only=True)
    assert "huggingface-cli download" in str(info.value)


def test_zoedepth_pipeline_with_random_weights():
    """Preprocessing, model and post-processing run end to end; output is one depth per input pixel."""
    import torch
    from transformers import BeitConfig, ZoeDepthConfig, ZoeDepthForDepthEstimation

    torch.manual_seed(0)
    backbone = BeitConfig(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=96,
                          out_indices=[1, 2, 3, 4], use_relative_position_bias=True, reshape_hidden_states=False,
                          out_features=["stage1", "stage2", "stage3", "stage4"])
    config = ZoeDepthConfig(backbone_config=backbone, neck_hidden_sizes=[16, 32, 64, 64], fusion_hidden_size=32, bottleneck_features=32,
                            num_relative_features=8, bin_embedding_dim=16, num_attractors=[4, 2, 2, 2],
                            bin_configurations=[{"n_bins": 8, "min_depth": 1e-3, "max_depth": 10.0}])
    estimator = ZoeDepthEstimator("random", model=ZoeDepthForDepthEstimation(config))
    depth = estimator(np.random.default_rng(0).integers(0, 255, (45, 80, 3), dtype=np.uint8))
    assert depth.shape == (45, 80) and np.isfinite(depth).all() and (depth > 0).all()
