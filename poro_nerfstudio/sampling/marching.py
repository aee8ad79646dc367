"""The ray marcher: packed samples on the ``delta0`` lattice of each ray, only where the occupancy grid is occupied.

Each ray is marched on the ``delta0`` lattice (cone stepping optional), keeping only the samples whose midpoints fall
in occupied cells (nerfacc's rule). nerfacc's traversal (``nerfacc.grid.traverse_grids``) is CUDA-only; this module
is its torch counterpart:

- :func:`march_rays` emits the packed samples, sorted by ray. It is exact (the same samples as the literal
  per-ray loop :func:`reference_march_rays`) and costs what a ray's surfaces cost rather than its length: a coarse
  pass checks blocks of lattice steps against a coarse, conservative copy of the grid, and only the blocks that may
  hold an occupied midpoint are expanded into steps and checked cell by cell.
- :func:`auto_block_steps` picks the block length of the coarse pass.

The grid is read only through its public contract (:meth:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.occupied_xyz`,
:meth:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.segments_may_be_occupied_xyz`, its ``aabbs``, ``binaries``,
``resolution`` and ``levels``). Everything here is device-agnostic torch (CPU or CUDA tensors) and runs without
gradients.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple, Union

import torch
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.sampling.coarse_table import coarse_factor_for
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.lattice import Lattice
from poro_nerfstudio.sampling.march_inputs import is_positive_int, validate_march_inputs
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid, reference_occupied_point

FLAT_BLOCK_STEPS = 32
"""Steps per block without a grid (blocks then only lay the steps out as [blocks, steps]): a ray wastes under one
block of padding, ~6% of a 277-step ray at 32, while wider blocks save little per-block work."""

MAX_BLOCK_STEPS = 256
"""Cap on the lattice steps in one coarse block: a kept block costs this many fine candidates, so a coarse pass that
keeps few blocks must not pay for huge ones (only reached when ``delta0`` is tiny next to a coarse cell)."""


def _offsets(jitter, num_rays: int, like: Tensor) -> Tensor:
    if isinstance(jitter, Tensor):
        return jitter.to(device=like.device, dtype=like.dtype)
    if jitter:
        return torch.rand(num_rays, dtype=like.dtype, device=like.device)
    return torch.zeros(num_rays, dtype=like.dtype, device=like.device)


def _empty(like: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    return (
        like.new_zeros((0,)),
        like.new_zeros((0,)),
        torch.zeros((0,), dtype=torch.long, device=like.device),
    )


CONE_COARSE_FACTOR = 8
"""The coarse factor with cone steps, where the cone caps the block (:func:`auto_block_steps`): 8 marched faster
than 4 on horns, in training and rendering (docs/performance_notes.md)."""


def march_lattice(t_min: Tensor, t_max: Tensor, delta0: float, jitter, cone_angle: float = 0.0,
                  shell_start: Optional[Tensor] = None, shell_cone_angle: float = 0.0) -> Tuple[Lattice, Tensor]:
    """The rays' lattice as :func:`march_rays` lays it (its arguments, already validated) and which rays are marched
    at all (``t_max > t_min``): shared with :func:`poro_nerfstudio.viewer.projected_march.march_image`, so both step on the
    same ``t_k``."""
    valid = t_max > t_min
    offsets = _offsets(jitter, t_min.shape[0], t_min)
    lattice = Lattice(torch.where(valid, t_min, 0.0) + offsets * float(delta0), float(delta0), float(cone_angle),
                      shell_start if shell_cone_angle > 0 else None, float(shell_cone_angle))
    return lattice, valid


def coarse_factor(grid: OccupancyGrid, delta0: float, cone_angle: float = 0.0) -> int:
    """Fine cells per coarse cell of the coarse pass: with uniform steps,
    :func:`~poro_nerfstudio.sampling.coarse_table.coarse_factor_for` of the lattice steps per level-0 fine cell,
    ``min_i s_i / (R delta0)``; with cone steps, :data:`CONE_COARSE_FACTOR`."""
    if cone_angle > 0:
        return CONE_COARSE_FACTOR
    size = grid.level0_min_side()
    return coarse_factor_for(size / grid.resolution / delta0)


def auto_block_steps(grid: OccupancyGrid, delta0: float, cone_angle: float, factor: Optional[int] = None) -> int:
    """Lattice steps per coarse block: as many as fit in one level-0 coarse cell (so the 2x2x2 window covers the
    block), capped for cones so that a block's length stays near the coarse cell of the level it is in.

    .. math::

        B = \\Big\\lfloor \\frac{\\min_i s_i\\, F / R}{\\delta_0} \\Big\\rfloor, \\qquad
        B_{\\text{cone}} = \\Big\\lfloor \\frac{2 F}{\\sqrt{3}\\, R\\, c} \\Big\\rfloor

    with ``s`` the level-0 box size and ``F`` :func:`coarse_factor`. The cone cap assumes the origin near the grid
    centre (a block at distance ``t`` in level ``l`` has length ``~B c t`` against a coarse cell ``2^l`` times the
    level-0 one). ``B`` only sets the speed: a block longer than a coarse cell is kept without a lookup, so
    correctness never depends on it. ``B < 2`` turns the coarse pass off. ``factor``: :func:`coarse_factor`'s, when
    the caller has it already.
    """
    if factor is None:
        factor = coarse_factor(grid, delta0, cone_angle)
    size = grid.level0_min_side()
    block = math.floor(size * factor / grid.resolution / delta0)
    if cone_angle > 0:
        block = min(block, math.floor(2 * factor / (math.sqrt(3) * grid.resolution * cone_angle)))
    return max(1, min(block, MAX_BLOCK_STEPS))


INFINITE_BOUNDS = (
    "march_rays needs finite bounds: with grid=None every ray with t_max > t_min must have finite t_min and t_max "
    "(clip to a far plane, or intersect with the scene box via ray_aabb_intersect); with a grid, t_min must be finite "
    "and rays_d non-zero."
)


def _step_range(
    rays_o: Tensor, rays_d: Tensor, t_min: Tensor, t_max: Tensor, valid: Tensor, lattice: Lattice,
    grid: Optional[OccupancyGrid],
) -> Tuple[Int[Tensor, "num_rays"], Int[Tensor, "num_rays"], Tensor]:
    """Per ray, a range of lattice steps ``[k_lo, k_hi)`` holding every step whose midpoint lies in ``[t_min, t_max)``
    (and, with a grid, in its outer box): ``count_below`` is within one step, so each end has one step of slack, and
    ``k_lo = 0`` without a grid. Empty (``k_lo == k_hi``) for rays that are not ``valid`` or miss the grid's box.
    Also a 0-dim bool, True when some valid ray has an infinite bound, which the marcher cannot step to: the caller
    reads it with its own sizes (one host sync) and raises :data:`INFINITE_BOUNDS` before using the range."""
    t_lo, t_hi = t_min, t_max
    if grid is not None:
        outer = grid.aabbs[-1]
        t_enter, t_exit, hit = ray_aabb_intersect(rays_o, rays_d, outer, near_plane=-math.inf)
        valid = valid & hit
        t_lo, t_hi = torch.maximum(t_min, t_enter), torch.minimum(t_max, t_exit)
    infinite = ~(torch.isfinite(t_hi) & torch.isfinite(t_min)) & valid
    k_hi = lattice.count_below(torch.where(valid, t_hi, 0.0)) + 1  # +1: count_below is within one step
    k_lo = torch.zeros_like(k_hi)
    if grid is not None:
        k_lo = (lattice.count_below(torch.where(valid, t_lo, 0.0)) - 1).clamp(min=0)  # -1: same slack
    k_hi = torch.where(valid, torch.maximum(k_hi, k_lo), k_lo)
    return k_lo, k_hi, infinite.any()


@torch.no_grad()
def march_rays(
    rays_o: Float[Tensor, "num_rays 3"],
    rays_d: Float[Tensor, "num_rays 3"],
    t_min: Float[Tensor, "num_rays"],
    t_max: Float[Tensor, "num_rays"],
    delta0: float,
    grid: Optional[OccupancyGrid] = None,
    jitter: Union[bool, Float[Tensor, "num_rays"]] = False,
    cone_angle: float = 0.0,
    max_samples_per_chunk: int = 2**21,
    block_steps: Optional[int] = None,
    coarse: bool = True,
    shell_start: Optional[Float[Tensor, "num_rays"]] = None,
    shell_cone_angle: float = 0.0,
) -> Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"], Int[Tensor, "total_samples"]]:
    """March each ray on the ``delta0`` lattice between ``t_min`` and ``t_max``, keeping the samples whose midpoints
    lie in occupied cells; packed, sorted by ray, ``t`` increasing within a ray.

    The lattice (:class:`Lattice`) and the rule for each step ``[t_k, t_{k+1})``:

    .. math::

        t_0 = t_{\\min} + \\text{offset}\\, \\delta_0, \\quad
        t_{k+1} = t_k + \\max(\\delta_0,\\ c\\, t_k), \\quad
        \\text{emit } k \\iff \\tfrac{t_k + t_{k+1}}{2} < t_{\\max}
        \\ \\wedge\\ \\text{occupied}\\big(o + \\tfrac{t_k + t_{k+1}}{2} d\\big)

    with ``offset`` the per-ray jitter in [0, 1) (0 when ``jitter=False``) and ``c = cone_angle``; past a ray's
    ``shell_start`` (when ``shell_cone_angle > cone_angle``) ``c = shell_cone_angle``: coarser steps where the field is
    coarse (an unbounded scene's contracted shell; :class:`~poro_nerfstudio.sampling.lattice.Lattice`). This is
    nerfacc's ``traverse_grids`` rule: every sample has its full length, so the last one may end past ``t_max``
    by less than half a step, and ``[t_min, t_0)`` is not covered (less than one step; the jittered start). The
    lattice does not depend on the grid (nerfacc keeps stepping through empty cells), so the grid only removes
    samples: an all-occupied grid, or ``grid=None``, gives the dense uniform samples. ``t_ends`` of step ``k`` is
    exactly ``t_starts`` of step ``k + 1`` (both are ``t_{k+1}`` in closed form; nerfacc accumulates ``t += dt`` in
    float32, which drifts by ~1e-5 relative over 500 steps).

    Cost. With a grid, rays are first clipped to its outer box; then a coarse pass checks blocks of
    ``block_steps`` consecutive steps (default :func:`auto_block_steps`: ~18, one coarse cell of
    :func:`coarse_factor` fine cells) against :meth:`OccupancyGrid.coarse_table` and drops the blocks that cannot
    hold an occupied midpoint.
    Only the kept blocks are laid out as [blocks, block_steps] steps and looked up cell by cell. The coarse pass is
    conservative on the float values (:meth:`OccupancyGrid.segments_may_be_occupied_xyz`), so it never changes the
    output; ``coarse=False`` turns it off (every step in the box is a candidate); measured costs are in
    ``docs/performance_notes.md``. Memory is bounded: blocks and steps are
    processed ``max_samples_per_chunk`` at a time, long rays split across chunks; only the output grows with the
    number of samples.

    Example: ``t_min = 0, t_max = 0.36, delta0 = 0.1``, no jitter, ``grid=None`` -> ``t_starts = [0, .1, .2, .3]``,
    ``t_ends = [.1, .2, .3, .4]`` (the last midpoint, 0.35, is below 0.36). With offset 0.5 the steps start at
    0.05 and the midpoints are 0.1, 0.2, 0.3 (0.4 is past 0.36): three samples.

    Where it breaks: ``t`` is in units of ``rays_d`` (use unit directions for world-unit steps, as cone stepping
    assumes). Rays with ``t_max <= t_min`` (or NaN) emit nothing. Without a grid ``t_max`` must be finite; with
    one, rays are clipped to its outer box. Lattice values are computed in the rays' dtype: in float32 a ray
    farther than ~1e5 steps from its origin loses sub-step resolution. Not differentiable (sample positions are
    not a function to differentiate in this model).

    Args:
        rays_o, rays_d: ray origins and directions.
        t_min, t_max: per-ray interval, same dtype as the rays.
        delta0: the reference step in world units.
        grid: occupancy grid on the rays' device, or None to keep every step.
        jitter: False (offset 0), True (``torch.rand`` per ray) or the [num_rays] offsets in [0, 1).
        cone_angle: step growth with distance (0 for uniform steps; nerfacc uses 1/256 for unbounded scenes).
        max_samples_per_chunk: bound on the candidates (blocks, or steps) processed at once.
        block_steps: steps per block; None picks :func:`auto_block_steps` with a grid and ``FLAT_BLOCK_STEPS``
            without one. Sets the speed only, never the samples.
        coarse: run the coarse pass (with a grid and ``block_steps >= 2``). Sets the speed only.
        shell_start: per-ray ``t`` from which ``shell_cone_angle`` applies (finite, t_min's dtype), or None.
        shell_cone_angle: step growth past ``shell_start``, ``>= cone_angle``; 0, or equal to ``cone_angle``: no
            shell (the two-phase lattice).

    Returns:
        ``t_starts``, ``t_ends`` in the rays' dtype and ``ray_indices`` (long), each [total_samples].
    """
    validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, jitter, cone_angle, max_samples_per_chunk,
                           shell_start, shell_cone_angle)
    if block_steps is not None and not is_positive_int(block_steps):
        raise ValueError(f"block_steps must be a positive int or None (automatic), got {block_steps!r}.")
    num_rays = rays_o.shape[0]
    delta0 = float(delta0)
    cone_angle = float(cone_angle)
    lattice, valid = march_lattice(t_min, t_max, delta0, jitter, cone_angle, shell_start, shell_cone_angle)
    if num_rays == 0:
        return _empty(t_min)
    k_lo, k_hi, infinite = _step_range(rays_o, rays_d, t_min, t_max, valid, lattice, grid)

    factor = coarse_factor(grid, delta0, cone_angle) if grid is not None else None
    if grid is not None:
        block = block_steps if block_steps is not None else auto_block_steps(grid, delta0, cone_angle, factor)
    else:
        block = block_steps if block_steps is not None else FLAT_BLOCK_STEPS
    use_coarse = grid is not None and coarse and block >= 2
    block = min(block, max_samples_per_chunk)

    blocks_per_ray = torch.div(k_hi - k_lo + block - 1, block, rounding_mode="floor")
    block_end = torch.cumsum(blocks_per_ray, dim=0)
    block_first = block_end - blocks_per_ray
    bad, total_blocks = torch.stack([infinite.to(block_end.dtype), block_end[-1]]).tolist()  # one host sync
    if bad:
        raise ValueError(INFINITE_BOUNDS)
    blocks_per_chunk = max(1, max_samples_per_chunk // block)
    rays = _Rays(rays_o, rays_d, t_max, lattice)
    out: Tuple[List[Tensor], List[Tensor], List[Tensor]] = ([], [], [])
    for first in range(0, total_blocks, blocks_per_chunk):
        ids = torch.arange(first, min(first + blocks_per_chunk, total_blocks), device=rays_o.device)
        ray = torch.searchsorted(block_end, ids, right=True)
        k_start = k_lo.index_select(0, ray) + (ids - block_first.index_select(0, ray)) * block
        count = (k_hi.index_select(0, ray) - k_start).clamp_(max=block)
        if use_coarse:
            params = lattice.gather(ray)
            k_first = k_start.to(t_min.dtype)
            start = rays.points(ray, lattice.at(params, k_first))
            end = rays.points(ray, lattice.at(params, k_first + count.to(t_min.dtype)))
            kept = torch.nonzero(grid.segments_may_be_occupied_xyz(start, end, factor))[:, 0]
            ray, k_start, count = ray.index_select(0, kept), k_start.index_select(0, kept), count.index_select(0, kept)
        _emit_blocks(rays, grid, ray, k_start, count, block, out)
    if not out[2]:
        return _empty(t_min)
    return torch.cat(out[0]), torch.cat(out[1]), torch.cat(out[2])


class _Rays:
    """The rays, per axis and contiguous, with their ``t_max`` and lattice."""

    def __init__(self, rays_o: Tensor, rays_d: Tensor, t_max: Tensor, lattice: Lattice) -> None:
        self.o = [rays_o[:, i].contiguous() for i in range(3)]
        self.d = [rays_d[:, i].contiguous() for i in range(3)]
        self.t_max = t_max
        self.lattice = lattice

    def points(self, ray: Int[Tensor, "m"], t: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """``o + t d`` per axis for rays ``ray``; ``t`` is [m] or [m, steps] (then broadcast along steps)."""
        expand = (lambda x: x[:, None]) if t.ndim == 2 else (lambda x: x)  # noqa: E731
        return tuple(
            expand(o.index_select(0, ray)) + t * expand(d.index_select(0, ray)) for o, d in zip(self.o, self.d)
        )


def _emit_blocks(rays: _Rays, grid: Optional[OccupancyGrid], ray: Tensor, k_start: Tensor, count: Tensor, block: int,
                 out: Tuple[List[Tensor], List[Tensor], List[Tensor]]) -> None:
    """Expand blocks ``(ray, k_start, count)`` into a [blocks, block] layout of steps and keep the emitted ones."""
    if ray.shape[0] == 0:
        return
    dtype = rays.t_max.dtype
    lattice = rays.lattice
    params = tuple(p[:, None] for p in lattice.gather(ray))
    rank = torch.arange(block, dtype=dtype, device=ray.device)
    k = k_start.to(dtype)[:, None] + rank
    t_s = lattice.at(params, k)
    t_e = lattice.at(params, k + 1)
    mid = (t_s + t_e) * 0.5
    keep = (rank < count.to(dtype)[:, None]) & (mid < rays.t_max.index_select(0, ray)[:, None])
    if grid is not None:
        keep &= grid.occupied_xyz(rays.points(ray, mid))
    kept = torch.nonzero(keep.reshape(-1))[:, 0]
    out[0].append(t_s.reshape(-1).index_select(0, kept))
    out[1].append(t_e.reshape(-1).index_select(0, kept))
    out[2].append(ray.index_select(0, torch.div(kept, block, rounding_mode="floor")))


def reference_march_rays(rays_o, rays_d, t_min, t_max, delta0, grid=None, jitter=False, cone_angle=0.0,
                         max_samples_per_chunk=2**21, shell_start=None,
                         shell_cone_angle=0.0) -> Tuple[Tensor, Tensor, Tensor]:
    """Slow twin of :func:`march_rays`: a per-ray Python loop that steps ``t`` as nerfacc does, in float64.

    Arguments, their shapes and defaults, and the outputs: those of :func:`march_rays` (without its speed knobs
    ``block_steps`` and ``coarse``).

    ``t_{k+1} = t_k + max(delta0, c t_k)`` (``c = shell_cone_angle`` once ``t_k >= shell_start``), written as
    ``t_0 + (k+1) delta0`` while the step is ``delta0`` (the same closed form as the fast path, so uniform lattices
    match bit for bit) and as ``t_k + c t_k`` after (nerfacc's
    accumulation, so cone lattices match to rounding). Every midpoint below ``t_max`` is looked up with
    :func:`poro_nerfstudio.sampling.occupancy_grid.reference_occupied`'s per-point rule. ``max_samples_per_chunk`` is ignored
    (nothing is batched).
    """
    validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, jitter, cone_angle, max_samples_per_chunk,
                           shell_start, shell_cone_angle)
    num_rays = rays_o.shape[0]
    offsets = _offsets(jitter, num_rays, t_min).tolist()
    shell = shell_start.tolist() if shell_cone_angle > cone_angle else [math.inf] * num_rays
    if grid is not None:
        binaries = grid.binaries.tolist()
        lo, hi = grid.aabbs[0, :3].tolist(), grid.aabbs[0, 3:].tolist()
    starts, ends, rays = [], [], []
    origins, directions = rays_o.tolist(), rays_d.tolist()
    for r, (lo_t, hi_t) in enumerate(zip(t_min.tolist(), t_max.tolist())):
        if not hi_t > lo_t:
            continue
        if not (math.isfinite(lo_t) and math.isfinite(hi_t)):
            raise ValueError("reference_march_rays steps to t_max one step at a time: t_min and t_max must be finite.")
        t0 = lo_t + offsets[r] * delta0
        t, k = t0, 0
        while True:
            c = shell_cone_angle if t >= shell[r] else cone_angle
            if c * t <= delta0:
                t_next = t0 + (k + 1) * delta0
            else:
                t_next = t + c * t
            mid = (t + t_next) * 0.5
            if not mid < hi_t:
                break
            if grid is None:
                keep = True
            else:
                point = [origins[r][i] + mid * directions[r][i] for i in range(3)]
                keep = reference_occupied_point(binaries, grid.resolution, grid.levels, lo, hi, point)
            if keep:
                starts.append(t)
                ends.append(t_next)
                rays.append(r)
            t, k = t_next, k + 1
    dtype, device = t_min.dtype, t_min.device
    return (
        torch.tensor(starts, dtype=dtype, device=device),
        torch.tensor(ends, dtype=dtype, device=device),
        torch.tensor(rays, dtype=torch.long, device=device),
    )
