"""Occupancy grid and ray marcher in pure torch: skip empty space on the CPU as nerfacc's OccGridEstimator does on CUDA.

poro-nerfacto has no proposal networks. It finds surfaces with a cascaded binary grid over the scene and marches
each ray on the ``delta0`` lattice, keeping only the samples whose midpoints fall in occupied cells (nerfacc's rule).
nerfacc's traversal (``nerfacc.grid.traverse_grids``) is CUDA-only; this module is its torch counterpart:

- :class:`OccupancyGrid` holds, per cell, a running max of ``rho`` at ``delta0`` (``occupancy``) and the binary
  mask derived from it (``binaries``), updated on nerfacc's schedule (:meth:`OccupancyGrid.update_every_n_steps`).
  ``rho`` is bounded in [0, 1], so the test is plain: a cell is empty when its running max is below a threshold.
- :func:`march_rays` emits the packed samples, sorted by ray. It is exact (the same samples as the literal
  per-ray loop :func:`reference_march_rays`) and costs what a ray's surfaces cost rather than its length: a coarse
  pass checks blocks of lattice steps against a coarse, conservative copy of the grid, and only the blocks that may
  hold an occupied midpoint are expanded into steps and checked cell by cell.
- :func:`ray_aabb_intersect` is the slab test that gives each ray its ``[t_min, t_max]``.

Everything here is device-agnostic torch (CPU or CUDA tensors) and runs without gradients.
"""

from __future__ import annotations

import math
from typing import Callable, List, Optional, Tuple, Union

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

COARSE_FACTOR = 8
"""Fine cells per coarse cell along each axis, for the marcher's coarse pass. A power of two, so that the coarse
index of a point, ``floor(fine / 8)``, is computed without rounding and always agrees with its fine index. 8 turns a
128^3 level into 16^3 coarse cells, one block of ~18 steps of a 512-steps-per-diagonal lattice; on 4096 rays it beat
4 and 16 on sparse grids (4 pays for more blocks, 16 keeps too many steps near surfaces)."""

FLAT_BLOCK_STEPS = 32
"""Steps per block without a grid (blocks then only lay the steps out as [blocks, steps]): a ray wastes under one
block of padding, ~6% of a 277-step ray at 32, while wider blocks save little per-block work."""

MAX_BLOCK_STEPS = 256
"""Cap on the lattice steps in one coarse block: a kept block costs this many fine candidates, so a coarse pass that
keeps few blocks must not pay for huge ones (only reached when ``delta0`` is tiny next to a coarse cell)."""

_INNER_MAP_EPS = 1e-3
"""Slack, in coarse cells of the outer level, when an inner level's occupied coarse cells are marked in the outer
level's coarse table: keeps the table conservative against float rounding of cell corners (rounding is ~1e-7 of
a cell in float32; being conservative costs nothing but a few extra fine candidates)."""


# --------------------------------------------------------------------------------------------------------------------
# Ray / box intersection
# --------------------------------------------------------------------------------------------------------------------
def ray_aabb_intersect(
    rays_o: Float[Tensor, "num_rays 3"],
    rays_d: Float[Tensor, "num_rays 3"],
    aabb: Float[Tensor, "6"],
    near_plane: float = 0.0,
) -> Tuple[Float[Tensor, "num_rays"], Float[Tensor, "num_rays"], Bool[Tensor, "num_rays"]]:
    """Where each ray enters and leaves an axis-aligned box (the slab test), clipped to ``t >= near_plane``.

    .. math::

        t_{\\min} = \\max\\Big(\\text{near},\\
            \\max_i \\min\\big(\\tfrac{lo_i - o_i}{d_i}, \\tfrac{hi_i - o_i}{d_i}\\big)\\Big),
        \\qquad
        t_{\\max} = \\min_i \\max\\big(\\tfrac{lo_i - o_i}{d_i}, \\tfrac{hi_i - o_i}{d_i}\\big),
        \\qquad \\text{hit} = t_{\\max} > t_{\\min}

    A direction component equal to 0 (or -0) gives no constraint on that axis when the origin lies within the
    slab ``lo_i <= o_i <= hi_i`` and a miss otherwise (the literal formula would give ``0 * inf = nan``).
    A miss returns ``t_min == t_max == near_plane`` (an empty interval), so it can go straight to
    :func:`march_rays`, which emits nothing for it. Rays starting inside the box get ``t_min = near_plane``.

    Example: ``rays_o = (-3, 0, 0)``, ``rays_d = (1, 0, 0)``, box ``[-1, 1]^3`` -> ``t_min = 2, t_max = 4, hit``.

    Where it breaks: ``rays_d`` need not be unit length (``t`` is in units of ``rays_d``), but a ray whose whole
    direction is 0 and whose origin is inside the box gets ``t_max = inf``. Not differentiable (no-grad use).
    nerfstudio's ``AABBBoxCollider`` computes the same interval on a ``RayBundle`` but returns no hit mask and
    pads misses to ``far = near + 1e-6``; this function works on plain tensors and is what the marcher uses.
    """
    if rays_o.ndim != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(
            f"rays_o and rays_d must both have shape [num_rays, 3], got {tuple(rays_o.shape)} and "
            f"{tuple(rays_d.shape)}; flatten batch dims first, e.g. rays_o.reshape(-1, 3)."
        )
    if aabb.numel() != 6:
        raise ValueError(
            f"aabb must hold 6 numbers (xmin, ymin, zmin, xmax, ymax, zmax), got shape {tuple(aabb.shape)}."
        )
    aabb = aabb.reshape(6).to(device=rays_o.device, dtype=rays_o.dtype)
    lo, hi = aabb[:3], aabb[3:]
    zero = rays_d == 0
    t1 = (lo - rays_o) / rays_d
    t2 = (hi - rays_o) / rays_d
    inside_slab = (rays_o >= lo) & (rays_o <= hi)
    inf = torch.full_like(t1, math.inf)
    t_near_axis = torch.where(zero, torch.where(inside_slab, -inf, inf), torch.minimum(t1, t2))
    t_far_axis = torch.where(zero, torch.where(inside_slab, inf, -inf), torch.maximum(t1, t2))
    t_min = t_near_axis.amax(dim=-1).clamp(min=near_plane)
    t_max = t_far_axis.amin(dim=-1)
    hit = t_max > t_min
    miss = torch.full_like(t_min, near_plane)
    return torch.where(hit, t_min, miss), torch.where(hit, t_max, miss), hit


# --------------------------------------------------------------------------------------------------------------------
# Occupancy grid
# --------------------------------------------------------------------------------------------------------------------
def _enlarge_aabb(aabb: Float[Tensor, "6"], factor: float) -> Float[Tensor, "6"]:
    """The box scaled by ``factor`` about its centre (nerfacc's ``_enlarge_aabb``)."""
    centre, half = (aabb[:3] + aabb[3:]) / 2, (aabb[3:] - aabb[:3]) / 2
    return torch.cat([centre - half * factor, centre + half * factor])


class OccupancyGrid(nn.Module):
    """A cascaded binary occupancy grid over ``rho`` at ``delta0``, updated on nerfacc's schedule.

    Level ``l`` covers the box scaled by ``2^l`` about its centre (``levels=1``: bounded scenes; more for unbounded
    ones), each with ``resolution^3`` cells. A point uses the finest level whose box strictly contains it, which in
    the level-0 unit coordinates ``x = (p - lo_0) / (hi_0 - lo_0)`` reads

    .. math::

        m = \\lVert x - \\tfrac12 \\rVert_\\infty, \\qquad
        l(p) = \\min\\{\\, l : m < 2^{l-1} \\,\\}, \\qquad
        \\text{cell}(p) = \\big\\lfloor \\big((x - \\tfrac12)\\, 2^{-l} + \\tfrac12\\big)\\, R \\big\\rfloor

    (nerfacc's ``grid._query``; a point with ``m >= 2^{L-2}``, outside every level, is empty). Each update
    evaluates ``rho`` at one jittered point of each chosen cell and keeps a decaying running max,

    .. math::

        \\text{occupancy}_c \\leftarrow \\max(\\gamma\\, \\text{occupancy}_c,\\ \\rho(p_c)), \\qquad
        \\text{binaries} = \\text{occupancy} > \\min(\\text{occ\\_thre},\\ \\overline{\\text{occupancy}})

    State lives in buffers, all saved with checkpoints: ``aabbs`` [levels, 6], ``occupancy`` and ``binaries``
    [levels, R, R, R]. There is no step counter: the schedule reads the trainer's ``step``, which a resumed run
    restores. A new grid is all occupied (``binaries`` True) with ``occupancy`` 0, so a model that renders before
    the first update samples uniformly; nerfacc starts all empty instead, which renders nothing until the first
    update. The first update re-derives ``binaries`` from ``occupancy``.

    Where it breaks: ``rho`` is sampled at one random point per cell and update, so a surface thinner than a cell
    can be missed by one update and found by a later one (the running max remembers it for ~1 / (1 - decay)
    updates). Memory: 5 bytes per cell and level (float32 + bool); 128^3 x 4 levels is 42 MB.

    Args:
        aabb: the level-0 box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` in world units.
        resolution: cells per side and level (>= 1).
        levels: cascaded levels (>= 1), each twice the size of the last.
    """

    def __init__(self, aabb: Float[Tensor, "6"], resolution: int = 128, levels: int = 1) -> None:
        super().__init__()
        if not _is_positive_int(resolution):
            raise ValueError(f"resolution must be a positive int (cells per side), got {resolution!r}; e.g. 128.")
        if isinstance(levels, bool) or not isinstance(levels, int) or not 1 <= levels <= 16:
            raise ValueError(
                f"levels must be an int in [1, 16] (1 for bounded scenes, ~4 for unbounded ones), got {levels!r}."
            )
        aabb = torch.as_tensor(aabb, dtype=torch.float32).reshape(-1)
        if aabb.numel() != 6 or not torch.isfinite(aabb).all() or not (aabb[3:] > aabb[:3]).all():
            raise ValueError(
                f"aabb must be 6 finite numbers (xmin, ymin, zmin, xmax, ymax, zmax) with max > min, got "
                f"{aabb.tolist()}."
            )
        self.resolution = resolution
        self.levels = levels
        self.cells_per_level = resolution**3
        aabbs = torch.stack([_enlarge_aabb(aabb, 2.0**lvl) for lvl in range(levels)], dim=0)
        self.register_buffer("aabbs", aabbs)
        self.register_buffer("occupancy", torch.zeros(levels, resolution, resolution, resolution))
        self.register_buffer("binaries", torch.ones(levels, resolution, resolution, resolution, dtype=torch.bool))
        self.register_buffer("visible", torch.ones(levels, resolution, resolution, resolution, dtype=torch.bool))
        self._coarse_cache: Optional[Tuple[Tensor, Tuple[int, int], Tensor]] = None

    def extra_repr(self) -> str:
        return f"resolution={self.resolution}, levels={self.levels}"

    # -- lookup -------------------------------------------------------------------------------------------------------
    # Points travel as three per-axis tensors of any one shape (structure of arrays): on the CPU an op on a
    # contiguous [n] tensor is ~3x faster than on a column of [n, 3], and the marcher's [blocks, steps] layout
    # broadcasts per-ray values without gathering them. Every function below is monotone in each coordinate for a
    # fixed level, which the marcher's coarse pass relies on.
    def _centred(self, xyz: Tuple[Tensor, Tensor, Tensor]) -> List[Tensor]:
        """Level-0 unit coordinates minus one half, ``(p - lo) / (hi - lo) - 1/2``: in (-1/2, 1/2) inside level 0."""
        aabb = self.aabbs[0].to(xyz[0].dtype)
        return [(xyz[i] - aabb[i]) / (aabb[i + 3] - aabb[i]) - 0.5 for i in range(3)]

    def _level_of(self, centred: List[Tensor]) -> Tuple[Optional[Tensor], Tensor]:
        """The finest level whose box strictly contains each point (the last if none does; None when ``levels == 1``),
        and whether any does: ``l = #{l < L-1 : m >= 2^(l-1)}`` with ``m = max_i |x_i - 1/2|``, compared exactly."""
        m = torch.maximum(torch.maximum(centred[0].abs(), centred[1].abs()), centred[2].abs())
        inside = m < 0.5 * 2.0 ** (self.levels - 1)
        if self.levels == 1:
            return None, inside
        level = (m >= 0.5).long()
        for lvl in range(1, self.levels - 1):
            level += m >= 0.5 * 2.0**lvl
        return level, inside

    def _fine_coords(self, centred: List[Tensor], level: Optional[Tensor]) -> List[Tensor]:
        """Continuous cell coordinates at ``level``, ``((x - 1/2) 2^-l + 1/2) R`` (scaling by ``2^-l`` is exact)."""
        res = self.resolution
        if level is None:
            return [(c + 0.5) * res for c in centred]
        table = torch.tensor([0.5**lvl for lvl in range(self.levels)], dtype=centred[0].dtype, device=level.device)
        scale = table.index_select(0, level.reshape(-1)).reshape(level.shape)
        return [(c * scale + 0.5) * res for c in centred]

    def occupied(self, positions: Float[Tensor, "n 3"]) -> Bool[Tensor, "n"]:
        """Whether each world position falls in an occupied cell (``False`` outside every level, and for NaN).

        Example: ``aabb = [0, 0, 0, 1, 1, 1]``, ``resolution = 2``, only cell (1, 0, 0) set: ``(0.75, 0.25, 0.25)``
        -> True, ``(0.25, 0.25, 0.25)`` -> False, ``(1.5, 0.5, 0.5)`` -> False (outside).
        """
        if positions.ndim != 2 or positions.shape[-1] != 3 or not positions.is_floating_point():
            raise ValueError(
                f"positions must be a floating [n, 3] tensor, got {positions.dtype} {tuple(positions.shape)}."
            )
        return self._occupied_xyz(positions.unbind(-1))

    def _occupied_xyz(self, xyz: Tuple[Tensor, Tensor, Tensor]) -> Tensor:
        centred = self._centred(xyz)
        level, inside = self._level_of(centred)
        fine = self._fine_coords(centred, level)
        res = self.resolution
        # Truncation equals floor wherever ``inside`` holds (fine >= 0 there, up to rounding, which the clamp
        # catches); outside, and for NaN or huge values, the index is garbage clamped into range and masked out.
        ix, iy, iz = (f.long().clamp_(0, res - 1) for f in fine)
        flat = (ix * res + iy) * res + iz
        if level is not None:
            flat += level * self.cells_per_level
        hits = self.binaries.reshape(-1).index_select(0, flat.reshape(-1)).reshape(flat.shape)
        return hits & inside

    def occupancy_fraction(self) -> float:
        """The fraction of cells marked occupied, over all levels (for logging)."""
        return self.binaries.float().mean().item()

    @torch.no_grad()
    def mark_invisible_cells(
        self,
        camera_to_worlds: Float[Tensor, "num_cameras 3 4"],
        intrinsics: Float[Tensor, "num_cameras 4"],
        image_sizes: Float[Tensor, "num_cameras 2"],
        chunk_size: int = 2**16,
    ) -> None:
        """Mark the cells that no camera sees as never occupied (nerfacc's ``mark_invisible_cells``, conservative).

        A cell is visible when its bounding sphere (centre ``p``, radius ``r``: half the cell's diagonal) meets
        some camera's frustum. In camera coordinates ``(x, y, -z)`` (OpenGL: the camera looks down ``-z``), with
        ``z = -(R^T (p - o))_z`` the depth,

        .. math::

            z > -r, \\qquad -\\frac{r f_x}{z_+} \\le c_x + f_x \\frac{x}{z_+} \\le W + \\frac{r f_x}{z_+}
            \\text{ (and the same in } y), \\qquad z_+ = \\max(z, r)

        so a cell straddling an image border or the camera plane counts as visible. Invisible cells are never
        evaluated by :meth:`update` and never occupied; training rays cannot reach them (they lie in no frustum), so
        only novel views far outside the training cameras' frusta lose samples. Saved with checkpoints
        (``visible`` buffer). Calling it again replaces the mask.

        Args:
            camera_to_worlds: OpenGL camera-to-world matrices (nerfstudio's ``Cameras.camera_to_worlds``).
            intrinsics: ``(fx, fy, cx, cy)`` per camera, in pixels.
            image_sizes: ``(width, height)`` per camera, in pixels.
            chunk_size: cells per batch (memory is ``chunk_size x num_cameras`` floats, a few times).
        """
        c2w = camera_to_worlds.to(self.aabbs)
        rot, origin = c2w[:, :3, :3], c2w[:, :3, 3]
        fx, fy, cx, cy = (intrinsics.to(self.aabbs)[:, i] for i in range(4))
        width, height = image_sizes.to(self.aabbs)[:, 0], image_sizes.to(self.aabbs)[:, 1]
        res = self.resolution
        idx = torch.arange(self.cells_per_level, device=self.aabbs.device)
        ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], dim=-1).to(self.aabbs.dtype)
        visible = torch.zeros_like(self.visible)
        for lvl in range(self.levels):
            aabb = self.aabbs[lvl]
            size = (aabb[3:] - aabb[:3]) / res
            radius = 0.5 * float(size.norm())
            flat = visible[lvl].reshape(-1)
            for start in range(0, self.cells_per_level, chunk_size):
                centres = aabb[:3] + (ijk[start : start + chunk_size] + 0.5) * size  # [m, 3]
                local = torch.einsum("cji,mcj->mci", rot, centres[:, None, :] - origin[None])  # R^T (p - o)
                depth = -local[..., 2]
                zpos = depth.clamp(min=radius)
                pad_x, pad_y = radius * fx / zpos, radius * fy / zpos
                u = cx + fx * local[..., 0] / zpos
                v = cy - fy * local[..., 1] / zpos
                seen = (
                    (depth > -radius)
                    & (u >= -pad_x) & (u <= width + pad_x)
                    & (v >= -pad_y) & (v <= height + pad_y)
                )
                flat[start : start + chunk_size] = seen.any(dim=1)
        self.visible = visible
        self.binaries = self.binaries & visible

    def visible_fraction(self) -> float:
        """The fraction of cells some training camera sees (1 until :meth:`mark_invisible_cells` runs)."""
        return self.visible.float().mean().item()

    # -- coarse table for the marcher ---------------------------------------------------------------------------------
    def coarse_table(self) -> Bool[Tensor, "levels rc1 rc1 rc1"]:
        """A conservative coarse copy of ``binaries``: ``table[l, i, j, k]`` is False only when every point of level
        ``l``'s box within coarse cells ``[i-1, i] x [j-1, j] x [k-1, k]`` is empty (index shifted by one for a ring of
        empty padding cells outside the box).

        Coarse cells hold ``COARSE_FACTOR^3`` fine cells; a coarse cell of level ``l`` counts the inner levels'
        occupancy inside it (a point there uses the inner level), so one lookup at the outer level of a segment's
        two ends covers the whole segment. The 2x2x2 window covers any segment whose ends lie at most one coarse cell
        apart on each axis. Cached until ``binaries`` changes (in place or replaced).
        """
        binaries = self.binaries
        try:
            version = binaries._version
        except RuntimeError:  # an inference-mode tensor has no version counter: rebuild each time
            version = -1
        cache = self._coarse_cache
        key = (version, COARSE_FACTOR)
        if cache is not None and version >= 0 and cache[0] is binaries and cache[1] == key:
            return cache[2]
        table = self._build_coarse_table()
        self._coarse_cache = (binaries, key, table) if version >= 0 else None
        return table

    def _build_coarse_table(self) -> Bool[Tensor, "levels rc1 rc1 rc1"]:
        res, fac, levels = self.resolution, COARSE_FACTOR, self.levels
        rc = -(-res // fac)
        device = self.binaries.device
        padded = torch.zeros(levels, rc + 2, rc + 2, rc + 2, dtype=torch.bool, device=device)
        # Fine cells of level l that lie inside level l-1's box, shrunk by one cell against rounding: a point there
        # always uses the inner level, so they do not count for level l.
        lo_in, hi_in = (res + 3) // 4 + 1, (3 * res) // 4 - 1
        for lvl in range(levels):
            fine = self.binaries[lvl]
            if lvl > 0 and hi_in > lo_in:
                fine = fine.clone()
                fine[lo_in:hi_in, lo_in:hi_in, lo_in:hi_in] = False
            if rc * fac != res:  # pad with empty cells up to whole coarse cells
                whole = torch.zeros(rc * fac, rc * fac, rc * fac, dtype=torch.bool, device=device)
                whole[:res, :res, :res] = fine
                fine = whole
            coarse = fine.reshape(rc, fac, rc, fac, rc, fac).any(dim=5).any(dim=3).any(dim=1)
            padded[lvl, 1:-1, 1:-1, 1:-1] = coarse
            if lvl > 0:
                inner = torch.nonzero(padded[lvl - 1, 1:-1, 1:-1, 1:-1]).to(torch.float64)
                if inner.shape[0] > 0:
                    # Inner coarse cell i spans [i, i+1] * fac / res in inner unit coords; outer = inner / 2 + 1/4.
                    to_outer = lambda u: (u * (fac / res) / 2 + 0.25) * (res / fac)  # noqa: E731
                    lo = torch.floor(to_outer(inner) - _INNER_MAP_EPS).long().clamp(0, rc - 1) + 1
                    hi = torch.floor(to_outer(inner + 1) + _INNER_MAP_EPS).long().clamp(0, rc - 1) + 1
                    for cx in (lo[:, 0], hi[:, 0]):
                        for cy in (lo[:, 1], hi[:, 1]):
                            for cz in (lo[:, 2], hi[:, 2]):
                                padded[lvl, cx, cy, cz] = True
        p = padded
        return (
            p[:, :-1, :-1, :-1] | p[:, 1:, :-1, :-1] | p[:, :-1, 1:, :-1] | p[:, :-1, :-1, 1:]
            | p[:, 1:, 1:, :-1] | p[:, 1:, :-1, 1:] | p[:, :-1, 1:, 1:] | p[:, 1:, 1:, 1:]
        )

    def segments_may_be_occupied(
        self, start: Float[Tensor, "n 3"], end: Float[Tensor, "n 3"]
    ) -> Bool[Tensor, "n"]:
        """Conservative test: False only if no point of the segment ``[start, end]`` is in an occupied cell.

        Exact on the float values the fine lookup sees, for points ``o + t d`` of one ray with ``t`` between the ends'
        (the marcher's case): each coordinate, and each step of the lookup, is monotone in ``t``, so such a point's
        fine coordinates lie between the ends', and its coarse index is ``floor(fine / COARSE_FACTOR)`` exactly.
        Segments whose ends are more than one coarse cell apart on some axis are kept (True) without a lookup.
        """
        return self._segments_xyz(start.unbind(-1), end.unbind(-1))

    def _segments_xyz(self, start: Tuple[Tensor, Tensor, Tensor], end: Tuple[Tensor, Tensor, Tensor]) -> Tensor:
        ca, cb = self._centred(start), self._centred(end)
        la, _ = self._level_of(ca)
        lb, _ = self._level_of(cb)
        # Both ends at the outer level of the two: the segment lies in that level's (convex) box or leaves all.
        level = None if la is None else torch.maximum(la, lb)
        table = self.coarse_table()
        side = table.shape[-1]  # coarse cells per side + 1: the padded ring, less one for the 2x2x2 window
        ia = [self._padded_coarse_index(f, side - 1) for f in self._fine_coords(ca, level)]
        ib = [self._padded_coarse_index(f, side - 1) for f in self._fine_coords(cb, level)]
        wide = ((ia[0] - ib[0]).abs() > 1) | ((ia[1] - ib[1]).abs() > 1) | ((ia[2] - ib[2]).abs() > 1)
        lo = [torch.minimum(u, v).clamp_(max=side - 1) for u, v in zip(ia, ib)]
        flat = (lo[0] * side + lo[1]) * side + lo[2]
        if level is not None:
            flat += level * side**3
        return wide | table.reshape(-1).index_select(0, flat.reshape(-1)).reshape(flat.shape)

    @staticmethod
    def _padded_coarse_index(fine: Tensor, rc: int) -> Tensor:
        """``floor(fine / F)`` clamped to the padded ring ``[-1, rc]``, plus one (dividing by ``2^n`` is exact)."""
        coarse = torch.floor(fine.clamp(-COARSE_FACTOR, rc * COARSE_FACTOR) / COARSE_FACTOR)
        return coarse.long().clamp_(-1, rc) + 1

    # -- update -------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def update_every_n_steps(
        self,
        step: int,
        rho_fn: Callable[[Float[Tensor, "n 3"]], Float[Tensor, "n"]],
        occ_thre: float = 0.01,
        ema_decay: float = 0.95,
        warmup_steps: int = 256,
        n: int = 16,
        chunk_size: int = 2**18,
    ) -> None:
        """Every ``n`` steps, re-evaluate ``rho`` in some cells and re-derive the binary mask (nerfacc's schedule).

        Before ``warmup_steps`` every cell of every level is evaluated; afterwards, per level, ``R^3 // 4`` cells drawn
        uniformly (with replacement) plus the occupied cells (all of them, or ``R^3 // 4`` drawn from them when there
        are more), deduplicated. Each evaluated cell ``c`` gets one point drawn uniformly inside it and

        .. math::

            \\text{occupancy}_c \\leftarrow \\max(\\text{ema\\_decay} \\cdot \\text{occupancy}_c,\\ \\rho(p_c))

        (cells not evaluated keep their value: nerfacc decays only what it re-evaluates). Then
        ``binaries = occupancy > min(occ_thre, mean(occupancy))``, the mean over all cells of all levels.

        Cost per update, in ``rho_fn`` evaluations: ``levels * R^3`` in warm-up (2,097,152 for one 128^3 level),
        then at most ``levels * R^3 / 2`` and in practice ``levels * (0.885 * R^3 / 4 + occupied)`` after
        deduplication (the 1/4 uniform draws hit ``1 - e^{-1/4} = 22%`` distinct cells): ~0.47 M + occupied for
        128^3. Deduplicating is where this is cheaper than nerfacc, which evaluates repeated draws again. Evaluated
        in chunks of ``chunk_size`` points, so peak memory is one chunk of ``rho_fn``.

        Example: a cell with occupancy 0.8 whose new sample gives rho 0.1 becomes ``max(0.95 * 0.8, 0.1) = 0.76``;
        with ``rho`` 0 everywhere from then on, a cell evaluated at every update falls below ``occ_thre = 0.01``
        after ``ceil(log(0.01 / 0.8) / log(0.95)) = 86`` updates.

        Args:
            step: the trainer's step; nothing happens unless ``step % n == 0``.
            rho_fn: world positions [m, 3] (float32, on the grid's device) -> rho at ``delta0``, [m] or [m, 1],
                in [0, 1] (the model passes ``sigmoid(logits)``). Called under ``torch.no_grad``.
            occ_thre: threshold in rho units (clamped to the mean occupancy, as nerfacc).
            ema_decay: decay of the running max per evaluation, in [0, 1].
            warmup_steps: steps before which every cell is evaluated.
            n: update period in steps.
            chunk_size: positions per ``rho_fn`` call.
        """
        if not _is_positive_int(n):
            raise ValueError(f"n (the update period in steps) must be a positive int, got {n!r}; nerfacc uses 16.")
        if step % n != 0:
            return
        self.update(step, rho_fn, occ_thre=occ_thre, ema_decay=ema_decay, warmup_steps=warmup_steps,
                    chunk_size=chunk_size)

    @torch.no_grad()
    def update(
        self,
        step: int,
        rho_fn: Callable[[Float[Tensor, "n 3"]], Float[Tensor, "n"]],
        occ_thre: float = 0.01,
        ema_decay: float = 0.95,
        warmup_steps: int = 256,
        chunk_size: int = 2**18,
    ) -> None:
        """One update now (nerfacc's ``_update``), whatever the step; see :meth:`update_every_n_steps`."""
        if not 0.0 <= ema_decay <= 1.0:
            raise ValueError(f"ema_decay must be in [0, 1], got {ema_decay}; nerfacc uses 0.95.")
        if not occ_thre >= 0.0:
            raise ValueError(f"occ_thre must be >= 0 (a rho value), got {occ_thre}; nerfacc uses 0.01.")
        if not _is_positive_int(chunk_size):
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}.")
        cells = self.cells_per_level
        device = self.occupancy.device
        occupancy = self.occupancy.reshape(self.levels, cells)
        all_visible = bool(self.visible.all())
        for lvl in range(self.levels):
            visible = None if all_visible else torch.nonzero(self.visible[lvl].reshape(-1))[:, 0]
            if step < warmup_steps:
                indices: Optional[Tensor] = visible
                count = cells if visible is None else visible.shape[0]
            else:
                indices = self._sample_uniform_and_occupied_cells(lvl, cells // 4, visible)
                count = indices.shape[0]
            for start in range(0, count, chunk_size):
                stop = min(start + chunk_size, count)
                if indices is None:
                    idx = torch.arange(start, stop, device=device)
                else:
                    idx = indices[start:stop]
                rho = self._evaluate_cells(lvl, idx, rho_fn)
                occupancy[lvl, idx] = torch.maximum(occupancy[lvl, idx] * ema_decay, rho)
        mean = self.occupancy.mean() if all_visible else self.occupancy[self.visible].mean()
        threshold = torch.clamp(mean, max=occ_thre)
        self.binaries = (self.occupancy > threshold) & self.visible

    def _sample_uniform_and_occupied_cells(self, lvl: int, n: int, visible: Optional[Tensor] = None) -> Int[Tensor, "m"]:
        """``n`` uniform cell draws (among ``visible`` cell indices when given) plus the occupied cells (``n`` draws
        from them when there are more), unique."""
        device = self.occupancy.device
        if visible is None:
            uniform = torch.randint(self.cells_per_level, (n,), device=device)
        elif visible.shape[0] == 0:
            uniform = visible
        else:
            uniform = visible[torch.randint(visible.shape[0], (min(n, visible.shape[0]),), device=device)]
        occupied = torch.nonzero(self.binaries[lvl].reshape(-1))[:, 0]
        if occupied.shape[0] > n:
            occupied = occupied[torch.randint(occupied.shape[0], (n,), device=device)]
        return torch.unique(torch.cat([uniform, occupied]))

    def _evaluate_cells(
        self, lvl: int, idx: Int[Tensor, "m"], rho_fn: Callable[[Tensor], Tensor]
    ) -> Float[Tensor, "m"]:
        res = self.resolution
        ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], dim=-1)
        unit = (ijk.to(torch.float32) + torch.rand(ijk.shape, device=idx.device)) / res
        aabb = self.aabbs[lvl]
        positions = aabb[:3] + unit * (aabb[3:] - aabb[:3])
        rho = rho_fn(positions)
        if not isinstance(rho, Tensor) or rho.numel() != idx.shape[0]:
            raise ValueError(
                f"rho_fn must return one rho per position ([{idx.shape[0]}] or [{idx.shape[0]}, 1]), got "
                f"{tuple(rho.shape) if isinstance(rho, Tensor) else type(rho).__name__}."
            )
        rho = rho.reshape(-1).to(self.occupancy.dtype)
        if not torch.isfinite(rho).all():
            raise ValueError("rho_fn returned non-finite values; rho must be in [0, 1] (e.g. sigmoid(logits)).")
        return rho


def reference_occupied(grid: OccupancyGrid, positions: Float[Tensor, "n 3"]) -> Bool[Tensor, "n"]:
    """Slow twin of :meth:`OccupancyGrid.occupied`: a per-point Python loop over levels, in float64."""
    binaries = grid.binaries.tolist()
    res = grid.resolution
    lo = grid.aabbs[0, :3].tolist()
    hi = grid.aabbs[0, 3:].tolist()
    out = []
    for p in positions.tolist():
        out.append(_reference_occupied_point(binaries, res, grid.levels, lo, hi, p))
    return torch.tensor(out, dtype=torch.bool, device=positions.device)


def _reference_occupied_point(binaries, res: int, levels: int, lo, hi, p) -> bool:
    centred = [(p[i] - lo[i]) / (hi[i] - lo[i]) - 0.5 for i in range(3)]
    m = max(abs(c) for c in centred)
    for lvl in range(levels):
        if m < 0.5 * 2.0**lvl:
            scale = 0.5**lvl
            idx = []
            for c in centred:
                f = ((c * scale if levels > 1 else c) + 0.5) * res
                idx.append(min(max(int(math.floor(f)), 0), res - 1))
            return bool(binaries[lvl][idx[0]][idx[1]][idx[2]])
    return False


# --------------------------------------------------------------------------------------------------------------------
# Ray marcher
# --------------------------------------------------------------------------------------------------------------------
class _Lattice:
    """Per-ray lattice ``t_k``, in closed form (no accumulated rounding, so any ``k`` is computed directly).

    .. math::

        t_0 = t_{\\min} + \\text{offset} \\cdot \\delta_0, \\qquad
        t_{k+1} = t_k + \\max(\\delta_0,\\ c\\, t_k)

    With ``c = 0`` this is ``t_k = t_0 + k \\delta_0``. With ``c > 0`` the step is ``delta0`` while
    ``t_k <= delta0 / c`` and grows geometrically after: with ``K`` the first index past ``delta0 / c``,
    ``t_k = t_0 + k \\delta_0`` for ``k <= K`` and ``t_k = t_K (1 + c)^{k - K}`` beyond.
    """

    def __init__(self, t0: Tensor, delta0: float, cone_angle: float) -> None:
        self.t0 = t0
        self.delta0 = delta0
        self.cone_angle = cone_angle
        if cone_angle > 0:
            t_switch = delta0 / cone_angle
            t0_64 = t0.to(torch.float64)
            k_switch = torch.floor((t_switch - t0_64) / delta0) + 1
            self.k_switch = torch.where(t0_64 > t_switch, 0.0, k_switch).clamp(max=2.0**62).long()
            self.t_switch = t0 + self.k_switch.to(t0.dtype) * delta0
            self.log_growth = math.log1p(cone_angle)

    def gather(self, ray: Int[Tensor, "m"]) -> Tuple[Tensor, ...]:
        """The lattice parameters of the rays ``ray``, for :meth:`at`."""
        t0 = self.t0.index_select(0, ray)
        if self.cone_angle == 0:
            return (t0,)
        return t0, self.k_switch.index_select(0, ray).to(t0.dtype), self.t_switch.index_select(0, ray)

    def at(self, params: Tuple[Tensor, ...], k: Tensor) -> Tensor:
        """``t_k`` for gathered rays ``params`` and step indices ``k`` (integers held in the rays' float dtype;
        exact below 2^24 steps in float32). Broadcasts, and is monotone in ``k``."""
        t0 = params[0]
        linear = t0 + k * self.delta0
        if self.cone_angle == 0:
            return linear
        _, k_switch, t_switch = params
        geometric = t_switch * torch.exp((k - k_switch).clamp(min=0) * self.log_growth)
        return torch.where(k < k_switch, linear, geometric)

    def count_below(self, t: Float[Tensor, "num_rays"]) -> Int[Tensor, "num_rays"]:
        """Approximately how many steps have midpoints ``< t`` (within one step; float64, per ray)."""
        t = t.to(torch.float64)
        t0 = self.t0.to(torch.float64)
        linear = torch.ceil((t - t0) / self.delta0 - 0.5).clamp(min=0)
        if self.cone_angle == 0:
            return linear.clamp(max=2.0**62).long()
        k_switch = self.k_switch.to(torch.float64)
        t_switch = self.t_switch.to(torch.float64)
        # Geometric step j has midpoint t_K (1+c)^j (1 + c/2).
        ratio = (t / (t_switch * (1 + self.cone_angle / 2))).clamp(min=1e-300)
        geometric = k_switch + torch.ceil(torch.log(ratio) / self.log_growth).clamp(min=0)
        count = torch.where(linear < k_switch, linear, geometric)
        return count.clamp(max=2.0**62).long()


def _is_positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, jitter, cone_angle, max_samples_per_chunk):
    if rays_o.ndim != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(
            f"rays_o and rays_d must both have shape [num_rays, 3], got {tuple(rays_o.shape)} and "
            f"{tuple(rays_d.shape)}; flatten batch dims first, e.g. rays_o.reshape(-1, 3)."
        )
    num_rays = rays_o.shape[0]
    if t_min.shape != (num_rays,) or t_max.shape != (num_rays,):
        raise ValueError(
            f"t_min and t_max must have shape [num_rays] = [{num_rays}], got {tuple(t_min.shape)} and "
            f"{tuple(t_max.shape)}."
        )
    tensors = (rays_o, rays_d, t_min, t_max)
    if not all(x.is_floating_point() for x in tensors) or len({x.dtype for x in tensors}) != 1:
        raise TypeError(
            f"rays_o, rays_d, t_min, t_max must share one floating dtype, got {[x.dtype for x in tensors]}; "
            "cast them, e.g. t_min.to(rays_o.dtype)."
        )
    if len({x.device for x in tensors}) != 1 or (grid is not None and grid.binaries.device != rays_o.device):
        raise ValueError(
            f"rays and grid must be on one device, got rays on {rays_o.device}"
            + (f" and the grid on {grid.binaries.device}" if grid is not None else "")
            + "; move them with .to(device)."
        )
    if not (isinstance(delta0, (int, float)) and math.isfinite(delta0) and delta0 > 0):
        raise ValueError(f"delta0 must be a positive finite step length in world units, got {delta0!r}.")
    if not (isinstance(cone_angle, (int, float)) and math.isfinite(cone_angle) and cone_angle >= 0):
        raise ValueError(f"cone_angle must be a finite number >= 0 (0: uniform steps), got {cone_angle!r}.")
    if not _is_positive_int(max_samples_per_chunk):
        raise ValueError(f"max_samples_per_chunk must be a positive int, got {max_samples_per_chunk!r}.")
    if isinstance(jitter, Tensor):
        if jitter.shape != (num_rays,):
            raise ValueError(
                f"jitter as a tensor must have shape [num_rays] = [{num_rays}], got {tuple(jitter.shape)}."
            )
        if num_rays > 0 and not ((jitter >= 0) & (jitter < 1)).all():
            raise ValueError("jitter offsets must lie in [0, 1) (a fraction of delta0), e.g. torch.rand(num_rays).")
    elif not isinstance(jitter, bool):
        raise TypeError(
            f"jitter must be a bool or a [num_rays] tensor of offsets in [0, 1), got {type(jitter).__name__}."
        )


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


def auto_block_steps(grid: OccupancyGrid, delta0: float, cone_angle: float) -> int:
    """Lattice steps per coarse block: as many as fit in one level-0 coarse cell (so the 2x2x2 window covers the
    block), capped for cones so that a block's length stays near the coarse cell of the level it is in.

    .. math::

        B = \\Big\\lfloor \\frac{\\min_i s_i\\, F / R}{\\delta_0} \\Big\\rfloor, \\qquad
        B_{\\text{cone}} = \\Big\\lfloor \\frac{2 F}{\\sqrt{3}\\, R\\, c} \\Big\\rfloor

    with ``s`` the level-0 box size and ``F = COARSE_FACTOR``. The cone cap assumes the origin near the grid
    centre (a block at distance ``t`` in level ``l`` has length ``~B c t`` against a coarse cell ``2^l`` times the
    level-0 one). ``B`` only sets the speed: a block longer than a coarse cell is kept without a lookup, so
    correctness never depends on it. ``B < 2`` turns the coarse pass off.
    """
    size = (grid.aabbs[0, 3:] - grid.aabbs[0, :3]).min().item()
    block = math.floor(size * COARSE_FACTOR / grid.resolution / delta0)
    if cone_angle > 0:
        block = min(block, math.floor(2 * COARSE_FACTOR / (math.sqrt(3) * grid.resolution * cone_angle)))
    return max(1, min(block, MAX_BLOCK_STEPS))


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
) -> Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"], Int[Tensor, "total_samples"]]:
    """March each ray on the ``delta0`` lattice between ``t_min`` and ``t_max``, keeping the samples whose midpoints
    lie in occupied cells; packed, sorted by ray, ``t`` increasing within a ray.

    The lattice (:class:`_Lattice`) and the rule for each step ``[t_k, t_{k+1})``:

    .. math::

        t_0 = t_{\\min} + \\text{offset}\\, \\delta_0, \\quad
        t_{k+1} = t_k + \\max(\\delta_0,\\ c\\, t_k), \\quad
        \\text{emit } k \\iff \\tfrac{t_k + t_{k+1}}{2} < t_{\\max}
        \\ \\wedge\\ \\text{occupied}\\big(o + \\tfrac{t_k + t_{k+1}}{2} d\\big)

    with ``offset`` the per-ray jitter in [0, 1) (0 when ``jitter=False``) and ``c = cone_angle``. This is
    nerfacc's ``traverse_grids`` rule: every sample has its full length, so the last one may end past ``t_max``
    by less than half a step, and ``[t_min, t_0)`` is not covered (less than one step; the jittered start). The
    lattice does not depend on the grid (nerfacc keeps stepping through empty cells), so the grid only removes
    samples: an all-occupied grid, or ``grid=None``, gives the dense uniform samples. ``t_ends`` of step ``k`` is
    exactly ``t_starts`` of step ``k + 1`` (both are ``t_{k+1}`` in closed form; nerfacc accumulates ``t += dt`` in
    float32, which drifts by ~1e-5 relative over 500 steps).

    Cost. With a grid, rays are first clipped to its outer box; then a coarse pass checks blocks of
    ``block_steps`` consecutive steps (default :func:`auto_block_steps`: 18 for a 128^3 grid and 512 steps per
    diagonal) against :meth:`OccupancyGrid.coarse_table` and drops the blocks that cannot hold an occupied midpoint.
    Only the kept blocks are laid out as [blocks, block_steps] steps and looked up cell by cell. The coarse pass is
    conservative on the float values (:meth:`OccupancyGrid.segments_may_be_occupied`), so it never changes the
    output; ``coarse=False`` turns it off (every step in the box is a candidate). Measured (float32, 2 shared CPU
    cores, 4096 rays of ~277 steps, 128^3 grid, medians): 7 ms for an empty grid, 9-19 ms for 2-5 % occupied,
    57 ms all occupied; 17-29 ms to lay out the dense steps with no grid at all; 34-66 ms with ``coarse=False``;
    a vectorised 3D-DDA over cells (a prototype) 111-226 ms, its ~340 sequential cell crossings costing more than
    the steps it skips. Memory is bounded: blocks and steps are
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

    Returns:
        ``t_starts``, ``t_ends`` in the rays' dtype and ``ray_indices`` (long), each [total_samples].
    """
    _validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, jitter, cone_angle, max_samples_per_chunk)
    if block_steps is not None and not _is_positive_int(block_steps):
        raise ValueError(f"block_steps must be a positive int or None (automatic), got {block_steps!r}.")
    num_rays = rays_o.shape[0]
    delta0 = float(delta0)
    cone_angle = float(cone_angle)
    offsets = _offsets(jitter, num_rays, t_min)
    if num_rays == 0:
        return _empty(t_min)

    valid = t_max > t_min
    lattice = _Lattice(torch.where(valid, t_min, 0.0) + offsets * delta0, delta0, cone_angle)
    t_lo, t_hi = t_min, t_max
    if grid is not None:
        outer = grid.aabbs[-1]
        t_enter, t_exit, hit = ray_aabb_intersect(rays_o, rays_d, outer, near_plane=-math.inf)
        valid = valid & hit
        t_lo, t_hi = torch.maximum(t_min, t_enter), torch.minimum(t_max, t_exit)
    finite = torch.isfinite(t_hi) & torch.isfinite(t_min)
    if not (finite | ~valid).all():
        raise ValueError(
            "march_rays needs finite bounds: with grid=None every ray with t_max > t_min must have finite t_min and "
            "t_max (clip to a far plane, or intersect with the scene box via ray_aabb_intersect); with a grid, "
            "t_min must be finite and rays_d non-zero."
        )
    k_hi = lattice.count_below(torch.where(valid, t_hi, 0.0)) + 1  # +1: count_below is within one step
    k_lo = torch.zeros_like(k_hi)
    if grid is not None:
        k_lo = (lattice.count_below(torch.where(valid, t_lo, 0.0)) - 1).clamp(min=0)  # -1: same slack
    k_hi = torch.where(valid, torch.maximum(k_hi, k_lo), k_lo)

    if grid is not None:
        block = block_steps if block_steps is not None else auto_block_steps(grid, delta0, cone_angle)
    else:
        block = block_steps if block_steps is not None else FLAT_BLOCK_STEPS
    use_coarse = grid is not None and coarse and block >= 2
    block = min(block, max_samples_per_chunk)

    blocks_per_ray = torch.div(k_hi - k_lo + block - 1, block, rounding_mode="floor")
    block_end = torch.cumsum(blocks_per_ray, dim=0)
    block_first = block_end - blocks_per_ray
    total_blocks = int(block_end[-1].item())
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
            kept = torch.nonzero(grid._segments_xyz(start, end))[:, 0]
            ray, k_start, count = ray.index_select(0, kept), k_start.index_select(0, kept), count.index_select(0, kept)
        _emit_blocks(rays, grid, ray, k_start, count, block, out)
    if not out[2]:
        return _empty(t_min)
    return torch.cat(out[0]), torch.cat(out[1]), torch.cat(out[2])


class _Rays:
    """The rays, per axis and contiguous, with their ``t_max`` and lattice."""

    def __init__(self, rays_o: Tensor, rays_d: Tensor, t_max: Tensor, lattice: _Lattice) -> None:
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
        keep &= grid._occupied_xyz(rays.points(ray, mid))
    kept = torch.nonzero(keep.reshape(-1))[:, 0]
    out[0].append(t_s.reshape(-1).index_select(0, kept))
    out[1].append(t_e.reshape(-1).index_select(0, kept))
    out[2].append(ray.index_select(0, torch.div(kept, block, rounding_mode="floor")))


def reference_march_rays(
    rays_o: Float[Tensor, "num_rays 3"],
    rays_d: Float[Tensor, "num_rays 3"],
    t_min: Float[Tensor, "num_rays"],
    t_max: Float[Tensor, "num_rays"],
    delta0: float,
    grid: Optional[OccupancyGrid] = None,
    jitter: Union[bool, Float[Tensor, "num_rays"]] = False,
    cone_angle: float = 0.0,
    max_samples_per_chunk: int = 2**21,
) -> Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"], Int[Tensor, "total_samples"]]:
    """Slow twin of :func:`march_rays`: a per-ray Python loop that steps ``t`` as nerfacc does, in float64.

    ``t_{k+1} = t_k + max(delta0, c t_k)``, written as ``t_0 + (k+1) delta0`` while the step is ``delta0`` (the same
    closed form as the fast path, so uniform lattices match bit for bit) and as ``t_k + c t_k`` after (nerfacc's
    accumulation, so cone lattices match to rounding). Every midpoint below ``t_max`` is looked up with
    :func:`reference_occupied`'s per-point rule. ``max_samples_per_chunk`` is ignored (nothing is batched).
    """
    _validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, jitter, cone_angle, max_samples_per_chunk)
    num_rays = rays_o.shape[0]
    offsets = _offsets(jitter, num_rays, t_min).tolist()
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
            if cone_angle * t <= delta0:
                t_next = t0 + (k + 1) * delta0
            else:
                t_next = t + cone_angle * t
            mid = (t + t_next) * 0.5
            if not mid < hi_t:
                break
            if grid is None:
                keep = True
            else:
                point = [origins[r][i] + mid * directions[r][i] for i in range(3)]
                keep = _reference_occupied_point(binaries, grid.resolution, grid.levels, lo, hi, point)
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
