"""Tests for poro_nerfstudio.sampling.occupancy_grid: the grid's lookups against ``reference_occupied``, its update
schedule and decay, checkpoints and the cells no camera sees. Tiers: worked examples, the fast lookup against its
slow twin, the update's documented rules, checkpoint wiring."""

from __future__ import annotations

import math

import pytest
import torch

from poro_nerfstudio.sampling.marching import march_rays
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid, reference_occupied

from tests.sampling.grids import (F64, BOX, cell_centres, random_sparse_grid, rays_towards_centre, bounds)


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
