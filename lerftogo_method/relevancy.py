"""LERF relevancy and scale search.

Relevancy of a language embedding ``e`` for a positive phrase ``p`` against canonical negatives
``n_1..n_K`` (LERF): for each negative, the pairwise softmax ``exp(s·e·p) / (exp(s·e·p) + exp(s·e·n_k))``
with temperature ``1/s`` (s = 10 as LERF); the relevancy is the minimum over negatives, so a point
is relevant only if it beats *every* generic phrase. Values lie in (0, 1); 0.5 means "no better than
'stuff'".

Scale search: CLIP semantics depend on how much context a crop holds, so a query is evaluated at a
grid of physical scales and the scale with the highest activation wins (the maximum over the points
considered — an optional mask restricts them, which is how a part query is conditioned on an object).
:func:`subsampled_scale_search` runs that search on an even subsample of the considered points and then
only the chosen scale on all of them: the activation is a maximum over many similar points (an object's
surface), which a few thousand of them estimate well, and a 30-scale search then costs about what two
full-resolution scales do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

CANONICAL_NEGATIVES: Tuple[str, ...] = ("object", "things", "stuff", "texture")
LERF_SOFTMAX_SCALE = 10.0


def relevancy(
    embeddings: Float[Tensor, "*bs D"],
    positive: Float[Tensor, "D"],
    negatives: Float[Tensor, "K D"],
    softmax_scale: float = LERF_SOFTMAX_SCALE,
) -> Float[Tensor, "*bs"]:
    """LERF relevancy (min over negatives of the pairwise softmax). Embeddings need not be normalised;
    they are normalised here so that rendered (averaged) embeddings behave like encoder outputs."""
    e = torch.nn.functional.normalize(embeddings.float(), dim=-1)
    pos = e @ torch.nn.functional.normalize(positive.float(), dim=-1)
    neg = e @ torch.nn.functional.normalize(negatives.float(), dim=-1).T
    return relevancy_from_cosines(pos, neg, softmax_scale)


def relevancy_from_cosines(positive: Float[Tensor, "*bs"], negatives: Float[Tensor, "*bs K"],
                           softmax_scale: float = LERF_SOFTMAX_SCALE) -> Float[Tensor, "*bs"]:
    """:func:`relevancy` from the embedding's cosines with the positive and with each negative (what a language
    field can read without forming the embedding: :class:`lerftogo_method.language_field.ClipReadout`). The two
    broadcast: (P, N) positives' cosines against (1, N, K) gives every positive's relevancy at once."""
    pairwise = torch.sigmoid(softmax_scale * (positive.unsqueeze(-1) - negatives))  # = exp(a) / (exp(a) + exp(b))
    return pairwise.min(dim=-1).values


@dataclass
class ScaleSearchResult:
    relevancy: Tensor
    """Relevancy at the chosen scale for every point/pixel (not only the masked ones)."""
    scale: float
    """The chosen scale (metres)."""
    activation: float
    """The maximum relevancy over the considered points at that scale."""
    per_scale_activation: Tensor


def search_over_scales(
    relevancy_at: Callable[[int], Float[Tensor, "*bs"]],
    scales: Sequence[float],
    mask: Optional[Bool[Tensor, "*bs"]] = None,
) -> ScaleSearchResult:
    """The scale search itself, written once: ``relevancy_at(i)`` is the relevancy at ``scales[i]`` (computed on
    demand, so only the best scale's is kept); the scale whose maximum over ``mask`` (or all) is highest wins,
    the first one on a tie. :func:`scale_search` runs it on embeddings, the grasping stage on its per-scale
    relevancy tables."""
    if len(scales) == 0:
        raise ValueError("scale search needs at least one scale")
    best: Optional[Tuple[float, float, Tensor]] = None
    activations = []
    for i, s in enumerate(scales):
        rel = relevancy_at(i)
        considered = rel if mask is None else rel[mask]
        if considered.numel() == 0:
            raise ValueError("the mask selects no points")
        act = float(considered.max())
        activations.append(act)
        if best is None or act > best[1]:
            best = (float(s), act, rel)
    assert best is not None
    return ScaleSearchResult(relevancy=best[2], scale=best[0], activation=best[1],
                             per_scale_activation=torch.tensor(activations, dtype=best[2].dtype))


def scale_search(
    embed_at_scale: Callable[[float], Float[Tensor, "*bs D"]],
    positive: Float[Tensor, "D"],
    negatives: Float[Tensor, "K D"],
    scales: Sequence[float],
    mask: Optional[Bool[Tensor, "*bs"]] = None,
    softmax_scale: float = LERF_SOFTMAX_SCALE,
) -> ScaleSearchResult:
    """Evaluate relevancy at each scale; keep the scale whose maximum over ``mask`` (or all) is highest."""
    return search_over_scales(lambda i: relevancy(embed_at_scale(float(scales[i])), positive, negatives, softmax_scale),
                              scales, mask)


DEFAULT_MAX_SEARCH_POINTS = 4096
"""Points (or rays) the subsampled scale search evaluates every scale on."""


def search_subset(num_points: int, mask: Optional[Bool[Tensor, "N"]] = None,
                  max_points: Optional[int] = DEFAULT_MAX_SEARCH_POINTS) -> Tuple[Int[Tensor, "M"], Int[Tensor, "K"]]:
    """(considered, subset): indices of the points the search considers (``mask``'s, or all), and of an
    even thinning of them to at most ``max_points`` (every k-th in order: deterministic, and a regular
    lattice on a raster-ordered image)."""
    device = mask.device if mask is not None else None
    considered = torch.arange(num_points, device=device) if mask is None else torch.nonzero(mask.reshape(-1)).reshape(-1)
    if considered.numel() == 0:
        raise ValueError("the mask selects no points")
    subset = considered
    if max_points is not None and considered.numel() > max_points:
        subset = considered[torch.linspace(0, considered.numel() - 1, int(max_points), device=considered.device).round().long()]
    return considered, subset


def subsampled_scale_search(
    relevancy_at_scale: Callable[[float, Optional[Int[Tensor, "K"]]], Float[Tensor, "*bs"]],
    num_points: int,
    scales: Sequence[float],
    mask: Optional[Bool[Tensor, "N"]] = None,
    max_search_points: Optional[int] = DEFAULT_MAX_SEARCH_POINTS,
    search_relevancy_at_scale: Optional[Callable[[float, Optional[Int[Tensor, "K"]]], Float[Tensor, "*bs"]]] = None,
) -> ScaleSearchResult:
    """LERF's scale search with every scale evaluated on a subsample only.

    ``relevancy_at_scale(s, index)`` returns the relevancy at scale ``s`` of the points ``index`` (all
    ``num_points`` when ``index`` is None). The scale whose maximum over the subsample of ``mask``'s points
    is highest wins; the relevancy of every point is then computed at that scale alone, and ``activation``
    is its maximum over all of ``mask``'s points. ``max_search_points=None`` searches on every point.
    ``search_relevancy_at_scale``, when given, replaces ``relevancy_at_scale`` for the search only (a cheaper
    approximation, e.g. fewer samples per ray); the chosen scale's relevancy is always ``relevancy_at_scale``'s.
    """
    if len(scales) == 0:
        raise ValueError("scale search needs at least one scale")
    considered, subset = search_subset(num_points, mask, max_search_points)
    search = search_relevancy_at_scale or relevancy_at_scale
    activations = torch.stack([search(float(s), subset).reshape(-1).max() for s in scales]).float().cpu()
    best = int(activations.argmax())
    full = relevancy_at_scale(float(scales[best]), None).reshape(-1)
    activation = float(full[considered.to(full.device)].max())
    return ScaleSearchResult(relevancy=full, scale=float(scales[best]), activation=activation,
                             per_scale_activation=activations)
