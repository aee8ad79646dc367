"""Tier 2, the viewer's bake of the field (poro_nerfstudio/viewer/bake.py). References: the field itself at the
bake's vertices (exact there), ``reference_lookup`` (the trilinear blend of the field at the point's sub-cell
corners, one point at a time in float64) everywhere else, and the transparent answer outside the baked cells."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid
from poro_nerfstudio.viewer.bake import EMPTY_LOGIT, PreviewVolume, reference_lookup, subdivision_for
from tests.sampling.grids import random_sparse_grid


def smooth_field(positions: torch.Tensor):
    """A field that is not trilinear anywhere (so interpolation error shows): logit and 3 features."""
    x, y, z = positions.to(torch.float64).unbind(-1)
    logit = torch.sin(3 * x) * torch.cos(2 * y) + z**2
    features = torch.stack([x * y, torch.exp(-z), torch.sin(x + y + z)], -1)
    return logit.to(positions.dtype), features.to(positions.dtype)


def points_in_occupied_cells(grid: OccupancyGrid, n: int, seed: int) -> torch.Tensor:
    """``n`` random points that the grid looks up in occupied cells (an outer level's cell under an inner level's
    box is looked up at the inner level, so points are drawn and kept until ``n`` land where they were drawn)."""
    gen = torch.Generator().manual_seed(seed)
    cells = torch.nonzero(grid.binaries.reshape(-1))[:, 0]
    pick = cells[torch.randint(cells.shape[0], (8 * n,), generator=gen)]
    lo, hi = grid.cell_boxes(pick)
    points = (lo + torch.rand(8 * n, 3, generator=gen, dtype=torch.float64) * (hi - lo)).float()
    flat, inside = grid.cell_index_xyz(points.unbind(-1))
    points = points[inside & (flat == pick)][:n]
    assert points.shape[0] == n
    return points


@pytest.mark.parametrize("levels,res,subdivisions", [(1, 16, 1), (1, 16, 3), (2, 12, 2), (3, 8, 4)])
def test_the_lookup_is_the_trilinear_blend_of_the_field_at_the_sub_cell_corners(levels, res, subdivisions):
    grid = random_sparse_grid(res, levels, seed=res + levels, density=0.05)
    volume = PreviewVolume.bake(smooth_field, grid, subdivisions)
    points = points_in_occupied_cells(grid, 60, seed=levels)
    logits, features = volume.lookup(points)
    for i in range(points.shape[0]):
        a, f = reference_lookup(smooth_field, grid, subdivisions, tuple(points[i].tolist()))
        assert abs(float(logits[i]) - a) < 1e-5, i
        torch.testing.assert_close(features[i].double(), f, rtol=0, atol=1e-5)
    # ... and not the field itself (the points lie between vertices): the blend is really tested
    assert (logits - smooth_field(points)[0]).abs().max() > 1e-3


def test_at_the_vertices_the_lookup_is_the_field():
    grid = random_sparse_grid(16, 1, seed=2, density=0.05)
    volume = PreviewVolume.bake(smooth_field, grid, 4)
    cells = torch.nonzero(grid.binaries.reshape(-1))[:, 0][:20]
    lo, hi = grid.cell_boxes(cells)
    # vertices inside each cell (one on a face may be looked up in the neighbour, which need not be baked)
    vertices = (lo[:, None] + torch.tensor([[0.5, 0.5, 0.5], [0.25, 0.75, 0.5], [0.75, 0.25, 0.25]],
                                           dtype=torch.float64) * (hi - lo)[:, None]).reshape(-1, 3).float()
    logits, features = volume.lookup(vertices)
    want_logits, want_features = smooth_field(vertices)
    torch.testing.assert_close(logits, want_logits, rtol=0, atol=2e-6)
    torch.testing.assert_close(features, want_features, rtol=0, atol=2e-6)


def test_outside_the_baked_cells_samples_are_transparent():
    grid = OccupancyGrid(torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]), resolution=4)
    grid.binaries.zero_()  # a new grid starts all occupied
    grid.binaries[0, 1, 2, 3] = True
    volume = PreviewVolume.bake(smooth_field, grid, 2)
    points = torch.tensor([[-0.25, 0.25, 0.75], [0.9, 0.9, 0.9], [3.0, 0.0, 0.0]])  # baked, empty, outside
    logits, features = volume.lookup(points)
    assert float(logits[0]) != EMPTY_LOGIT
    assert logits[1:].tolist() == [EMPTY_LOGIT, EMPTY_LOGIT] and not features[1:].any()
    grid.binaries.zero_()
    empty = PreviewVolume.bake(smooth_field, grid, 2)
    logits, features = empty.lookup(points)
    assert logits.tolist() == [EMPTY_LOGIT] * 3 and features.shape == (3, 3)


def test_the_bake_knows_when_the_grid_has_changed():
    grid = random_sparse_grid(8, 1, seed=5, density=0.1)
    volume = PreviewVolume.bake(smooth_field, grid, 1)
    assert volume.is_current()
    grid.binaries[0, 0, 0, 0] = not bool(grid.binaries[0, 0, 0, 0])  # in place
    assert not volume.is_current()
    volume = PreviewVolume.bake(smooth_field, grid, 1)
    grid.binaries = grid.binaries.clone()  # replaced, as the grid's update does
    assert not volume.is_current()


def test_the_subdivision_is_the_finest_that_fits():
    assert subdivision_for(4892, 2**21) == 4  # the bundled mic: 611,500 vertices
    assert subdivision_for(13627, 2**20) == 3  # lego_200 at half the default budget
    assert subdivision_for(210747, 2**21) == 0  # horns: s = 2 needs 5.7M, s = 1 is not offered
    assert subdivision_for(0, 1) == 4
