"""Checks of the pure-torch hash encoding against a plain autograd reference written here."""

from __future__ import annotations

import math

import pytest
import torch

from lerftogo_method.hash_encoding import (
    HASH_PRIMES,
    HashEncoding,
    _corners,
    hash_grid_encode,
    level_resolutions,
    make_level_params,
)

# 4 levels with a 256-row table: N = 4, 8, 16, 32; only level 0 (5**3 = 125 vertices) is dense.
SMALL = dict(num_levels=4, min_res=4, max_res=32, log2_hashmap_size=8)


def reference_encode(x: torch.Tensor, table: torch.Tensor, num_levels, min_res, max_res, log2_hashmap_size):
    """Plain differentiable reference: python loops over levels and corners, full int64 hash, then mod T."""
    size = 2**log2_hashmap_size
    feats = []
    for level, res in enumerate(level_resolutions(num_levels, min_res, max_res)):
        scaled = x.clamp(0, 1) * res
        lower = torch.clamp(torch.floor(scaled), max=res - 1)
        frac = scaled - lower
        lower = lower.long()
        acc = 0.0
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    i, j, k = lower[:, 0] + a, lower[:, 1] + b, lower[:, 2] + c
                    if (res + 1) ** 3 <= size:
                        row = i + j * (res + 1) + k * (res + 1) ** 2
                    else:
                        row = (i * HASH_PRIMES[0]) ^ (j * HASH_PRIMES[1]) ^ (k * HASH_PRIMES[2])
                        row = row % size
                    w = 1.0
                    for axis, bit in enumerate((a, b, c)):
                        w = w * (frac[:, axis] if bit else 1 - frac[:, axis])
                    acc = acc + w[:, None] * table[level * size + row]
        feats.append(acc)
    return torch.cat(feats, dim=-1)


def _away_from_cell_faces(n: int, resolutions, generator, margin=1e-3, dtype=torch.float64) -> torch.Tensor:
    """Random points not within `margin` cells of any cell face (the encoding has kinks there)."""
    pts = []
    while len(pts) < n:
        p = torch.rand(3, generator=generator, dtype=dtype)
        if all(((p * r) - torch.round(p * r)).abs().min() > margin for r in resolutions):
            pts.append(p)
    return torch.stack(pts)


def test_shape_dtype_and_out_dim():
    enc = HashEncoding(num_levels=5, min_res=4, max_res=64, log2_hashmap_size=10, features_per_level=3)
    assert enc.get_out_dim() == 15
    assert enc.hash_table.shape == (5 * 1024, 3) and enc.hash_table.dtype == torch.float32
    assert enc.hash_table.abs().max() <= enc.hash_init_scale
    out = enc(torch.rand(7, 3))
    assert out.shape == (7, 15) and out.dtype == torch.float32
    # Resolutions follow floor(min_res * b**l), finest level exactly max_res.
    assert enc.resolutions == [4, 8, 16, 32, 64]
    assert level_resolutions(16, 16, 2048)[-1] == 2048 and level_resolutions(1, 16, 2048) == [16]


def _small_chunks(monkeypatch, points: int) -> None:
    """Process points in chunks of ``points`` (CPU chunks are normally thousands of points)."""
    import lerftogo_method.hash_encoding as he

    monkeypatch.setattr(he, "_chunk_points", lambda n, num_levels, device: points)


@pytest.mark.parametrize("chunk", [None, 16])  # one chunk, or 5 chunks with a partial last one
@pytest.mark.parametrize("features", [2, 3])  # 2 takes the complex-scatter path, 3 the flat scatter
def test_matches_reference_values_and_gradients(features, chunk, monkeypatch):
    if chunk:
        _small_chunks(monkeypatch, chunk)
    gen = torch.Generator().manual_seed(0)
    enc = HashEncoding(**SMALL, features_per_level=features)
    assert enc.num_dense_levels == 1
    with torch.no_grad():
        enc.hash_table.normal_(generator=gen)
    x = torch.rand(70, 3, generator=gen).requires_grad_(True)
    upstream = torch.randn(70, enc.get_out_dim(), generator=gen)

    out = enc(x)
    (out * upstream).sum().backward()
    table_ref = enc.hash_table.detach().clone().requires_grad_(True)
    x_ref = x.detach().clone().requires_grad_(True)
    ref = reference_encode(x_ref, table_ref, **SMALL)
    (ref * upstream).sum().backward()

    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(enc.hash_table.grad, table_ref.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("chunk", [None, 2])
@pytest.mark.parametrize("features", [2, 3])
def test_gradcheck_float64(features, chunk, monkeypatch):
    if chunk:
        _small_chunks(monkeypatch, chunk)
    gen = torch.Generator().manual_seed(1)
    cfg = dict(num_levels=2, min_res=2, max_res=8, log2_hashmap_size=6)  # N = 2 (dense), 8 (hashed)
    res = level_resolutions(cfg["num_levels"], cfg["min_res"], cfg["max_res"])
    params, num_dense = make_level_params(res, cfg["log2_hashmap_size"])
    assert num_dense == 1
    table = torch.randn(2 * 64, features, generator=gen, dtype=torch.float64, requires_grad=True)
    x = _away_from_cell_faces(5, res, gen).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, t: hash_grid_encode(p, t, params, num_dense), (x, table))
    # Same values as the reference in float64 too.
    torch.testing.assert_close(hash_grid_encode(x, table, params, num_dense), reference_encode(x, table, **cfg))


def _vertex_row(level: int, res: int, ijk, size: int) -> int:
    i, j, k = ijk
    if (res + 1) ** 3 <= size:
        return level * size + i + j * (res + 1) + k * (res + 1) ** 2
    return level * size + ((i * HASH_PRIMES[0]) ^ (j * HASH_PRIMES[1]) ^ (k * HASH_PRIMES[2])) % size


def test_exact_at_vertices_and_linear_along_edges():
    enc = HashEncoding(**SMALL, features_per_level=2).double()
    with torch.no_grad():
        enc.hash_table.normal_(generator=torch.Generator().manual_seed(2))
    table, size = enc.hash_table.detach(), enc.hash_table_size
    gen = torch.Generator().manual_seed(3)
    for level, res in enumerate(enc.resolutions):
        feats = slice(2 * level, 2 * level + 2)
        for _ in range(5):
            ijk = torch.randint(0, res, (3,), generator=gen).tolist()
            vertex = torch.tensor(ijk, dtype=torch.float64) / res
            expected = table[_vertex_row(level, res, ijk, size)]
            torch.testing.assert_close(enc(vertex[None])[0, feats], expected, rtol=0, atol=1e-12)
            for axis in range(3):  # midpoint of the edge to the +1 neighbour = mean of its two ends
                nxt = list(ijk)
                nxt[axis] += 1
                mid = vertex.clone()
                mid[axis] += 0.5 / res
                mean = 0.5 * (expected + table[_vertex_row(level, res, nxt, size)])
                torch.testing.assert_close(enc(mid[None])[0, feats], mean, rtol=0, atol=1e-12)
        # The far corner x == 1 is a vertex too (lower corner capped at N - 1, weight 1 on the top end).
        top = table[_vertex_row(level, res, (res, res, res), size)]
        torch.testing.assert_close(enc(torch.ones(1, 3, dtype=torch.float64))[0, feats], top, rtol=0, atol=1e-12)


def test_dense_levels_are_collision_free_and_hashed_levels_hash():
    size_log2 = 13  # 8192 rows: N = 8 (729 vertices) and 16 (4913) dense, N = 32 (35937) hashed
    res = level_resolutions(3, 8, 32)
    params, num_dense = make_level_params(res, size_log2)
    assert res == [8, 16, 32] and num_dense == 2
    size = 2**size_log2
    for level, n in enumerate(res):
        grid = torch.stack(torch.meshgrid(*[torch.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        # Row of each lattice vertex: corner 0 of its cell, or corner 7 for the vertices on the far faces.
        index, _ = _corners(grid.double() / n, params[level : level + 1], int(level < num_dense))
        lower = torch.clamp(grid, max=n - 1)
        corner = ((grid - lower) * torch.tensor([4, 2, 1])).sum(-1)
        rows = index[0].gather(0, corner[None]).squeeze(0).long()
        assert rows.min() >= level * size and rows.max() < (level + 1) * size
        if level < num_dense:
            assert rows.unique().numel() == (n + 1) ** 3  # one row per vertex, no collision
            assert rows.max() - level * size < (n + 1) ** 3
        else:
            i, j, k = grid.unbind(-1)
            expected = level * size + ((i * HASH_PRIMES[0]) ^ (j * HASH_PRIMES[1]) ^ (k * HASH_PRIMES[2])) % size
            assert torch.equal(rows, expected)
            assert rows.unique().numel() < (n + 1) ** 3  # more vertices than rows: the hash collides


def test_int32_hash_matches_full_int64_hash():
    res = level_resolutions(6, 16, 1024)
    params32, num_dense = make_level_params(res, 14)
    assert params32.dtype == torch.int32
    params64 = params32.long()
    params64[num_dense:, 1:4] = torch.tensor(HASH_PRIMES)  # unreduced primes, int64 products
    x = torch.rand(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    idx32 = _corners(x, params32, num_dense)[0]
    assert torch.equal(idx32.long(), _corners(x, params64, num_dense)[0])
    assert torch.equal(idx32.long(), _corners(x, params32.long(), num_dense)[0])
    # Large tables fall back to int64 index math, still equal to the full-width hash.
    big, big_dense = make_level_params([1024, 2048], 22)
    assert big.dtype == torch.int64 and big_dense == 0
    idx = _corners(x, big, big_dense)[0]  # [2, 8, n]
    for level, res in enumerate((1024, 2048)):
        ijk = torch.clamp(torch.floor(x * res), max=res - 1).long() + torch.tensor([1, 1, 1])  # corner 7
        expected = torch.tensor([_vertex_row(level, res, v, 2**22) for v in ijk.tolist()])
        assert torch.equal(idx[level, 7], expected)


def test_outside_unit_cube_is_clamped():
    enc = HashEncoding(**SMALL)
    x = torch.tensor([[-0.5, 0.3, 1.5], [7.0, -3.0, 0.2], [1.0, 0.0, 0.5], [0.4, 0.6, 0.7]], requires_grad=True)
    out = enc(x)
    torch.testing.assert_close(out, enc(x.detach().clamp(0, 1)))
    out.sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(enc.hash_table.grad).all()
    outside = (x < 0) | (x > 1)
    assert (x.grad[outside] == 0).all() and (x.grad[~outside] != 0).all()
    # Infinities clamp too; NaN reads as 0 instead of indexing out of the table.
    odd = torch.tensor([[float("inf"), float("-inf"), float("nan")]])
    torch.testing.assert_close(enc(odd), enc(torch.tensor([[1.0, 0.0, 0.0]])))


def test_two_features_without_complex_fast_path(monkeypatch):
    """The generic (real, flat-scatter) path that non-contiguous tables take gives the same results."""
    import lerftogo_method.hash_encoding as he

    enc = HashEncoding(**SMALL)
    x = torch.rand(33, 3, generator=torch.Generator().manual_seed(5)).requires_grad_(True)
    enc(x).square().sum().backward()
    fast = (enc(x.detach()), enc.hash_table.grad.clone(), x.grad.clone())
    enc.hash_table.grad, x.grad = None, None
    monkeypatch.setattr(he, "_use_complex", lambda t: False)
    enc(x).square().sum().backward()
    for a, b in zip(fast, (enc(x.detach()), enc.hash_table.grad, x.grad)):
        torch.testing.assert_close(a, b)


def test_batch_shape_and_no_position_grad_by_default():
    enc = HashEncoding(**SMALL)
    x = torch.rand(2, 5, 3)
    out = enc(x)
    assert out.shape == (2, 5, enc.get_out_dim())
    assert enc(torch.rand(0, 3)).shape == (0, enc.get_out_dim())
    torch.testing.assert_close(out, enc(x.reshape(10, 3)).reshape(2, 5, -1))
    out.sum().backward()  # positions do not require grad: only the table gets one
    assert x.grad is None and enc.hash_table.grad is not None
    # Every level's weights sum to one, so d(sum of a level's features)/d(table) sums to the point count.
    grad = enc.hash_table.grad.view(SMALL["num_levels"], -1, 2).sum(dim=1)
    torch.testing.assert_close(grad, torch.full_like(grad, 10.0))


def test_matches_nerfstudio_layout():
    """Same parameter name, shape and output width as nerfstudio's torch fallback (drop-in)."""
    from nerfstudio.field_components.encodings import HashEncoding as NerfstudioHashEncoding

    ours = HashEncoding(num_levels=3, min_res=4, max_res=16, log2_hashmap_size=9)
    theirs = NerfstudioHashEncoding(num_levels=3, min_res=4, max_res=16, log2_hashmap_size=9, implementation="torch")
    assert ours.hash_table.shape == theirs.hash_table.shape
    assert ours.get_out_dim() == theirs.get_out_dim()
    assert set(ours.state_dict()) == set(theirs.state_dict()) == {"hash_table"}
    assert math.isclose(ours.growth_factor, theirs.growth_factor)
    # Call sites written for nerfstudio's class pass `implementation=`; only trilinear exists here.
    HashEncoding(num_levels=2, log2_hashmap_size=8, implementation="tcnn", interpolation="Linear")
    with pytest.raises(ValueError):
        HashEncoding(num_levels=2, log2_hashmap_size=8, interpolation="Smoothstep")


def test_corner_weights_are_trilinear():
    x = torch.rand(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    params, num_dense = make_level_params(level_resolutions(3, 4, 16), 10)
    _, w = _corners(x, params, num_dense)
    torch.testing.assert_close(w.sum(dim=1), torch.ones(3, 50, dtype=torch.float64))
    frac = x.t()[None] * params[:, 0, None, None].double()
    frac = frac - torch.minimum(frac.floor(), params[:, 0, None, None].double() - 1)
    for c in range(8):  # corner c = 4 a + 2 b + d: product of frac (offset 1) or 1 - frac (offset 0) per axis
        bits = ((c >> 2) & 1, (c >> 1) & 1, c & 1)
        expected = torch.ones(3, 50, dtype=torch.float64)
        for axis, bit in enumerate(bits):
            expected = expected * (frac[:, axis] if bit else 1 - frac[:, axis])
        torch.testing.assert_close(w[:, c], expected)


def _grad_of(enc: HashEncoding, x: torch.Tensor, upstream: torch.Tensor) -> torch.Tensor:
    enc.hash_table.grad = None
    (enc(x) * upstream).sum().backward()
    return enc.hash_table.grad


def test_table_gradient_storage_is_recycled_only_when_free():
    enc = HashEncoding(**SMALL)
    gen = torch.Generator().manual_seed(7)
    x1, x2 = torch.rand(40, 3, generator=gen), torch.rand(40, 3, generator=gen)
    up1, up2 = torch.randn(40, enc.get_out_dim(), generator=gen), torch.randn(40, enc.get_out_dim(), generator=gen)
    fresh = HashEncoding(**SMALL)  # the same table in a second encoding: the reference gradients
    fresh.load_state_dict(enc.state_dict())

    g1 = _grad_of(enc, x1, up1)
    ptr = g1.data_ptr()
    del g1
    g2 = _grad_of(enc, x2, up2)  # the optimizer dropped the last gradient: its memory comes back, zeroed
    assert g2.data_ptr() == ptr
    torch.testing.assert_close(g2, _grad_of(fresh, x2, up2))

    kept = enc.hash_table.grad.view(-1)  # someone still holds (a view of) the gradient: never overwritten
    kept_values = kept.clone()
    g3 = _grad_of(enc, x1, up1)
    assert g3.data_ptr() != ptr and torch.equal(kept, kept_values)
    torch.testing.assert_close(g3, _grad_of(fresh, x1, up1))

    # Without zero_grad the second backward accumulates onto the first, as for any parameter.
    enc(x2).mul(up2).sum().backward()
    torch.testing.assert_close(enc.hash_table.grad, _grad_of(fresh, x1, up1) + _grad_of(fresh, x2, up2))


def test_no_grad_forward_equals_the_differentiable_one(monkeypatch):
    _small_chunks(monkeypatch, 7)
    enc = HashEncoding(**SMALL)
    x = torch.rand(30, 3, generator=torch.Generator().manual_seed(8))
    with_graph = enc(x)
    with torch.no_grad():
        without = enc(x)
    assert with_graph.requires_grad and not without.requires_grad
    torch.testing.assert_close(without, with_graph.detach(), rtol=0, atol=0)
