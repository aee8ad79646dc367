"""The occupancy grid's update: ``rho`` re-evaluated in chosen cells, a decaying running max, the binary mask.

:class:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid` holds the state and answers the marcher's lookups; this module
changes that state, through the grid's public buffers (``occupancy``, ``binaries``, ``visible``, ``aabbs``) only.
:meth:`OccupancyGrid.update <poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.update>` and
:meth:`~poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.update_every_n_steps` (nerfacc's schedule) call :func:`update_grid`.

Under torch.distributed (multi-GPU training) rank 0 updates the grid and broadcasts it, so every rank marches the
same one (:func:`update_grid`). Everything here is device-agnostic torch and runs without gradients.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Optional

import torch
import torch.distributed as dist
from jaxtyping import Float, Int
from torch import Tensor

if TYPE_CHECKING:
    from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid

RhoFn = Callable[[Float[Tensor, "n 3"]], Float[Tensor, "n"]]


def distributed_rank() -> Optional[int]:
    """This process's rank when ``torch.distributed`` is initialised with more than one process, else None."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() < 2:
        return None
    return dist.get_rank()


@torch.no_grad()
def update_grid(
    grid: OccupancyGrid,
    step: int,
    rho_fn: RhoFn,
    occ_thre: float = 0.01,
    ema_decay: float = 0.95,
    warmup_steps: int = 256,
    chunk_size: int = 2**18,
) -> None:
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
    ``binaries``; the other ranks skip the evaluation and receive them (:func:`distributed_rank`). A max all-reduce
    of ``occupancy`` would undo the decay, and a shared seed gives one grid only where every rank computes bitwise
    the same ``rho`` (``docs/reliability.md``). The broadcast is exact and costs 5 bytes per cell per update. The
    grid's device must be one the process group's backend reduces on (CPU for gloo, CUDA for NCCL).

    Args:
        grid: the grid to update, in place.
        step: the trainer's step (below ``warmup_steps``: every cell is evaluated).
        rho_fn: world positions [m, 3] (float32, on the grid's device) -> rho at ``delta0``, [m] or [m, 1],
            in [0, 1] (the model passes ``sigmoid(logits)``). Called under ``torch.no_grad``.
        occ_thre: threshold in rho units (clamped to the mean occupancy, as nerfacc).
        ema_decay: decay of the running max per evaluation, in [0, 1].
        warmup_steps: steps before which every cell is evaluated.
        chunk_size: positions per ``rho_fn`` call.
    """
    if not 0.0 <= ema_decay <= 1.0:
        raise ValueError(f"ema_decay must be in [0, 1], got {ema_decay}; nerfacc uses 0.95.")
    if not occ_thre >= 0.0:
        raise ValueError(f"occ_thre must be >= 0 (a rho value), got {occ_thre}; nerfacc uses 0.01.")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}.")
    rank = distributed_rank()
    if rank is None or rank == 0:
        _update_here(grid, step, rho_fn, occ_thre, ema_decay, warmup_steps, chunk_size)
    if rank is not None:
        _broadcast_from_rank_0(grid)


def _broadcast_from_rank_0(grid: OccupancyGrid) -> None:
    """Replace this rank's ``occupancy`` and ``binaries`` by rank 0's (a collective: every rank calls it)."""
    dist.broadcast(grid.occupancy, src=0)
    binaries = grid.binaries.to(torch.uint8)  # bool is not a dtype every backend broadcasts
    dist.broadcast(binaries, src=0)
    grid.binaries = binaries.bool()


def _update_here(grid: OccupancyGrid, step: int, rho_fn: RhoFn, occ_thre: float, ema_decay: float,
                 warmup_steps: int, chunk_size: int) -> None:
    """The update of :func:`update_grid` on this process's grid, with this process's random stream."""
    cells = grid.cells_per_level
    device = grid.occupancy.device
    occupancy = grid.occupancy.reshape(grid.levels, cells)
    all_visible = bool(grid.visible.all())
    for lvl in range(grid.levels):
        visible = None if all_visible else torch.nonzero(grid.visible[lvl].reshape(-1))[:, 0]
        if step < warmup_steps:
            indices: Optional[Tensor] = visible
            count = cells if visible is None else visible.shape[0]
        else:
            indices = _sample_uniform_and_occupied_cells(grid, lvl, cells // 4, visible)
            count = indices.shape[0]
        for start in range(0, count, chunk_size):
            stop = min(start + chunk_size, count)
            if indices is None:
                idx = torch.arange(start, stop, device=device)
            else:
                idx = indices[start:stop]
            rho = _evaluate_cells(grid, lvl, idx, rho_fn)
            occupancy[lvl, idx] = torch.maximum(occupancy[lvl, idx] * ema_decay, rho)
    mean = grid.occupancy.mean() if all_visible else grid.occupancy[grid.visible].mean()
    threshold = torch.clamp(mean, max=occ_thre)
    grid.binaries = (grid.occupancy > threshold) & grid.visible


def _sample_uniform_and_occupied_cells(
    grid: OccupancyGrid, lvl: int, n: int, visible: Optional[Tensor] = None
) -> Int[Tensor, "m"]:
    """``n`` uniform cell draws (among ``visible`` cell indices when given) plus the occupied cells (``n`` draws
    from them when there are more), unique."""
    device = grid.occupancy.device
    if visible is None:
        uniform = torch.randint(grid.cells_per_level, (n,), device=device)
    elif visible.shape[0] == 0:
        uniform = visible
    else:
        uniform = visible[torch.randint(visible.shape[0], (min(n, visible.shape[0]),), device=device)]
    occupied = torch.nonzero(grid.binaries[lvl].reshape(-1))[:, 0]
    if occupied.shape[0] > n:
        occupied = occupied[torch.randint(occupied.shape[0], (n,), device=device)]
    return torch.unique(torch.cat([uniform, occupied]))


def _evaluate_cells(grid: OccupancyGrid, lvl: int, idx: Int[Tensor, "m"], rho_fn: RhoFn) -> Float[Tensor, "m"]:
    """``rho`` at one point drawn uniformly in each cell ``idx`` (flat indices) of level ``lvl``, checked."""
    res = grid.resolution
    ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], dim=-1)
    unit = (ijk.to(torch.float32) + torch.rand(ijk.shape, device=idx.device)) / res
    aabb = grid.aabbs[lvl]
    positions = aabb[:3] + unit * (aabb[3:] - aabb[:3])
    rho = rho_fn(positions)
    if not isinstance(rho, Tensor) or rho.numel() != idx.shape[0]:
        raise ValueError(
            f"rho_fn must return one rho per position ([{idx.shape[0]}] or [{idx.shape[0]}, 1]), got "
            f"{tuple(rho.shape) if isinstance(rho, Tensor) else type(rho).__name__}."
        )
    rho = rho.reshape(-1).to(grid.occupancy.dtype)
    if not torch.isfinite(rho).all():
        raise ValueError("rho_fn returned non-finite values; rho must be in [0, 1] (e.g. sigmoid(logits)).")
    return rho
