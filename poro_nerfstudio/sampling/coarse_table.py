"""The marcher's coarse copy of the occupancy grid: blocks of fine cells, conservative against rounding.

The marcher's coarse pass (:func:`poro_nerfstudio.sampling.marching.march_rays`) asks whether a whole segment of a ray may meet
an occupied cell. :meth:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.segments_may_be_occupied_xyz` answers from the
table built here: one bool per coarse cell of ``F^3`` fine cells (``F`` one of ``COARSE_FACTORS``), per level, with a
ring of empty padding cells and each entry OR-ed over its 2x2x2 window (so a segment whose ends lie at most one coarse
cell apart on each axis needs one lookup). The grid owns the table's cache and its meaning; this module computes it
and the factor that fits a lattice (:func:`coarse_factor_for`).

Where it breaks: the table is conservative, never exact. An inner level's occupied coarse cells are marked in the
outer level's table with ``_INNER_MAP_EPS`` of slack, and the fine cells next to the inner box are not counted for the
outer level (a point there uses the inner level). A wrong table can only cost time (extra candidates) if it is too
full; if it were too empty, samples would be lost, which the marcher's tests against its per-ray loop twin would see.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Bool
from torch import Tensor

COARSE_FACTORS = (2, 4, 8, 16)
"""The fine cells per coarse cell along each axis that the marcher may use (:func:`coarse_factor_for`). Powers of
two, so that the coarse index of a point, ``floor(fine / F)``, is computed without rounding and always agrees with its
fine index."""

TARGET_BLOCK_STEPS = 18
"""Lattice steps per coarse cell that :func:`coarse_factor_for` aims at: shorter blocks pay for more coarse lookups,
longer ones keep too many steps near surfaces. 18 steps was the best block on 4096 rays of sparse 128^3 grids
(factor 8), and again on the bundled mic run's 64^3 grid (factor 4: the march of a 200x200 view 1.5x faster than
at 8, whose blocks are 36 steps; docs/performance_notes.md)."""


def coarse_factor_for(steps_per_cell: float) -> int:
    """The factor of :data:`COARSE_FACTORS` whose coarse cell holds closest to :data:`TARGET_BLOCK_STEPS` lattice
    steps (in ratio), for a lattice of ``steps_per_cell`` steps per fine cell.

    Example: a 3-unit box at 64^3 and ``delta0 = 0.0101`` has 4.64 steps per cell, so 4 (18.6 steps) is chosen over 8
    (37) and 2 (9.3); at 128^3 (2.32 steps per cell) it is 8.
    """
    if not steps_per_cell > 0:
        raise ValueError(f"steps_per_cell must be > 0, got {steps_per_cell}")
    return min(COARSE_FACTORS, key=lambda f: abs(math.log(f * steps_per_cell / TARGET_BLOCK_STEPS)))


_INNER_MAP_EPS = 1e-3
"""Slack, in coarse cells of the outer level, when an inner level's occupied coarse cells are marked in the outer
level's coarse table: keeps the table conservative against float rounding of cell corners (rounding is ~1e-7 of
a cell in float32; being conservative costs nothing but a few extra fine candidates)."""


def build_coarse_table(binaries: Bool[Tensor, "levels res res res"], res: int, factor: int
                       ) -> Bool[Tensor, "levels rc1 rc1 rc1"]:  # fmt: skip
    """The coarse table of :meth:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.coarse_table` (which documents its meaning
    and caches it) from a grid's ``binaries`` and resolution ``res``, ``factor`` (one of :data:`COARSE_FACTORS`) fine
    cells per coarse cell along each axis."""
    if factor not in COARSE_FACTORS:
        raise ValueError(f"factor must be one of {COARSE_FACTORS}, got {factor!r}")
    fac, levels = factor, binaries.shape[0]
    rc = -(-res // fac)
    device = binaries.device
    padded = torch.zeros(levels, rc + 2, rc + 2, rc + 2, dtype=torch.bool, device=device)
    # Fine cells of level l that lie inside level l-1's box, shrunk by one cell against rounding: a point there
    # always uses the inner level, so they do not count for level l.
    lo_in, hi_in = (res + 3) // 4 + 1, (3 * res) // 4 - 1
    for lvl in range(levels):
        fine = binaries[lvl]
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


def padded_coarse_index(fine: Tensor, rc: int, factor: int) -> Tensor:
    """``floor(fine / F)`` clamped to the padded ring ``[-1, rc]``, plus one (dividing by ``2^n`` is exact)."""
    coarse = torch.floor(fine.clamp(-factor, rc * factor) / factor)
    return coarse.long().clamp_(-1, rc) + 1
