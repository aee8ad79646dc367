"""Shared helpers of the sampling tests (and the viewer's): grids, rays and sample comparisons."""

from __future__ import annotations

import functools

import torch
from hypothesis import HealthCheck, settings

from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid

F64 = torch.float64
BOX = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
HYPO = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------------
def cell_centres(grid: OccupancyGrid, level: int) -> torch.Tensor:
    """World positions of the cell centres of one level, [R, R, R, 3] (float64)."""
    res = grid.resolution
    ijk = torch.stack(torch.meshgrid(*[torch.arange(res, dtype=F64)] * 3, indexing="ij"), dim=-1)
    aabb = grid.aabbs[level].to(F64)
    return aabb[:3] + (ijk + 0.5) / res * (aabb[3:] - aabb[:3])


def random_sparse_grid(res: int, levels: int, seed: int, density: float = 1e-4) -> OccupancyGrid:
    """Six blobs plus salt noise at every level: isolated occupied cells among empty coarse cells, so that the
    coarse pass (8^3 fine cells per coarse cell) has blocks to drop and to keep. ~2-5% occupied at res 64."""
    gen = torch.Generator().manual_seed(seed)
    grid = OccupancyGrid(BOX, resolution=res, levels=levels)
    for lvl in range(levels):
        axis = ((torch.arange(res) + 0.5) / res * 2 - 1) * 2.0**lvl  # cell-centre coordinates of this level
        mask = torch.rand(res, res, res, generator=gen) < density
        for c in (torch.rand(6, 3, generator=gen) * 1.6 - 0.8) * 2.0**lvl:
            dist2 = (axis - c[0])[:, None, None] ** 2 + (axis - c[1])[None, :, None] ** 2 + (axis - c[2]) ** 2
            mask |= dist2 < (0.25 * 2.0**lvl) ** 2
        grid.binaries[lvl] = mask
    return grid


@functools.lru_cache(maxsize=None)
def shared_sparse_grid(res: int, levels: int, seed: int) -> OccupancyGrid:
    """A cached :func:`random_sparse_grid` for the property tests that only read it (building one costs ~0.1 s)."""
    return random_sparse_grid(res, levels, seed)


def rays_towards_centre(n: int, seed: int, radius: float, spread: float = 1.0):
    """Rays from a sphere of ``radius`` aimed at random points of the box ``[-spread, spread]^3`` (float64)."""
    gen = torch.Generator().manual_seed(seed)
    origins = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1) * radius
    targets = (torch.rand(n, 3, generator=gen, dtype=F64) * 2 - 1) * spread
    return origins, torch.nn.functional.normalize(targets - origins, dim=-1)


def adversarial_rays(grid: OccupancyGrid):
    """Axis-aligned rays lying on cell and coarse-cell boundary planes, rays through the centre (a coarse boundary
    and the corner of 8 cells), rays with one tiny direction component, and rays starting inside the grid."""
    res = grid.resolution
    half = 2.0 ** (grid.levels - 1)  # outer box is [-half, half]^3
    cell = 2.0 / res  # level-0 cell size
    origins, directions = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            for u, v in [(0.0, 0.0), (cell, 0.0), (8 * cell, -8 * cell), (0.3, -0.45), (0.5 * cell, 3 * cell)]:
                o = [u, v, u]
                o[axis] = -sign * (half + 0.5)
                d = [0.0, 0.0, 0.0]
                d[axis] = sign
                origins.append(o)
                directions.append(d)
    for d in [(1, 1, 1), (1, -1, 0), (1, 1e-9, -1e-9), (0, 1, 1e-12)]:
        d = torch.nn.functional.normalize(torch.tensor(d, dtype=F64), dim=0).tolist()
        origins.append([-(half + 0.5) * x for x in d])
        directions.append(d)
    inside = [((0.1, 0.2, -0.3), (0.6, -0.8, 0.0)), ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.9, 0.9, 0.9), (-1, 0, 0))]
    for o, d in inside:
        origins.append(list(o))
        directions.append(torch.nn.functional.normalize(torch.tensor(d, dtype=F64), dim=0).tolist())
    return torch.tensor(origins, dtype=F64), torch.tensor(directions, dtype=F64)


def bounds(grid: OccupancyGrid, rays_o, rays_d):
    t_min, t_max, _ = ray_aabb_intersect(rays_o, rays_d, grid.aabbs[-1].to(rays_o.dtype))
    return t_min, t_max


def assert_same_samples(fast, ref, exact: bool) -> None:
    """Same samples: ray indices always exactly; ``t`` bit for bit (uniform lattice, both compute
    ``t_0 + k delta0`` with the same float64 ops) or to rtol 1e-12 (cone lattice: the fast path's ``t_K (1+c)^j``
    in closed form against nerfacc's accumulated ``t += c t``, which differ by ~j ulp, j < 1000 here)."""
    assert fast[0].shape == ref[0].shape, (fast[0].shape, ref[0].shape)
    assert torch.equal(fast[2], ref[2])
    if exact:
        assert torch.equal(fast[0], ref[0]) and torch.equal(fast[1], ref[1])
    else:
        torch.testing.assert_close(fast[0], ref[0], rtol=1e-12, atol=0.0)
        torch.testing.assert_close(fast[1], ref[1], rtol=1e-12, atol=0.0)
