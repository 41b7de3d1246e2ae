import math

import pytest
import torch

from lerftogo_method.relevancy import relevancy, scale_search


def test_relevancy_matches_a_hand_computation():
    pos = torch.tensor([1.0, 0.0, 0.0])
    negs = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    e = torch.tensor([0.8, 0.6, 0.0])  # unit norm
    # pairwise softmax with scale 10: exp(8) / (exp(8) + exp(6)) vs exp(8) / (exp(8) + exp(0)); min is the first
    expected = math.exp(8) / (math.exp(8) + math.exp(6))
    assert relevancy(e, pos, negs).item() == pytest.approx(expected, rel=1e-6)
    # scaling the embedding does not change it (rendered embeddings are not unit length)
    assert relevancy(3 * e, pos, negs).item() == pytest.approx(expected, rel=1e-6)
    # equal similarity to positive and a negative -> 0.5
    assert relevancy(torch.tensor([1.0, 1.0, 0.0]), pos, negs).item() == pytest.approx(0.5)
    batch = torch.stack([e, torch.tensor([0.0, 1.0, 0.0])])
    out = relevancy(batch, pos, negs)
    assert out.shape == (2,) and out[0] > 0.5 > out[1]


def test_scale_search_picks_the_most_activated_scale_within_the_mask():
    pos = torch.tensor([1.0, 0.0])
    negs = torch.tensor([[0.0, 1.0]])
    # Two points; at scale 1 point 0 is strongly positive, at scale 2 point 1 is even more so.
    table = {1.0: torch.tensor([[1.0, 0.1], [0.0, 1.0]]), 2.0: torch.tensor([[0.0, 1.0], [1.0, 0.0]])}
    result = scale_search(lambda s: table[s], pos, negs, [1.0, 2.0])
    assert result.scale == 2.0  # activation at 2 (point 1: sigmoid(10)) beats scale 1 (sigmoid(9))
    masked = scale_search(lambda s: table[s], pos, negs, [1.0, 2.0], mask=torch.tensor([True, False]))
    assert masked.scale == 1.0
    assert masked.relevancy.shape == (2,)  # relevancy is returned for every point
    with pytest.raises(ValueError):
        scale_search(lambda s: table[s], pos, negs, [1.0], mask=torch.tensor([False, False]))


def test_subsampled_scale_search_agrees_with_the_exhaustive_search_at_a_fraction_of_the_cost():
    from lerftogo_method.relevancy import search_subset, subsampled_scale_search

    g = torch.Generator().manual_seed(0)
    n, dim, scales = 20_000, 16, [0.01 * (i + 1) for i in range(12)]
    pos = torch.nn.functional.normalize(torch.randn(dim, generator=g), dim=0)
    negs = torch.nn.functional.normalize(torch.randn(4, dim, generator=g), dim=-1)
    noise = {s: torch.randn(n, dim, generator=g) for s in scales}
    # A 2 % patch of points (an object) looks like the phrase most at scale 0.07, less at its neighbours.
    patch = torch.zeros(n, dtype=torch.bool)
    patch[5000:5400] = True
    background = 2.0 * negs[torch.arange(n) % 4]  # the rest of the scene reads as the canonical negatives
    table = {s: background + 0.3 * noise[s] + patch[:, None] * pos * 6.0 * math.exp(-((s - 0.07) / 0.02) ** 2)
             for s in scales}
    sizes = []

    def rel_at(s, index):
        e = table[s] if index is None else table[s][index]
        sizes.append(len(e))
        return relevancy(e, pos, negs)

    exhaustive = scale_search(lambda s: table[s], pos, negs, scales)
    fast = subsampled_scale_search(rel_at, n, scales, max_search_points=1000)
    assert fast.scale == exhaustive.scale == 0.07
    assert torch.allclose(fast.relevancy, exhaustive.relevancy)
    assert fast.activation == pytest.approx(exhaustive.activation)
    assert sizes == [1000] * len(scales) + [n]  # every scale on the subsample, the chosen one on all
    # A mask restricts both the search and the activation; the subset is an even, deterministic thinning.
    mask = torch.zeros(n, dtype=torch.bool)
    mask[:4000] = True
    considered, subset = search_subset(n, mask, 1000)
    assert len(considered) == 4000 and len(subset) == 1000 and bool(mask[subset].all())
    assert torch.equal(subset, search_subset(n, mask, 1000)[1])
    masked = subsampled_scale_search(rel_at, n, scales, mask=mask, max_search_points=1000)
    assert masked.activation == pytest.approx(float(masked.relevancy[:4000].max()))
    with pytest.raises(ValueError, match="no points"):
        subsampled_scale_search(rel_at, n, scales, mask=torch.zeros(n, dtype=torch.bool))


def test_a_search_approximation_picks_the_scale_and_the_exact_relevancy_is_rendered_at_it():
    from lerftogo_method.relevancy import subsampled_scale_search

    n, scales = 500, [0.05, 0.1, 0.2]
    peak = {0.05: 0.2, 0.1: 0.9, 0.2: 0.5}
    calls = []

    def exact(s, index):
        calls.append(("exact", s, None if index is None else len(index)))
        return torch.full((n if index is None else len(index),), peak[s])

    def approx(s, index):  # ranks the scales alike, at other values
        calls.append(("approx", s, None if index is None else len(index)))
        return torch.full((n if index is None else len(index),), peak[s] - 0.1)

    result = subsampled_scale_search(exact, n, scales, max_search_points=100, search_relevancy_at_scale=approx)
    assert result.scale == 0.1
    assert torch.equal(result.relevancy, torch.full((n,), 0.9))  # the exact function's values at the chosen scale
    assert calls == [("approx", s, 100) for s in scales] + [("exact", 0.1, None)]
    assert result.per_scale_activation.tolist() == pytest.approx([0.1, 0.8, 0.4])


@pytest.mark.parametrize("masked", [False, True])
def test_the_grasping_stages_table_search_and_the_embedding_search_agree(masked: bool):
    """One scale search: grasping's numpy entry point on a per-scale table and the plugin's on embeddings give the
    same scale, activation and relevancy, and the numpy argmax of the masked maxima the old one computed."""
    import numpy as np

    from grasping.scene import relevancy_scale_search

    gen = torch.Generator().manual_seed(0)
    scales = [0.02 * (k + 1) for k in range(7)]
    embeds = {s: torch.randn(500, 16, generator=gen) for s in scales}
    pos, negs = torch.randn(16, generator=gen), torch.randn(4, 16, generator=gen)
    mask = (torch.rand(500, generator=gen) < 0.3) if masked else None
    table = torch.stack([relevancy(embeds[s], pos, negs) for s in scales], dim=1).numpy()
    np_mask = None if mask is None else mask.numpy()

    from_embeddings = scale_search(lambda s: embeds[s], pos, negs, scales, mask=mask)
    from_table = relevancy_scale_search(table, scales, mask=np_mask)

    considered = table if np_mask is None else table[np_mask]
    expected = int(np.argmax(considered.max(axis=0)))
    assert from_table.scale == from_embeddings.scale == scales[expected]
    assert from_table.activation == from_embeddings.activation == float(considered.max(axis=0)[expected])
    assert np.array_equal(from_table.relevancy, from_embeddings.relevancy.numpy().astype(np.float64))
    assert np.array_equal(from_table.relevancy, table[:, expected])
    assert np.array_equal(from_table.per_scale_activation, from_embeddings.per_scale_activation.numpy().astype(np.float64))
    assert from_table.relevancy.dtype == from_table.per_scale_activation.dtype == np.float64
