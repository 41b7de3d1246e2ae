"""The language field's training half: datamanager targets, the model's language outputs and losses,
and a short CPU training on a simulated capture whose relevancy maps must find the queried things."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import numpy as np
import pytest
import torch


def _datamanager(capture: Path, rays: int = 256, language_rays: Optional[int] = None, crop_sampling: Optional[str] = None):
    from lerftogo_method.lerftogo_config import lerftogo_cpu_config  # before nerfstudio.utils.writer (import cycle)

    config = lerftogo_cpu_config()
    dm_config = config.pipeline.datamanager
    dm_config.data = capture
    dm_config.train_num_rays_per_batch = rays
    dm_config.language_rays_per_batch = language_rays
    if crop_sampling is not None:
        dm_config.crop_size_sampling = crop_sampling
    return config, dm_config.setup(device="cpu", test_mode="val")


@pytest.mark.parametrize("language_rays", [None, 100])
def test_batch_carries_language_targets_and_crop_angle(mugs_capture: Path, language_rays):
    from lerftogo_method.lerftogo_model import LANGUAGE_RAY

    torch.set_num_threads(1)
    _, dm = _datamanager(mugs_capture, language_rays=language_rays)
    ray_bundle, batch = dm.next_train(0)
    n = batch["indices"].shape[0]
    k = n if language_rays is None else language_rays
    assert batch["clip"].shape == (k, 384)
    assert torch.allclose(batch["clip"].norm(dim=-1), torch.ones(k), atol=1e-3)
    assert batch["dino"].shape == (k, 128)
    angle = ray_bundle.metadata["clip_crop_angle"]
    assert angle.shape == (n, 1)
    if language_rays is None:
        assert LANGUAGE_RAY not in ray_bundle.metadata
    else:  # the batch's last rays (uniform pixels, after the depth-ranking patches) are the supervised ones
        chosen = ray_bundle.metadata[LANGUAGE_RAY][:, 0]
        assert chosen.dtype == torch.bool and int(chosen.sum()) == k and bool(chosen[n - k:].all())
        assert (angle[~chosen] == 0).all()
        angle = angle[chosen]
        assert n - k >= dm.train_pixel_sampler.num_patch_rays
    lo, hi = dm.crop_range_px
    fy = float(dm.train_dataset.cameras.fy[0])
    assert float(angle.min()) >= lo / fy - 1e-6 and float(angle.max()) <= hi / fy + 1e-6
    assert float(angle.std()) > 0  # a random crop size per ray
    meta = dm.train_dataset.metadata
    assert meta["clip_embed_dim"] == 384
    text = meta["clip_text_encoder"](["blue mug", "handle"])
    assert text.shape == (2, 384)


@pytest.mark.parametrize("language_rays", [None, 24])
def test_model_renders_and_supervises_language(mugs_capture: Path, language_rays):
    torch.set_num_threads(1)
    config, dm = _datamanager(mugs_capture, rays=64, language_rays=language_rays)
    model = config.pipeline.model.setup(scene_box=dm.train_dataset.scene_box, num_train_data=len(dm.train_dataset),
                                        metadata=dm.train_dataset.metadata, device="cpu")
    assert model.language_field is not None and "language" in model.get_param_groups()
    ray_bundle, batch = dm.next_train(0)
    model.train()
    model.step = 0
    assert "clip" not in model(ray_bundle)  # before the schedule starts language
    model.step = config.pipeline.model.schedule.language_start_step
    outputs = model(ray_bundle)
    assert outputs["clip"].shape == batch["clip"].shape and outputs["dino"].shape == batch["dino"].shape
    losses = model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))
    assert {"clip_loss", "dino_loss"} <= set(losses)
    (losses["clip_loss"] + losses["dino_loss"]).backward()
    assert model.language_field.encoding.parameters().__next__().grad is not None
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.field.parameters())  # weights detached

    model.eval()
    model.set_positives(["blue mug"])
    points = torch.zeros(5, 3)
    clip, dino = model.language_at_points(points, 0.05)
    assert clip.shape == (5, 384) and dino.shape == (5, 128)
    result = model.point_relevancy(points, "handle", scales=[0.02, 0.1])
    assert result.relevancy.shape == (5,) and result.scale in (0.02, 0.1)
    # the per-scale table is the relevancy at each scale, for every phrase at once
    points = torch.rand(7, 3) - 0.5
    table = model.point_relevancy_per_scale(points, ["handle", "blue mug"], [0.02, 0.1])
    assert table.shape == (2, 7, 2)
    for k, phrase in enumerate(["handle", "blue mug"]):
        for j, s in enumerate([0.02, 0.1]):
            alone = model.point_relevancy(points, phrase, scales=[s]).relevancy
            assert torch.allclose(table[k, :, j], alone, atol=1e-5)


def test_loaded_model_rebuilds_the_same_language_field(mugs_capture: Path):
    """test_mode="inference" extracts nothing, yet the model gets the same field and loads the weights."""
    torch.set_num_threads(1)
    config, dm = _datamanager(mugs_capture, rays=64)
    kw = dict(scene_box=dm.train_dataset.scene_box, num_train_data=len(dm.train_dataset), device="cpu")
    trained = config.pipeline.model.setup(metadata=dm.train_dataset.metadata, **kw)
    loaded_dm = config.pipeline.datamanager.setup(device="cpu", test_mode="inference")
    assert loaded_dm.features is None
    loaded = config.pipeline.model.setup(metadata=loaded_dm.train_dataset.metadata, **kw)
    assert loaded.language_field is not None
    loaded.load_state_dict(trained.state_dict(), strict=True)


def render_view(model, dm, index: int):
    camera = dm.train_dataset.cameras[index: index + 1].to(model.device)
    with torch.no_grad():
        return model.get_outputs_for_camera_ray_bundle(camera.generate_rays(camera_indices=0, keep_shape=True))


def _frame_labels(capture: Path, image_index: int, dm):
    manifest = json.loads((capture / "ground_truth" / "manifest.json").read_text())
    stem = Path(dm.train_dataparser_outputs.image_filenames[image_index]).stem
    from PIL import Image

    instance = np.asarray(Image.open(capture / "ground_truth" / "instance" / f"{stem}.png")).astype(np.int64)
    part = np.asarray(Image.open(capture / "ground_truth" / "part" / f"{stem}.png")).astype(np.int64)
    return manifest, instance, part


@pytest.fixture(scope="module")
def mugs_query_view(trained_mugs):
    """The session's trained Mugs model, loaded from its config.yml as ns-viewer does, rendered on the
    training view that shows the most handle pixels (the blue mug in view)."""
    from nerfstudio.utils.eval_utils import eval_setup

    config_path, capture = trained_mugs
    _, pipeline, _, _ = eval_setup(config_path, test_mode="inference")
    model, dm = pipeline.model, pipeline.datamanager
    model.eval()
    # The model reads the query scales from its saved config; the 6-scale grid keeps this render cheap.
    model.config.query_scales_m = (0.02, 0.04, 0.07, 0.1, 0.15, 0.2)
    manifest = json.loads((capture / "ground_truth" / "manifest.json").read_text())
    blue = {i["instance_id"] for i in manifest["instances"] if i["object_id"] == "blue_mug"}
    handle_parts = {p["part_id"] for p in manifest["parts"] if "handle" in p["name"]}
    views = [_frame_labels(capture, i, dm) for i in range(len(dm.train_dataset))]
    index = max((i for i, (_, inst, _) in enumerate(views) if np.isin(inst, list(blue)).any()),
                key=lambda i: np.isin(views[i][2], list(handle_parts)).sum())
    _, instance, part = views[index]
    model.set_positives(["blue mug", "handle"])
    outputs = render_view(model, dm, index)
    return model, outputs, instance, part, blue, handle_parts


@pytest.mark.slow
def test_trained_relevancy_finds_the_blue_mug(mugs_query_view):
    model, outputs, instance, _, blue, _ = mugs_query_view
    mug = outputs["relevancy_0"][..., 0]
    y, x = np.unravel_index(int(mug.argmax()), tuple(mug.shape))
    assert instance[y, x] in blue, (y, x, instance[y, x], model.chosen_scales)


@pytest.mark.slow
def test_trained_relevancy_finds_handles(mugs_query_view):
    model, outputs, _, part, _, handle_parts = mugs_query_view
    handle = outputs["relevancy_1"][..., 0].flatten()
    top = torch.topk(handle, 20).indices.numpy()
    on_handle = np.isin(part.reshape(-1)[top], list(handle_parts)).mean()
    assert on_handle > 0.5, (on_handle, model.chosen_scales)


def test_language_ray_count_must_be_positive():
    from lerftogo_method.datamanager import LerfTogoDataManagerConfig

    with pytest.raises(ValueError, match="language_rays_per_batch"):
        LerfTogoDataManagerConfig(language_rays_per_batch=0).setup(device="cpu")


@pytest.mark.parametrize("sampling", ["uniform", "log-uniform", "mixed"])
def test_crop_sizes_follow_the_sampling(mugs_capture: Path, sampling):
    """``uniform`` draws crop sides evenly in pixels (median at the range's middle); ``log-uniform`` evenly in
    log size (median at the geometric mean), so small crops, where parts differ, get more rays; ``mixed`` half
    and half (median where the two distributions' mean CDF is 1/2, between the two)."""
    torch.set_num_threads(1)
    _, dm = _datamanager(mugs_capture, crop_sampling=sampling)
    n = 20000
    g = torch.Generator().manual_seed(0)
    h, w = dm.clip_geometry.height, dm.clip_geometry.width
    indices = torch.stack([torch.zeros(n, dtype=torch.long), torch.randint(0, h, (n,), generator=g),
                           torch.randint(0, w, (n,), generator=g)], dim=1)
    crop = dm.language_targets(indices)["clip_crop_angle"][:, 0] * float(dm.train_dataset.cameras.fy[0])
    lo, hi = dm.crop_range_px
    assert float(crop.min()) >= lo - 1e-3 and float(crop.max()) <= hi + 1e-3
    def cdf(x: float) -> float:
        linear, log = (x - lo) / (hi - lo), math.log(x / lo) / math.log(hi / lo)
        return {"uniform": linear, "log-uniform": log, "mixed": (linear + log) / 2}[sampling]

    a, b = lo, hi  # the distribution's median by bisection
    for _ in range(60):
        a, b = ((a + b) / 2, b) if cdf((a + b) / 2) < 0.5 else (a, (a + b) / 2)
    expected = (a + b) / 2
    assert abs(float(crop.median()) - expected) < 0.03 * (hi - lo), (float(crop.median()), expected, lo, hi)
    if sampling == "mixed":  # every other ray each way
        assert abs(float(crop[0::2].median()) - (lo + hi) / 2) < 0.03 * (hi - lo)
        assert abs(float(crop[1::2].median()) - (lo * hi) ** 0.5) < 0.03 * (hi - lo)


def test_crop_size_sampling_must_be_known():
    from lerftogo_method.datamanager import LerfTogoDataManagerConfig

    with pytest.raises(ValueError, match="crop_size_sampling"):
        LerfTogoDataManagerConfig(crop_size_sampling="linear").setup(device="cpu")  # type: ignore[arg-type]


# -- the language-only tail (schedule.geometry_steps) --------------------------------------------------------
def test_frozen_sample_cache_renders_each_pixel_once():
    from lerftogo_method.language_tail import FrozenSampleCache

    calls = []

    def render(ids_of):
        def fn(rows):
            calls.append(ids_of[rows].tolist())
            ids = ids_of[rows].float()
            return ids[:, None, None].expand(-1, 2, 1) * 1.0, ids[:, None, None].expand(-1, 2, 3) + 0.5, -ids[:, None, None].expand(-1, 2, 1)
        return fn

    cache = FrozenSampleCache(num_pixels=10, samples_per_ray=2, max_bytes=10**6)
    first = torch.tensor([3, 7, 3])
    w, p, d = cache.lookup(first, render(first))
    assert calls == [[3, 7, 3]] and cache.rendered == 3
    assert w.shape == (3, 2, 1) and p.shape == (3, 2, 3) and d.shape == (3, 2, 1)
    second = torch.tensor([7, 1, 3])
    w, p, d = cache.lookup(second, render(second))
    assert calls[-1] == [1]  # 7 and 3 come from the cache
    assert torch.equal(w[:, 0, 0], torch.tensor([7.0, 1.0, 3.0])) and torch.equal(p[:, 1, 2], torch.tensor([7.5, 1.5, 3.5]))
    assert torch.equal(d[:, 0, 0], -torch.tensor([7.0, 1.0, 3.0]))
    with pytest.raises(IndexError):
        cache.lookup(torch.tensor([10]), render(torch.tensor([10])))
    none = FrozenSampleCache(num_pixels=10, samples_per_ray=2, max_bytes=2 * 20 - 1)  # not one pixel's worth
    assert not none.enabled and none.capacity == 0
    none.lookup(first, render(first))
    none.lookup(first, render(first))
    assert calls[-2:] == [[3, 7, 3], [3, 7, 3]] and none.rendered == 6


def test_a_cache_smaller_than_the_capture_holds_the_pixels_that_fit_and_renders_the_rest_at_every_visit():
    from lerftogo_method.language_tail import FrozenSampleCache

    calls = []

    def render(ids_of, offset=0.0):
        def fn(rows):
            calls.append(ids_of[rows].tolist())
            ids = ids_of[rows].float() + offset
            return ids[:, None, None].expand(-1, 2, 1) * 1.0, ids[:, None, None].expand(-1, 2, 3) + 0.5, -ids[:, None, None].expand(-1, 2, 1)
        return fn

    cache = FrozenSampleCache(num_pixels=10, samples_per_ray=2, max_bytes=6 * 2 * 20 + 39)  # six pixels and change
    assert cache.enabled and cache.capacity == 6
    ids = torch.tensor([8, 2, 5, 9, 2])
    w, p, d = cache.lookup(ids, render(ids))
    assert calls == [[8, 2, 5, 9, 2]] and cache.rendered == 5
    assert torch.equal(w[:, 0, 0], ids.float()) and torch.equal(p[:, 1, 2], ids.float() + 0.5)
    # the second visit renders only the pixels beyond the capacity, and returns their new render (a new draw)
    w, p, d = cache.lookup(ids, render(ids, offset=100.0))
    assert calls[-1] == [8, 9] and cache.rendered == 7
    assert torch.equal(w[:, 0, 0], torch.tensor([108.0, 2.0, 5.0, 109.0, 2.0]))
    assert torch.equal(d[:, 1, 0], -torch.tensor([108.0, 2.0, 5.0, 109.0, 2.0]))
    held = torch.tensor([5, 0])
    cache.lookup(held, render(held))
    assert calls[-1] == [0] and cache.rendered == 8


@pytest.mark.parametrize("language_rays", [None, 24])
def test_the_tail_trains_language_alone_from_cached_frozen_samples(mugs_capture: Path, language_rays):
    """Past ``geometry_steps`` a step renders no colour, has only the language losses, leaves every geometry
    parameter without a gradient, renders a pixel's frozen geometry once, and feeds the language field the very
    samples a step before the tail would (sampler made deterministic to compare)."""
    from lerftogo_method.language_tail import PIXEL_ID, TRAIN_PIXELS

    torch.set_num_threads(1)
    config, dm = _datamanager(mugs_capture, rays=64, language_rays=language_rays)
    config.pipeline.model.schedule.geometry_steps = 200
    model = config.pipeline.model.setup(scene_box=dm.train_dataset.scene_box, num_train_data=len(dm.train_dataset),
                                        metadata=dm.train_dataset.metadata, device="cpu")
    height, width = int(dm.train_dataset.cameras.height[0]), int(dm.train_dataset.cameras.width[0])
    assert dm.train_dataset.metadata[TRAIN_PIXELS] == len(dm.train_dataset) * height * width
    ray_bundle, batch = dm.next_train(0)
    cam, y, x = (batch["indices"][:, i].long() for i in range(3))
    assert torch.equal(ray_bundle.metadata[PIXEL_ID][:, 0], (cam * height + y) * width + x)
    model.train()
    model.proposal_sampler.eval()  # no stratified jitter: both passes draw the same samples
    model.step = 199
    assert not model.geometry_frozen()
    before = model(model.collider(ray_bundle))
    model.step = 200
    assert model.geometry_frozen()
    tail = model(model.collider(ray_bundle))
    assert set(tail) == {"clip", "dino"}
    assert torch.allclose(tail["clip"], before["clip"], atol=1e-5) and torch.allclose(tail["dino"], before["dino"], atol=1e-5)
    losses = model.get_loss_dict(tail, batch, model.get_metrics_dict(tail, batch))
    assert set(losses) == {"clip_loss", "dino_loss"}
    sum(losses.values()).backward()
    assert all(p.grad is None for p in model.field.parameters()) and all(p.grad is None for p in model.proposal_networks.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.language_field.parameters())
    rendered = model.tail_rays_rendered
    supervised = ray_bundle.metadata[PIXEL_ID][-(language_rays or 64):]  # the language rays: the batch's last
    assert rendered == len(torch.unique(supervised)) <= (language_rays or 64)
    again = model(model.collider(ray_bundle))
    assert model.tail_rays_rendered == rendered  # every pixel came from the cache
    assert torch.allclose(again["clip"], tail["clip"]) and torch.allclose(again["dino"], tail["dino"])


def test_a_model_without_language_keeps_training_geometry_past_geometry_steps(mugs_capture: Path):
    from lerftogo_method.lerftogo_config import lerftogo_cpu_config

    torch.set_num_threads(1)
    config = lerftogo_cpu_config()
    dm_config = config.pipeline.datamanager
    dm_config.data = mugs_capture
    dm_config.train_num_rays_per_batch = 64
    dm_config.clip_extractor = None
    dm = dm_config.setup(device="cpu", test_mode="val")
    model = config.pipeline.model.setup(scene_box=dm.train_dataset.scene_box, num_train_data=len(dm.train_dataset),
                                        metadata=dm.train_dataset.metadata, device="cpu")
    ray_bundle, batch = dm.next_train(0)
    model.train()
    model.step = config.pipeline.model.schedule.geometry_steps + 1
    assert not model.geometry_frozen()
    outputs = model(model.collider(ray_bundle))
    assert "rgb" in outputs and "rgb_loss" in model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))


def test_geometry_steps_must_be_positive():
    from lerftogo_method.schedule import StagedScheduleConfig

    with pytest.raises(ValueError, match="geometry_steps"):
        StagedScheduleConfig(geometry_steps=0)
