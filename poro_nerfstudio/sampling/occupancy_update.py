"""The occupancy grid's update, as functions of tensors: the cells to evaluate, ``rho`` in them, the binary mask.

:meth:`OccupancyGrid.update <poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.update>` runs the update (nerfacc's
``_update``) and is the only writer of the grid's buffers; the steps here read tensors and return new ones. Under
torch.distributed (several processes) rank 0 updates the grid and broadcasts it (:func:`distributed_rank`,
:func:`broadcast_from_rank_0`). Everything here is device-agnostic torch and runs without gradients.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.distributed as dist
from jaxtyping import Bool, Float, Int
from torch import Tensor

RhoFn = Callable[[Float[Tensor, "n 3"]], Float[Tensor, "n"]]


def distributed_rank() -> Optional[int]:
    """This process's rank when ``torch.distributed`` is initialised with more than one process, else None."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() < 2:
        return None
    return dist.get_rank()


def check_update_args(occ_thre: float, ema_decay: float, chunk_size: int) -> None:
    """Raise ``ValueError`` naming the argument when an update's setting is out of range."""
    if not 0.0 <= ema_decay <= 1.0:
        raise ValueError(f"ema_decay must be in [0, 1], got {ema_decay}; nerfacc uses 0.95.")
    if not occ_thre >= 0.0:
        raise ValueError(f"occ_thre must be >= 0 (a rho value), got {occ_thre}; nerfacc uses 0.01.")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}.")


def broadcast_from_rank_0(occupancy: Tensor, binaries: Tensor) -> Tensor:
    """Replace ``occupancy`` (in place) by rank 0's and return rank 0's ``binaries`` (a collective: every rank calls
    it)."""
    dist.broadcast(occupancy, src=0)
    as_bytes = binaries.to(torch.uint8)  # bool is not a dtype every backend broadcasts
    dist.broadcast(as_bytes, src=0)
    return as_bytes.bool()


def cells_to_evaluate(binaries: Bool[Tensor, "cells"], n: int, visible: Optional[Int[Tensor, "v"]] = None
                      ) -> Int[Tensor, "m"]:
    """``n`` uniform cell draws (among the ``visible`` cell indices when given) plus the occupied cells of one level
    (``binaries``, flat; ``n`` draws from them when there are more), unique."""
    device = binaries.device
    if visible is None:
        uniform = torch.randint(binaries.shape[0], (n,), device=device)
    elif visible.shape[0] == 0:
        uniform = visible
    else:
        uniform = visible[torch.randint(visible.shape[0], (min(n, visible.shape[0]),), device=device)]
    occupied = torch.nonzero(binaries)[:, 0]
    if occupied.shape[0] > n:
        occupied = occupied[torch.randint(occupied.shape[0], (n,), device=device)]
    return torch.unique(torch.cat([uniform, occupied]))


def rho_in_cells(aabb: Float[Tensor, "6"], resolution: int, idx: Int[Tensor, "m"], rho_fn: RhoFn,
                 dtype: torch.dtype) -> Float[Tensor, "m"]:
    """``rho`` at one point drawn uniformly in each cell ``idx`` (flat indices) of the level whose box is ``aabb``,
    checked: one finite value per cell."""
    res = resolution
    ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], dim=-1)
    unit = (ijk.to(torch.float32) + torch.rand(ijk.shape, device=idx.device)) / res
    positions = aabb[:3] + unit * (aabb[3:] - aabb[:3])
    rho = rho_fn(positions)
    if not isinstance(rho, Tensor) or rho.numel() != idx.shape[0]:
        raise ValueError(
            f"rho_fn must return one rho per position ([{idx.shape[0]}] or [{idx.shape[0]}, 1]), got "
            f"{tuple(rho.shape) if isinstance(rho, Tensor) else type(rho).__name__}."
        )
    rho = rho.reshape(-1).to(dtype)
    if not torch.isfinite(rho).all():
        raise ValueError("rho_fn returned non-finite values; rho must be in [0, 1] (e.g. sigmoid(logits)).")
    return rho


def binaries_from_occupancy(occupancy: Tensor, visible: Tensor, occ_thre: float, all_visible: bool) -> Tensor:
    """``occupancy > min(occ_thre, mean)``, the mean over the visible cells of all levels, and visible."""
    mean = occupancy.mean() if all_visible else occupancy[visible].mean()
    return (occupancy > torch.clamp(mean, max=occ_thre)) & visible
