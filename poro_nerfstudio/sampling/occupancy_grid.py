"""The occupancy grid: a cascaded binary grid over ``rho`` that tells the marcher which space is empty.

poro-nerfacto has no proposal networks. It finds surfaces with a cascaded binary grid over the scene, as nerfacc's
``OccGridEstimator`` does on CUDA, here in pure torch. :class:`OccupancyGrid` holds, per cell, a running max of
``rho`` at ``delta0`` (``occupancy``) and the binary mask derived from it (``binaries``), updated on nerfacc's
schedule (:meth:`OccupancyGrid.update_every_n_steps`, :meth:`OccupancyGrid.update`: one estimator object, as nerfacc's
``OccGridEstimator``, and the only writer of its buffers; the update's steps are functions of tensors in
:mod:`poro_nerfstudio.sampling.occupancy_update`).
``rho`` is bounded in [0, 1], so the test is plain: a cell is empty when its running max is below a threshold.

Contract with the marcher (:mod:`poro_nerfstudio.sampling.marching`): :meth:`OccupancyGrid.occupied_xyz` says whether points
fall in occupied cells, and :meth:`OccupancyGrid.segments_may_be_occupied_xyz` is a conservative test over whole
segments of a ray (False only where no point of the segment is occupied), backed by :meth:`OccupancyGrid.coarse_table`
(built by :mod:`poro_nerfstudio.sampling.coarse_table`).
Both take points as three per-axis tensors. :func:`reference_occupied` is the slow per-point twin of the lookup.

Everything here is device-agnostic torch (CPU or CUDA tensors) and runs without gradients.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Tuple

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from poro_nerfstudio.sampling.coarse_table import build_coarse_table, padded_coarse_index
from poro_nerfstudio.sampling.geometry import cells_seen_by_cameras, enlarge_aabb
from poro_nerfstudio.sampling import occupancy_update as update_math
from poro_nerfstudio.sampling.occupancy_update import RhoFn

__all__ = ["OccupancyGrid", "reference_occupied", "reference_occupied_point"]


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
        if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 1:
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
        aabbs = torch.stack([enlarge_aabb(aabb, 2.0**lvl) for lvl in range(levels)], dim=0)
        self.register_buffer("aabbs", aabbs)
        self.register_buffer("occupancy", torch.zeros(levels, resolution, resolution, resolution))
        self.register_buffer("binaries", torch.ones(levels, resolution, resolution, resolution, dtype=torch.bool))
        self.register_buffer("visible", torch.ones(levels, resolution, resolution, resolution, dtype=torch.bool))
        self._coarse_cache: Dict[int, Tuple[Tensor, int, Tensor]] = {}  # factor -> (binaries, version, table)

    def extra_repr(self) -> str:
        return f"resolution={self.resolution}, levels={self.levels}"

    # -- lookup --------------------------------------------------------------------------------------------------------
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
        return self.occupied_xyz(positions.unbind(-1))

    def occupied_xyz(self, xyz: Tuple[Tensor, Tensor, Tensor]) -> Bool[Tensor, "*shape"]:
        """:meth:`occupied` for points given per axis, without its checks: the marcher's lookup.

        ``xyz`` is three floating tensors of one shape (any shape), the x, y and z world coordinates; the result is
        a bool tensor of that shape, True where the point falls in an occupied cell (``False`` outside every level,
        and for NaN).
        """
        flat, inside = self.cell_index_xyz(xyz)
        hits = self.binaries.reshape(-1).index_select(0, flat.reshape(-1)).reshape(flat.shape)
        return hits & inside

    def cell_index_xyz(self, xyz: Tuple[Tensor, Tensor, Tensor]) -> Tuple[Int[Tensor, "*shape"], Bool[Tensor, "*shape"]]:
        """The cell each point falls in, as an index into ``binaries.reshape(-1)`` (``((l R + i) R + j) R + k`` for
        cell ``(i, j, k)`` of level ``l``), and whether it falls in any level (where not, the index is meaningless).
        The lookup of :meth:`occupied_xyz`, which is ``binaries.reshape(-1)[index] & inside``."""
        flat, inside, _ = self.locate_xyz(xyz)
        return flat, inside

    def locate_xyz(self, xyz: Tuple[Tensor, Tensor, Tensor]) -> Tuple[Tensor, Tensor, List[Tensor]]:
        """:meth:`cell_index_xyz`, and each point's continuous cell coordinates at its level (per axis; the cell's
        integer index is their floor, clamped into ``[0, R - 1]``)."""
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
        return flat, inside, fine

    def cell_boxes(self, cells: Int[Tensor, "n"]) -> Tuple[Float[Tensor, "n 3"], Float[Tensor, "n 3"]]:
        """The world boxes ``[lo, hi]`` (float64) of cells given as :meth:`cell_index_xyz` indices: cell ``(i, j, k)``
        of level ``l`` spans ``[i, i + 1) x [j, j + 1) x [k, k + 1)`` in that level's cell coordinates."""
        res = self.resolution
        level = torch.div(cells, res**3, rounding_mode="floor")
        rest = cells - level * res**3
        ijk = torch.stack([torch.div(rest, res * res, rounding_mode="floor"),
                           torch.div(rest, res, rounding_mode="floor") % res, rest % res], -1).to(torch.float64)
        box = self.aabbs[0].to(torch.float64)
        centre, half = (box[:3] + box[3:]) / 2, (box[3:] - box[:3]) / 2
        scale = (2.0 ** level.to(torch.float64))[:, None]
        lo_level, size = centre - half * scale, 2 * half * scale / res
        return lo_level + ijk * size, lo_level + (ijk + 1) * size

    def level0_min_side(self) -> float:
        """The shortest side of level 0's box (world units), on the host: read once per change of ``aabbs`` (a
        checkpoint's load copies into it), so the marcher's per-step sizing needs no device read."""
        key = (self.aabbs.data_ptr(), self.aabbs._version)
        if getattr(self, "_min_side_key", None) != key:
            self._min_side = float((self.aabbs[0, 3:] - self.aabbs[0, :3]).min())
            self._min_side_key = key
        return self._min_side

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
        some camera's frustum (:func:`poro_nerfstudio.sampling.geometry.cells_seen_by_cameras` has the test), so a cell
        straddling an image border or the camera plane counts as visible. Invisible cells are never
        evaluated by :meth:`update` and never occupied; training rays cannot reach them (they lie in no frustum), so
        only novel views far outside the training cameras' frusta lose samples. Saved with checkpoints
        (``visible`` buffer). Calling it again replaces the mask.

        Args:
            camera_to_worlds: OpenGL camera-to-world matrices (nerfstudio's ``Cameras.camera_to_worlds``).
            intrinsics: ``(fx, fy, cx, cy)`` per camera, in pixels.
            image_sizes: ``(width, height)`` per camera, in pixels.
            chunk_size: cells per batch (memory is ``chunk_size x num_cameras`` floats, a few times).
        """
        visible = cells_seen_by_cameras(
            self.aabbs, self.resolution, camera_to_worlds, intrinsics, image_sizes, chunk_size=chunk_size
        )
        self.visible = visible
        self.binaries = self.binaries & visible

    def visible_fraction(self) -> float:
        """The fraction of cells some training camera sees (1 until :meth:`mark_invisible_cells` runs)."""
        return self.visible.float().mean().item()

    # -- coarse table for the marcher ----------------------------------------------------------------------------------
    def coarse_table(self, factor: int = 8) -> Bool[Tensor, "levels rc1 rc1 rc1"]:
        """A conservative coarse copy of ``binaries``: ``table[l, i, j, k]`` is False only when every point of level
        ``l``'s box within coarse cells ``[i-1, i] x [j-1, j] x [k-1, k]`` is empty (index shifted by one for a ring of
        empty padding cells outside the box).

        Coarse cells hold ``factor^3`` fine cells (``factor`` one of
        :data:`~poro_nerfstudio.sampling.coarse_table.COARSE_FACTORS`); a coarse cell of level ``l`` counts the inner levels'
        occupancy inside it (a point there uses the inner level), so one lookup at the outer level of a segment's
        two ends covers the whole segment. The 2x2x2 window covers any segment whose ends lie at most one coarse cell
        apart on each axis. Cached per factor until ``binaries`` changes (in place or replaced).
        """
        binaries = self.binaries
        try:
            version = binaries._version
        except RuntimeError:  # an inference-mode tensor has no version counter: rebuild each time
            version = -1
        cache = self._coarse_cache.get(factor)
        if cache is not None and version >= 0 and cache[0] is binaries and cache[1] == version:
            return cache[2]
        table = build_coarse_table(self.binaries, self.resolution, factor)
        if version >= 0:
            self._coarse_cache[factor] = (binaries, version, table)
        else:
            self._coarse_cache.pop(factor, None)
        return table

    def segments_may_be_occupied_xyz(
        self, start: Tuple[Tensor, Tensor, Tensor], end: Tuple[Tensor, Tensor, Tensor], factor: int = 8
    ) -> Bool[Tensor, "*shape"]:
        """Conservative test: False only if no point of the segment ``[start, end]`` is in an occupied cell.

        ``start`` and ``end`` are each three floating tensors of one shape (any shape), the x, y and z world
        coordinates of the segments' ends, as in :meth:`occupied_xyz`; the result is a bool tensor of that shape.

        Exact on the float values the fine lookup sees, for points ``o + t d`` of one ray with ``t`` between the ends'
        (the marcher's case): each coordinate, and each step of the lookup, is monotone in ``t``, so such a point's
        fine coordinates lie between the ends', and its coarse index is ``floor(fine / factor)`` exactly.
        Segments whose ends are more than one coarse cell apart on some axis are kept (True) without a lookup.
        ``factor``: the coarse table's (:meth:`coarse_table`); any gives a conservative answer, the marcher picks
        the one that fits its blocks.
        """
        ca, cb = self._centred(start), self._centred(end)
        la, _ = self._level_of(ca)
        lb, _ = self._level_of(cb)
        # Both ends at the outer level of the two: the segment lies in that level's (convex) box or leaves all.
        level = None if la is None else torch.maximum(la, lb)
        table = self.coarse_table(factor)
        side = table.shape[-1]  # coarse cells per side + 1: the padded ring, less one for the 2x2x2 window
        ia = [padded_coarse_index(f, side - 1, factor) for f in self._fine_coords(ca, level)]
        ib = [padded_coarse_index(f, side - 1, factor) for f in self._fine_coords(cb, level)]
        wide = ((ia[0] - ib[0]).abs() > 1) | ((ia[1] - ib[1]).abs() > 1) | ((ia[2] - ib[2]).abs() > 1)
        lo = [torch.minimum(u, v).clamp_(max=side - 1) for u, v in zip(ia, ib)]
        flat = (lo[0] * side + lo[1]) * side + lo[2]
        if level is not None:
            flat += level * side**3
        return wide | table.reshape(-1).index_select(0, flat.reshape(-1)).reshape(flat.shape)

    # -- update: the only writer of the buffers (the steps are poro_nerfstudio.sampling.occupancy_update's) ----------
    def update_every_n_steps(self, step: int, rho_fn: RhoFn, n: int = 16, **kwargs) -> None:
        """Every ``n`` steps (``step % n == 0``; nerfacc's schedule), one :meth:`update`; ``kwargs`` as there."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n (the update period in steps) must be a positive int, got {n!r}; nerfacc uses 16.")
        if step % n == 0:
            self.update(step, rho_fn, **kwargs)

    @torch.no_grad()
    def update(self, step: int, rho_fn: RhoFn, occ_thre: float = 0.01, ema_decay: float = 0.95,
               warmup_steps: int = 256, chunk_size: int = 2**18) -> None:
        """Re-evaluate ``rho`` in some of the grid's cells and re-derive its binary mask (nerfacc's ``_update``).

        Before ``warmup_steps`` every cell of every level is evaluated; afterwards, per level, ``R^3 // 4`` cells drawn
        uniformly (with replacement) plus the occupied cells (all of them, or ``R^3 // 4`` drawn from them when there
        are more), deduplicated. Each evaluated cell ``c`` gets one point drawn uniformly inside it and

        .. math::

            \\text{occupancy}_c \\leftarrow \\max(\\text{ema\\_decay} \\cdot \\text{occupancy}_c,\\ \\rho(p_c))

        (cells not evaluated keep their value: nerfacc decays only what it re-evaluates). Then
        ``binaries = occupancy > min(occ_thre, mean(occupancy))``, the mean over all (visible) cells of all levels.

        Cost per update, in ``rho_fn`` evaluations: ``levels * R^3`` in warm-up (2,097,152 for one 128^3 level),
        then at most ``levels * R^3 / 2`` and in practice ``levels * (0.885 * R^3 / 4 + occupied)`` after
        deduplication (the 1/4 uniform draws hit ``1 - e^{-1/4} = 22%`` distinct cells): ~0.47 M + occupied for
        128^3. Deduplicating is where this is cheaper than nerfacc, which evaluates repeated draws again. Evaluated
        in chunks of ``chunk_size`` points, so peak memory is one chunk of ``rho_fn``.

        Example: a cell with occupancy 0.8 whose new sample gives rho 0.1 becomes ``max(0.95 * 0.8, 0.1) = 0.76``;
        with ``rho`` 0 everywhere from then on, a cell evaluated at every update falls below ``occ_thre = 0.01``
        after ``ceil(log(0.01 / 0.8) / log(0.95)) = 86`` updates.

        Under ``torch.distributed`` (initialised, world size > 1: nerfstudio's ``--machine.num-devices N``) every rank
        must march the same grid, but each rank draws its own cells and jitter (nerfstudio seeds rank ``r`` with
        ``seed + r``), so each would carve a different one. Rank 0 updates and broadcasts ``occupancy`` and
        ``binaries``; the other ranks skip the evaluation and receive them (:func:`~poro_nerfstudio.sampling.occupancy_update.distributed_rank`). A max all-reduce
        of ``occupancy`` would undo the decay, and a shared seed gives one grid only where every rank computes bitwise
        the same ``rho`` (``docs/reliability.md``). The broadcast is exact and costs 5 bytes per cell per update. The
        grid's device must be one the process group's backend reduces on (CPU for gloo, CUDA for NCCL).

        Args:
            step: the trainer's step (below ``warmup_steps``: every cell is evaluated).
            rho_fn: world positions [m, 3] (float32, on the grid's device) -> rho at ``delta0``, [m] or [m, 1],
                in [0, 1] (the model passes ``sigmoid(logits)``). Called under ``torch.no_grad``.
            occ_thre: threshold in rho units (clamped to the mean occupancy, as nerfacc).
            ema_decay: decay of the running max per evaluation, in [0, 1].
            warmup_steps: steps before which every cell is evaluated.
            chunk_size: positions per ``rho_fn`` call.
        """
        update_math.check_update_args(occ_thre, ema_decay, chunk_size)
        rank = update_math.distributed_rank()
        if rank is None or rank == 0:
            self._update_here(step, rho_fn, occ_thre, ema_decay, warmup_steps, chunk_size)
        if rank is not None:
            self.binaries = update_math.broadcast_from_rank_0(self.occupancy, self.binaries)

    def _update_here(self, step: int, rho_fn: RhoFn, occ_thre: float, ema_decay: float, warmup_steps: int,
                     chunk_size: int) -> None:
        """The update of :meth:`update` on this process's grid, with this process's random stream."""
        cells = self.cells_per_level
        occupancy = self.occupancy.reshape(self.levels, cells)
        all_visible = bool(self.visible.all())
        for lvl in range(self.levels):
            visible = None if all_visible else torch.nonzero(self.visible[lvl].reshape(-1))[:, 0]
            if step < warmup_steps:
                indices: Optional[Tensor] = visible
                count = cells if visible is None else visible.shape[0]
            else:
                indices = update_math.cells_to_evaluate(self.binaries[lvl].reshape(-1), cells // 4, visible)
                count = indices.shape[0]
            for start in range(0, count, chunk_size):
                stop = min(start + chunk_size, count)
                idx = torch.arange(start, stop, device=occupancy.device) if indices is None else indices[start:stop]
                rho = update_math.rho_in_cells(self.aabbs[lvl], self.resolution, idx, rho_fn, occupancy.dtype)
                occupancy[lvl, idx] = torch.maximum(occupancy[lvl, idx] * ema_decay, rho)
        self.binaries = update_math.binaries_from_occupancy(self.occupancy, self.visible, occ_thre, all_visible)


def reference_occupied(grid: OccupancyGrid, positions: Float[Tensor, "n 3"]) -> Bool[Tensor, "n"]:
    """Slow twin of :meth:`OccupancyGrid.occupied`: a per-point Python loop over levels, in float64."""
    binaries = grid.binaries.tolist()
    res = grid.resolution
    lo = grid.aabbs[0, :3].tolist()
    hi = grid.aabbs[0, 3:].tolist()
    out = []
    for p in positions.tolist():
        out.append(reference_occupied_point(binaries, res, grid.levels, lo, hi, p))
    return torch.tensor(out, dtype=torch.bool, device=positions.device)


def reference_occupied_point(binaries, res: int, levels: int, lo, hi, p) -> bool:
    """The per-point rule of :func:`reference_occupied` on plain Python values: ``binaries`` as nested lists
    ``[levels][res][res][res]``, ``lo`` and ``hi`` the level-0 box's corners, ``p`` the point (float64 arithmetic)."""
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
