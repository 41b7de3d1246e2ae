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
