"""Tiers 1-3 for the voxel grid's interpolation and growth: worked example, grid_sample in float64, properties.

The twin is ``reference_trilinear`` (``torch.nn.functional.grid_sample`` with ``align_corners=True``, float64, dense
gradients); growth is also checked against ``torch.nn.functional.interpolate(mode="trilinear")``.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from poro_nerfstudio.fields.trilinear import corner_indices_and_weights, reference_trilinear, resample_grid, trilinear

TIGHT = dict(rtol=1e-12, atol=1e-12)  # float64 on both sides: the sums differ only in their order


def random_grid(resolution: int, channels: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(resolution**3, channels, generator=g, dtype=torch.float64)


def random_points(n: int, seed: int = 1, spill: float = 0.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=torch.float64) * (1 + 2 * spill) - spill


def test_worked_example_from_the_docstring():
    # R = 2, vertex values = row index i + 2 j + 4 k: at x = (0.25, 0.5, 1) only the z = 1 face counts,
    # 0.375 * 4 + 0.125 * 5 + 0.375 * 6 + 0.125 * 7 = 5.25.
    values = torch.arange(8.0)[:, None]
    out = trilinear(values, torch.tensor([[0.25, 0.5, 1.0]]), 2)
    assert out.item() == pytest.approx(5.25, abs=1e-6)


def test_vertices_hold_their_rows():
    # The index convention: vertex (i, j, k) sits at (i, j, k) / (R - 1) and is row i + R (j + R k). A layout bug
    # (x slowest, or cell centres) fails here.
    r = 4
    values = random_grid(r, 2)
    ijk = torch.tensor([[0, 0, 0], [3, 0, 0], [0, 2, 1], [1, 3, 2], [3, 3, 3]])
    x = ijk.double() / (r - 1)
    rows = ijk[:, 0] + r * (ijk[:, 1] + r * ijk[:, 2])
    torch.testing.assert_close(trilinear(values, x, r), values[rows], **TIGHT)


@pytest.mark.parametrize("spill", [0.0, 0.3])  # 0.3: points outside the cube take the border value (clamped)
def test_values_match_grid_sample(spill: float):
    values, x = random_grid(5, 3), random_points(400, spill=spill)
    torch.testing.assert_close(trilinear(values, x, 5), reference_trilinear(values, x, 5), **TIGHT)


def test_sparse_gradients_match_grid_sample_with_random_cotangents():
    r = 4
    values, x = random_grid(r, 3), random_points(300, spill=0.2)
    cot = torch.randn(300, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    fast_v, ref_v = values.clone().requires_grad_(True), values.clone().requires_grad_(True)
    fast_x, ref_x = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    (trilinear(fast_v, fast_x, r) * cot).sum().backward()
    (reference_trilinear(ref_v, ref_x, r) * cot).sum().backward()
    assert fast_v.grad.is_sparse, "the fast path must give a sparse gradient (the row optimiser needs it)"
    torch.testing.assert_close(fast_v.grad.to_dense(), ref_v.grad, **TIGHT)
    # Positions: the weights' gradient; zero outside the cube (clamped), where grid_sample's border also gives 0.
    torch.testing.assert_close(fast_x.grad, ref_x.grad, rtol=1e-10, atol=1e-10)  # grid_sample rescales to [-1, 1]


def test_gradcheck_in_values_and_positions():
    r = 3
    values = random_grid(r, 2).requires_grad_(True)
    x = random_points(20, seed=3).mul(0.98).add(0.01).requires_grad_(True)  # off the faces: the gradient jumps there
    assert torch.autograd.gradcheck(lambda v, p: trilinear(v, p, r, sparse=False), (values, x))


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 9), st.integers(0, 10_000))
def test_weights_are_a_partition_of_unity_on_the_cell(resolution: int, seed: int):
    x = random_points(64, seed=seed, spill=0.1)
    idx, w = corner_indices_and_weights(x, resolution)
    assert (w >= 0).all() and torch.allclose(w.sum(-1), torch.ones(64, dtype=w.dtype))
    assert idx.min() >= 0 and idx.max() < resolution**3


@pytest.mark.parametrize("old, new", [(3, 5), (5, 9), (5, 17), (2, 4)])
def test_nested_growth_preserves_the_field_exactly(old: int, new: int):
    values, x = random_grid(old, 3), random_points(500, spill=0.1)
    grown = resample_grid(values, old, new)
    assert grown.shape == (new**3, 3)
    torch.testing.assert_close(trilinear(grown, x, new), reference_trilinear(values, x, old), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("old, new", [(4, 6), (5, 7), (3, 8)])
def test_growth_equals_torch_interpolate_and_stays_within_the_corner_spread(old: int, new: int):
    values = random_grid(old, 2)
    grown = resample_grid(values, old, new)
    volume = values.reshape(old, old, old, 2).permute(3, 0, 1, 2)[None]
    expected = F.interpolate(volume, size=(new,) * 3, mode="trilinear", align_corners=True)
    torch.testing.assert_close(grown, expected[0].permute(1, 2, 3, 0).reshape(-1, 2), **TIGHT)
    # Not nested: the new interpolant differs from the old one inside a cell, by at most the spread of the old
    # cell's 8 corners (both are convex combinations of them).
    x = random_points(2000, seed=9)
    idx, _ = corner_indices_and_weights(x, old)
    corners = values[idx]  # [n, 8, C]
    spread = corners.amax(1) - corners.amin(1)
    error = (trilinear(grown, x, new) - trilinear(values, x, old)).abs()
    assert (error <= spread + 1e-12).all()
    assert error.max() > 1e-6, "a non-nested resampling is not exact: the test must see the difference"


def test_bad_resolution_is_a_value_error():
    with pytest.raises(ValueError, match="resolution must be an int >= 2"):
        trilinear(torch.zeros(1, 1), torch.zeros(1, 3), 1)
    with pytest.raises(ValueError, match="rows"):
        trilinear(torch.zeros(7, 1), torch.zeros(1, 3), 2)
