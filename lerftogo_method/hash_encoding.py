"""Pure-torch multiresolution hash encoding (Instant-NGP) with a hand-written backward.

nerfstudio's torch fallback (``HashEncoding(implementation="torch")``) indexes the table eight times per
call; autograd then builds eight dense zero gradients of the whole table and scatters into each of them.
Here one autograd ``Function`` computes every level's eight corner indices and trilinear weights in one
pass vectorised over points, levels and corners, gathers once from the table and, in backward,
accumulates the table gradient with a single ``index_add_``/``scatter_add_`` into a single zero tensor.
The gradient w.r.t. the positions is computed analytically, and only when the positions require grad.

Conventions (per level ``l`` with resolution ``N_l``):

* ``N_l = floor(min_res * b**l)`` with ``b = exp((ln max_res - ln min_res) / (num_levels - 1))`` (``b = 1``
  for one level), evaluated in float64 with a 1e-6 tolerance so that the finest level is exactly
  ``max_res`` (float32 rounding, as in nerfstudio, can give ``max_res - 1``).
* A position ``x`` in ``[0, 1]^3`` maps to ``x * N_l``; the lattice has vertices ``0..N_l`` per axis, so
  ``x = 0`` and ``x = 1`` are vertices. Coordinates outside ``[0, 1]`` are clamped to it and NaN reads
  as 0 (their gradient w.r.t. the position is zero), so no index can leave the table.
* Dense vs hashed: a level whose lattice has ``(N_l + 1)**3 <= 2**log2_hashmap_size`` vertices uses dense,
  collision-free indexing ``i + j (N_l + 1) + k (N_l + 1)**2``. Finer levels use the Instant-NGP spatial hash
  ``(i * 1) xor (j * 2654435761) xor (k * 805459861) mod T`` with ``T = 2**log2_hashmap_size``. Because
  ``T`` is a power of two, ``mod T`` is a bit mask that distributes over xor and products, so each axis
  term is masked on its own and the primes are stored reduced mod ``T``: the result is bit-identical to
  the full-width hash, products stay below ``(max_res + 1) * T`` (no int64 overflow), and the index math
  runs in int32 whenever that and ``num_levels * T`` fit (else in int64). Resolutions grow with the level, so dense levels come first.
* The table is one ``(num_levels * T, features_per_level)`` parameter named ``hash_table`` (nerfstudio's
  name and layout); level ``l`` owns rows ``[l T, (l + 1) T)``, dense levels use their first
  ``(N_l + 1)**3`` rows.
* Output features are level-major: ``[level0_f0, level0_f1, level1_f0, ...]``, like nerfstudio's.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Tuple

import torch
from jaxtyping import Float, Int
from nerfstudio.field_components.encodings import Encoding
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

#: Instant-NGP's per-axis hashing primes (the first is 1 so that x-neighbours stay close in memory).
HASH_PRIMES = (1, 2654435761, 805459861)

# Columns of the packed per-level constants (see `make_level_params`).
_RES, _MUL, _MASK, _OFFSET = 0, slice(1, 4), 4, 5


def level_resolutions(num_levels: int, min_res: int, max_res: int) -> list[int]:
    """Per-level lattice resolutions ``N_l = floor(min_res * b**l)`` (float64, 1e-6 tolerance)."""
    if num_levels < 1:
        raise ValueError("num_levels must be >= 1")
    growth = math.exp((math.log(max_res) - math.log(min_res)) / (num_levels - 1)) if num_levels > 1 else 1.0
    return [int(math.floor(min_res * growth**level + 1e-6)) for level in range(num_levels)]


def make_level_params(resolutions: list[int], log2_hashmap_size: int) -> Tuple[Int[Tensor, "num_levels 6"], int]:
    """Pack the per-level integer constants into one tensor; also return the number of dense levels.

    Columns: ``N_l``, three axis multipliers, a bit mask and the level's first table row. Dense levels
    get strides ``(1, N + 1, (N + 1)**2)`` (corner index = sum of axis terms) and mask ``-1`` (all bits);
    hashed levels get the primes reduced mod ``T`` (corner index = xor of axis terms) and mask ``T - 1``.
    One small tensor keeps the forward free of host-to-device copies.
    """
    table_size = 2**log2_hashmap_size
    num_levels = len(resolutions)
    if min(resolutions) < 1:
        raise ValueError("every level needs a resolution >= 1")
    if any(b < a for a, b in zip(resolutions, resolutions[1:])):
        raise ValueError("resolutions must be non-decreasing")  # keeps the dense levels a prefix
    # Largest intermediate: (N + 1) * (reduced prime < T) for the axis terms, L * T for the final rows.
    small = (max(resolutions) + 1) * table_size < 2**31 and num_levels * table_size < 2**31
    if (max(resolutions) + 1) * table_size >= 2**63:
        raise ValueError("max_res * 2**log2_hashmap_size too large for int64 index math")
    rows = []
    num_dense = 0
    for level, res in enumerate(resolutions):
        side = res + 1
        offset = level * table_size
        if side**3 <= table_size:
            num_dense += 1
            rows.append([res, 1, side, side * side, -1, offset])
        else:
            rows.append([res, *(p & (table_size - 1) for p in HASH_PRIMES), table_size - 1, offset])
    return torch.tensor(rows, dtype=torch.int32 if small else torch.int64), num_dense


def _corners(
    positions: Float[Tensor, "n 3"], level_params: Int[Tensor, "num_levels 6"], num_dense: int
) -> Tuple[Int[Tensor, "num_levels 8 n"], Float[Tensor, "num_levels 8 n"], Float[Tensor, "num_levels 3 2 n"]]:
    """Table rows and trilinear weights of each level's eight cell corners, plus per-axis weights.

    Work is laid out level/corner-major and point-minor, so every elementwise op runs over a long
    contiguous point axis (broadcasting over tiny trailing dims is several times slower on CPU).
    Corner ``c = 4 a + 2 b + d`` is the vertex ``(i + a, j + b, k + d)``; its weight is
    ``w[:, 0, a] * w[:, 1, b] * w[:, 2, d]`` with per-axis weights ``w[:, axis, 0] = 1 - frac`` and
    ``w[:, axis, 1] = frac``.
    """
    n = positions.shape[0]
    num_levels = level_params.shape[0]
    res_f = level_params[:, _RES].to(positions.dtype)[:, None, None]  # [L, 1, 1]
    # NaN would become an arbitrary int and index out of the table: map it to 0 (with zero gradient).
    scaled = positions.nan_to_num(0.0).clamp(0.0, 1.0).t()[None] * res_f  # [L, 3, n]
    # Lower corner; capping it at N - 1 keeps x == 1 inside the last cell (with frac == 1).
    lower = torch.minimum(torch.floor(scaled), res_f - 1.0)
    frac = scaled - lower
    axis_w = torch.stack((1.0 - frac, frac), dim=2)  # [L, 3, 2, n]
    wx, wy, wz = axis_w.unbind(dim=1)  # each [L, 2, n]
    corner_w = wx[:, :, None, None] * (wy[:, :, None] * wz[:, None])[:, None]  # [L, 2, 2, 2, n]

    # Axis terms at offsets 0 and 1, masked per level; the level's first row rides on the x term (its
    # bits lie above the mask, so adding it commutes with both the sum and the xor below).
    mult = level_params[:, _MUL, None]  # [L, 3, 1]
    base = lower.to(level_params.dtype) * mult
    terms = torch.stack((base, base + mult), dim=2)  # [L, 3, 2, n]
    terms &= level_params[:, _MASK, None, None, None]
    terms[:, 0] += level_params[:, _OFFSET, None, None]
    tx, ty, tz = terms.unbind(dim=1)  # each [L, 2, n]

    index = torch.empty((num_levels, 2, 2, 2, n), dtype=level_params.dtype, device=positions.device)
    if num_dense > 0:  # dense levels: mixed-radix sum
        d = slice(0, num_dense)
        torch.add((tx[d, :, None] + ty[d, None])[:, :, :, None], tz[d, None, None], out=index[d])
    if num_dense < num_levels:  # hashed levels: xor
        h = slice(num_dense, num_levels)
        xy = torch.bitwise_xor(tx[h, :, None], ty[h, None])
        torch.bitwise_xor(xy[:, :, :, None], tz[h, None, None], out=index[h])
    return index.view(num_levels, 8, n), corner_w.view(num_levels, 8, n), axis_w


def _pairs_as_complex(t: Tensor) -> bool:
    """Whether rows of two features can be handled as one complex number (fp32/fp64 on CPU or CUDA).

    A row then is a scalar element: gathers, blends and ``index_add_`` avoid the slow per-row inner loop
    of size two. Complex arithmetic on such rows is exactly the per-feature real arithmetic used here
    (sums, and products with real weights).
    """
    return (
        t.shape[-1] == 2
        and t.dtype in (torch.float32, torch.float64)
        and t.device.type in ("cpu", "cuda")
        and t.is_contiguous()
        and t.storage_offset() % 2 == 0
    )


def _table_grad(
    index: Int[Tensor, "num_levels 8 n"],
    corner_w: Float[Tensor, "num_levels 8 n"],
    grad_out: Float[Tensor, "num_levels n f"],
    rows: int,
) -> Float[Tensor, "rows f"]:
    """``sum_points w_corner * grad_out`` per table row: one zero tensor, one scatter.

    Row-wise ``index_add_`` on a 2-D tensor is slow on CPU, so rows are made scalar: two-feature rows
    as complex numbers (see :func:`_pairs_as_complex`), otherwise flat element indices ``row * f + feature``.
    """
    num_features = grad_out.shape[-1]
    if _pairs_as_complex(grad_out):
        contrib = corner_w * torch.view_as_complex(grad_out)[:, None]  # [L, 8, n] complex
        grad = torch.zeros(rows, dtype=contrib.dtype, device=contrib.device)
        grad.index_add_(0, index.view(-1), contrib.view(-1))
        return torch.view_as_real(grad)
    contrib = corner_w[..., None] * grad_out[:, None]  # [L, 8, n, f]
    flat = index.reshape(-1, 1).to(torch.int64) * num_features
    flat = (flat + torch.arange(num_features, device=flat.device)).view(-1)
    grad = torch.zeros(rows * num_features, dtype=contrib.dtype, device=contrib.device)
    return grad.scatter_add_(0, flat, contrib.view(-1)).view(rows, num_features)


class _HashGridFunction(torch.autograd.Function):
    """Gather + trilinear blend with a single-scatter table gradient and an analytic position gradient."""

    @staticmethod
    def forward(  # type: ignore[override]  # pylint: disable=arguments-differ
        ctx: Any,
        positions: Float[Tensor, "n 3"],
        table: Float[Tensor, "rows f"],
        level_params: Int[Tensor, "num_levels 6"],
        num_dense: int,
    ) -> Float[Tensor, "n num_levels f"]:
        n = positions.shape[0]
        num_levels = level_params.shape[0]
        num_features = table.shape[1]
        index, corner_w, axis_w = _corners(positions, level_params, num_dense)
        if _pairs_as_complex(table):  # one gather; a complex row blends without broadcasting over f
            corners_c = torch.view_as_complex(table).index_select(0, index.view(-1)).view(num_levels, 8, n)
            out = torch.view_as_real((corners_c * corner_w).sum(dim=1))  # [L, n, 2]
            corners = torch.view_as_real(corners_c)  # [L, 8, n, 2]
        else:
            corners = table.index_select(0, index.view(-1)).view(num_levels, 8, n, num_features)  # one gather
            out = (corners * corner_w[..., None]).sum(dim=1)  # [L, n, f]

        ctx.need_pos_grad = ctx.needs_input_grad[0]
        ctx.num_rows = table.shape[0]
        if ctx.need_pos_grad:
            inside = ((positions >= 0.0) & (positions <= 1.0)).to(positions.dtype)  # clamped => zero grad
            ctx.save_for_backward(index, corner_w, axis_w, corners, inside, level_params)
        else:
            ctx.save_for_backward(index, corner_w)
        return out.transpose(0, 1).contiguous()  # [n, L, f]

    @staticmethod
    @once_differentiable
    def backward(  # type: ignore[override]  # pylint: disable=arguments-differ
        ctx: Any, grad_out: Float[Tensor, "n num_levels f"]
    ) -> Tuple[Optional[Tensor], Optional[Tensor], None, None]:
        grad_out = grad_out.transpose(0, 1).contiguous()  # [L, n, f], the layout of the saved tensors
        index, corner_w = ctx.saved_tensors[:2]
        grad_table = _table_grad(index, corner_w, grad_out, ctx.num_rows) if ctx.needs_input_grad[1] else None

        grad_pos = None
        if ctx.need_pos_grad:
            _, _, axis_w, corners, inside, level_params = ctx.saved_tensors
            num_levels, n = grad_out.shape[:2]
            # d out / d x_axis = N * sum_corners (d w_corner / d frac_axis) <corner feature, grad_out>, where
            # d w_corner / d frac_axis is the other two axes' weights times -1 (offset 0) or +1 (offset 1).
            g = (corners * grad_out[:, None]).sum(dim=-1).view(num_levels, 2, 2, 2, n)  # corner axes x, y, z
            wx, wy, wz = axis_w.unbind(dim=1)  # each [L, 2, n]
            dx = ((g[:, 1] - g[:, 0]) * (wy[:, :, None] * wz[:, None])).sum(dim=(1, 2))
            dy = ((g[:, :, 1] - g[:, :, 0]) * (wx[:, :, None] * wz[:, None])).sum(dim=(1, 2))
            dz = ((g[:, :, :, 1] - g[:, :, :, 0]) * (wx[:, :, None] * wy[:, None])).sum(dim=(1, 2))
            d = torch.stack((dx, dy, dz), dim=1)  # [L, 3, n]
            res = level_params[:, _RES, None, None].to(d.dtype)
            grad_pos = (d * res).sum(dim=0).t() * inside
        return grad_pos, grad_table, None, None


def hash_grid_encode(
    positions: Float[Tensor, "*bs 3"],
    table: Float[Tensor, "rows f"],
    level_params: Int[Tensor, "num_levels 6"],
    num_dense: int,
) -> Float[Tensor, "*bs num_levels_times_f"]:
    """Functional core of :class:`HashEncoding` (exposed for tests, e.g. float64 ``gradcheck``).

    Args:
        positions: Points in ``[0, 1]^3`` (clamped); cast to the table's dtype (differentiably).
        table: ``(num_levels * T, f)`` feature table.
        level_params: Per-level constants from :func:`make_level_params`, on the table's device.
        num_dense: Number of leading dense (collision-free) levels, from :func:`make_level_params`.
    """
    batch_shape = positions.shape[:-1]
    flat_pos = positions.reshape(-1, 3).to(table.dtype)
    out = _HashGridFunction.apply(flat_pos, table, level_params, num_dense)
    return out.reshape(*batch_shape, level_params.shape[0] * table.shape[1])


class HashEncoding(Encoding):
    """Multiresolution hash encoding, a faster drop-in for nerfstudio's torch ``HashEncoding`` fallback.

    Args:
        num_levels: Number of feature grids.
        min_res: Resolution of the coarsest grid.
        max_res: Resolution of the finest grid.
        log2_hashmap_size: Each level's table has ``2**log2_hashmap_size`` rows.
        features_per_level: Features stored per vertex.
        hash_init_scale: Table entries start uniform in ``[-hash_init_scale, hash_init_scale]``.
        implementation: Ignored; accepted so that call sites written for nerfstudio's class (which pass
            ``implementation=...``) can construct this one unchanged.
        interpolation: Only ``None``/``"Linear"`` (trilinear) is implemented; accepted for the same reason.
    """

    def __init__(
        self,
        num_levels: int = 16,
        min_res: int = 16,
        max_res: int = 1024,
        log2_hashmap_size: int = 19,
        features_per_level: int = 2,
        hash_init_scale: float = 0.001,
        implementation: str = "torch",
        interpolation: Optional[str] = None,
    ) -> None:
        super().__init__(in_dim=3)
        del implementation  # always this pure-torch implementation
        if interpolation not in (None, "Linear"):
            raise ValueError(f"interpolation {interpolation!r} is not supported (only 'Linear')")
        self.num_levels = num_levels
        self.min_res = min_res
        self.max_res = max_res
        self.features_per_level = features_per_level
        self.hash_init_scale = hash_init_scale
        self.log2_hashmap_size = log2_hashmap_size
        self.hash_table_size = 2**log2_hashmap_size
        self.growth_factor = (
            math.exp((math.log(max_res) - math.log(min_res)) / (num_levels - 1)) if num_levels > 1 else 1.0
        )
        self.resolutions = level_resolutions(num_levels, min_res, max_res)
        level_params, self.num_dense_levels = make_level_params(self.resolutions, log2_hashmap_size)
        # Integer buffer: follows .to(device), ignores .half()/.double(), not part of checkpoints.
        self.register_buffer("level_params", level_params, persistent=False)

        table = torch.rand(self.hash_table_size * num_levels, features_per_level) * 2 - 1
        self.hash_table = nn.Parameter(table * hash_init_scale)

    def get_out_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def forward(self, in_tensor: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs output_dim"]:
        """Encode positions in ``[0, 1]^3`` (clamped); the output has the table's dtype (fp32)."""
        assert in_tensor.shape[-1] == 3
        return hash_grid_encode(in_tensor, self.hash_table, self.level_params, self.num_dense_levels)
