"""Unit tests of the geometry half of ``lerftogo``: schedule, depth ranking, gradient scaling, model set-up."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerftogo_method.depth_ranking import (
    DepthRankingPixelSamplerConfig,
    depth_ranking_loss,
    patch_neighbour_pairs,
)
from lerftogo_method.gradient_scaling import distance_gradient_scale, scale_gradients_by_distance
from lerftogo_method.schedule import StagedScheduleConfig


@pytest.mark.parametrize("step, expected", [(0, 0.0), (499, 0.0), (500, 0.0), (1250, 0.5), (2000, 1.0), (3000, 1.0)])
def test_staged_schedule_follows_the_paper(step, expected):
    assert StagedScheduleConfig().depth_weight(step) == pytest.approx(expected)


def test_language_starts_when_geometry_settles():
    sched = StagedScheduleConfig()
    assert not sched.language_active(499) and sched.language_active(500)
    assert StagedScheduleConfig(settle_steps=10, ramp_steps=0).depth_weight(10) == 1.0
    assert StagedScheduleConfig(language_start=42).language_start_step == 42
    with pytest.raises(ValueError):
        StagedScheduleConfig(settle_steps=-1)


def test_ranking_loss_zero_when_order_kept_positive_when_broken():
    mono = torch.tensor([1.0, 2.0, 3.0, 4.0])
    pairs = torch.tensor([[0, 1], [1, 2], [3, 2]])
    ordered = torch.tensor([0.5, 0.7, 0.9, 1.1])
    assert depth_ranking_loss(ordered, mono, pairs, margin=1e-3).item() == 0.0
    flipped = torch.tensor([0.7, 0.5, 0.9, 1.1], requires_grad=True)
    loss = depth_ranking_loss(flipped, mono, pairs, margin=1e-3)
    assert loss.item() == pytest.approx((0.2 + 1e-3) / 3)
    loss.backward()
    assert flipped.grad[0] > 0 and flipped.grad[1] < 0  # pushes the near pixel nearer, the far one farther
    # Equal rendered depths violate the margin; ties and missing (0) mono depth are ignored.
    assert depth_ranking_loss(torch.ones(4), mono, pairs, margin=0.01).item() == pytest.approx(0.01)
    tie = depth_ranking_loss(flipped.detach(), torch.tensor([1.0, 1.0, 0.0, 4.0]), pairs, margin=0.0)
    assert tie.item() == 0.0


def test_patch_pairs_are_pixel_neighbours_of_the_sampled_patches():
    from nerfstudio.data.pixel_samplers import PixelSampler

    cfg = DepthRankingPixelSamplerConfig(patch_size=4, patch_fraction=0.5, num_rays_per_batch=256)
    sampler = cfg.setup()
    torch.manual_seed(0)
    images = torch.rand(3, 20, 30, 3)
    batch = sampler.sample({"image": images, "image_idx": torch.arange(3), "mono_depth": torch.rand(3, 20, 30, 1)})
    idx, pairs = batch["indices"], batch["depth_ranking_pairs"]
    assert idx.shape == (256, 3) and batch["mono_depth"].shape == (256, 1)
    assert sampler.num_patches == 8 and pairs.shape == (8 * 2 * 4 * 3, 2)
    a, b = idx[pairs[:, 0]], idx[pairs[:, 1]]
    assert (a[:, 0] == b[:, 0]).all()
    assert ((a[:, 1:] - b[:, 1:]).abs().sum(dim=1) == 1).all()
    assert pairs.max() < sampler.num_patch_rays
    assert (idx[:, 1] < 20).all() and (idx[:, 2] < 30).all()
    assert isinstance(sampler, PixelSampler)
    assert patch_neighbour_pairs(1, 2).tolist() == [[0, 1], [2, 3], [0, 2], [1, 3]]


def test_gradient_scaling_shrinks_near_samples_only():
    from nerfstudio.cameras.rays import Frustums, RaySamples

    starts = torch.tensor([[0.01], [0.05], [0.5], [2.0]]).view(1, 4, 1)
    ends = starts + 0.02
    frustums = Frustums(origins=torch.zeros(1, 4, 3), directions=torch.ones(1, 4, 3), starts=starts, ends=ends, pixel_area=torch.ones(1, 4, 1))
    samples = RaySamples(frustums=frustums)
    density = torch.ones(1, 4, 1, requires_grad=True)
    rgb = torch.ones(1, 4, 3, requires_grad=True)
    out = scale_gradients_by_distance({"density": density, "rgb": rgb}, samples, reference_distance=0.3)
    assert torch.equal(out["density"], density)  # forward is the identity
    (out["density"].sum() + out["rgb"].sum()).backward()
    mid = (starts + ends) / 2
    expected = torch.clamp((mid / 0.3) ** 2, max=1.0).view(4)
    assert torch.allclose(density.grad.view(4), expected)
    assert torch.allclose(rgb.grad[0, :, 0], expected)
    assert density.grad.view(4)[2:].eq(1.0).all() and density.grad.view(4)[0] < 0.01
    assert distance_gradient_scale(torch.tensor([0.15]), 0.3).item() == pytest.approx(0.25)


def _tiny_model(**overrides):
    from nerfstudio.data.scene_box import SceneBox

    from lerftogo_method.lerftogo_model import LerfTogoModelConfig

    cfg = LerfTogoModelConfig(**{"num_levels": 4, "max_res": 64, "log2_hashmap_size": 12, "large_heads": False, **overrides})
    return cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=4,
                     metadata={"scene_units_per_metre": 2.0})


def test_model_uses_our_hash_grids_and_never_downloads_lpips(tmp_path, monkeypatch):
    from nerfstudio.field_components.encodings import HashEncoding as NerfstudioHashEncoding

    from lerftogo_method.hash_encoding import HashEncoding
    from lerftogo_method.lazy_metrics import LazyLPIPS, LazyPSNR

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    model = _tiny_model()
    assert not any(isinstance(m, NerfstudioHashEncoding) for m in model.modules())
    ours = [m for m in model.modules() if isinstance(m, HashEncoding)]
    assert len({id(m) for m in ours}) == 3  # field + two proposal networks
    for net in model.proposal_networks:
        assert net.encoding is net.mlp_base[0]  # shared references survive the swap
    assert isinstance(model.lpips, LazyLPIPS)
    assert torch.isnan(model.lpips(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16)))
    assert not any("lpips" in k or "psnr" in k for k in model.state_dict())
    assert model.scene_units_per_metre == 2.0
    # PSNR and SSIM are torchmetrics' own, built on the first call
    assert isinstance(model.psnr, LazyPSNR)
    a, b = torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16)
    mse = float(((a - b) ** 2).mean())
    assert float(model.psnr(a, b)) == pytest.approx(-10 * np.log10(mse), rel=1e-5)
    from torchmetrics.functional import structural_similarity_index_measure

    assert float(model.ssim(a, b)) == pytest.approx(float(structural_similarity_index_measure(a, b)))


def test_a_render_can_take_fewer_samples_per_ray():
    """``RenderRequest.samples_per_ray`` renders with its own counts through a separate sampler; the trained one and
    the training counts are untouched."""
    from nerfstudio.cameras.rays import RayBundle

    from lerftogo_method.lerftogo_model import RenderRequest

    model = _tiny_model()
    model.eval()
    own = model.proposal_sampler
    trained = (*own.num_proposal_samples_per_ray, own.num_nerf_samples_per_ray)
    assert model.sampler_for(None) is own and model.sampler_for(trained) is own
    fewer = model.sampler_for((8, 4, 6))
    assert fewer is not own and model.sampler_for((8, 4, 6)) is fewer  # built once
    assert (tuple(fewer.num_proposal_samples_per_ray), fewer.num_nerf_samples_per_ray) == ((8, 4), 6)
    assert not fewer.training
    with pytest.raises(ValueError, match="3 positive counts"):
        model.sampler_for((8, 4))
    seen = []
    forward = model.field.forward

    def spy(ray_samples, compute_normals=False):
        seen.append(int(ray_samples.shape[-1]))
        return forward(ray_samples, compute_normals=compute_normals)

    model.field.forward = spy
    h, w = 3, 4
    bundle = RayBundle(origins=torch.zeros(h, w, 3), directions=torch.nn.functional.normalize(torch.rand(h, w, 3) + 0.1, dim=-1),
                       pixel_area=torch.ones(h, w, 1), camera_indices=torch.zeros(h, w, 1, dtype=torch.long))
    out = model.render_camera(bundle, RenderRequest(samples_per_ray=(8, 4, 6)))
    assert out["depth"].shape == (h, w, 1) and seen == [6]
    model.render_camera(bundle)
    assert seen == [6, trained[-1]]
    assert (*own.num_proposal_samples_per_ray, own.num_nerf_samples_per_ray) == trained


def test_modules_replaced_restores_what_was_there():
    """A stand-in is visible only inside the block; a name that was absent is absent again, one that was present
    maps to its own module again."""
    import sys
    import types

    from lerftogo_method.module_stand_ins import modules_replaced

    absent, present = "lerftogo_no_such_module", "json"
    real_json = __import__(present)
    stand_ins = {absent: types.ModuleType(absent), present: types.ModuleType(present)}
    with modules_replaced(stand_ins):
        assert __import__(absent) is stand_ins[absent]
        assert __import__(present) is stand_ins[present]
    assert absent not in sys.modules
    assert sys.modules[present] is real_json


def test_building_the_model_does_not_import_torchmetrics():
    """A query start loads a trained model and never evaluates an image metric: torchmetrics (seconds to import)
    stays out until a metric is called."""
    import subprocess
    import sys

    code = ("import sys, torch\n"
            "from nerfstudio.data.scene_box import SceneBox\n"
            "from lerftogo_method.lerftogo_model import LerfTogoModelConfig\n"
            "cfg = LerfTogoModelConfig(num_levels=4, max_res=64, log2_hashmap_size=12, large_heads=False)\n"
            "m = cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=4, metadata={})\n"
            "print(sorted(n for n in sys.modules if n.startswith('torchmetrics')))\n"
            "m.psnr(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))\n"
            "print(hasattr(sys.modules['torchmetrics'], '__version__'), 'stand-in' in (sys.modules['torchmetrics.image'].__doc__ or ''))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert lines[-2] == "[]"
    assert lines[-1] == "True False"  # the real torchmetrics after the first metric call, not a stand-in


def test_every_scene_contraction_is_the_fast_one_with_the_same_values():
    from nerfstudio.field_components.spatial_distortions import SceneContraction

    from lerftogo_method.contraction import LinfSceneContraction

    model = _tiny_model()
    users = [model.field, *model.proposal_networks]
    assert all(isinstance(m.spatial_distortion, LinfSceneContraction) for m in users)
    assert len({id(m.spatial_distortion) for m in users}) == 1  # still one shared contraction
    assert not any(type(m) is SceneContraction for m in model.modules())
    x = torch.randn(4096, 8, 3) * 3  # inside and outside the unit cube, and exact ties
    x[0, 0] = torch.tensor([2.0, -2.0, 1.0])
    x[0, 1] = torch.tensor([0.5, 0.5, -0.5])
    assert torch.equal(model.field.spatial_distortion(x), SceneContraction(order=float("inf"))(x))
    assert sum(v.numel() for k, v in model.state_dict().items() if "spatial_distortion" in k) == 0  # checkpoints unchanged


def test_far_plane_is_metric_and_bounds_every_sample():
    from nerfstudio.cameras.rays import RayBundle

    import yaml

    from lerftogo_method.lerftogo_config import lerftogo_cpu_config, lerftogo_paper_config
    from lerftogo_method.lerftogo_model import TABLETOP_FAR_PLANE_M, LerfTogoModelConfig

    model = _tiny_model(far_plane_m=1.5)
    assert model.collider.far_plane == 3.0  # 1.5 m at 2 scene units per metre
    assert _tiny_model().collider.far_plane == 1000.0  # unset: Nerfacto's, in scene units
    assert lerftogo_cpu_config().pipeline.model.far_plane_m == TABLETOP_FAR_PLANE_M
    assert lerftogo_paper_config().pipeline.model.far_plane_m == TABLETOP_FAR_PLANE_M
    # A config.yml written before the setting existed loads without it: the model renders as it was trained.
    text = yaml.dump(LerfTogoModelConfig(far_plane_m=2.0)).replace("far_plane_m: 2.0\n", "")
    assert "far_plane_m" not in text and yaml.load(text, Loader=yaml.Loader).far_plane_m is None
    with pytest.raises(ValueError, match="far_plane_m"):
        _tiny_model(far_plane_m=0.0)
    model.eval()
    n = 16
    bundle = RayBundle(origins=torch.zeros(n, 3), directions=torch.nn.functional.normalize(torch.randn(n, 3), dim=-1),
                       pixel_area=torch.ones(n, 1), camera_indices=torch.zeros(n, 1, dtype=torch.long))
    bundle = model.collider(bundle)
    samples, _, _ = model.proposal_sampler(bundle, density_fns=model.density_fns)
    assert float(samples.frustums.ends.max()) <= 3.0 + 1e-5


def test_large_heads_widen_the_mlps():
    small, large = _tiny_model(), _tiny_model(large_heads=True)
    assert large.config.hidden_dim == 128 and small.config.hidden_dim == 64
    assert sum(p.numel() for p in large.field.parameters()) > sum(p.numel() for p in small.field.parameters())


def test_model_forward_and_ranking_loss_on_a_batch():
    from nerfstudio.cameras.rays import RayBundle

    model = _tiny_model()
    model.train()
    n = 32
    origins = torch.zeros(n, 3)
    directions = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    bundle = RayBundle(origins=origins, directions=directions, pixel_area=torch.ones(n, 1), camera_indices=torch.zeros(n, 1, dtype=torch.long),
                       nears=torch.zeros(n, 1), fars=torch.ones(n, 1) * 2, metadata={"directions_norm": torch.ones(n, 1)})
    outputs = model(bundle)
    batch = {"image": torch.rand(n, 3), "mono_depth": torch.rand(n, 1) + 0.1, "depth_ranking_pairs": patch_neighbour_pairs(2, 4)}
    model.step = 0
    assert "depth_ranking_loss" not in model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))
    model.step = 10_000
    losses = model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))
    assert losses["depth_ranking_loss"].requires_grad
    sum(losses.values()).backward()
    assert next(iter(model.field.mlp_base.parameters())).grad is not None
