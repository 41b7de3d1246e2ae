"""Pure-torch multiresolution hash encoding (Instant-NGP) with a hand-written backward.

nerfstudio's torch fallback (``HashEncoding(implementation="torch")``) indexes the table eight times per
call; autograd then builds eight dense zero gradients of the whole table and scatters into each of them.
Here one autograd ``Function`` does the least memory traffic eager torch allows:

* rows of two features are complex numbers, so the gather, the blend and the scatter move one scalar
  per corner (no broadcasting over a trailing axis of size two);
* on CPU the points go through in chunks of a few MiB of temporaries, which the allocator recycles
  (fresh multi-MiB temporaries cost page faults); on CUDA in one chunk;
* per chunk: the eight corner rows of every level from per-axis terms (int32 where it fits), one gather,
  and the trilinear blend as three lerps (z, then y, then x) instead of eight weighted products;
* the corner rows and per-axis fractions are saved, so the backward only splits the incoming gradient
  axis by axis into the eight corner shares and scatters them with one ``scatter_add_`` per chunk (on
  CPU ~1.5x faster than ``index_add_``, which gives the same sums in the same order) into a
  single table gradient, whose memory is recycled across steps on CPU (:class:`TableGradStorage`);
* the gradient w.r.t. the positions is computed analytically, and only when the positions require grad.

``torch.compile`` of this encoding was measured on CPU (``benchmarks/bench_hash_encoding.py --compile``):
about a minute of warm-up and a slower step than eager, so it is not used.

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


#: On CPU, points are processed in chunks of about this many corner entries (levels x 8 x points): the
#: temporaries (~8 MiB of complex64) are recycled by the allocator instead of being page-faulted in
#: afresh, and fewer chunks cost less per-op overhead. Measured on a 2-core EPYC (1 MiB L2 per core,
#: 32 MiB L3): 2^20 beat 2^18 (L2-sized temporaries) by ~10 % both in the lerftogo-cpu geometry step and
#: at 4 096 / 65 536 points in ``benchmarks/bench_hash_encoding.py``. On CUDA one chunk holds everything.
CPU_CHUNK_CORNERS = 1 << 20


def _chunk_points(n: int, num_levels: int, device: torch.device) -> int:
    if device.type != "cpu":
        return max(n, 1)
    return max(64, CPU_CHUNK_CORNERS // (8 * num_levels))


def _use_complex(table: Tensor) -> bool:
    """Whether rows of two features are handled as one complex number (fp32/fp64 on CPU or CUDA).

    A row then is a scalar element: the gather, the trilinear blend and the ``scatter_add_`` need no
    broadcasting over a trailing feature axis of size two (several times slower on CPU), and complex
    arithmetic on such rows is exactly the per-feature real arithmetic used here (sums, and products
    with real weights, carried as complex numbers with zero imaginary part).
    """
    return (
        table.shape[-1] == 2
        and table.dtype in (torch.float32, torch.float64)
        and table.device.type in ("cpu", "cuda")
        and table.is_contiguous()
        and table.storage_offset() % 2 == 0
    )


def _cells(
    p: Float[Tensor, "3 m"], res_f: Float[Tensor, "num_levels 1 1"], level_params: Int[Tensor, "num_levels 6"]
) -> Tuple[Int[Tensor, "num_levels 3 m"], Float[Tensor, "num_levels 3 m"]]:
    """Each level's lower cell corner (integer) and the position's fraction inside the cell."""
    scaled = p[None] * res_f  # [L, 3, m]
    lower = torch.floor(scaled)
    torch.minimum(lower, res_f - 1.0, out=lower)  # keeps x == 1 inside the last cell (with frac == 1)
    frac = scaled.sub_(lower)
    return lower.to(level_params.dtype), frac


def _corner_index(
    lower: Int[Tensor, "num_levels 3 m"],
    level_params: Int[Tensor, "num_levels 6"],
    num_dense: int,
    out: Optional[Tensor] = None,
) -> Int[Tensor, "num_levels 8 m"]:
    """Table rows of each level's eight cell corners; corner ``c = 4 a + 2 b + d`` is vertex ``(i + a, j + b, k + d)``.

    Per axis, the terms at offsets 0 and 1 are built once (``[L, 3, 2, m]``) and masked per hashed level;
    the level's first row rides on the x term (its bits lie above the mask, so adding it commutes with
    both the dense sum and the xor). Two broadcasting ops then give all eight corners, written into
    ``out`` (``L * 8 * m`` elements) when given.
    """
    num_levels, _, m = lower.shape
    mult = level_params[:, _MUL, None]  # [L, 3, 1]
    terms = torch.empty((num_levels, 3, 2, m), dtype=lower.dtype, device=lower.device)
    torch.mul(lower, mult, out=terms[:, :, 0])
    torch.add(terms[:, :, 0], mult, out=terms[:, :, 1])
    if num_dense < num_levels:  # dense levels' mask is all ones
        terms[num_dense:] &= level_params[num_dense:, _MASK, None, None, None]
    terms[:, 0] += level_params[:, _OFFSET, None, None]
    tx, ty, tz = terms.unbind(dim=1)  # each [L, 2, m]
    if out is None:
        out = torch.empty(num_levels * 8 * m, dtype=lower.dtype, device=lower.device)
    index = out.view(num_levels, 2, 2, 2, m)
    if num_dense > 0:  # dense levels: mixed-radix sum
        d = slice(0, num_dense)
        torch.add(torch.add(tx[d, :, None], ty[d, None])[:, :, :, None], tz[d, None, None], out=index[d])
    if num_dense < num_levels:  # hashed levels: xor
        h = slice(num_dense, num_levels)
        xy = torch.bitwise_xor(tx[h, :, None], ty[h, None])
        torch.bitwise_xor(xy[:, :, :, None], tz[h, None, None], out=index[h])
    return index.view(num_levels, 8, m)


def _unit_positions(positions: Float[Tensor, "n 3"]) -> Float[Tensor, "3 n"]:
    """Positions clamped to ``[0, 1]``, axis-major; NaN reads as 0 (it would index out of the table)."""
    return positions.nan_to_num(0.0).clamp(0.0, 1.0).t().contiguous()


def _corners(
    positions: Float[Tensor, "n 3"], level_params: Int[Tensor, "num_levels 6"], num_dense: int
) -> Tuple[Int[Tensor, "num_levels 8 n"], Float[Tensor, "num_levels 8 n"]]:
    """Table rows and trilinear weights of every level's eight cell corners (unchunked; for tests and tools)."""
    p = _unit_positions(positions)
    res_f = level_params[:, _RES].to(p.dtype)[:, None, None]
    lower, frac = _cells(p, res_f, level_params)
    w = torch.stack((1.0 - frac, frac), dim=2)  # [L, 3, 2, n]
    wx, wy, wz = w.unbind(dim=1)
    corner_w = wx[:, :, None, None] * (wy[:, :, None] * wz[:, None])[:, None]
    return _corner_index(lower, level_params, num_dense), corner_w.reshape(level_params.shape[0], 8, -1)


class _Rows:
    """The table seen as one scalar (complex) or one ``f``-vector (real) per row; shapes below use ``*f``."""

    def __init__(self, table: Tensor) -> None:
        self.complex = _use_complex(table)
        self.values = torch.view_as_complex(table) if self.complex else table  # [rows] or [rows, f]
        self.feat = () if self.complex else (table.shape[1],)

    @property
    def weight_dtype(self) -> torch.dtype:
        """Fractions are kept as complex numbers (imaginary part 0) for complex rows."""
        return self.values.dtype

    def weights(self, frac: Tensor) -> Tensor:
        """Per-axis fractions ``[L, 3, m]`` (in ``weight_dtype``) shaped to blend values: ``[L, 3, m, *1]``."""
        return frac if self.complex else frac[..., None]

    def gather(self, index: Int[Tensor, "num_levels 8 m"]) -> Tensor:
        """Corner values ``[L, 2, 2, 2, m, *f]`` (axes x, y, z offsets), one gather."""
        rows = self.values.index_select(0, index.reshape(-1))
        return rows.view(*index.shape[:1], 2, 2, 2, index.shape[-1], *self.feat)


def _blend(c: Tensor, w: Tensor) -> Tensor:
    """Trilinear blend of corner values ``[L, 2, 2, 2, m, *f]`` by per-axis fractions ``[L, 3, m, *1]``: three lerps."""
    wx, wy, wz = w.unbind(dim=1)
    cz = torch.lerp(c[:, :, :, 0], c[:, :, :, 1], wz[:, None, None])  # [L, 2, 2, m]
    cy = torch.lerp(cz[:, :, 0], cz[:, :, 1], wy[:, None])  # [L, 2, m]
    return torch.lerp(cy[:, 0], cy[:, 1], wx)  # [L, m]


def _blend_with_slopes(c: Tensor, w: Tensor) -> Tensor:
    """Derivatives of :func:`_blend` w.r.t. the x, y and z fractions: ``[L, 3, m, *f]``."""
    wx, wy, wz = w.unbind(dim=1)
    dz = c[:, :, :, 1] - c[:, :, :, 0]  # [L, 2, 2, m]
    cz = torch.lerp(c[:, :, :, 0], c[:, :, :, 1], wz[:, None, None])
    dy = cz[:, :, 1] - cz[:, :, 0]  # [L, 2, m]
    cy = torch.lerp(cz[:, :, 0], cz[:, :, 1], wy[:, None])
    dx = cy[:, 1] - cy[:, 0]
    dy = torch.lerp(dy[:, 0], dy[:, 1], wx)
    dz = torch.lerp(torch.lerp(dz[:, 0, 0], dz[:, 0, 1], wy), torch.lerp(dz[:, 1, 0], dz[:, 1, 1], wy), wx)
    return torch.stack((dx, dy, dz), dim=1)


def _corner_grads(g: Tensor, w: Tensor) -> Tensor:
    """``w_corner * g`` for the eight corners, ``[L, 2, 2, 2, m, *f]``, from ``g`` ``[L, m, *f]`` axis by axis.

    Per axis the offset-1 share is ``g * frac`` and the offset-0 share the remainder ``g - g * frac``: one
    product and one difference per axis, and no ``1 - frac`` tensors.
    """
    wx, wy, wz = w.unbind(dim=1)  # each [L, m, *1]
    num_levels, rest = g.shape[0], g.shape[1:]
    gx = torch.empty((num_levels, 2, *rest), dtype=g.dtype, device=g.device)
    torch.mul(g, wx, out=gx[:, 1])
    torch.sub(g, gx[:, 1], out=gx[:, 0])
    gxy = torch.empty((num_levels, 2, 2, *rest), dtype=g.dtype, device=g.device)
    torch.mul(gx, wy[:, None], out=gxy[:, :, 1])
    torch.sub(gx, gxy[:, :, 1], out=gxy[:, :, 0])
    out = torch.empty((num_levels, 2, 2, 2, *rest), dtype=g.dtype, device=g.device)
    torch.mul(gxy, wz[:, None, None], out=out[:, :, :, 1])
    torch.sub(gxy, out[:, :, :, 1], out=out[:, :, :, 0])
    return out


class TableGradStorage:
    """Reusable memory for a CPU table gradient.

    Each step's table gradient is dense (Adam reads all of it), but on CPU a fresh multi-MiB
    ``torch.zeros`` is page-faulted in (glibc serves blocks above 32 MiB by ``mmap``): for a 2^19-row,
    16-level table that costs several times the rest of the backward. This keeps the last gradient's
    storage and hands it out again, zeroed, once no tensor refers to it any more (the optimizer's
    ``zero_grad`` dropped it); while anything still holds it, a fresh tensor is allocated, so values
    someone kept are never overwritten. CUDA's caching allocator already recycles memory: no-op there.
    """

    def __init__(self) -> None:
        self._storage: Optional[torch.UntypedStorage] = None

    def zeros(self, numel: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        storage = self._storage
        use_count = getattr(torch._C, "_storage_Use_Count", None)  # pylint: disable=protected-access
        if device.type != "cpu" or use_count is None:
            return torch.zeros(numel, dtype=dtype, device=device)
        nbytes = numel * torch.empty((), dtype=dtype).element_size()
        if storage is not None and storage.nbytes() == nbytes and use_count(storage._cdata) == 1:
            return torch.empty(0, dtype=dtype).set_(storage, 0, (numel,), (1,)).zero_()
        grad = torch.zeros(numel, dtype=dtype, device=device)
        self._storage = grad.untyped_storage()
        return grad


def _encode(
    positions: Float[Tensor, "n 3"],
    table: Float[Tensor, "rows f"],
    level_params: Int[Tensor, "num_levels 6"],
    num_dense: int,
    keep: bool,
) -> Tuple[Float[Tensor, "n num_levels f"], Optional[Tensor], Optional[Tensor]]:
    """The forward, chunk by chunk; with ``keep``, also every chunk's corner rows and per-axis fractions
    (one block per chunk, in chunk order), which the backward needs."""
    n = positions.shape[0]
    num_levels = level_params.shape[0]
    rows = _Rows(table)
    p = _unit_positions(positions)
    res_f = level_params[:, _RES].to(p.dtype)[:, None, None]
    out = torch.empty((n, num_levels, *rows.feat), dtype=rows.values.dtype, device=table.device)
    index_all = frac_all = None
    if keep:
        index_all = torch.empty(num_levels * 8 * n, dtype=level_params.dtype, device=table.device)
        frac_all = torch.empty(num_levels * 3 * n, dtype=rows.weight_dtype, device=table.device)
    step = _chunk_points(n, num_levels, table.device)
    for s in range(0, n, step):
        m = min(step, n - s)
        lower, frac = _cells(p[:, s : s + m], res_f, level_params)
        if frac_all is None:
            w = frac.to(rows.weight_dtype)
        else:  # written once, in the dtype the blend and the backward use
            w = frac_all[num_levels * 3 * s : num_levels * 3 * (s + m)].view(num_levels, 3, m)
            w.copy_(frac)
        block = None if index_all is None else index_all[num_levels * 8 * s : num_levels * 8 * (s + m)]
        index = _corner_index(lower, level_params, num_dense, out=block)
        out[s : s + m] = _blend(rows.gather(index), rows.weights(w)).transpose(0, 1)
    return (torch.view_as_real(out) if rows.complex else out), index_all, frac_all


class _HashGridFunction(torch.autograd.Function):
    """Chunked gather + trilinear blend; backward scatters the saved corners' shares into one gradient."""

    @staticmethod
    def forward(  # type: ignore[override]  # pylint: disable=arguments-differ
        ctx: Any,
        positions: Float[Tensor, "n 3"],
        table: Float[Tensor, "rows f"],
        level_params: Int[Tensor, "num_levels 6"],
        num_dense: int,
        grad_storage: Optional[TableGradStorage],
    ) -> Float[Tensor, "n num_levels f"]:
        out, index_all, frac_all = _encode(positions, table, level_params, num_dense, keep=True)
        ctx.grad_storage = grad_storage
        ctx.need_pos_grad = ctx.needs_input_grad[0]
        if ctx.need_pos_grad:
            inside = ((positions >= 0.0) & (positions <= 1.0)).to(positions.dtype)  # clamped => zero grad
            ctx.save_for_backward(index_all, frac_all, level_params, table, inside)
        else:
            ctx.save_for_backward(index_all, frac_all, level_params, table)
        return out

    @staticmethod
    @once_differentiable
    def backward(  # type: ignore[override]  # pylint: disable=arguments-differ
        ctx: Any, grad_out: Float[Tensor, "n num_levels f"]
    ) -> Tuple[Optional[Tensor], Optional[Tensor], None, None, None]:
        index_all, frac_all, level_params, table = ctx.saved_tensors[:4]
        rows = _Rows(table)
        num_levels, n = level_params.shape[0], grad_out.shape[0]
        num_features = table.shape[1]
        need_table = ctx.needs_input_grad[1]
        grad_table = None
        if need_table:
            storage = ctx.grad_storage or TableGradStorage()
            grad_table = storage.zeros(table.shape[0] if rows.complex else table.numel(), rows.values.dtype, table.device)
        grad_pos = None
        if ctx.need_pos_grad:
            grad_pos = torch.empty((3, n), dtype=table.dtype, device=table.device)
            res_f = level_params[:, _RES].to(grad_pos.dtype)[:, None, None]
        step = _chunk_points(n, num_levels, table.device)
        for s in range(0, n, step):
            m = min(step, n - s)
            g = grad_out[s : s + m].transpose(0, 1).contiguous()  # [L, m, f], from any layout (e.g. expanded)
            if rows.complex:
                g = torch.view_as_complex(g if g.storage_offset() % 2 == 0 else g.clone())
            index = index_all[num_levels * 8 * s : num_levels * 8 * (s + m)]
            w = rows.weights(frac_all[num_levels * 3 * s : num_levels * 3 * (s + m)].view(num_levels, 3, m))
            if grad_table is not None:
                contrib = _corner_grads(g, w)  # [L, 2, 2, 2, m, *f]
                if rows.complex:
                    grad_table.scatter_add_(0, index, contrib.view(-1))
                else:
                    flat = index.view(-1, 1).to(torch.int64) * num_features
                    flat = flat + torch.arange(num_features, device=flat.device)
                    grad_table.scatter_add_(0, flat.view(-1), contrib.reshape(-1))
            if grad_pos is not None:
                # d out / d x_axis = N * <d blend / d frac_axis, grad_out>, summed over levels.
                slopes = _blend_with_slopes(rows.gather(index.view(num_levels, 8, m)), w)  # [L, 3, m, *f]
                dots = (slopes * g.conj()[:, None]).real if rows.complex else (slopes * g[:, None]).sum(dim=-1)
                grad_pos[:, s : s + m] = (dots * res_f).sum(dim=0)
        if grad_table is not None:
            grad_table = torch.view_as_real(grad_table) if rows.complex else grad_table.view(-1, num_features)
        if grad_pos is not None:
            grad_pos = grad_pos.t() * ctx.saved_tensors[4]
        return grad_pos, grad_table, None, None, None


def hash_grid_encode(
    positions: Float[Tensor, "*bs 3"],
    table: Float[Tensor, "rows f"],
    level_params: Int[Tensor, "num_levels 6"],
    num_dense: int,
    grad_storage: Optional[TableGradStorage] = None,
) -> Float[Tensor, "*bs num_levels_times_f"]:
    """Functional core of :class:`HashEncoding` (exposed for tests, e.g. float64 ``gradcheck``).

    Args:
        positions: Points in ``[0, 1]^3`` (clamped); cast to the table's dtype (differentiably).
        table: ``(num_levels * T, f)`` feature table.
        level_params: Per-level constants from :func:`make_level_params`, on the table's device.
        num_dense: Number of leading dense (collision-free) levels, from :func:`make_level_params`.
        grad_storage: Memory to recycle for the table gradient (see :class:`TableGradStorage`).
    """
    batch_shape = positions.shape[:-1]
    flat_pos = positions.reshape(-1, 3).to(table.dtype)
    if torch.is_grad_enabled() and (table.requires_grad or flat_pos.requires_grad):
        out = _HashGridFunction.apply(flat_pos, table, level_params, num_dense, grad_storage)
    else:  # rendering / queries: nothing is kept for a backward
        out = _encode(flat_pos, table, level_params, num_dense, keep=False)[0]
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
        self.grad_storage = TableGradStorage()

    def get_out_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def forward(self, in_tensor: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs output_dim"]:
        """Encode positions in ``[0, 1]^3`` (clamped); the output has the table's dtype (fp32)."""
        assert in_tensor.shape[-1] == 3
        return hash_grid_encode(in_tensor, self.hash_table, self.level_params, self.num_dense_levels, self.grad_storage)
