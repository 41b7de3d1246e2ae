"""Feature extraction: pyramid geometry and lookup, PCA-128, the cache through extract_dataset_features,
and the real OpenCLIP / DINO loaders with random weights (no pretrained weights exist offline)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Type

import numpy as np
import pytest
import torch
from PIL import Image

from lerftogo_method.feature_cache import image_content_key
from lerftogo_method.features import (
    FeatureExtractionOptions,
    FrameContext,
    MissingWeightsError,
    PackedPyramids,
    PCAProjection,
    PyramidConfig,
    PyramidGeometry,
    extract_dataset_features,
    fit_pca,
    make_clip_extractor,
    make_dino_extractor,
    pixel_centers,
    sample_patch_grid,
)
from lerftogo_method.features.base import ClipExtractor, DinoExtractor, ExtractorConfig, patch_grid_size

@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """These tensors are tiny: one thread is as fast, and immune to a busy machine's spinning thread barriers."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --- pyramid geometry ----------------------------------------------------------------------------


def test_paper_pyramid_sizes_and_strides():
    g = PyramidGeometry.for_image(200, 300)
    assert g.num_levels == 6
    np.testing.assert_allclose(g.crop_sizes, np.linspace(0.05, 0.35, 6) * 200)
    np.testing.assert_allclose(g.crop_sizes[[0, -1]], [10.0, 70.0])
    # 300 - 10 = 290 px is exactly 58 strides of 5 px (half the crop).
    np.testing.assert_allclose(np.diff(g.levels[0].xs), 5.0)
    for lv in g.levels:
        stride = lv.crop_size / 2
        for centres, extent in ((lv.xs, 300), (lv.ys, 200)):
            assert centres[0] == pytest.approx(lv.crop_size / 2) and centres[-1] == pytest.approx(extent - lv.crop_size / 2)
            gaps = np.diff(centres)
            np.testing.assert_allclose(gaps, gaps[0])  # evenly spaced
            assert gaps[0] <= stride + 1e-9
            # as few centres as that allows: one fewer would leave a gap wider than the stride
            assert (extent - lv.crop_size) / (len(centres) - 2) > stride if len(centres) > 2 else True


@pytest.mark.parametrize("hw", [(90, 160), (180, 320), (896, 1600), (37, 23)])
def test_crops_cover_the_whole_image_at_every_level(hw):
    h, w = hw
    g = PyramidGeometry.for_image(h, w)
    for lv in g.levels:
        boxes = lv.boxes()
        assert boxes[:, :2].min() >= -1e-9 and boxes[:, 2].max() <= w + 1e-9 and boxes[:, 3].max() <= h + 1e-9
        xs = (np.arange(4 * w) + 0.5) / 4
        ys = (np.arange(4 * h) + 0.5) / 4
        covered_x = ((xs[None] >= boxes[:, [0]]) & (xs[None] <= boxes[:, [2]])).any(axis=0)
        covered_y = ((ys[None] >= boxes[:, [1]]) & (ys[None] <= boxes[:, [3]])).any(axis=0)
        assert covered_x.all() and covered_y.all()  # grid of boxes: axis coverage is full coverage
        assert len(boxes) == len(lv.xs) * len(lv.ys)


def test_pyramid_config_validation():
    with pytest.raises(ValueError):
        PyramidConfig(min_crop=0.4, max_crop=0.3)
    with pytest.raises(ValueError):
        PyramidConfig(overlap=1.0)


# --- lookup --------------------------------------------------------------------------------------


def _random_pyramid(geometry: PyramidGeometry, dim: int, seed: int = 0) -> List[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    levels = []
    for lv in geometry.levels:
        t = torch.randn(*lv.shape, dim, generator=g)
        levels.append(torch.nn.functional.normalize(t, dim=-1).half())
    return levels


def test_lookup_at_centres_and_level_sizes_returns_stored_embeddings():
    g = PyramidGeometry.for_image(90, 160)
    pyr = _random_pyramid(g, 16)
    for l, lv in enumerate(g.levels):
        centres = torch.from_numpy(lv.centres()).float()
        out = g.interpolate(pyr, centres, torch.full((len(centres),), lv.crop_size))
        expected = torch.nn.functional.normalize(pyr[l].float().reshape(-1, 16), dim=-1)
        torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)


def test_lookup_bilinear_within_a_level_and_linear_between_levels_by_hand():
    # Two levels on a 40x40 image: crops 10 px (centres 5, 10, ..., 35) and 20 px (centres 10, 20, 30).
    g = PyramidGeometry.for_image(40, 40, PyramidConfig(num_levels=2, min_crop=0.25, max_crop=0.5))
    assert g.crop_sizes.tolist() == [10.0, 20.0]
    assert g.levels[0].xs.tolist() == [5, 10, 15, 20, 25, 30, 35] and g.levels[1].xs.tolist() == [10, 20, 30]
    e = torch.eye(4)
    lvl0 = torch.zeros(7, 7, 4)
    lvl0[..., 0] = 1.0  # e0 everywhere ...
    lvl0[1, 2] = e[1]   # ... but e1 at (x=15, y=10)
    lvl1 = torch.zeros(3, 3, 4)
    lvl1[..., 3] = 1.0  # e3 everywhere
    pyr = [lvl0.half(), lvl1.half()]

    def at(x, y, s):
        return g.interpolate(pyr, torch.tensor([[x, y]], dtype=torch.float32), torch.tensor([s]))[0]

    # Bilinear: at x = 13.75 (3/4 of the way from centre 10 to 15), y = 10: 0.75 e1 + 0.25 e0.
    torch.testing.assert_close(at(13.75, 10.0, 10.0), torch.nn.functional.normalize(torch.tensor([0.25, 0.75, 0, 0]), dim=0))
    # Between rows too: x = 15, y = 11.25 (1/4 from row 10 to row 15): 0.75 e1 + 0.25 e0.
    torch.testing.assert_close(at(15.0, 11.25, 10.0), torch.nn.functional.normalize(torch.tensor([0.25, 0.75, 0, 0]), dim=0))
    # Both: x = 12.5, y = 12.5 -> weight of (15, 10) is 0.5 * 0.5.
    torch.testing.assert_close(at(12.5, 12.5, 10.0), torch.nn.functional.normalize(torch.tensor([0.75, 0.25, 0, 0]), dim=0))
    # Between levels: size 12.5 = 1/4 of the way from 10 to 20 -> 0.75 level-0 + 0.25 level-1 at (15, 10).
    torch.testing.assert_close(at(15.0, 10.0, 12.5), torch.nn.functional.normalize(torch.tensor([0, 0.75, 0, 0.25]), dim=0))
    # Clamped: sizes beyond the range and positions beyond the outermost centres.
    torch.testing.assert_close(at(15.0, 10.0, 3.0), e[1])
    torch.testing.assert_close(at(0.0, 0.0, 100.0), e[3])
    torch.testing.assert_close(at(-50.0, 10.0, 10.0), at(5.0, 10.0, 10.0))


def test_packed_lookup_selects_images_and_matches_reference():
    g = PyramidGeometry.for_image(90, 160)
    pyrs = [_random_pyramid(g, 8, seed) for seed in range(3)]
    packed = PackedPyramids.pack(g, pyrs)
    rng = np.random.default_rng(0)
    n = 500
    px = torch.from_numpy(rng.uniform([-5, -5], [165, 95], size=(n, 2))).float()
    size = torch.from_numpy(rng.uniform(0, 40, size=n)).float()
    img = torch.from_numpy(rng.integers(0, 3, size=n))
    out = g.interpolate(packed, px, size, img)
    for b in range(3):
        m = img == b
        torch.testing.assert_close(out[m], g.interpolate(pyrs[b], px[m], size[m]))
    assert torch.allclose(out.norm(dim=-1), torch.ones(n), atol=1e-5)
    assert pixel_centers(torch.tensor([0, 2]), torch.tensor([3, 4])).tolist() == [[3.5, 0.5], [4.5, 2.5]]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_lookup_on_cuda_matches_cpu():
    g = PyramidGeometry.for_image(90, 160)
    pyrs = [_random_pyramid(g, 8, s) for s in range(2)]
    px = torch.rand(1000, 2) * torch.tensor([160.0, 90.0])
    size = torch.rand(1000) * 35
    img = torch.randint(0, 2, (1000,))
    cpu = g.interpolate(PackedPyramids.pack(g, pyrs), px, size, img)
    gpu = g.interpolate(PackedPyramids.pack(g, pyrs, device="cuda"), px.cuda(), size.cuda(), img.cuda())
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-5, rtol=0)


def test_sample_patch_grid_bilinear():
    maps = torch.arange(2 * 2 * 3, dtype=torch.float32).reshape(1, 2, 3, 2)  # h=2, w=3 grid over a 20x30 image
    # patch centres: x = 5, 15, 25; y = 5, 15
    px = torch.tensor([[5.0, 5.0], [10.0, 5.0], [25.0, 15.0], [0.0, 0.0]])
    out = sample_patch_grid(maps, px, (20, 30))
    torch.testing.assert_close(out, torch.stack([maps[0, 0, 0], (maps[0, 0, 0] + maps[0, 0, 1]) / 2, maps[0, 1, 2], maps[0, 0, 0]]))


# --- PCA -------------------------------------------------------------------------------------------


def test_pca_round_trip_on_rank_128_data(tmp_path):
    rng = np.random.default_rng(0)
    n, c, rank = 3000, 384, 128
    z = rng.standard_normal((n, rank))
    z, _ = np.linalg.qr(z - z.mean(axis=0))  # centred, orthonormal columns
    basis, _ = np.linalg.qr(rng.standard_normal((c, rank)))  # orthonormal directions in 384-d
    sigmas = np.linspace(10.0, 0.5, rank)
    data = (z * np.sqrt(n - 1) * sigmas) @ basis.T + rng.standard_normal(c) * 3
    pca = fit_pca([data[:1000].reshape(10, 100, c), data[1000:].reshape(20, 100, c)], dims=128, max_samples=10**6)
    assert pca.components.shape == (128, c)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(128), atol=1e-5)
    assert np.all(np.diff(pca.explained_variance) <= 1e-6)
    np.testing.assert_allclose(pca.explained_variance, sigmas**2, rtol=1e-4)
    proj = pca.project(data)
    assert proj.shape == (n, 128) and proj.dtype == np.float32
    np.testing.assert_allclose(pca.reconstruct(proj), data, atol=2e-3)
    # not normalised: the projections keep the data's scale
    assert np.linalg.norm(proj, axis=1).mean() > 5
    pca.save(tmp_path / "pca.npz")
    again = PCAProjection.load(tmp_path / "pca.npz")
    np.testing.assert_array_equal(again.components, pca.components)
    torch.testing.assert_close(again.project(torch.from_numpy(data[:5]).float()), torch.from_numpy(proj[:5]), atol=1e-3, rtol=1e-4)


def test_pca_subsample_is_seeded_and_bounded():
    rng = np.random.default_rng(1)
    feats = [rng.standard_normal((50, 40, 16)) for _ in range(4)]
    a = fit_pca(feats, dims=8, max_samples=1000, seed=3)
    b = fit_pca(feats, dims=8, max_samples=1000, seed=3)
    np.testing.assert_array_equal(a.components, b.components)
    with pytest.raises(ValueError):
        fit_pca(feats, dims=17)


# --- cache through extract_dataset_features --------------------------------------------------------


@dataclass
class _FakeClipConfig(ExtractorConfig):
    _target: Type = field(default_factory=lambda: _FakeClip)
    name = "fake-clip"
    pyramid: PyramidConfig = field(default_factory=lambda: PyramidConfig(num_levels=3, min_crop=0.2, max_crop=0.6))

    def identity(self) -> dict:
        return {"pyramid": self.pyramid.identity()}


class _FakeClip(ClipExtractor):
    name = "fake-clip"
    embed_dim = 8

    def __init__(self, config: _FakeClipConfig, device: str = "cpu") -> None:
        self.config = config
        self.calls = 0

    def encode_text(self, phrases):
        return torch.nn.functional.normalize(torch.ones(len(phrases), 8), dim=-1)

    def pyramid(self, image, frame):
        self.calls += 1
        rng = np.random.default_rng(int(image_content_key(image)[:8], 16))
        out = []
        for lv in self.geometry(*image.shape[:2]).levels:
            v = rng.standard_normal((*lv.shape, 8))
            out.append((v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float16))
        return out


@dataclass
class _FakeDinoConfig(ExtractorConfig):
    _target: Type = field(default_factory=lambda: _FakeDino)
    name = "fake-dino"

    def identity(self) -> dict:
        return {}


class _FakeDino(DinoExtractor):
    name = "fake-dino"
    feature_dim = 32

    def __init__(self, config: _FakeDinoConfig, device: str = "cpu") -> None:
        self.config = config
        self.calls = 0

    def raw_features(self, image, frame):
        self.calls += 1
        h, w = patch_grid_size(image.shape[0], image.shape[1], 640, 8)
        small = np.asarray(Image.fromarray(image).resize((w // 8, h // 8)), np.float32) / 255.0
        return np.concatenate([np.sin(k * small) for k in range(1, 11)] + [small], axis=-1)[..., :32].astype(np.float32)


def _write_images(directory: Path, count: int, hw=(36, 48)) -> List[Path]:
    rng = np.random.default_rng(0)
    (directory / "images").mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        p = directory / "images" / f"frame_{i:05d}.png"
        Image.fromarray(rng.integers(0, 255, (*hw, 3), dtype=np.uint8)).save(p)
        paths.append(p)
    return paths


def test_extraction_cache_hit_miss_and_corruption(tmp_path):
    paths = _write_images(tmp_path, 3)
    opts = FeatureExtractionOptions(pca_dims=16, progress=False)
    clip, dino = _FakeClip(_FakeClipConfig()), _FakeDino(_FakeDinoConfig())
    first = extract_dataset_features(clip, dino, paths, tmp_path, opts)
    assert (clip.calls, dino.calls) == (3, 3)
    assert first.stats["clip"]["computed"] == 3 and first.stats["pca"]["computed"] == 1
    assert len(first.clip_pyramids) == 3 and [t.shape for t in first.clip_pyramids[0]] == [(*s, 8) for s in first.geometry.level_shapes]
    assert first.dino[0].shape == (5, 6, 16) and first.dino[0].dtype == torch.float32
    assert (tmp_path / ".lerftogo_cache").is_dir()

    clip2, dino2 = _FakeClip(_FakeClipConfig()), _FakeDino(_FakeDinoConfig())
    second = extract_dataset_features(clip2, dino2, paths, tmp_path, opts)
    assert (clip2.calls, dino2.calls) == (0, 0)
    assert all(s["computed"] == 0 and s["misses"] == 0 for s in second.stats.values())
    assert second.stats["clip"]["hits"] == 3 and second.stats["pca"]["hits"] == 1
    for a, b in zip(first.dino, second.dino):
        torch.testing.assert_close(a, b)

    # A truncated entry is detected and rebuilt (only that one).
    clip_dir = next((tmp_path / ".lerftogo_cache").glob("clip-fake-clip-*"))
    victim = sorted(clip_dir.glob("*.npz"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    dino_dir = next((tmp_path / ".lerftogo_cache").glob("dino-fake-dino-*"))
    dino_victim = sorted(dino_dir.glob("*.npz"))[1]
    dino_victim.write_bytes(b"")
    clip3, dino3 = _FakeClip(_FakeClipConfig()), _FakeDino(_FakeDinoConfig())
    third = extract_dataset_features(clip3, dino3, paths, tmp_path, opts)
    assert (clip3.calls, dino3.calls) == (1, 1)
    assert third.stats["clip"]["rebuilt"] == 1 and third.stats["dino"]["rebuilt"] == 1 and third.stats["pca"]["computed"] == 0
    for a, b in zip(first.clip_pyramids, third.clip_pyramids):
        for la, lb in zip(a, b):
            torch.testing.assert_close(la, lb)

    # A changed image misses alone and the PCA is refitted; another pyramid config is another cache.
    Image.fromarray(np.zeros((36, 48, 3), np.uint8)).save(paths[2])
    clip4, dino4 = _FakeClip(_FakeClipConfig()), _FakeDino(_FakeDinoConfig())
    fourth = extract_dataset_features(clip4, dino4, paths, tmp_path, opts)
    assert (clip4.calls, dino4.calls) == (1, 1) and fourth.stats["pca"]["computed"] == 1
    clip5 = _FakeClip(_FakeClipConfig(pyramid=PyramidConfig(num_levels=2, min_crop=0.3, max_crop=0.6)))
    extract_dataset_features(clip5, None, paths, tmp_path, opts)
    assert clip5.calls == 3


def test_extraction_rebuilds_a_stale_entry(tmp_path):
    """An entry under the right key but of the wrong shape (e.g. written by other code) is recomputed."""
    from lerftogo_method.feature_cache import FeatureCache

    paths = _write_images(tmp_path, 1)
    clip = _FakeClip(_FakeClipConfig())
    opts = FeatureExtractionOptions(progress=False)
    extract_dataset_features(clip, None, paths, tmp_path, opts)
    cache = FeatureCache.beside_dataset(tmp_path, "clip-fake-clip", clip.identity())
    image = np.asarray(Image.open(paths[0]).convert("RGB"))
    cache.put(clip.frame_key(image, FrameContext(0, paths[0], tmp_path)), {"level_0": np.zeros((2, 2, 8), np.float16)})
    again = extract_dataset_features(clip, None, paths, tmp_path, opts)
    assert clip.calls == 2 and again.stats["clip"]["rebuilt"] == 1


# --- real loaders, random weights --------------------------------------------------------------------

TINY_PYRAMID = PyramidConfig(num_levels=2, min_crop=0.5, max_crop=1.0, overlap=0.0)  # 4 + 1 crops on a 16x16 image


@pytest.fixture(scope="module")
def vit_b16_random():
    """ViT-B-16 with random weights at a 32 px input (4 patches) so a CPU test stays fast; 512-d as the real one."""
    import open_clip

    torch.manual_seed(0)
    return open_clip.create_model("ViT-B-16", pretrained=None, force_image_size=32).eval()


@pytest.fixture(scope="module")
def dino_vits8_random():
    import timm

    torch.manual_seed(0)
    return timm.create_model("vit_small_patch8_224_dino", pretrained=False, num_classes=0).eval()


def _tiny_image(h=24, w=32, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def test_openclip_vit_b16_pyramid_shapes_normalisation_and_batching(vit_b16_random):
    frame = FrameContext(0, Path("frame.png"), Path("."))
    image = _tiny_image(16, 16)
    one = make_clip_extractor("openclip", model=vit_b16_random, pyramid=TINY_PYRAMID, batch_size=1)
    many = make_clip_extractor("openclip", model=vit_b16_random, pyramid=TINY_PYRAMID, batch_size=3)
    assert one.embed_dim == 512 and one.input_size == (32, 32)
    a, b = one.pyramid(image, frame), many.pyramid(image, frame)  # 5 batches of 1 vs. 3 + 2
    geometry = one.geometry(16, 16)
    assert geometry.level_shapes == [(2, 2), (1, 1)]
    assert [x.shape for x in a] == [(*s, 512) for s in geometry.level_shapes]
    assert all(x.dtype == np.float16 for x in a)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.linalg.norm(x.astype(np.float32), axis=-1), 1.0, atol=2e-3)
        np.testing.assert_allclose(x.astype(np.float32), y.astype(np.float32), atol=2e-3)
    assert not np.allclose(a[0][0, 0], a[0][0, 1], atol=1e-2)  # crops differ
    text = one.encode_text(["blue mug", "handle"])
    assert text.shape == (2, 512) and text.dtype == torch.float32
    torch.testing.assert_close(text.norm(dim=-1), torch.ones(2))
    # injected weights never share cache entries with the named pretrained weights
    assert one.identity()["pretrained"].startswith("injected:")


def test_dino_vits8_random_weights_patch_grid(dino_vits8_random):
    ext = make_dino_extractor("dino", model=dino_vits8_random)
    assert ext.feature_dim == 384 and ext.patch == 8
    frame = FrameContext(0, Path("frame.png"), Path("."))
    assert ext.raw_features(_tiny_image(40, 56), frame).shape == (5, 7, 384)
    out = ext.raw_features(_tiny_image(45, 61), frame)  # rounded to 48 x 64
    assert out.shape == (6, 8, 384) and out.dtype == np.float32 and np.isfinite(out).all()
    capped = make_dino_extractor("dino", model=dino_vits8_random, max_size=64)
    assert capped.raw_features(_tiny_image(90, 160), frame).shape == (5, 8, 384)  # 36 x 64 -> 40 x 64 (half rounds up)


def test_real_extractors_through_extract_dataset_features(tmp_path, vit_b16_random, dino_vits8_random):
    paths = _write_images(tmp_path, 2, hw=(16, 16))
    opts = FeatureExtractionOptions(clip={"model": vit_b16_random, "pyramid": TINY_PYRAMID, "batch_size": 16},
                                    dino={"model": dino_vits8_random}, pca_dims=8, progress=False)
    out = extract_dataset_features("openclip", "dino", paths, tmp_path, opts)
    assert out.embed_dim == 512 and out.clip_name == "openclip"
    assert out.dino[0].shape == (2, 2, 8)
    lookup = out.geometry.interpolate(out.pack_clip(), torch.tensor([[12.0, 12.0], [3.0, 3.0]]), torch.tensor([8.0, 16.0]),
                                      torch.tensor([0, 1]))
    assert lookup.shape == (2, 512)


def test_offline_without_weights_raises_missing_weights_error(tmp_path):
    with pytest.raises(MissingWeightsError) as err:
        make_clip_extractor("openclip", local_files_only=True, cache_dir=tmp_path / "empty")
    msg = str(err.value)
    assert "ViT-B-16" in msg and "laion2b_s34b_b88k" in msg and "pretrained=/path/to/open_clip_pytorch_model.bin" in msg
    with pytest.raises(MissingWeightsError, match="no such file"):
        make_clip_extractor("openclip", pretrained=str(tmp_path / "missing.bin"))
    with pytest.raises(MissingWeightsError, match="known tags"):
        make_clip_extractor("openclip", pretrained="no-such-tag", local_files_only=True)
    with pytest.raises(MissingWeightsError) as err:
        make_dino_extractor("dino", local_files_only=True, cache_dir=tmp_path / "empty")
    assert "dino_deitsmall8_pretrain.pth" in str(err.value) and "weights=" in str(err.value)
    with pytest.raises(ValueError, match="unknown CLIP extractor"):
        make_clip_extractor("clip-ultra")


def test_openclip_finds_weights_in_the_hugging_face_cache_offline(tmp_path):
    """The offline lookup open_clip's own download would hit: <cache>/models--<org>--<repo>/snapshots/<rev>/<file>."""
    from lerftogo_method.features.openclip import resolve_openclip_weights

    snapshot = tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K" / "snapshots" / "0123abc"
    snapshot.mkdir(parents=True)
    (snapshot / "open_clip_pytorch_model.bin").write_bytes(b"weights")
    (tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K" / "refs").mkdir()
    (tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K" / "refs" / "main").write_text("0123abc")
    found = resolve_openclip_weights("ViT-B-16", "laion2b_s34b_b88k", cache_dir=tmp_path, local_files_only=True)
    assert found.read_bytes() == b"weights"
    # a file that is not a checkpoint is reported as such, not silently replaced
    with pytest.raises(MissingWeightsError, match="could not be loaded"):
        make_clip_extractor("openclip", pretrained=str(found))


def test_dino_loads_release_checkpoints_from_the_cache_and_from_a_file(tmp_path, dino_vits8_random):
    state = {k: v.half() for k, v in dino_vits8_random.state_dict().items()}
    (tmp_path / "hub").mkdir()
    torch.save(state, tmp_path / "hub" / "dino_deitsmall8_pretrain.pth")  # DINO's release layout
    torch.save({"teacher": {f"backbone.{k}": v for k, v in state.items()}}, tmp_path / "train_ckpt.pth")  # a DINO training checkpoint
    import timm

    reference = timm.create_model("vit_small_patch8_224_dino", pretrained=False, num_classes=0)
    reference.load_state_dict({k: v.float() for k, v in state.items()})
    frame = FrameContext(0, Path("frame.png"), Path("."))
    image = _tiny_image(16, 24)
    expected = make_dino_extractor("dino", model=reference).raw_features(image, frame)
    from_cache = make_dino_extractor("dino", cache_dir=tmp_path / "hub", local_files_only=True)
    from_file = make_dino_extractor("dino", weights=tmp_path / "train_ckpt.pth")
    assert not from_cache.injected
    np.testing.assert_allclose(from_cache.raw_features(image, frame), expected, atol=1e-5)
    np.testing.assert_allclose(from_file.raw_features(image, frame), expected, atol=1e-5)

