"""Tests for poro_nerfstudio.sampling.marching and .geometry: the ray marcher and the ray-box test, against
``reference_march_rays`` (a per-ray Python loop) in float64, with properties (hypothesis) and worked examples.
CPU only; the reference marcher is a Python loop, so rays are few and short."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from poro_nerfstudio.sampling import marching
from poro_nerfstudio.sampling.coarse_table import COARSE_FACTORS, coarse_factor_for
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.marching import march_rays, reference_march_rays
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid

from tests.sampling.grids import (F64, BOX, HYPO, random_sparse_grid,
                                  shared_sparse_grid, rays_towards_centre, adversarial_rays, bounds, assert_same_samples)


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
