import torch

from lerftogo_method.language_field import LanguageField, LanguageFieldConfig, render_clip, render_features


def _field(clip_dim=24):
    cfg = LanguageFieldConfig(num_levels=4, max_res=32, log2_hashmap_size=10, clip_hidden_dim=32, dino_hidden_dim=32)
    return LanguageField(cfg, clip_dim=clip_dim, aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))


def test_heads_shapes_normalisation_and_scale_dependence():
    torch.manual_seed(0)
    field = _field()
    pos = torch.rand(5, 7, 3) * 2 - 1
    feats = field.grid_features(pos)
    assert feats.shape == (5, 7, 8)
    clip_small = field.clip(feats, torch.full((5, 7, 1), 0.02))
    clip_large = field.clip(feats, torch.full((5, 7, 1), 0.20))
    assert clip_small.shape == (5, 7, 24)
    assert torch.allclose(clip_small.norm(dim=-1), torch.ones(5, 7), atol=1e-5)
    assert not torch.allclose(clip_small, clip_large)  # the CLIP head is scale-conditioned
    dino = field.dino(feats)
    assert dino.shape == (5, 7, 128)


def test_rendering_and_gradients_reach_the_language_grid_only():
    torch.manual_seed(0)
    field = _field()
    pos = torch.rand(4, 6, 3) * 2 - 1
    density_weights = torch.rand(4, 6, 1, requires_grad=True)
    feats = field.grid_features(pos)
    clip = render_clip(density_weights.detach(), field.clip(feats, torch.full((4, 6, 1), 0.05)))
    dino = render_features(density_weights.detach(), field.dino(feats))
    assert torch.allclose(clip.norm(dim=-1), torch.ones(4), atol=1e-5)
    (clip.sum() + dino.sum()).backward()
    assert field.encoding.hash_table.grad is not None and field.encoding.hash_table.grad.abs().sum() > 0
    assert density_weights.grad is None  # language supervision never moves geometry
