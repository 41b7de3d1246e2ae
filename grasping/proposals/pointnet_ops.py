"""The five point-cloud operators Contact-GraspNet's PointNet++ takes from torch_geometric, in plain torch + scipy.

``cgn-pytorch`` imports ``fps``, ``radius``, ``knn_interpolate``, ``global_max_pool`` and ``PointNetConv`` from
torch_geometric, whose sampling and neighbour searches need compiled extensions (torch_cluster) that have no wheel
for our torch. These stand-ins follow torch_geometric's documented semantics closely enough for the released
checkpoint: one batch, radius neighbours as on a GPU (the first ones in the cloud's order), max aggregation, and PointNetConv's default self-loops (every target
``i`` also hears source ``i``, as the network was trained). They are handed to cgn-pytorch only while it is imported
(:func:`stand_in_modules`); a real torch_geometric elsewhere in the process is left alone.

Deterministic where torch_geometric is random: farthest point sampling starts at the first point.
"""

from __future__ import annotations

import contextlib
import importlib.resources
import math
import types
from typing import Iterator, Optional

import numpy as np
import torch
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from lerftogo_method.module_stand_ins import modules_replaced

__all__ = ["PointNetConv", "fps", "global_max_pool", "knn_interpolate", "radius", "stand_in_modules"]


def _one_batch(*batches: Optional[torch.Tensor]) -> None:
    for b in batches:
        if b is not None and len(b) and int(b.max()) != int(b.min()):
            raise ValueError("these point-cloud operators handle one cloud at a time (a single batch index)")


def fps(pos: Float[torch.Tensor, "N 3"], batch: Optional[torch.Tensor] = None, ratio: float = 0.5,
        random_start: bool = False) -> Int[torch.Tensor, "M"]:
    """Farthest point sampling: ``ceil(ratio * N)`` indices, each the point farthest from those already taken."""
    _one_batch(batch)
    n = pos.shape[0]
    k = min(n, max(1, math.ceil(ratio * n - 1e-6)))
    p = pos.detach().to(torch.float64)
    out = torch.empty(k, dtype=torch.long)
    dist = torch.full((n,), float("inf"), dtype=torch.float64)
    last = 0
    for i in range(k):
        out[i] = last
        dist = torch.minimum(dist, ((p - p[last]) ** 2).sum(1))
        last = int(torch.argmax(dist))
    return out.to(pos.device)


def radius(x: Float[torch.Tensor, "N 3"], y: Float[torch.Tensor, "M 3"], r: float, batch_x: Optional[torch.Tensor] = None,
           batch_y: Optional[torch.Tensor] = None, max_num_neighbors: int = 32,
           block: int = 256) -> Int[torch.Tensor, "2 E"]:
    """For each ``y`` point, the ``x`` points within ``r``, at most ``max_num_neighbors`` of them: the first in
    ``x``'s order, as torch_geometric does on a GPU (where such networks are trained). Not the nearest: with
    radii of 8-32 cm and 64 neighbours the nearest would cover a much smaller ball than the network learnt on, so
    a caller whose cloud has some spatial order shuffles it first. Rows ``(index into y, index into x)``."""
    _one_batch(batch_x, batch_y)
    rows, cols = [], []
    for start in range(0, len(y), block):
        within = torch.cdist(y[start:start + block], x) < r  # (B, N)
        taken = within & (torch.cumsum(within.to(torch.int32), dim=1) <= max_num_neighbors)
        row, col = torch.nonzero(taken, as_tuple=True)
        rows.append(row + start)
        cols.append(col)
    return torch.stack([torch.cat(rows), torch.cat(cols)]) if rows else torch.zeros((2, 0), dtype=torch.long)


def knn_interpolate(x: Float[torch.Tensor, "N F"], pos_x: Float[torch.Tensor, "N 3"], pos_y: Float[torch.Tensor, "M 3"],
                    batch_x: Optional[torch.Tensor] = None, batch_y: Optional[torch.Tensor] = None,
                    k: int = 3) -> Float[torch.Tensor, "M F"]:
    """Features at ``pos_y``: the inverse-squared-distance-weighted mean of the ``k`` nearest ``x`` features."""
    _one_batch(batch_x, batch_y)
    k = min(k, pos_x.shape[0])
    _, idx = cKDTree(pos_x.detach().cpu().numpy()).query(pos_y.detach().cpu().numpy(), k=k, workers=-1)
    idx = torch.as_tensor(np.asarray(idx).reshape(len(pos_y), k), dtype=torch.long, device=x.device)
    sq = ((pos_x[idx] - pos_y[:, None]) ** 2).sum(-1, keepdim=True)  # (M, k, 1)
    w = 1.0 / torch.clamp(sq, min=1e-16)
    return (x[idx] * w).sum(1) / w.sum(1)


def global_max_pool(x: Float[torch.Tensor, "N F"], batch: Optional[torch.Tensor] = None) -> Float[torch.Tensor, "1 F"]:
    _one_batch(batch)
    return x.max(dim=0, keepdim=True).values


class PointNetConv(torch.nn.Module):
    """PointNet set abstraction: ``max_j local_nn([x_j, pos_j - pos_i])`` over each target ``i``'s edges, then
    ``global_nn``. ``edge_index`` rows are (source, target). With ``add_self_loops`` (the default), edges whose
    source and target indices are equal are dropped and ``(i, i)`` added for every ``i < min(N_source, N_target)``."""

    def __init__(self, local_nn: Optional[torch.nn.Module] = None, global_nn: Optional[torch.nn.Module] = None,
                 add_self_loops: bool = True) -> None:
        super().__init__()
        self.local_nn, self.global_nn, self.add_self_loops = local_nn, global_nn, add_self_loops

    def forward(self, x: Optional[torch.Tensor], pos, edge_index: Int[torch.Tensor, "2 E"]) -> torch.Tensor:
        x_src = x[0] if isinstance(x, tuple) else x
        pos_src, pos_dst = pos if isinstance(pos, tuple) else (pos, pos)
        src, dst = edge_index[0], edge_index[1]
        if self.add_self_loops:
            keep = src != dst
            loops = torch.arange(min(len(pos_src), len(pos_dst)), device=src.device)
            src, dst = torch.cat([src[keep], loops]), torch.cat([dst[keep], loops])
        msg = pos_src[src] - pos_dst[dst]
        if x_src is not None:
            msg = torch.cat([x_src[src], msg], dim=1)
        if self.local_nn is not None:
            msg = self.local_nn(msg)
        out = msg.new_zeros((len(pos_dst), msg.shape[1]))
        out = out.scatter_reduce(0, dst[:, None].expand_as(msg), msg, reduce="amax", include_self=False)
        return self.global_nn(out) if self.global_nn is not None else out


@contextlib.contextmanager
def stand_in_modules() -> Iterator[None]:
    """While importing cgn-pytorch: ``torch_geometric.nn`` (these operators), an empty ``meshcat`` (its
    visualiser, never used here) and ``importlib_resources`` (the standard library's) where absent. What was in
    ``sys.modules`` before is put back afterwards; the importer keeps the names it bound."""
    tg = types.ModuleType("torch_geometric")
    tg_nn = types.ModuleType("torch_geometric.nn")
    tg_conv = types.ModuleType("torch_geometric.nn.conv")
    for name in ("fps", "radius", "knn_interpolate", "global_max_pool"):
        setattr(tg_nn, name, globals()[name])
    tg_conv.PointNetConv = PointNetConv
    tg_nn.conv, tg.nn = tg_conv, tg_nn
    meshcat = types.ModuleType("meshcat")
    meshcat.geometry = types.ModuleType("meshcat.geometry")
    stand_ins = {"torch_geometric": tg, "torch_geometric.nn": tg_nn, "torch_geometric.nn.conv": tg_conv}
    for name, module in (("meshcat", meshcat), ("meshcat.geometry", meshcat.geometry),
                         ("importlib_resources", importlib.resources)):
        try:
            __import__(name)
        except ImportError:
            stand_ins[name] = module
    with modules_replaced(stand_ins):
        yield
