import pytest
import torch

from lerftogo_method.language_field import (ClipReadout, LanguageField, LanguageFieldConfig, render_clip,
                                            render_clip_head, render_features, top_weight_samples)


def _field(clip_dim=24, dino_grid=False, clip_num_layers=3):
    cfg = LanguageFieldConfig(num_levels=4, max_res=32, log2_hashmap_size=10, clip_hidden_dim=32, dino_hidden_dim=32,
                              dino_grid=dino_grid, clip_num_layers=clip_num_layers)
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
    clip = render_clip_head(density_weights.detach(), field.clip_head(feats, torch.full((4, 6, 1), 0.05)))
    dino = render_features(density_weights.detach(), field.dino(feats))
    assert torch.allclose(clip.norm(dim=-1), torch.ones(4), atol=1e-5)
    (clip.sum() + dino.sum()).backward()
    assert field.encoding.hash_table.grad is not None and field.encoding.hash_table.grad.abs().sum() > 0
    assert density_weights.grad is None  # language supervision never moves geometry


def test_a_dino_grid_of_its_own_takes_only_the_dino_loss():
    """With ``dino_grid`` the CLIP loss moves the CLIP grid only and the DINO loss the DINO grid only, so weighting
    one loss up cannot take detail from the other; without it both pull the one shared grid (LERF)."""
    torch.manual_seed(0)
    pos = torch.rand(4, 6, 3) * 2 - 1
    weights = torch.rand(4, 6, 1)
    own = _field(dino_grid=True)
    feats = own.grid_features(pos)
    assert feats.shape == (4, 6, own.grid_dim) and own.grid_dim == 2 * own.encoding.get_out_dim()
    render_clip_head(weights, own.clip_head(feats, torch.full((4, 6, 1), 0.05))).sum().backward()
    assert own.encoding.hash_table.grad.abs().sum() > 0
    assert own.dino_encoding.hash_table.grad is None or own.dino_encoding.hash_table.grad.abs().sum() == 0
    own.zero_grad(set_to_none=True)
    render_features(weights, own.dino(own.grid_features(pos))).sum().backward()
    assert own.dino_encoding.hash_table.grad.abs().sum() > 0
    assert own.encoding.hash_table.grad is None or own.encoding.hash_table.grad.abs().sum() == 0
    shared = _field()
    assert shared.dino_encoding is None and shared.grid_dim == shared.encoding.get_out_dim()
    render_features(weights, shared.dino(shared.grid_features(pos))).sum().backward()
    assert shared.encoding.hash_table.grad.abs().sum() > 0


def test_top_weight_samples_keeps_each_rays_heaviest_samples():
    weights = torch.tensor([[0.125, 0.5, 0.0, 0.25], [0.0, 0.0, 0.75, 0.0625]])[..., None]  # 2 rays, 4 samples
    positions = torch.arange(2 * 4 * 3, dtype=torch.float32).view(2, 4, 3)
    dist = torch.arange(8, dtype=torch.float32).view(2, 4, 1)
    w, p, d = top_weight_samples(2, weights, positions, dist)
    assert w.shape == (2, 2, 1) and p.shape == (2, 2, 3) and d.shape == (2, 2, 1)
    assert sorted(w[0, :, 0].tolist()) == [0.25, 0.5] and sorted(w[1, :, 0].tolist()) == [0.0625, 0.75]
    for ray in range(2):  # positions and distances travel with their weights
        for j in range(2):
            sample = int((weights[ray, :, 0] == w[ray, j, 0]).nonzero()[0])
            assert torch.equal(p[ray, j], positions[ray, sample]) and d[ray, j, 0] == dist[ray, sample, 0]
    # k = 0 or k >= samples keeps everything, untouched.
    for k in (0, 4, 9):
        kept = top_weight_samples(k, weights, positions)
        assert kept[0] is weights and kept[1] is positions


def test_top_weight_samples_can_keep_each_rays_total_weight():
    weights = torch.tensor([[0.125, 0.5, 0.0, 0.25], [0.0, 0.0, 0.75, 0.0625]])[..., None]
    values = torch.ones(2, 4, 5)
    w, v = top_weight_samples(2, weights, values, keep_total=True)
    torch.testing.assert_close(w.sum(dim=(-2, -1)), weights.sum(dim=(-2, -1)))
    # A constant feature renders as the whole weight times that feature, as with every sample.
    torch.testing.assert_close(render_features(w, v), render_features(weights, values))
    torch.testing.assert_close(w[0, :, 0] / w[0, :, 0].sum(), torch.tensor([0.5, 0.25]) / 0.75)


def test_the_one_pass_renderer_equals_normalise_then_render_with_the_same_gradients():
    torch.manual_seed(0)
    raw = (torch.randn(64, 8, 24) * torch.rand(64, 8, 1) * 3).requires_grad_()
    weights = torch.rand(64, 8, 1)
    weights[0] = 0.0  # a ray that hit nothing
    ref = render_clip(weights, torch.nn.functional.normalize(raw, dim=-1))
    fused = render_clip_head(weights, raw)
    assert torch.allclose(fused, ref, atol=1e-6)
    target = torch.randn(64, 24)
    (g_ref,) = torch.autograd.grad((ref * target).sum(), raw)
    (g_fused,) = torch.autograd.grad((fused * target).sum(), raw)
    assert torch.allclose(g_fused, g_ref, atol=1e-5)


@pytest.mark.parametrize("clip_dim,dino_grid,layers", [(24, False, 3), (64, False, 3), (64, True, 3), (64, False, 1)])
def test_the_folded_readout_gives_the_cosines_of_the_normalised_and_rendered_head(clip_dim, dino_grid, layers):
    """:class:`ClipReadout` reads a query's cosines off the CLIP head's last hidden layer: the same values as forming
    each sample's unit embedding (points) or the rendered embedding (rays), for every direction, on a ray whose
    samples nearly cancel and on one that hit nothing; in the head's own basis (output 24 wide, hidden 32) and in
    the 33 dimensions a 64-wide output spans; with the DINO grid's features beside the CLIP grid's; and a head of one
    layer (its input is the hidden vector)."""
    torch.manual_seed(0)
    field = _field(clip_dim=clip_dim, dino_grid=dino_grid, clip_num_layers=layers)
    with torch.no_grad():  # a bias as large as the weights' output: its part outside W's columns must count
        field.clip_net.layers[-1].bias.copy_(torch.randn(clip_dim))
    directions = torch.randn(5, clip_dim)
    unit = torch.nn.functional.normalize(directions, dim=-1)
    readout = field.clip_readout(directions)
    feats = field.grid_features(torch.rand(64, 8, 3) * 2 - 1).detach()
    scale = torch.full((64, 8, 1), 0.07)
    hidden = field.clip_hidden(feats, 0.07)
    raw = field.clip_head(feats, scale).detach()
    width = 32 if layers > 1 else 8 + 1  # the hidden layer, or the 4 levels x 2 features + the scale
    assert hidden.shape == (64, 8, width)
    assert isinstance(readout, ClipReadout) and readout.width == min(clip_dim, width + 1)
    torch.testing.assert_close(readout.cosines(hidden[:, 0]), field.clip(feats[:, 0], scale[:, 0]) @ unit.T,
                               atol=2e-6, rtol=0)
    weights = torch.rand(64, 8, 1)
    weights[0] = 0.0
    torch.testing.assert_close(readout.cosines(hidden, weights), render_clip_head(weights, raw) @ unit.T,
                               atol=2e-6, rtol=0)
    # a ray whose two samples point largely opposite ways (the second's hidden vector is chosen to give about minus
    # the first's embedding): the rendered sum is short, its cosines still those of the sum
    last = field.clip_net.layers[-1]
    w_, b_ = last.weight.detach(), last.bias.detach()
    h1 = 10 * torch.rand(width)
    h2 = -h1 - 2 * torch.linalg.pinv(w_) @ b_
    h = torch.stack([h1, h2])[None]
    e = h @ w_.T + b_
    assert torch.nn.functional.cosine_similarity(e[0, 0], e[0, 1], dim=0) < -0.5
    weights = torch.tensor([[[1.0], [0.9]]])
    ref = render_clip_head(weights, e.detach()) @ unit.T
    torch.testing.assert_close(readout.cosines(h, weights), ref, atol=2e-6, rtol=0)


@pytest.mark.parametrize("clip_dim,dino_grid,layers", [(64, False, 3), (24, True, 3), (64, False, 1)])
def test_the_heads_last_layers_on_the_rays_render_what_the_samples_outputs_do_with_the_same_gradients(clip_dim, dino_grid, layers):
    """Training renders CLIP and DINO with each head's last layer applied once per ray (:meth:`LanguageField.render_clip`,
    :meth:`LanguageField.render_dino`): the same rendered values and the same gradients on every parameter of the
    field as forming every sample's output first, for a head of three layers and of one (CLIP's last layer is then
    its only one), a hidden layer narrower than the output and one wider, with a ray that hit nothing and sample
    scales that differ along a ray."""
    torch.manual_seed(0)
    field = _field(clip_dim=clip_dim, dino_grid=dino_grid, clip_num_layers=layers)
    with torch.no_grad():
        field.clip_net.layers[-1].bias.copy_(torch.randn(clip_dim))
        field.dino_net.layers[-1].bias.copy_(torch.randn(field.config.dino_dim))
    pos = torch.rand(64, 8, 3) * 2 - 1
    weights = torch.rand(64, 8, 1) ** 3
    weights[0] = 0.0
    scale = 0.02 + 0.2 * torch.rand(64, 8, 1)
    clip_target, dino_target = torch.randn(64, clip_dim), torch.randn(64, field.config.dino_dim)

    def losses(per_ray: bool):
        field.zero_grad(set_to_none=True)
        feats = field.grid_features(pos)
        if per_ray:
            clip, dino = field.render_clip(weights, feats, scale), field.render_dino(weights, feats)
        else:
            clip, dino = render_clip_head(weights, field.clip_head(feats, scale)), render_features(weights, field.dino(feats))
        (torch.nn.functional.huber_loss(clip, clip_target, delta=1.25) + ((dino - dino_target) ** 2).mean()).backward()
        return clip.detach(), dino.detach(), {n: p.grad.clone() for n, p in field.named_parameters() if p.grad is not None}

    clip_ref, dino_ref, grads_ref = losses(per_ray=False)
    clip, dino, grads = losses(per_ray=True)
    torch.testing.assert_close(clip, clip_ref, atol=2e-6, rtol=0)
    torch.testing.assert_close(dino, dino_ref, atol=2e-5, rtol=1e-5)
    assert clip.shape == (64, clip_dim) and dino.shape == (64, field.config.dino_dim)
    assert sorted(grads) == sorted(grads_ref) and len(grads) > 4
    for name, ref in grads_ref.items():
        torch.testing.assert_close(grads[name], ref, atol=1e-6, rtol=1e-4, msg=lambda m: f"{name}: {m}")
