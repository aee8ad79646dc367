"""Tests for poro_nerfstudio.sampling.occupancy_grid, poro_nerfstudio.sampling.marching and poro_nerfstudio.sampling.geometry: the occupancy grid, its
update schedule, the ray marcher and the ray-box test (one file: the marcher's tests need the grid's and vice versa).

Tiers: (1) worked examples, (2) the fast paths against their slow twins (``reference_march_rays``,
``reference_occupied``) in float64, (3) properties (hypothesis), (4) checkpoint wiring. CPU only; the whole file runs
in well under a minute (the reference marcher is a Python loop, so rays are few and short).
"""

from __future__ import annotations

import functools
import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from poro_nerfstudio.sampling import marching
from poro_nerfstudio.sampling.coarse_table import COARSE_FACTORS, coarse_factor_for
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.marching import march_rays, reference_march_rays
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid, reference_occupied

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


# ----------------------------------------------------------------------------------------------------------------------
# tier 1: worked examples
# ----------------------------------------------------------------------------------------------------------------------
def test_march_worked_example_uniform_and_jittered():
    o, d = torch.zeros(1, 3, dtype=F64), torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
    t_min, t_max = torch.tensor([0.0], dtype=F64), torch.tensor([0.36], dtype=F64)
    # t_k = 0 + k * 0.1; midpoints 0.05, 0.15, 0.25, 0.35 < 0.36, next 0.45 is not: 4 samples, the last ends at 0.4.
    t_s, t_e, ray = march_rays(o, d, t_min, t_max, 0.1)
    assert t_s.tolist() == [0.0, 0.1, 0.2, 3 * 0.1] and t_e.tolist() == [0.1, 0.2, 3 * 0.1, 0.4]
    assert ray.tolist() == [0, 0, 0, 0] and ray.dtype == torch.long
    # offset 0.5: t_0 = 0.05, steps [.05,.15], [.15,.25], [.25,.35]; the next midpoint 0.4 is past 0.36.
    t_s, t_e, _ = march_rays(o, d, t_min, t_max, 0.1, jitter=torch.tensor([0.5], dtype=F64))
    torch.testing.assert_close(t_s, torch.tensor([0.05, 0.15, 0.25], dtype=F64), rtol=0, atol=1e-15)  # rounding
    torch.testing.assert_close(t_e, torch.tensor([0.15, 0.25, 0.35], dtype=F64), rtol=0, atol=1e-15)


def test_march_worked_example_cone():
    # delta0 = 0.1, c = 0.5: dt = max(0.1, 0.5 t). t = 0, .1, .2 (0.5 * 0.2 = 0.1: still delta0), .3, then x1.5:
    # .45, .675, 1.0125. Midpoints .05 .15 .25 .375 .5625 .84375 < 1; the next, 1.265625, is not: 6 samples.
    o, d = torch.zeros(1, 3, dtype=F64), torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    t_s, t_e, _ = march_rays(o, d, torch.tensor([0.0], dtype=F64), torch.tensor([1.0], dtype=F64), 0.1, cone_angle=0.5)
    expected = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.45, 0.675, 1.0125], dtype=F64)
    torch.testing.assert_close(t_s, expected[:-1], rtol=1e-15, atol=1e-16)  # a few ulp of closed form vs decimal
    torch.testing.assert_close(t_e, expected[1:], rtol=1e-15, atol=1e-16)
    torch.testing.assert_close(t_e - t_s, torch.clamp(0.5 * t_s, min=0.1), rtol=1e-14, atol=0)  # nerfacc's dt rule


def test_march_worked_example_shell():
    # delta0 = 0.1, no cone inside, c = 0.5 from t = 0.25: t = 0, .1, .2 (below 0.25: delta0), .3 (0.5 * 0.3 = 0.15),
    # then x1.5: .45, .675, 1.0125, 1.51875, 2.278125. Midpoints up to 1.8984375 are below 2: 8 samples.
    o, d = torch.zeros(1, 3, dtype=F64), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    t_s, t_e, _ = march_rays(o, d, torch.tensor([0.0], dtype=F64), torch.tensor([2.0], dtype=F64), 0.1,
                             shell_start=torch.tensor([0.25], dtype=F64), shell_cone_angle=0.5)
    expected = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.45, 0.675, 1.0125, 1.51875, 2.278125], dtype=F64)
    torch.testing.assert_close(t_s, expected[:-1], rtol=1e-15, atol=1e-16)
    torch.testing.assert_close(t_e, expected[1:], rtol=1e-15, atol=1e-16)
    # A ray that starts in the shell (rendering: no jitter, shell_start = t_min) grows at once: 1, 1.5, 2.25, 3.375
    # (midpoints 1.25, 1.875, 2.8125 below 3), with c = 0.01 inside (the lattice docstring's example).
    t_s, t_e, _ = march_rays(o, d, torch.tensor([1.0], dtype=F64), torch.tensor([3.0], dtype=F64), 0.1,
                             cone_angle=0.01, shell_start=torch.tensor([1.0], dtype=F64), shell_cone_angle=0.5)
    torch.testing.assert_close(t_s, torch.tensor([1.0, 1.5, 2.25], dtype=F64), rtol=1e-15, atol=0)
    torch.testing.assert_close(t_e, torch.tensor([1.5, 2.25, 3.375], dtype=F64), rtol=1e-15, atol=0)
    # The same ray with the shell past its end is the uniform lattice: 20 steps of 0.1.
    t_s, _, _ = march_rays(o, d, torch.tensor([0.0], dtype=F64), torch.tensor([2.0], dtype=F64), 0.1,
                           shell_start=torch.tensor([5.0], dtype=F64), shell_cone_angle=0.5)
    assert t_s.shape == (20,)


def test_ray_aabb_intersect_worked_examples():
    box = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], dtype=F64)
    rays_o = torch.tensor([[-3.0, 0.0, 0.0], [-3.0, 2.0, 0.0], [0.0, 0.0, 0.0], [-3.0, 1.0, 0.0], [3.0, 0.0, 0.0]],
                          dtype=F64)
    rays_d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
                          dtype=F64)
    t_min, t_max, hit = ray_aabb_intersect(rays_o, rays_d, box)
    # through the middle: enters at x=-1 (t=2), leaves at x=1 (t=4); zero components give no 0*inf = nan
    assert (t_min[0].item(), t_max[0].item(), hit[0].item()) == (2.0, 4.0, True)
    assert not hit[1] and t_min[1] == t_max[1] == 0.0  # passes above the box: an empty interval at the near plane
    assert (t_min[2].item(), t_max[2].item(), hit[2].item()) == (0.0, 1.0, True)  # starts inside: near plane 0
    assert (t_min[3].item(), t_max[3].item(), hit[3].item()) == (2.0, 4.0, True)  # along the face y = 1 (closed)
    assert not hit[4] and t_min[4] == t_max[4]  # box behind the ray
    assert torch.isfinite(t_min).all() and torch.isfinite(t_max).all()


def test_occupied_worked_example():
    grid = OccupancyGrid(torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]), resolution=2)
    grid.binaries.zero_()
    grid.binaries[0, 1, 0, 0] = True
    pts = torch.tensor([[0.75, 0.25, 0.25], [0.25, 0.25, 0.25], [1.5, 0.5, 0.5], [1.0, 0.25, 0.25], [math.nan] * 3])
    # x = 1.0 lies on the box face: outside (the level test is strict, as nerfacc's frexp rule)
    assert grid.occupied(pts).tolist() == [True, False, False, False, False]


def test_update_worked_example_ema():
    grid = OccupancyGrid(BOX, resolution=2)
    grid.occupancy.fill_(0.8)
    grid.update(0, lambda x: torch.full(x.shape[:1], 0.1), ema_decay=0.95)  # warm-up: every cell
    # max(0.95 * 0.8, 0.1) = 0.76; float32 rounding of 0.95 * 0.8
    torch.testing.assert_close(grid.occupancy, torch.full_like(grid.occupancy, 0.76), rtol=1e-6, atol=0)
    assert grid.binaries.all()  # 0.76 > min(0.01, mean = 0.76)


# ----------------------------------------------------------------------------------------------------------------------
# tier 2: fast paths against their slow twins, float64
# ----------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("jittered", [False, True])
def test_all_occupied_grid_gives_dense_uniform_samples(jittered):
    grid = OccupancyGrid(BOX, resolution=16)  # a new grid is all occupied
    assert grid.binaries.all()
    rays_o, rays_d = rays_towards_centre(40, seed=1, radius=3.0)
    t_min, t_max = bounds(grid, rays_o, rays_d)
    jitter = torch.rand(40, generator=torch.Generator().manual_seed(2), dtype=F64) if jittered else False
    delta0 = 0.05
    fast = march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=grid, jitter=jitter)
    dense = march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=None, jitter=jitter)
    ref = reference_march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=grid, jitter=jitter)
    assert_same_samples(fast, dense, exact=True)
    assert_same_samples(fast, ref, exact=True)
    # dense uniform means: per ray, t_k = t_0 + k delta0 for k = 0..n-1 with n the number of midpoints below t_max
    offsets = jitter if jittered else torch.zeros(40, dtype=F64)
    t0 = t_min + offsets * delta0
    counts = torch.bincount(fast[2], minlength=40)
    expected_n = torch.where(t_max > t_min, torch.ceil((t_max - t0) / delta0 - 0.5).clamp(min=0), 0).long()
    assert torch.equal(counts, expected_n)
    k = torch.arange(fast[2].shape[0]) - (torch.cumsum(counts, 0) - counts)[fast[2]]
    assert torch.equal(fast[0], t0[fast[2]] + k.to(F64) * delta0)


def test_box_of_cells_gives_samples_only_in_its_cells():
    res = 16
    grid = OccupancyGrid(BOX, resolution=res)
    grid.binaries.zero_()
    grid.binaries[0, 4:9, 6:12, 3:7] = True  # a box of cells: world [-0.5, 0.125] x [-0.25, 0.5] x [-0.625, -0.125]
    lo = torch.tensor([4, 6, 3], dtype=F64) * (2 / res) - 1
    hi = torch.tensor([9, 12, 7], dtype=F64) * (2 / res) - 1
    rays_o, rays_d = rays_towards_centre(200, seed=3, radius=3.0, spread=0.6)
    miss_o, miss_d = torch.tensor([[-3.0, 1.5, 0.0]], dtype=F64), torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
    rays_o, rays_d = torch.cat([rays_o, miss_o]), torch.cat([rays_d, miss_d])
    t_min, t_max = bounds(grid, rays_o, rays_d)
    t_s, t_e, ray = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=grid, jitter=True)
    assert ray.shape[0] > 1000  # the box is hit by many rays
    assert not (ray == 200).any()  # the ray passing above the box emits nothing
    mids = rays_o[ray] + (t_s + t_e)[:, None] / 2 * rays_d[ray]
    assert ((mids >= lo - 1e-12) & (mids <= hi + 1e-12)).all()  # 1e-12: float64 rounding of the midpoint position
    # and nothing inside the box (away from its faces) is skipped: the dense midpoints strictly inside are all emitted
    torch.manual_seed(0)
    dense = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=None, jitter=True)
    torch.manual_seed(0)
    t_s, t_e, ray = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=grid, jitter=True)
    dense_mids = rays_o[dense[2]] + (dense[0] + dense[1])[:, None] / 2 * rays_d[dense[2]]
    inner = ((dense_mids > lo + 1e-9) & (dense_mids < hi - 1e-9)).all(-1)
    emitted = set(zip(ray.tolist(), t_s.tolist()))
    assert all((r, t) in emitted for r, t in zip(dense[2][inner].tolist(), dense[0][inner].tolist()))


@pytest.mark.parametrize("levels,res,cone_angle", [(1, 64, 0.0), (1, 40, 0.02), (2, 48, 0.0), (3, 32, 1 / 32)])
def test_march_matches_reference_random_rays(levels, res, cone_angle):
    grid = random_sparse_grid(res, levels, seed=levels * 100 + res)
    rays_o, rays_d = rays_towards_centre(60, seed=res, radius=1.3 * 2.0 ** (levels - 1), spread=2.0 ** (levels - 1))
    rays_o[:10] *= 0.2  # some rays start inside the grid
    t_min, t_max = bounds(grid, rays_o, rays_d)
    t_max[:5] = t_min[:5]  # empty intervals emit nothing
    jitter = torch.rand(60, generator=torch.Generator().manual_seed(5), dtype=F64)
    fast = march_rays(rays_o, rays_d, t_min, t_max, 0.03, grid=grid, jitter=jitter, cone_angle=cone_angle)
    ref = reference_march_rays(rays_o, rays_d, t_min, t_max, 0.03, grid=grid, jitter=jitter, cone_angle=cone_angle)
    assert fast[0].shape[0] > 100  # the grid is sparse but not empty along these rays
    assert not (fast[2] < 5).any()
    assert_same_samples(fast, ref, exact=cone_angle == 0)


@pytest.mark.parametrize("levels,res,cone_angle,shell_cone_angle", [
    (1, 40, 0.0, 0.05), (2, 48, 0.01, 0.05), (3, 32, 1 / 256, 1 / 32), (3, 32, 1 / 32, 1 / 32),
])
def test_shell_march_matches_reference_random_rays(levels, res, cone_angle, shell_cone_angle):
    """Steps of ``max(delta0, c t)`` with ``c`` switching to ``shell_cone_angle`` at each ray's ``shell_start`` (some
    before the ray's start, some past its end, the rest in between): the closed-form lattice against the loop."""
    grid = random_sparse_grid(res, levels, seed=levels * 100 + res)
    rays_o, rays_d = rays_towards_centre(60, seed=res, radius=1.3 * 2.0 ** (levels - 1), spread=2.0 ** (levels - 1))
    rays_o[:10] *= 0.2
    t_min, t_max = bounds(grid, rays_o, rays_d)
    gen = torch.Generator().manual_seed(11)
    shell = t_min + torch.rand(60, generator=gen, dtype=F64) * (t_max - t_min)
    shell[:6] = t_min[:6] - 1.0
    shell[6:12] = t_max[6:12] + 1.0
    shell[12:18] = t_min[12:18]  # rendering's rays that miss the cube: the shell starts at t_0 itself (no jitter)
    jitter = torch.rand(60, generator=gen, dtype=F64)
    jitter[12:18] = 0.0
    kw = dict(grid=grid, jitter=jitter, cone_angle=cone_angle, shell_start=shell, shell_cone_angle=shell_cone_angle)
    fast = march_rays(rays_o, rays_d, t_min, t_max, 0.03, **kw)
    ref = reference_march_rays(rays_o, rays_d, t_min, t_max, 0.03, **kw)
    assert fast[0].shape[0] > 100
    assert_same_samples(fast, ref, exact=cone_angle == shell_cone_angle == 0)
    t_s, t_e, ray = fast
    c = torch.where(t_s >= shell[ray], torch.tensor(shell_cone_angle, dtype=F64), torch.tensor(cone_angle, dtype=F64))
    torch.testing.assert_close(t_e - t_s, torch.clamp(c * t_s, min=0.03), rtol=1e-9, atol=0)
    if shell_cone_angle > cone_angle:  # the shell's coarser steps remove samples
        assert t_s.shape[0] < march_rays(rays_o, rays_d, t_min, t_max, 0.03, grid=grid, jitter=jitter,
                                         cone_angle=cone_angle)[0].shape[0]
    for chunk, coarse, block in [(7, True, None), (1000, False, None), (2**21, True, 3)]:
        out = march_rays(rays_o, rays_d, t_min, t_max, 0.03, max_samples_per_chunk=chunk, coarse=coarse,
                         block_steps=block, **kw)
        assert_same_samples(out, fast, exact=True)


@pytest.mark.parametrize("factor", COARSE_FACTORS)
@pytest.mark.parametrize("levels,res", [(1, 64), (1, 44), (2, 48), (3, 32)])
def test_coarse_pass_changes_nothing_on_adversarial_rays(levels, res, factor, monkeypatch):
    """The coarse pass is conservative at every coarse factor: rays on cell / coarse boundaries, through the centre,
    grazing, or with near-zero direction components get the same samples with and without it, and as the
    reference."""
    monkeypatch.setattr(marching, "coarse_factor", lambda grid, delta0, cone_angle=0.0: factor)
    grid = random_sparse_grid(res, levels, seed=7)
    verdicts = []
    real = OccupancyGrid.segments_may_be_occupied_xyz
    monkeypatch.setattr(OccupancyGrid, "segments_may_be_occupied_xyz",
                        lambda self, a, b, f=8: verdicts.append(real(self, a, b, f)) or verdicts[-1])
    rays_o, rays_d = adversarial_rays(grid)
    t_min, t_max = bounds(grid, rays_o, rays_d)
    delta0 = 0.013
    base = march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=grid, coarse=False)
    ref = reference_march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=grid)
    assert_same_samples(base, ref, exact=True)
    assert base[0].shape[0] > 100
    for block_steps in (None, 2, 5, 64):
        out = march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=grid, block_steps=block_steps)
        assert_same_samples(out, base, exact=True)
    dropped = (~torch.cat(verdicts)).float().mean().item()
    if factor < 16:  # at 16, these grids' coarse cells (16^3 of 32-64^3 fine cells) are nearly all occupied
        assert 0.02 < dropped < 0.98  # the coarse pass did drop blocks (and kept some): the comparison has teeth


def test_coarse_factor_aims_at_18_steps_per_coarse_cell():
    assert coarse_factor_for(3 / 64 / 0.0101) == 4  # the Blender box at the default 64^3 grid: 18.6 steps, not 37
    assert coarse_factor_for(3 / 128 / 0.0101) == 8  # at 128^3: 18.6 steps
    assert coarse_factor_for(0.1) == 16 and coarse_factor_for(100.0) == 2  # the ends of the range
    grid = OccupancyGrid(torch.tensor([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5]), resolution=64)
    assert marching.coarse_factor(grid, 3 * math.sqrt(3) / 512) == 4
    assert marching.auto_block_steps(grid, 3 * math.sqrt(3) / 512, 0.0) == 18
    assert marching.coarse_factor(grid, 3 * math.sqrt(3) / 512, 1 / 32) == marching.CONE_COARSE_FACTOR == 8
    with pytest.raises(ValueError, match="steps_per_cell"):
        coarse_factor_for(0.0)


def test_occupied_matches_reference_including_level_faces():
    grid = random_sparse_grid(8, 3, seed=11, density=0.3)  # dense salt: both answers common
    gen = torch.Generator().manual_seed(0)
    pts = (torch.rand(3000, 3, generator=gen, dtype=F64) * 2 - 1) * 4.5
    faces = torch.tensor([[1.0, 0.3, 0.2], [-1.0, 0.3, 0.2], [2.0, 2.0, 0.0], [-4.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                          [0.25, -0.75, 0.5], [3.9999999, 0.0, 0.0]], dtype=F64)
    pts = torch.cat([pts, faces])
    assert torch.equal(grid.occupied(pts), reference_occupied(grid, pts))


def test_cascaded_levels_pick_the_finest_containing_level():
    grid = OccupancyGrid(BOX, resolution=4, levels=2)  # level 0: [-1, 1]^3, level 1: [-2, 2]^3, cells 0.5 and 1.0
    grid.binaries.zero_()
    grid.binaries[1] = True  # level 1 all occupied, including the cells that overlap level 0
    grid.binaries[0, 3, 2, 2] = True  # level 0: only the cell [0.5, 1) x [0, 0.5) x [0, 0.5)
    pts = torch.tensor([
        [0.75, 0.25, 0.25],  # in level 0, its occupied cell
        [0.25, 0.25, 0.25],  # in level 0, an empty cell: level 0 decides even though level 1's cell is occupied
        [1.5, 0.25, 0.25],  # outside level 0, inside level 1: level 1's cell (3, 2, 2), occupied
        [1.0, 0.25, 0.25],  # on level 0's face: level 1 (strict containment, as nerfacc)
        [2.5, 0.0, 0.0],  # outside all levels
    ])
    assert grid.occupied(pts).tolist() == [True, False, True, True, False]
    grid.binaries[1, 3, 2, 2] = False
    assert grid.occupied(pts).tolist() == [True, False, False, False, False]
    grid.binaries[1] = False
    grid.binaries[1, 1, 1, 1] = True  # level-1 cell [-1, 0)^3 is hidden under level 0
    assert not grid.occupied(torch.tensor([[-0.5, -0.5, -0.5]])).item()


@HYPO
@given(seed=st.integers(0, 10_000), cone_angle=st.sampled_from([0.0, 0.05]))
def test_t_max_exactly_at_a_midpoint(seed, cone_angle):
    """The last-step rule is ``midpoint < t_max``, strict, on the float midpoints: ``t_max`` equal to step n's
    midpoint gives n samples, the next float up gives n + 1 (and the reference agrees), with or without a grid.
    This is where the marcher's step count, estimated in closed form, must not fall one short."""
    gen = torch.Generator().manual_seed(seed)
    n_rays = 16
    t_min = torch.rand(n_rays, generator=gen, dtype=F64) * 0.5
    delta0 = float(torch.rand(1, generator=gen, dtype=F64) * 0.05 + 0.005)
    jitter = torch.rand(n_rays, generator=gen, dtype=F64)
    n = torch.randint(1, 60, (n_rays,), generator=gen)
    probe = march_rays(torch.zeros(n_rays, 3, dtype=F64), torch.tensor([[1.0, 0, 0]] * n_rays, dtype=F64), t_min,
                       t_min + 100.0, delta0, jitter=jitter, cone_angle=cone_angle)
    first = torch.cumsum(torch.bincount(probe[2], minlength=n_rays), 0) - torch.bincount(probe[2], minlength=n_rays)
    mid_n = (probe[0][first + n] + probe[1][first + n]) * 0.5  # the float midpoint of step n of each ray
    rays_o = torch.tensor([[-1.5, 0.0, 0.0]] * n_rays, dtype=F64)  # inside the box [-16, 16]^3 ...
    rays_d = torch.tensor([[1.0, 0.0, 0.0]] * n_rays, dtype=F64)  # ... which the 60 steps (t < 11) never leave
    grid = OccupancyGrid(16 * BOX, resolution=8)
    for t_max, expected in [(mid_n, n), (torch.nextafter(mid_n, torch.full_like(mid_n, math.inf)), n + 1)]:
        for g in (None, grid):
            out = march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=g, jitter=jitter, cone_angle=cone_angle)
            assert torch.equal(torch.bincount(out[2], minlength=n_rays), expected)
        if cone_angle == 0:  # a cone lattice differs from the reference's by ulps, enough to flip a tie like this
            ref = reference_march_rays(rays_o, rays_d, t_min, t_max, delta0, jitter=jitter)
            assert_same_samples(out, ref, exact=True)


# ----------------------------------------------------------------------------------------------------------------------
# chunking and memory bounds
# ----------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cone_angle", [0.0, 0.05])
def test_chunking_changes_nothing(cone_angle):
    grid = random_sparse_grid(16, 2, seed=3)
    rays_o, rays_d = rays_towards_centre(50, seed=9, radius=2.6, spread=2.0)
    t_min, t_max = bounds(grid, rays_o, rays_d)
    jitter = torch.rand(50, generator=torch.Generator().manual_seed(1), dtype=F64)
    huge = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=grid, jitter=jitter, cone_angle=cone_angle,
                      max_samples_per_chunk=2**30)
    assert huge[0].shape[0] > 50
    for chunk in (1, 7, 100):
        for coarse in (True, False):
            # chunk = 1 marches one candidate per loop iteration: keep it to the first 4 rays (of ~40 steps each)
            n = 4 if chunk == 1 else 50
            out = march_rays(rays_o[:n], rays_d[:n], t_min[:n], t_max[:n], 0.02, grid=grid, jitter=jitter[:n],
                             cone_angle=cone_angle, max_samples_per_chunk=chunk, coarse=coarse)
            keep = huge[2] < n
            assert_same_samples(out, tuple(x[keep] for x in huge), exact=True)


def test_single_long_ray_is_split_into_chunks(monkeypatch):
    """One ray of 20,000 steps, 64 candidates at a time: no intermediate tensor holds more than 64 steps."""
    rays_o, rays_d = torch.zeros(1, 3, dtype=F64), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    t_min, t_max = torch.tensor([0.0], dtype=F64), torch.tensor([200.0], dtype=F64)
    widths = []
    real_emit = marching._emit_blocks

    def spy(rays, grid, ray, k_start, count, block, out):
        widths.append(ray.shape[0] * block)
        return real_emit(rays, grid, ray, k_start, count, block, out)

    monkeypatch.setattr(marching, "_emit_blocks", spy)
    t_s, t_e, ray = march_rays(rays_o, rays_d, t_min, t_max, 0.01, max_samples_per_chunk=64)
    assert max(widths) <= 64 and len(widths) >= 20000 // 64
    assert t_s.shape[0] == 20000  # midpoints 0.005 ... 199.995 < 200 (t_k = k * 0.01 exactly rounds below)
    assert torch.equal(t_s, torch.arange(20000, dtype=F64) * 0.01)
    assert torch.equal(t_e[:-1], t_s[1:])


# ----------------------------------------------------------------------------------------------------------------------
# tier 3: properties
# ----------------------------------------------------------------------------------------------------------------------
@HYPO
@given(
    seed=st.integers(0, 10_000),
    levels=st.integers(1, 3),
    res=st.sampled_from([8, 12, 16, 20]),
    cone_angle=st.sampled_from([0.0, 0.01, 0.1]),
    delta0=st.floats(0.01, 0.2),
)
def test_march_invariants(seed, levels, res, cone_angle, delta0):
    grid = random_sparse_grid(res, levels, seed=seed, density=0.05)
    rays_o, rays_d = rays_towards_centre(30, seed=seed, radius=1.5 * 2.0 ** (levels - 1), spread=2.0 ** (levels - 1))
    t_min, t_max = bounds(grid, rays_o, rays_d)
    t_s, t_e, ray = march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=grid, jitter=True, cone_angle=cone_angle)
    assert t_s.dtype == t_e.dtype == F64 and ray.dtype == torch.long
    assert (ray[1:] >= ray[:-1]).all()  # sorted by ray
    same = ray[1:] == ray[:-1]
    assert (t_s[1:][same] > t_s[:-1][same]).all()  # t increasing within a ray
    assert (t_s >= t_min[ray]).all() and ((t_s + t_e) / 2 < t_max[ray]).all()  # within [t_min, t_max) by midpoint
    torch.testing.assert_close(t_e - t_s, torch.clamp(cone_angle * t_s, min=delta0), rtol=1e-9, atol=0)  # rounding
    mids = rays_o[ray] + (t_s + t_e)[:, None] / 2 * rays_d[ray]
    assert grid.occupied(mids).all()


@HYPO
@given(seed=st.integers(0, 10_000), levels=st.integers(1, 3), res=st.sampled_from([40, 48, 64]),
       length=st.floats(0.0, 3.0), factor=st.sampled_from(COARSE_FACTORS))
def test_coarse_segment_test_is_conservative(seed, levels, res, length, factor):
    """Any occupied point o + t d with t between a segment's ends is caught by the coarse test (including segments
    much longer than a coarse cell, and ones leaving the grid)."""
    grid = shared_sparse_grid(res, levels, seed % 4)
    gen = torch.Generator().manual_seed(seed)
    n = 64
    o = (torch.rand(n, 3, generator=gen, dtype=F64) * 2 - 1) * 1.2 * 2.0 ** (levels - 1)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1)
    d[:8, 1:] = 0.0  # axis-aligned
    o[:8, 1] = 0.0  # on a coarse boundary plane
    t_a = torch.rand(n, generator=gen, dtype=F64)
    t_b = t_a + length * torch.rand(n, generator=gen, dtype=F64)
    may = grid.segments_may_be_occupied_xyz((o + t_a[:, None] * d).unbind(-1), (o + t_b[:, None] * d).unbind(-1),
                                            factor)  # fmt: skip
    frac = torch.linspace(0, 1, 257, dtype=F64)
    t = t_a[:, None] + (t_b - t_a)[:, None] * frac  # [n, 257], within [t_a, t_b] up to rounding
    t = torch.minimum(torch.maximum(t, t_a[:, None]), t_b[:, None])
    pts = o[:, None, :] + t[..., None] * d[:, None, :]
    hit = grid.occupied(pts.reshape(-1, 3)).reshape(n, -1).any(-1)
    assert not (hit & ~may).any()


def test_coarse_segment_test_drops_segments_far_from_occupied_cells():
    grid = OccupancyGrid(BOX, resolution=64)
    grid.binaries.zero_()
    grid.binaries[0, 40, 40, 40] = True  # one cell, [0.25, 0.28125)^3, in coarse cell 5 = [0.25, 0.5)^3 per axis
    xs = [(0.26, 0.27), (0.05, 0.1), (0.55, 0.6), (0.8, 0.9), (-0.9, 0.9)]
    start = torch.tensor([[a, 0.26, 0.26] for a, _ in xs])
    end = torch.tensor([[b, 0.26, 0.26] for _, b in xs])
    # x in coarse 5 (through the cell); in coarse 4, whose 2x2x2 window {4, 5} holds it (kept, conservatively);
    # in coarse 6 (window {6, 7}) and 7: dropped; spanning the box, wider than a coarse cell: kept without a lookup
    may = grid.segments_may_be_occupied_xyz(start.unbind(-1), end.unbind(-1))
    assert may.tolist() == [True, True, False, False, True]
    far = torch.tensor([[-0.9, -0.9, -0.9]]), torch.tensor([[-0.8, -0.8, -0.8]])
    assert not grid.segments_may_be_occupied_xyz(*(p.unbind(-1) for p in far)).item()


def test_empty_inputs_and_empty_intervals_have_right_shapes():
    grid = OccupancyGrid(BOX, resolution=8)
    for dtype in (torch.float32, F64):
        z3, z1 = torch.zeros(0, 3, dtype=dtype), torch.zeros(0, dtype=dtype)
        for g in (None, grid):
            t_s, t_e, ray = march_rays(z3, z3, z1, z1, 0.1, grid=g, jitter=True)
            assert t_s.shape == t_e.shape == ray.shape == (0,)
            assert t_s.dtype == dtype and ray.dtype == torch.long
        o, d = torch.zeros(3, 3, dtype=dtype), torch.tensor([[1.0, 0, 0]] * 3, dtype=dtype)
        t_min = torch.tensor([0.5, 0.2, 0.0], dtype=dtype)
        t_max = torch.tensor([0.5, 0.1, math.nan], dtype=dtype)  # equal, reversed, NaN: nothing
        t_s, t_e, ray = march_rays(o, d, t_min, t_max, 0.1, grid=grid)
        assert t_s.shape == (0,) and t_s.dtype == dtype and ray.dtype == torch.long
    grid.binaries.zero_()
    o, d = torch.tensor([[-2.0, 0, 0]]), torch.tensor([[1.0, 0, 0]])
    assert march_rays(o, d, torch.tensor([0.0]), torch.tensor([4.0]), 0.1, grid=grid)[0].shape == (0,)


def test_float32_marching_agrees_with_float64():
    grid = random_sparse_grid(16, 2, seed=4)
    rays_o, rays_d = rays_towards_centre(40, seed=4, radius=2.5, spread=2.0)
    t_min, t_max = bounds(grid, rays_o, rays_d)
    f64 = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=grid)
    f32 = march_rays(rays_o.float(), rays_d.float(), t_min.float(), t_max.float(), 0.02, grid=grid)
    assert f32[0].dtype == torch.float32
    # float32 rounding moves a midpoint across a cell face or t_max for a handful of samples at most (of ~1000)
    assert abs(f32[0].shape[0] - f64[0].shape[0]) <= 0.01 * f64[0].shape[0]


def test_infinite_far_is_clipped_by_the_grid_and_rejected_without_one():
    grid = OccupancyGrid(BOX, resolution=8, levels=2)
    o, d = torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, 1.0]])
    t_s, t_e, _ = march_rays(o, d, torch.tensor([0.0]), torch.tensor([math.inf]), 0.1, grid=grid)
    assert t_s.shape[0] == 20  # up to the outer box face at z = 2: midpoints 0.05 ... 1.95
    with pytest.raises(ValueError, match="finite"):
        march_rays(o, d, torch.tensor([0.0]), torch.tensor([math.inf]), 0.1)


@pytest.mark.parametrize(
    "kwargs,error",
    [
        (dict(delta0=0.0), ValueError),
        (dict(delta0=math.nan), ValueError),
        (dict(cone_angle=-0.1), ValueError),
        (dict(max_samples_per_chunk=0), ValueError),
        (dict(jitter=torch.tensor([1.0, 0.0])), ValueError),
        (dict(jitter=torch.tensor([0.5])), ValueError),
        (dict(jitter="yes"), TypeError),
        (dict(t_max=torch.tensor([1.0, 1.0], dtype=F64)), TypeError),
        (dict(rays_o=torch.zeros(2, 2)), ValueError),
        (dict(block_steps=0), ValueError),
        (dict(shell_cone_angle=0.05), ValueError),  # no shell_start
        (dict(shell_cone_angle=0.05, shell_start=torch.zeros(3)), ValueError),
        (dict(shell_cone_angle=0.05, shell_start=torch.zeros(2, dtype=F64)), ValueError),
        (dict(shell_cone_angle=0.05, shell_start=torch.tensor([0.5, math.nan])), ValueError),
        (dict(shell_cone_angle=0.01, cone_angle=0.05, shell_start=torch.zeros(2)), ValueError),  # finer than inside
        (dict(shell_cone_angle=-1.0), ValueError),
        (dict(shell_cone_angle=math.inf), ValueError),
    ],
)
def test_bad_arguments_raise(kwargs, error):
    args = dict(rays_o=torch.zeros(2, 3), rays_d=torch.ones(2, 3), t_min=torch.zeros(2), t_max=torch.ones(2),
                delta0=0.1)
    args.update(kwargs)
    with pytest.raises(error):
        march_rays(**args)


# ----------------------------------------------------------------------------------------------------------------------
# update schedule
# ----------------------------------------------------------------------------------------------------------------------
def ball_rho(radius: float):
    return lambda x: (x.norm(dim=-1) < radius).to(x.dtype)


def test_warmup_mask_covers_the_ball_and_little_else():
    res, radius = 16, 0.5
    grid = OccupancyGrid(BOX, resolution=res)
    for step in range(0, 64, 16):  # four warm-up updates: every cell each time
        grid.update_every_n_steps(step, ball_rho(radius), warmup_steps=256, n=16)
    centres = cell_centres(grid, 0)[None].reshape(-1, 3)
    half_diag = math.sqrt(3) / res  # half a cell diagonal (cell size 2 / res)
    dist = centres.norm(dim=-1).reshape(grid.binaries.shape)
    assert grid.binaries[dist < radius - half_diag].all()  # cells wholly inside the ball: every jitter hits it
    assert not grid.binaries[dist > radius + half_diag].any()  # cells wholly outside: never
    assert grid.occupancy_fraction() < 2 * (4 / 3 * math.pi * radius**3) / 8  # "little else": < 2x the ball volume


def test_ema_decays_as_documented_and_threshold_is_clamped_to_the_mean():
    grid = OccupancyGrid(BOX, resolution=8)
    grid.update(0, ball_rho(0.6), ema_decay=0.9)
    inner = grid.occupancy == 1.0
    assert inner.any()
    for m in range(1, 9):  # rho = 0 from now on; warm-up evaluates every cell, so each decays once per update
        grid.update(16 * m, lambda x: torch.zeros(x.shape[0]), ema_decay=0.9, occ_thre=0.5)
        torch.testing.assert_close(grid.occupancy[inner], torch.full_like(grid.occupancy[inner], 0.9**m),
                                   rtol=1e-6, atol=0)  # float32 products of 0.9
        threshold = min(0.5, grid.occupancy.mean().item())  # nerfacc's clamp: the mean wins when it is lower
        assert torch.equal(grid.binaries, grid.occupancy > threshold)
    # 0.9^8 = 0.43 is below occ_thre = 0.5 but above the mean: the clamp keeps these cells occupied
    assert grid.binaries[inner].all() and not grid.binaries[~inner].any()


def test_after_warmup_only_uniform_and_occupied_cells_are_evaluated():
    res = 16
    grid = OccupancyGrid(BOX, resolution=res)
    grid.update(0, ball_rho(0.4))
    occupied_cells = set(torch.nonzero(grid.binaries[0].reshape(-1))[:, 0].tolist())
    before = grid.occupancy.clone()
    seen = []

    def record(x):
        seen.append(x.clone())
        return torch.zeros(x.shape[0])

    grid.update_every_n_steps(512, record, warmup_steps=256, n=16, chunk_size=100)
    x = torch.cat(seen)
    assert max(len(s) for s in seen) <= 100  # chunked
    cells = ((x + 1) / 2 * res).floor().long()
    flat = (cells[:, 0] * res + cells[:, 1]) * res + cells[:, 2]
    assert flat.unique().shape[0] == flat.shape[0]  # each cell at most once (deduplicated draws)
    assert occupied_cells <= set(flat.tolist())  # fewer occupied cells than R^3 / 4: all re-evaluated
    assert flat.shape[0] <= res**3 // 4 + len(occupied_cells)
    evaluated = torch.zeros(res**3, dtype=torch.bool)
    evaluated[flat] = True
    evaluated = evaluated.reshape(grid.occupancy.shape)
    assert torch.equal(grid.occupancy[~evaluated], before[~evaluated])  # the rest keep their value (no decay)
    torch.testing.assert_close(grid.occupancy[evaluated], before[evaluated] * 0.95, rtol=1e-6, atol=0)


def test_update_runs_only_every_n_steps_and_validates_rho_fn():
    grid = OccupancyGrid(BOX, resolution=4, levels=2)
    calls = []
    grid.update_every_n_steps(3, lambda x: calls.append(1) or torch.zeros(x.shape[0]), n=16)
    assert not calls and grid.binaries.all()
    positions = []
    grid.update_every_n_steps(32, lambda x: positions.append(x) or torch.ones(x.shape[0], 1), n=16)  # [m, 1] is fine
    x = torch.cat(positions)
    assert x.shape == (2 * 64, 3) and x.dtype == torch.float32
    assert (x[:64].abs() <= 1).all() and (x[64:].abs() <= 2).all() and (x[64:].abs() > 1).any()  # level boxes
    with pytest.raises(ValueError, match="one rho per position"):
        grid.update(0, lambda x: torch.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        grid.update(0, lambda x: torch.full((x.shape[0],), math.nan))
    with pytest.raises(ValueError, match="ema_decay"):
        grid.update(0, lambda x: torch.zeros(x.shape[0]), ema_decay=1.5)


def test_coarse_table_follows_binaries_changes():
    grid = OccupancyGrid(BOX, resolution=16)
    o, d = torch.tensor([[-2.0, 0.1, 0.1]]), torch.tensor([[1.0, 0.0, 0.0]])
    t_min, t_max = bounds(grid, o, d)
    assert march_rays(o, d, t_min, t_max, 0.05, grid=grid)[0].shape[0] == 40
    grid.binaries.zero_()  # in place: all empty (a stale table would still say occupied: conservative)
    assert march_rays(o, d, t_min, t_max, 0.05, grid=grid)[0].shape[0] == 0
    grid.binaries[0, :8] = True  # in place: x < 0 occupied again (a stale table would now drop it)
    assert march_rays(o, d, t_min, t_max, 0.05, grid=grid)[0].shape[0] == 20
    grid.update(0, lambda x: torch.zeros(x.shape[0]))  # replaced: everything empty
    assert march_rays(o, d, t_min, t_max, 0.05, grid=grid)[0].shape[0] == 0
    with torch.inference_mode():  # inference tensors have no version counter: the table is rebuilt each call
        grid.update(0, ball_rho(0.5))
        n = march_rays(o, d, t_min, t_max, 0.05, grid=grid)[0].shape[0]
    assert 14 <= n <= 24 and march_rays(o, d, t_min, t_max, 0.05, grid=grid)[0].shape[0] == n  # ball: ~20 steps


# ----------------------------------------------------------------------------------------------------------------------
# tier 4: checkpoint round trip
# ----------------------------------------------------------------------------------------------------------------------
def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    grid = OccupancyGrid(BOX, resolution=16, levels=2)
    grid.update(0, ball_rho(0.7), ema_decay=0.9)
    grid.update(300, ball_rho(0.5), ema_decay=0.9)
    path = tmp_path / "grid.ckpt"
    torch.save(grid.state_dict(), path)
    state = torch.load(path, weights_only=True)
    assert set(state) == {"aabbs", "occupancy", "binaries", "visible"}
    fresh = OccupancyGrid(BOX, resolution=16, levels=2)
    rays_o, rays_d = rays_towards_centre(30, seed=2, radius=2.5, spread=1.0)
    rays_o, rays_d = rays_o.float(), rays_d.float()
    t_min, t_max = bounds(fresh, rays_o, rays_d)
    fresh.binaries.zero_()
    assert march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=fresh)[0].shape[0] == 0  # caches an empty table
    fresh.load_state_dict(state)
    for name, buf in grid.named_buffers():
        other = dict(fresh.named_buffers())[name]
        assert other.dtype == buf.dtype and torch.equal(other, buf)
    jitter = torch.rand(30)
    a = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=grid, jitter=jitter)
    b = march_rays(rays_o, rays_d, t_min, t_max, 0.02, grid=fresh, jitter=jitter)
    assert a[0].shape[0] > 0 and not fresh.binaries.all()
    assert all(torch.equal(x, y) for x, y in zip(a, b))


# ----------------------------------------------------------------------------------------------------------------
# cells no camera sees


FX = 80.0  # a 28 deg field of view: the frusta leave most of the outer levels unseen


def _frustum_cameras():
    """Two nerfstudio cameras looking down -z and -x from outside a [-1, 1]^3 box (OpenGL c2w)."""
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.zeros(2, 3, 4)
    c2w[0, :3, :3] = torch.eye(3)
    c2w[0, :3, 3] = torch.tensor([0.0, 0.0, 3.0])
    c2w[1, :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # looks down -x
    c2w[1, :3, 3] = torch.tensor([3.0, 0.2, 0.1])
    return Cameras(camera_to_worlds=c2w, fx=FX, fy=FX, cx=20.0, cy=15.0, width=40, height=30)


def _mark(grid, cameras):
    grid.mark_invisible_cells(
        cameras.camera_to_worlds,
        torch.cat([cameras.fx, cameras.fy, cameras.cx, cameras.cy], dim=-1),
        torch.cat([cameras.width, cameras.height], dim=-1),
        chunk_size=1000,  # several chunks
    )


def test_every_training_ray_sample_lies_in_a_visible_cell():
    """The property the model relies on: no point of any camera's rays falls in a cell marked invisible, at any level
    (points generated by nerfstudio's own Cameras.generate_rays, up to the outer level's box)."""
    cameras = _frustum_cameras()
    grid = OccupancyGrid(torch.tensor([-1.0, -1, -1, 1, 1, 1]), resolution=16, levels=3)
    _mark(grid, cameras)
    fraction = grid.visible_fraction()
    assert 0.02 < fraction < 0.6, fraction  # a real cut, not all or nothing
    assert grid.binaries.sum() == grid.visible.sum()  # binaries restricted to visible cells
    rays = cameras.generate_rays(camera_indices=torch.arange(2)[:, None].expand(2, 1)).flatten()  # type: ignore
    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    t = torch.linspace(0.0, 12.0, 600)
    points = (o[:, None, :] + d[:, None, :] * t[None, :, None]).reshape(-1, 3)
    inside = (points.abs() < 4.0 * (1 - 1e-6)).all(dim=-1)
    everything = OccupancyGrid(torch.tensor([-1.0, -1, -1, 1, 1, 1]), resolution=16, levels=3)
    everything.binaries = grid.visible.clone()
    assert everything.occupied(points[inside]).all()


def test_visibility_matches_a_per_cell_loop():
    """Slow twin: each cell's bounding sphere against each camera's padded image rectangle, one at a time."""
    cameras = _frustum_cameras()
    grid = OccupancyGrid(torch.tensor([-1.0, -1, -1, 1, 1, 1]), resolution=6, levels=2)
    _mark(grid, cameras)
    c2w = cameras.camera_to_worlds.double()
    for lvl in range(2):
        aabb = grid.aabbs[lvl].double()
        size = (aabb[3:] - aabb[:3]) / 6
        radius = 0.5 * float(size.norm())
        for i in range(6):
            for j in range(6):
                for k in range(6):
                    centre = aabb[:3] + (torch.tensor([i, j, k], dtype=F64) + 0.5) * size
                    seen = False
                    for c in range(2):
                        local = c2w[c, :3, :3].T @ (centre - c2w[c, :3, 3])
                        depth = -float(local[2])
                        z = max(depth, radius)
                        u = 20.0 + FX * float(local[0]) / z
                        v = 15.0 - FX * float(local[1]) / z
                        pad = radius * FX / z
                        seen |= depth > -radius and -pad <= u <= 40 + pad and -pad <= v <= 30 + pad
                    assert bool(grid.visible[lvl, i, j, k]) == seen, (lvl, i, j, k)


def test_update_never_occupies_invisible_cells():
    cameras = _frustum_cameras()
    grid = OccupancyGrid(torch.tensor([-1.0, -1, -1, 1, 1, 1]), resolution=8, levels=2)
    _mark(grid, cameras)
    calls = []

    def rho_fn(positions):
        calls.append(positions.shape[0])
        return torch.ones(positions.shape[0])

    grid.update(step=0, rho_fn=rho_fn, warmup_steps=10)
    assert torch.equal(grid.binaries, grid.visible)
    assert sum(calls) == int(grid.visible.sum())  # warm-up evaluates the visible cells only
    grid.update(step=20, rho_fn=rho_fn, warmup_steps=10)
    assert torch.equal(grid.binaries, grid.visible)
