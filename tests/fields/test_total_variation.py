"""Tiers 1-3 for Plenoxels' total variation: worked example, a float64 loop (values and gradients), properties."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.fields.total_variation import TV_EPS, random_vertices, reference_total_variation, total_variation


def test_worked_example_from_the_docstring():
    # R = 2, values = row index: at (0, 0, 0) the x, y, z differences are 1, 2, 4: sqrt(1 + 4 + 16 + 1e-5).
    values = torch.arange(8.0)[:, None]
    assert total_variation(values, 2, torch.tensor([0])).item() == pytest.approx(4.5826, abs=1e-4)


@pytest.mark.parametrize("resolution, channels", [(3, 1), (4, 5)])
def test_matches_the_float64_loop_in_value_and_gradient(resolution: int, channels: int):
    g = torch.Generator().manual_seed(0)
    values = torch.randn(resolution**3, channels, generator=g, dtype=torch.float64)
    vertices = random_vertices(40, resolution, generator=g)  # with repeats: they count twice in both
    fast, ref = values.clone().requires_grad_(True), values.clone().requires_grad_(True)
    out, expected = total_variation(fast, resolution, vertices), reference_total_variation(ref, resolution, vertices)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)  # float64, sums in another order
    out.backward()
    expected.backward()
    assert fast.grad.is_sparse
    torch.testing.assert_close(fast.grad.to_dense(), ref.grad, rtol=1e-12, atol=1e-12)


def test_a_constant_grid_costs_only_the_epsilon_and_pulls_nowhere():
    values = torch.full((27, 3), 2.5, dtype=torch.float64, requires_grad=True)
    out = total_variation(values, 3, torch.tensor([0, 1, 4, 13]), sparse=False)
    assert out.item() == pytest.approx(3 * TV_EPS**0.5, rel=1e-12)
    out.backward()
    assert values.grad.abs().max() == 0


def test_a_linear_ramp_along_x_costs_its_slope_per_channel():
    # V = 0.5 i: every difference along x is 0.5, none along y or z, so each vertex costs sqrt(0.25 + eps).
    r = 4
    i = torch.arange(r**3) % r
    values = (0.5 * i.double())[:, None]
    vertices = random_vertices(100, r, generator=torch.Generator().manual_seed(1))
    assert total_variation(values, r, vertices).item() == pytest.approx((0.25 + TV_EPS) ** 0.5, rel=1e-12)


def test_random_vertices_have_three_forward_neighbours():
    r = 5
    v = random_vertices(5000, r, generator=torch.Generator().manual_seed(2))
    i, j, k = v % r, (v // r) % r, v // (r * r)
    for axis in (i, j, k):
        assert axis.min() == 0 and axis.max() == r - 2, "uniform over 0..R-2 on every axis, never R-1"


def test_no_vertices_gives_zero():
    assert total_variation(torch.ones(8, 2), 2, torch.zeros(0, dtype=torch.long)).item() == 0.0
