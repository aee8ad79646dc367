"""Tests for poro_nerfstudio.fields.hash_encoding and poro_nerfstudio.fields.hash_layout: the fast hash grid against its slow reference,
nerfstudio, and properties."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from poro_nerfstudio.fields.hash_encoding import (
    HashGridEncoding,
    _corners,
    _index_dtype,
    _make_plan,
    hash_encoding,
)
from poro_nerfstudio.fields.hash_layout import (
    HashGridLayout,
    hash_grid_layout,
    layout_tensors,
    level_resolutions,
    reference_grid_index,
    reference_hash_encoding,
)

# float64 fast path vs reference: each output is a sum of 8 products (weight <= 1) x (table value <= 1) taken in a
# different order, so they differ by a few ulps of 1: 8 * 2.2e-16 < 2e-15. We allow 4e-15, no relative slack.
ATOL64 = 4e-15


def mixed_encoder(features: int = 2, dtype=torch.float64, seed: int = 0) -> HashGridEncoding:
    """6 levels, T = 2^12: resolutions 4, 6, 12 (dense: (N + 1)^3 <= 4096) and 21, 36, 64 (hashed)."""
    torch.manual_seed(seed)
    enc = HashGridEncoding(num_levels=6, features_per_level=features, log2_hashmap_size=12, min_res=4, max_res=64)
    enc = enc.to(dtype)
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0)  # O(1) values, so that absolute tolerances mean something
    return enc


def structured_points(resolutions, n_random: int = 40, seed: int = 0) -> torch.Tensor:
    """Lattice points of every level, points on edges and faces, the domain boundary, and random points."""
    g = torch.Generator().manual_seed(seed)
    pts = []
    for res in resolutions:
        lattice = torch.randint(0, res + 1, (6, 3), generator=g).double() / res  # vertices of this level
        pts.append(lattice)
        rnd = torch.rand(6, 3, generator=g, dtype=torch.float64)
        edges = lattice.clone()
        edges[:, 0] = rnd[:, 0]  # two coordinates on the lattice: a point on a cell edge
        faces = lattice.clone()
        faces[:, :2] = rnd[:, :2]  # one coordinate on the lattice: a point on a cell face
        pts += [edges, faces]
    corners = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=torch.float64)
    boundary = torch.rand(12, 3, generator=g, dtype=torch.float64)
    boundary[:6, 0] = 0.0
    boundary[6:, 1] = 1.0
    pts += [corners, boundary, torch.rand(n_random, 3, generator=g, dtype=torch.float64)]
    return torch.cat(pts)


# --- tier 1: worked examples -------------------------------------------------------------------------------------


def test_nerfacto_default_layout():
    # b = 128^(1/15) = 1.3819; floor(16 b^l). Dense while (N + 1)^3 <= 2^19 = 524288: 59^3 = 205379 yes, 81^3 no.
    enc = HashGridEncoding()
    assert enc.layout.resolutions == (16, 22, 30, 42, 58, 80, 111, 153, 212, 294, 406, 561, 776, 1072, 1482, 2048)
    assert enc.layout.hashed == (False,) * 5 + (True,) * 11
    # 11 hashed levels of 2^19 rows first, then 17^3 + 23^3 + 31^3 + 43^3 + 59^3 = 331757 dense rows.
    assert enc.layout.offsets[5:] == tuple(k * 2**19 for k in range(11))
    assert enc.layout.offsets[0] == 11 * 2**19
    assert enc.table.shape == (11 * 2**19 + 331757, 2) == (6098925, 2)
    assert enc.get_out_dim() == 32
    assert _index_dtype(enc.layout) == torch.int32  # 2048 * (2654435761 mod 2^19 = 489905) < 2^31


def test_hash_of_a_vertex():
    # (1 * 1) xor (1 * 2654435761) xor (1 * 805459861) = 2922720805; mod 2^19 = 339493.
    assert reference_grid_index((1, 1, 1), 100, True, 2**19) == 339493
    # the fast path reads the same row for vertex (1, 1, 1): at x = 1/100 on a hashed level of resolution 100
    layout = HashGridLayout(resolutions=(100,), offsets=(0,), hashed=(True,), hashmap_size=2**19)
    table = torch.zeros(2**19, 1, dtype=torch.float64)
    table[339493] = 7.0
    x = torch.full((1, 3), 1 / 100, dtype=torch.float64)
    assert hash_encoding(x, table, layout).item() == 7.0


def test_dense_level_reproduces_a_linear_table():
    # One dense level, N = 2: vertex (i, j, k) is row i + 3 j + 9 k. A table holding its own row index is linear in
    # the lattice coordinates, and trilinear interpolation reproduces linear functions: at x = (0.25, 0.5, 0.75),
    # s = 2x = (0.5, 1, 1.5), v = (0, 1, 1), f = (0.5, 0, 0.5), and the encoding is 0.5 + 3 * 1 + 9 * 1.5 = 17.
    layout = HashGridLayout(resolutions=(2,), offsets=(0,), hashed=(False,), hashmap_size=64)
    table = torch.arange(27, dtype=torch.float64).unsqueeze(-1)
    x = torch.tensor([[0.25, 0.5, 0.75]], dtype=torch.float64)
    assert hash_encoding(x, table, layout).item() == 17.0
    assert reference_hash_encoding(x, table, layout).item() == 17.0


def test_domain_boundary_is_a_vertex():
    # x = 0 reads vertex (0, 0, 0) alone; x = 1 reads vertex (N, N, N) alone (last cell, fraction 1).
    enc = mixed_encoder(features=1)
    rows = torch.arange(enc.table.shape[0], dtype=torch.float64).unsqueeze(-1)
    zero = hash_encoding(torch.zeros(1, 3, dtype=torch.float64), rows, enc.layout)[0]
    one = hash_encoding(torch.ones(1, 3, dtype=torch.float64), rows, enc.layout)[0]
    for level, res in enumerate(enc.layout.resolutions):
        hashed = enc.layout.hashed[level]
        assert zero[level].item() == enc.layout.offsets[level] + reference_grid_index((0, 0, 0), res, hashed, 2**12)
        assert one[level].item() == enc.layout.offsets[level] + reference_grid_index((res,) * 3, res, hashed, 2**12)


def test_tcnn_corner_convention_differs():
    # tiny-cuda-nn scales by (b^l N_min - 1) and adds 0.5: x = 0 is the centre of the first cell, the average of its
    # 8 vertices. Ours (and nerfstudio's torch path) puts x = 0 on vertex 0. A dense level of resolution N, with the
    # linear "row index" table i + (N + 1) j + (N + 1)^2 k, shows it: ours gives 0, tcnn's 0.5 (1 + R + R^2).
    res = 4
    layout = HashGridLayout(resolutions=(res,), offsets=(0,), hashed=(False,), hashmap_size=2**12)
    rows = torch.arange((res + 1) ** 3, dtype=torch.float64).unsqueeze(-1)

    def tcnn_dense_level(x: torch.Tensor, base_res: int) -> torch.Tensor:
        scale = base_res - 1.0  # level 0: b^0 * N_min - 1
        grid = math.ceil(scale) + 1  # tcnn's vertices per axis
        pos = x * scale + 0.5
        v = torch.floor(pos)
        f = pos - v
        out = torch.zeros(x.shape[0], dtype=torch.float64)
        for c in range(8):
            bits = torch.tensor([(c >> 2) & 1, (c >> 1) & 1, c & 1], dtype=torch.float64)
            w = torch.prod(torch.where(bits.bool(), f, 1 - f), dim=-1)
            vi = (v + bits).long()
            out += w * (vi[:, 0] + grid * vi[:, 1] + grid**2 * vi[:, 2]).double()
        return out

    x0 = torch.zeros(1, 3, dtype=torch.float64)
    assert hash_encoding(x0, rows, layout).item() == 0.0
    r = math.ceil(res - 1.0) + 1
    assert tcnn_dense_level(x0, res).item() == 0.5 * (1 + r + r * r)


# --- tier 2: reference comparisons in float64 ---------------------------------------------------------------------


@pytest.mark.parametrize("dense_levels", [True, False])
def test_forward_matches_reference(dense_levels):
    enc = mixed_encoder()
    if not dense_levels:
        enc = HashGridEncoding(num_levels=6, log2_hashmap_size=12, min_res=4, max_res=64, dense_levels=False).double()
        with torch.no_grad():
            enc.table.uniform_(-1.0, 1.0)
    x = structured_points(enc.layout.resolutions)
    torch.testing.assert_close(enc(x), reference_hash_encoding(x, enc.table, enc.layout), rtol=0, atol=ATOL64)


def test_indices_and_weights_exact_per_point_level_corner():
    enc = mixed_encoder()
    x = structured_points(enc.layout.resolutions, n_random=20)
    plan = _make_plan(enc.layout, *layout_tensors(enc.layout), torch.float64)
    for group in plan.groups:
        idx, weights = _corners(x, *group.constants, group.hashed, plan.hashmap_size, plan.index_dtype)
        for j, level in enumerate(range(group.start, group.stop)):
            res = enc.layout.resolutions[level]
            for p, point in enumerate(x.tolist()):
                s = [c * res for c in point]
                v = [min(math.floor(c), res - 1) for c in s]
                for corner in range(8):
                    bits = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
                    vertex = tuple(vd + b for vd, b in zip(v, bits))
                    row = enc.layout.offsets[level] + reference_grid_index(vertex, res, group.hashed, 2**12)
                    assert idx[j, corner, p].item() == row
                    w = math.prod(sc - vd if b else 1 - (sc - vd) for sc, vd, b in zip(s, v, bits))
                    assert weights[j, corner, p].item() == pytest.approx(w, abs=1e-15)  # product order: 1 ulp


@pytest.mark.parametrize("features", [1, 2, 3])
def test_table_gradient_matches_autograd_through_reference(features):
    # features 1, 2 and 3 take the three CPU scatter paths (1-D, complex pairs, flattened rows).
    enc = mixed_encoder(features=features, seed=features)
    x = structured_points(enc.layout.resolutions, n_random=30, seed=1)
    x = torch.cat([x, x[:10], x[:5]])  # repeated points: the scatter must accumulate duplicates
    cotangent = torch.randn(x.shape[0], enc.get_out_dim(), dtype=torch.float64)
    (fast,) = torch.autograd.grad(enc(x), enc.table, cotangent)
    (slow,) = torch.autograd.grad(reference_hash_encoding(x, enc.table, enc.layout), enc.table, cotangent)
    # each table entry sums up to ~60 contributions of size <= 4 (|cotangent| * weight): 60 * 4 * 2.2e-16 < 1e-13
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-13)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gpu_branches_on_cpu(monkeypatch, dtype):
    # No GPU here: run the branches a GPU takes (embedding_bag for every dtype, 2-D index_add_ without the complex
    # view) on CPU tensors, against the CPU branches. float32: 1e-6 on O(1) values; float64: as the reference test.
    import poro_nerfstudio.fields.hash_encoding as encoding

    enc = mixed_encoder(dtype=dtype)
    x = torch.rand(300, 3, dtype=dtype)
    cotangent = torch.randn(300, enc.get_out_dim(), dtype=dtype)
    out = enc(x)
    (grad,) = torch.autograd.grad(out, enc.table, cotangent)
    monkeypatch.setattr(encoding, "_on_cpu", lambda tensor: False)
    out_gpu_branch = enc(x)
    (grad_gpu_branch,) = torch.autograd.grad(out_gpu_branch, enc.table, cotangent)
    atol = 1e-6 if dtype == torch.float32 else 1e-13
    torch.testing.assert_close(out_gpu_branch, out, rtol=0, atol=atol)
    torch.testing.assert_close(grad_gpu_branch, grad, rtol=0, atol=atol)


def test_table_gradient_float32_matches_float64():
    enc = mixed_encoder(dtype=torch.float32)
    x = torch.rand(500, 3)
    cotangent = torch.randn(500, enc.get_out_dim())
    (g32,) = torch.autograd.grad(enc(x), enc.table, cotangent)
    table64 = enc.table.detach().double().requires_grad_()
    (g64,) = torch.autograd.grad(hash_encoding(x.double(), table64, enc.layout), table64, cotangent.double())
    # float32 sums of up to ~500 terms of size <= 4: 500 * 4 * 6e-8 = 1.2e-4 worst case; typical far less.
    torch.testing.assert_close(g32.double(), g64, rtol=0, atol=1e-4)


def test_gradcheck_small_table():
    # 3 levels, T = 2^6: resolution 2 is dense (27 rows), 4 and 8 hashed (64 rows each): 155 rows x 2 features.
    layout = hash_grid_layout(num_levels=3, log2_hashmap_size=6, min_res=2, max_res=8)
    assert layout.hashed == (False, True, True) and layout.total_rows == 155
    table = torch.randn(155, 2, dtype=torch.float64, requires_grad=True)
    x = torch.rand(8, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: hash_encoding(x, t, layout), (table,))


def test_positions_requiring_grad():
    enc = mixed_encoder()
    x = torch.rand(10, 3, dtype=torch.float64, requires_grad=True)
    with pytest.raises(ValueError, match="position_grad=True"):
        enc(x)
    with torch.no_grad():
        enc(x)  # no graph, no complaint
    enc.position_grad = True
    out = enc(x)
    torch.testing.assert_close(out, reference_hash_encoding(x, enc.table, enc.layout), rtol=0, atol=ATOL64)
    # the slow path's table gradient is the fast path's
    cotangent = torch.randn_like(out)
    (slow,) = torch.autograd.grad(out, enc.table, cotangent)
    (fast,) = torch.autograd.grad(enc(x.detach()), enc.table, cotangent)
    torch.testing.assert_close(slow, fast, rtol=0, atol=1e-13)
    # random points sit > 1e-6 (gradcheck's step) from cell faces almost surely: interpolation is smooth there
    assert torch.autograd.gradcheck(enc, (x,))


# --- nerfstudio's torch HashEncoding --------------------------------------------------------------------------------


def nerfstudio_twin(enc: HashGridEncoding, same_resolutions: bool = True):
    """nerfstudio's torch HashEncoding with our table, and our resolutions unless told otherwise."""
    from nerfstudio.field_components.encodings import HashEncoding

    ns = HashEncoding(
        num_levels=enc.num_levels,
        min_res=enc.min_res,
        max_res=enc.max_res,
        log2_hashmap_size=enc.log2_hashmap_size,
        features_per_level=enc.features_per_level,
        implementation="torch",
    ).to(enc.table.dtype)
    with torch.no_grad():
        ns.hash_table.copy_(enc.table)
    # nerfstudio floors in float32; its last level is max_res - 1 where ours is max_res (see the next test)
    assert ns.scalings.tolist()[:-1] == list(enc.layout.resolutions[:-1])
    if same_resolutions:
        ns.scalings = torch.tensor(enc.layout.resolutions, dtype=torch.float32)
    return ns


def test_agrees_with_nerfstudio_given_same_table_and_layout():
    enc = HashGridEncoding(num_levels=8, log2_hashmap_size=14, max_res=512, dense_levels=False).double()
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0)
    ns = nerfstudio_twin(enc)
    assert enc.layout.offsets == tuple(ns.hash_offset.tolist())  # the same rows: levels * 2^14
    x = structured_points(enc.layout.resolutions, n_random=200)
    torch.testing.assert_close(enc(x), ns(x), rtol=0, atol=ATOL64)
    cotangent = torch.randn(x.shape[0], enc.get_out_dim(), dtype=torch.float64)
    (ours,) = torch.autograd.grad(enc(x), enc.table, cotangent)
    (theirs,) = torch.autograd.grad(ns(x), ns.hash_table, cotangent)
    torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-13)  # as the reference gradient test


def test_differences_from_nerfstudio_defaults():
    enc = HashGridEncoding(dense_levels=False)  # nerfacto's settings, every level hashed: nerfstudio's layout
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0)
    ns = nerfstudio_twin(enc, same_resolutions=False)
    # 1. resolutions: nerfstudio floors 16 * b^15 in float32 and gets 2047; ours is max_res = 2048.
    assert ns.scalings.tolist() == list(enc.layout.resolutions[:15]) + [2047]
    x = torch.rand(2000, 3)
    differs = (enc(x) - ns(x)).abs().view(2000, 16, 2).amax(dim=(0, 2))
    assert (differs[:15] < 1e-6).all() and differs[15] > 0.1  # float32 round-off on O(1) values vs a real change
    # 2. with the same resolutions the two agree (float32: different operation order, 1e-6 on O(1) values)
    ns.scalings = torch.tensor(enc.layout.resolutions, dtype=torch.float32)
    torch.testing.assert_close(enc(x), ns(x), rtol=0, atol=1e-6)
    # 3. outside [0, 1]^3 we clamp (constant extension); nerfstudio hashes the out-of-range lattice.
    outside = torch.tensor([[1.5, 0.5, 0.5], [-0.25, 0.3, 0.9]])
    torch.testing.assert_close(enc(outside), enc(outside.clamp(0, 1)), rtol=0, atol=0)
    assert (enc(outside) - ns(outside)).abs().max() > 0.1


# --- tier 3: properties -------------------------------------------------------------------------------------------

coordinate = st.floats(-0.5, 1.5, allow_nan=False, allow_infinity=False) | st.sampled_from([0.0, 1.0, -1e300, 1e300])
point = st.tuples(coordinate, coordinate, coordinate)


@settings(max_examples=50, deadline=None)
@given(st.lists(point, min_size=1, max_size=20))
def test_weights_are_a_partition_of_unity(points):
    enc = mixed_encoder(features=1)
    ones = torch.ones_like(enc.table)
    out = hash_encoding(torch.tensor(points, dtype=torch.float64), ones, enc.layout)
    torch.testing.assert_close(out, torch.ones_like(out), rtol=0, atol=ATOL64)


@settings(max_examples=50, deadline=None)
@given(st.lists(point, min_size=1, max_size=20))
def test_dense_levels_reproduce_linear_tables(points):
    # every level dense (21^3 <= 2^15): row index = offset + i + (N + 1) j + (N + 1)^2 k, linear in (i, j, k)
    layout = hash_grid_layout(num_levels=3, log2_hashmap_size=15, min_res=5, max_res=20)
    assert not any(layout.hashed)
    table = torch.arange(layout.total_rows, dtype=torch.float64).unsqueeze(-1)
    x = torch.tensor(points, dtype=torch.float64)
    out = hash_encoding(x, table, layout)
    for level, res in enumerate(layout.resolutions):
        s = x.clamp(0, 1) * res
        expected = layout.offsets[level] + s[:, 0] + (res + 1) * s[:, 1] + (res + 1) ** 2 * s[:, 2]
        torch.testing.assert_close(out[:, level], expected, rtol=0, atol=1e-10)  # rows < 3e4: 3e4 * 2e-16 * 8


@settings(max_examples=30, deadline=None)
@given(st.lists(point, min_size=1, max_size=10))
def test_outside_is_clamped(points):
    enc = mixed_encoder()
    x = torch.tensor(points, dtype=torch.float64)
    torch.testing.assert_close(enc(x), enc(x.clamp(0, 1)), rtol=0, atol=0)


def test_batch_shapes_empty_and_dtypes():
    enc = mixed_encoder(dtype=torch.float32)
    x = torch.rand(2, 3, 5, 3)
    out = enc(x)
    assert out.shape == (2, 3, 5, 12) and out.dtype == torch.float32
    torch.testing.assert_close(out.view(-1, 12), enc(x.view(-1, 3)), rtol=0, atol=0)
    empty = enc(torch.zeros(0, 3))
    assert empty.shape == (0, 12)
    empty.sum().backward()
    assert enc.table.grad.abs().sum() == 0
    # float64 positions with a float32 table: scaled in float64, output in the table's dtype
    assert enc(x.double()).dtype == torch.float32


@pytest.mark.parametrize("dtype, atol", [(torch.bfloat16, 2e-2), (torch.float16, 2e-3)])
def test_half_precision_tables(dtype, atol):
    # positions are scaled in float32; the gather and weights in the table's dtype: 8 terms of O(1) values with
    # unit roundoff 2^-8 (bf16) / 2^-11 (fp16): ~8 * 4e-3 = 3e-2 / ~8 * 5e-4 = 4e-3 worst case, far less typically.
    enc = mixed_encoder(dtype=torch.float32)
    x = torch.rand(300, 3)
    half = HashGridEncoding(num_levels=6, log2_hashmap_size=12, min_res=4, max_res=64).to(dtype)
    with torch.no_grad():
        half.table.copy_(enc.table.to(dtype))
    out = half(x)
    assert out.dtype == dtype
    expected = hash_encoding(x.double(), half.table.detach().double(), half.layout)
    torch.testing.assert_close(out.double(), expected, rtol=0, atol=atol)
    out.float().sum().backward()
    assert half.table.grad.dtype == dtype and torch.isfinite(half.table.grad).all()


def test_float32_positions_against_float64():
    # At N = 2048 a float32 s = x * N carries |ds| <= ulp(2048) / 2 = 1.2e-4 of a cell: with O(1) table values the
    # encoding moves by at most ~2 * 1.2e-4 per level; plus the weights' float32 round-off.
    enc = HashGridEncoding(log2_hashmap_size=15)
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0)
    x = torch.rand(2000, 3, dtype=torch.float64)
    out32 = enc(x.float()).double()
    out64 = hash_encoding(x, enc.table.detach().double(), enc.layout)
    torch.testing.assert_close(out32, out64, rtol=0, atol=5e-4)


def test_nan_positions_give_nan_features_and_no_out_of_bounds_read():
    enc = mixed_encoder()
    x = torch.rand(4, 3, dtype=torch.float64)
    x_nan = x.clone()
    x_nan[1, 2] = float("nan")
    out = enc(x_nan)
    assert torch.isnan(out[1]).all()
    keep = [0, 2, 3]
    torch.testing.assert_close(out[keep], enc(x[keep]), rtol=0, atol=0)


def test_deterministic_and_duplicates_accumulate():
    enc = mixed_encoder(dtype=torch.float32)
    x = torch.rand(1000, 3)
    cot = torch.randn(1000, 12)
    g1 = torch.autograd.grad(enc(x), enc.table, cot)[0]
    g2 = torch.autograd.grad(enc(x), enc.table, cot)[0]
    assert torch.equal(g1, g2)  # CPU index_add_ is a serial loop: bitwise reproducible
    one = x[:1]
    g_one = torch.autograd.grad(enc(one), enc.table, cot[:1])[0]
    g_many = torch.autograd.grad(enc(one.expand(8, 3)), enc.table, cot[:1].expand(8, 12))[0]
    torch.testing.assert_close(g_many, 8 * g_one, rtol=1e-6, atol=0)  # 8 float32 additions of the same value


def test_int64_index_path():
    # Resolutions near 2^22 with T = 2^10: (v + 1) * (p mod T) can reach 2^22 * 1023 > 2^31, so indices go int64.
    layout = hash_grid_layout(num_levels=2, log2_hashmap_size=10, min_res=2**21, max_res=2**22)
    assert _index_dtype(layout) == torch.int64
    table = torch.randn(layout.total_rows, 2, dtype=torch.float64)
    x = torch.rand(30, 3, dtype=torch.float64)
    torch.testing.assert_close(
        hash_encoding(x, table, layout), reference_hash_encoding(x, table, layout), rtol=0, atol=ATOL64
    )
    # and int32 and int64 arithmetic agree where both are exact
    small = mixed_encoder().layout
    plan = _make_plan(small, *layout_tensors(small), torch.float64)
    for group in plan.groups:
        i32, _ = _corners(x, *group.constants, group.hashed, plan.hashmap_size, torch.int32)
        consts = list(group.constants)
        consts[2], consts[3], consts[4] = (c.to(torch.int64) for c in consts[2:5])
        i64, _ = _corners(x, *consts, group.hashed, plan.hashmap_size, torch.int64)
        assert torch.equal(i32.long(), i64)


def test_level_resolutions():
    assert level_resolutions(1, 16, 16) == [16]
    assert level_resolutions(2, 16, 2048) == [16, 2048]
    assert level_resolutions(4, 8, 64) == [8, 16, 32, 64]  # exact powers: the guard keeps each integer


# --- tier 4: wiring -------------------------------------------------------------------------------------------------


def test_state_dict_holds_only_the_table_and_moves_with_the_module():
    enc = mixed_encoder(dtype=torch.float32)
    assert list(enc.state_dict()) == ["table"]
    enc64 = enc.double()
    assert enc64.table.dtype == torch.float64 and enc64.resolutions.dtype == torch.int64
    assert [n for n, _ in enc.named_parameters()] == ["table"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_levels": 0}, "num_levels"),
        ({"features_per_level": 0}, "features_per_level"),
        ({"log2_hashmap_size": 40}, "log2_hashmap_size"),
        ({"min_res": 64, "max_res": 32}, "max_res"),
        ({"num_levels": 1, "min_res": 16, "max_res": 32}, "max_res = min_res"),
    ],
)
def test_rejects_bad_configs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HashGridEncoding(**kwargs)


def test_rejects_bad_inputs():
    enc = mixed_encoder()
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        enc(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="floating"):
        enc(torch.zeros(4, 3, dtype=torch.int64))
