"""Benchmark: poro_nerfstudio.sampling.marching.march_rays on CPU, coarse-block pass vs flat candidates vs a torch DDA.

Run (from the repo root):  python -m benchmarks.bench_occupancy 4 8 16
(the coarse-block factors F to compare; default 8). It prints its Markdown tables; it writes no file.
Scene: box [-1.5, 1.5]^3, grid 128^3 x 1 level, delta0 = diagonal / 512, 4096 rays from cameras on a sphere of
radius 4 looking at the centre (40 deg field of view), jittered. Medians of REPEATS runs after one warm-up.
"""
import copy
import math
import statistics
import sys
import time

import torch

import poro_nerfstudio.sampling.coarse_table as coarse_table
import poro_nerfstudio.sampling.marching as marching
import poro_nerfstudio.sampling.occupancy_grid as occ
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.marching import auto_block_steps, march_rays

from benchmarks import provenance
from benchmarks.reports import markdown_header

REPEATS = 9
NUM_RAYS = 4096
RES = 128


def make_rays(n, gen):
    theta = torch.rand(n, generator=gen) * 2 * math.pi
    phi = torch.acos(torch.rand(n, generator=gen) * 2 - 1)
    origin = 4.0 * torch.stack([torch.sin(phi) * torch.cos(theta), torch.sin(phi) * torch.sin(theta), torch.cos(phi)], -1)
    # a point within the 40-degree cone around the centre direction
    target = (torch.rand(n, 3, generator=gen) * 2 - 1) * 4.0 * math.tan(math.radians(20))
    d = torch.nn.functional.normalize(target - origin, dim=-1)
    return origin, d


def cell_centres(grid):
    r = grid.resolution
    ijk = torch.stack(torch.meshgrid(*[torch.arange(r)] * 3, indexing="ij"), -1).float()
    a = grid.aabbs[0]
    return a[:3] + (ijk + 0.5) / r * (a[3:] - a[:3])


def make_grids():
    aabb = torch.tensor([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])
    grids = {}
    x = None
    for name in ["empty", "ball r=0.5", "shell r=1 (thick 0.05)", "blobs", "full"]:
        g = occ.OccupancyGrid(aabb, resolution=RES, levels=1)
        if x is None:
            x = cell_centres(g)
        rad = x.norm(dim=-1)
        if name == "empty":
            mask = torch.zeros_like(rad, dtype=torch.bool)
        elif name.startswith("ball"):
            mask = rad < 0.5
        elif name.startswith("shell"):
            mask = (rad - 1.0).abs() < 0.05
        elif name == "blobs":
            gen = torch.Generator().manual_seed(1)
            centres = (torch.rand(12, 3, generator=gen) * 2 - 1) * 1.0
            mask = torch.zeros_like(rad, dtype=torch.bool)
            for c in centres:
                mask |= (x - c).norm(dim=-1) < 0.3
        else:
            mask = torch.ones_like(rad, dtype=torch.bool)
        g.binaries[0] = mask
        grids[name] = g
    return grids


@torch.no_grad()
def dda_march(rays_o, rays_d, t_min, t_max, delta0, grid, offsets):
    """Prototype: vectorised 3D-DDA over the cells of one level, emitting lattice steps in occupied cells only."""
    res = grid.resolution
    a = grid.aabbs[0].to(rays_o.dtype)
    lo, size = a[:3], a[3:] - a[:3]
    cs = size / res
    t_enter, t_exit, hit = ray_aabb_intersect(rays_o, rays_d, a, near_plane=-math.inf)
    t_lo = torch.maximum(t_min, t_enter)
    t_hi = torch.minimum(t_max, t_exit)
    active = hit & (t_hi > t_lo)
    ray = torch.nonzero(active)[:, 0]
    o, d = rays_o[ray], rays_d[ray]
    t_cur, t_end = t_lo[ray], t_hi[ray]
    p = o + (t_cur + 1e-6)[:, None] * d
    cell = ((p - lo) / cs).floor().long().clamp(0, res - 1)
    step = torch.sign(d).long()
    inv = 1.0 / d
    t_delta = torch.where(d == 0, torch.inf, cs * inv.abs())
    nxt = lo + (cell + (step > 0).long()) * cs
    t_next = torch.where(d == 0, torch.inf, (nxt - o) * inv)
    bins = grid.binaries.reshape(-1)
    seg_r, seg_a, seg_b = [], [], []
    it = 0
    while ray.numel() > 0:
        t_leave = torch.minimum(t_next.amin(-1), t_end)
        flat = (cell[:, 0] * res + cell[:, 1]) * res + cell[:, 2]
        o_mask = bins[flat]
        seg_r.append(ray[o_mask]); seg_a.append(t_cur[o_mask]); seg_b.append(t_leave[o_mask])
        axis = t_next.argmin(-1, keepdim=True)
        cell.scatter_add_(1, axis, step.gather(1, axis))
        t_next.scatter_add_(1, axis, t_delta.gather(1, axis))
        t_cur = t_leave
        alive = (t_cur < t_end) & (cell >= 0).all(-1) & (cell < res).all(-1)
        it += 1
        if it % 8 == 0 or not alive.all():
            ray, t_cur, t_end, cell, t_next, step, t_delta = (
                v[alive] for v in (ray, t_cur, t_end, cell, t_next, step, t_delta))
    r = torch.cat(seg_r); ta = torch.cat(seg_a); tb = torch.cat(seg_b)
    t0 = t_min + offsets * delta0
    ka = torch.ceil((ta - t0[r]) / delta0 - 0.5).clamp(min=0).long()
    kb = torch.ceil((tb - t0[r]) / delta0 - 0.5).clamp(min=0).long()
    cnt = (kb - ka).clamp(min=0)
    order = torch.argsort(r * (2**40) + ka)  # segments come out by cell, not by ray
    r, ka, cnt = r[order], ka[order], cnt[order]
    seg = torch.repeat_interleave(torch.arange(cnt.numel()), cnt)
    start = torch.cumsum(cnt, 0) - cnt
    k = ka[seg] + torch.arange(seg.numel()) - start[seg]
    rr = r[seg]
    ts = t0[rr] + k * delta0
    return ts, ts + delta0, rr, it


def time_interleaved(fns, repeats):
    """Run each variant once per round, round-robin, so that load from other processes hits all alike."""
    outs = [fn() for fn in fns]  # warm-up
    times = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t = time.perf_counter(); fn(); times[i].append(time.perf_counter() - t)
    return [(statistics.median(ts) * 1e3, min(ts) * 1e3) for ts in times], outs


def set_coarse_factor(f):
    """The marcher picks its coarse factor with ``marching.coarse_factor`` (for its blocks and the grid's coarse
    table alike): pin it to ``f``."""
    marching.coarse_factor = lambda grid, delta0, cone_angle=0.0: f


def with_factor(f, fn):
    def run():
        set_coarse_factor(f)
        return fn()
    return run


def main():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    rays_o, rays_d = make_rays(NUM_RAYS, gen)
    aabb = torch.tensor([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])
    delta0 = math.sqrt(3) * 3 / 512
    t_min, t_max, hit = ray_aabb_intersect(rays_o, rays_d, aabb)
    offsets = torch.rand(NUM_RAYS, generator=gen)
    steps = march_rays(rays_o, rays_d, t_min, t_max, delta0, None, offsets)[0].numel()
    grids = make_grids()
    print(markdown_header("march_rays benchmark", provenance.facts(), [
        f"sizes: {NUM_RAYS} rays, grid {RES}^3 x 1, delta0 = {delta0:.5f} (diag/512), {steps} lattice steps in the "
        f"box ({steps / NUM_RAYS:.0f}/ray); median of {REPEATS}"]))  # fmt: skip
    factors = [int(f) for f in (sys.argv[1:] or ["8"])]
    header = ("| grid | occupied | samples | no grid | flat | " + " | ".join(f"blocks F={f}" for f in factors)
              + " | DDA |")
    print("ms per march_rays call, median (min) of %d interleaved rounds\n" % REPEATS)
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for name, g in grids.items():
        fns = [lambda: march_rays(rays_o, rays_d, t_min, t_max, delta0, None, offsets),
               with_factor(8, lambda: march_rays(rays_o, rays_d, t_min, t_max, delta0, g, offsets, coarse=False))]
        for f in factors:
            # Each factor marches its own copy of the grid: the coarse-table cache keys on binaries, not on the factor.
            g_f = copy.deepcopy(g)
            fns.append(with_factor(f, lambda g_f=g_f: march_rays(rays_o, rays_d, t_min, t_max, delta0, g_f, offsets)))
        fns.append(lambda: dda_march(rays_o, rays_d, t_min, t_max, delta0, g, offsets))
        res, outs = time_interleaved(fns, REPEATS)
        set_coarse_factor(8)
        ref = outs[1]
        for out in outs[2:-1]:
            assert torch.equal(out[0], ref[0]) and torch.equal(out[2], ref[2])
        cells = " | ".join(f"{m:.1f} ({lo:.1f})" for m, lo in res)
        print(f"| {name} | {g.occupancy_fraction():.1%} | {ref[0].numel()} (DDA {outs[-1][0].numel()}) | {cells} |")
    print(f"\nDDA loop iterations (cells crossed by the longest ray): {outs[-1][3]}")
    unbounded_table()
    update_table()


def unbounded_table():
    """Cascaded grid, cone stepping: 4 levels of 128^3 over [-1, 1]^3 (outer [-8, 8]^3), cone 1/256,
    delta0 = diagonal / 512; rays from radius 1.5 towards the centre region, marched to the outer box."""
    gen = torch.Generator().manual_seed(1)
    o, d = make_rays(NUM_RAYS, gen)
    o = o * (1.5 / 4.0)
    box = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
    delta0 = 2 * math.sqrt(3) / 512
    cone = 1 / 256
    g = occ.OccupancyGrid(box, resolution=RES, levels=4)
    for lvl in range(4):
        a = g.aabbs[lvl]
        axis = (torch.arange(RES) + 0.5) / RES * (a[3] - a[0]) + a[0]
        r2 = axis[:, None, None] ** 2 + axis[None, :, None] ** 2 + axis ** 2
        g.binaries[lvl] = (r2 < 0.5**2) | ((r2.sqrt() - 5.0).abs() < 0.3)
    t_min, t_max, _ = ray_aabb_intersect(o, d, g.aabbs[-1])
    offsets = torch.rand(NUM_RAYS, generator=gen)
    fns = [lambda: march_rays(o, d, t_min, t_max, delta0, None, offsets, cone_angle=cone),
           lambda: march_rays(o, d, t_min, t_max, delta0, g, offsets, cone_angle=cone, coarse=False),
           lambda: march_rays(o, d, t_min, t_max, delta0, g, offsets, cone_angle=cone)]
    res, outs = time_interleaved(fns, REPEATS)
    assert torch.equal(outs[1][0], outs[2][0])
    print(f"\n## Unbounded: 4 levels x {RES}^3, box [-1,1]^3, cone 1/256, delta0 {delta0:.5f}, rays from r=1.5 "
          f"to the outer box ({outs[0][0].numel() / NUM_RAYS:.0f} lattice steps/ray); occupied: ball r=0.5 + shell "
          f"r=5 +- 0.3 ({g.occupancy_fraction():.1%}); block {auto_block_steps(g, delta0, cone)} steps\n")
    print("| samples | no grid | flat | blocks F=8 |\n|---|---|---|---|")
    print(f"| {outs[2][0].numel()} | " + " | ".join(f"{m:.1f} ({lo:.1f})" for m, lo in res) + " |")


def update_table():
    """Grid overhead of one update, rho_fn excluded as far as possible (a ball indicator, ~5 ns a point)."""
    box = torch.tensor([-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])
    g = occ.OccupancyGrid(box, resolution=RES, levels=1)
    calls = []
    rho = lambda x: calls.append(x.shape[0]) or (x.norm(dim=-1) < 0.5).float()  # noqa: E731
    fns = [lambda: g.update(0, rho), lambda: g.update(1000, rho), lambda: coarse_table.build_coarse_table(g.binaries, g.resolution, 8)]
    res, _ = time_interleaved(fns, 5)
    calls.clear(); g.update(0, rho); warm = sum(calls)
    calls.clear(); g.update(1000, rho); after = sum(calls)
    print(f"\n## Grid update, {RES}^3 x 1, ball rho_fn (cost of the grid side only)\n")
    print("| warm-up update | post-warm-up update | coarse table build |\n|---|---|---|")
    print(f"| {res[0][0]:.0f} ms ({warm} rho evals) | {res[1][0]:.0f} ms ({after} rho evals) | {res[2][0]:.1f} ms |")


if __name__ == "__main__":
    main()
