r"""The field baked into the occupied cells of the occupancy grid: what the viewer's moving frames look up.

A moving frame of nerfstudio's viewer is a preview, replaced by the exact frame once the camera rests
(:mod:`poro_nerfstudio.viewer.render_thread`). Evaluating the hash grid and its MLP at every sample is most of such a
frame's cost. :class:`PreviewVolume` evaluates the field once, at the vertices of an ``s x s x s`` sub-lattice of
every occupied cell, and a frame's samples then interpolate those values trilinearly:

.. math::

    \hat f(x) = \sum_{c \in \{0, 1\}^3} \prod_{i=1}^{3} \big(c_i w_i + (1 - c_i)(1 - w_i)\big)\,
    f\big(v_c(x)\big), \qquad f = (a, \text{geometry features})

with ``v_c(x)`` the corners of the sub-cell holding ``x`` and ``w`` its position in that sub-cell. At the vertices
``\hat f = f`` exactly; in between it is the trilinear interpolant of the field (the logit ``a`` then goes through the
porosity renderer as usual, the features through the colour head). ``s`` is the largest of :data:`SUBDIVISIONS` that
keeps the vertices within ``max_vertices`` (each cell holds its own ``(s + 1)^3``, shared faces baked twice, so a
lookup is one slot gather and eight row gathers).

Contract: :meth:`lookup` answers for points in cells that were occupied when the volume was baked; anywhere else
(an empty cell, outside the grid, a cell occupied since) it returns :data:`EMPTY_LOGIT`, a transparent sample. The
marcher only emits samples in occupied cells, so with the grid the volume was baked from, every sample is answered.

Where it breaks: the bake is a snapshot. While training goes on, the field and the grid move on; the model rebakes
(``PoroNerfactoModel``'s preview) and a frame in between shows the older field. Detail finer than a sub-cell
(``cell / s``) is smoothed away; at the bundled scene's ``s = 4`` (a 256^3 lattice over the scene box) a moving
200x200 frame of the mic is within ~40 dB of the exact frame (docs/after_training.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid

FieldFn = Callable[[Tensor], Tuple[Tensor, Tensor]]  # positions [m, 3] -> (logits [m], features [m, F])

SUBDIVISIONS = (4, 3, 2)
"""The sub-lattices tried, finest first."""

EMPTY_LOGIT = -30.0
"""The logit returned outside the baked cells: ``softplus(-30) = 9e-14``, a transparent sample."""

BAKE_CHUNK = 2**16
"""Vertices evaluated per field call while baking (bounds the bake's memory)."""


def subdivision_for(occupied_cells: int, max_vertices: int) -> int:
    """The largest ``s`` of :data:`SUBDIVISIONS` with ``occupied_cells (s + 1)^3 <= max_vertices``; 0 if none fits.

    Example: within the default 2^21, a run of the bundled mic with 4,962 occupied cells fits ``s = 4`` (620,250
    vertices); horns' 211,357 fit none (``s = 2`` would take 5.7 M)."""
    for s in SUBDIVISIONS:
        if occupied_cells * (s + 1) ** 3 <= max_vertices:
            return s
    return 0


@dataclass
class PreviewVolume:
    """The baked field: ``values[slot * (s + 1)^3 + (i (s + 1) + j) (s + 1) + k]`` is ``(a, features)`` at vertex
    ``(i, j, k)`` of the cell whose slot is ``slot`` (``slots[cell]``, ``-1`` for a cell not baked)."""

    grid: OccupancyGrid
    slots: Int[Tensor, "cells"]
    values: Float[Tensor, "vertices channels"]
    subdivisions: int
    bake_seconds: float
    baked_from: Tuple[Tensor, int]
    """The grid's ``binaries`` tensor when baked and its ``_version`` (-1: none, never current): :meth:`is_current`."""

    @classmethod
    @torch.no_grad()
    def bake(cls, field_fn: FieldFn, grid: OccupancyGrid, subdivisions: int) -> "PreviewVolume":
        """Evaluate ``field_fn`` at the ``(s + 1)^3`` vertices of every occupied cell of ``grid`` (``s`` =
        ``subdivisions`` >= 1), in chunks of :data:`BAKE_CHUNK`."""
        if not (isinstance(subdivisions, int) and subdivisions >= 1):
            raise ValueError(f"subdivisions must be an int >= 1, got {subdivisions!r}.")
        start = time.perf_counter()
        device = grid.binaries.device
        cells = torch.nonzero(grid.binaries.reshape(-1))[:, 0]
        slots = torch.full((grid.binaries.numel(),), -1, dtype=torch.long, device=device)
        slots[cells] = torch.arange(cells.shape[0], device=device)
        lo, hi = grid.cell_boxes(cells)
        s1 = subdivisions + 1
        local = torch.stack(torch.meshgrid(*[torch.arange(s1, device=device, dtype=torch.float64)] * 3,
                                           indexing="ij"), -1).reshape(-1, 3) / subdivisions  # [s1^3, 3]
        dtype = grid.aabbs.dtype
        chunks, cells_per_chunk = [], max(1, BAKE_CHUNK // s1**3)
        for first in range(0, cells.shape[0], cells_per_chunk):
            lo_c, hi_c = lo[first:first + cells_per_chunk], hi[first:first + cells_per_chunk]
            positions = (lo_c[:, None] + local[None] * (hi_c - lo_c)[:, None]).reshape(-1, 3).to(dtype)
            logits, features = field_fn(positions)
            chunks.append(torch.cat([logits.reshape(-1, 1).float(), features.float()], -1))
        if chunks:
            values = torch.cat(chunks)
        else:  # nothing occupied: every lookup is empty, the width is read from one evaluation
            logits, features = field_fn(grid.aabbs[0, :3].reshape(1, 3))
            values = torch.zeros(0, 1 + features.shape[-1], device=device)
        return cls(grid, slots, values.contiguous(), subdivisions, time.perf_counter() - start, _version(grid))

    def is_current(self) -> bool:
        """Whether the grid's occupancy is the one this volume was baked from (same tensor, unchanged)."""
        binaries, version = self.baked_from
        return version >= 0 and self.grid.binaries is binaries and _version(self.grid)[1] == version

    @torch.no_grad()
    def lookup(self, positions: Float[Tensor, "n 3"]) -> Tuple[Float[Tensor, "n"], Float[Tensor, "n features"]]:
        """The interpolated ``(a, features)`` at each position (module docstring; :data:`EMPTY_LOGIT` and zero
        features outside the baked cells). The signature of the field's ``logits_and_features``."""
        n, s = positions.shape[0], self.subdivisions
        s1 = s + 1
        if self.values.shape[0] == 0:  # nothing was occupied
            return positions.new_full((n,), EMPTY_LOGIT), positions.new_zeros((n, self.values.shape[1] - 1))
        flat, inside, fine = self.grid.locate_xyz(positions.unbind(-1))
        slot = self.slots.index_select(0, flat)
        known = inside & (slot >= 0)
        sub, weight = [], []
        res = self.grid.resolution
        for f in fine:
            cell = f.floor().clamp_(0, res - 1)
            q = ((f - cell) * s).clamp_(0, s)
            i = q.floor().clamp_(max=s - 1)
            sub.append(i.long())
            weight.append((q - i).to(self.values.dtype))
        base = torch.where(known, slot, 0) * s1**3 + (sub[0] * s1 + sub[1]) * s1 + sub[2]
        # Corner c = 4 c_x + 2 c_y + c_z: its row offset in the cell's block, and its trilinear weight.
        offsets = torch.tensor([((c >> 2) * s1 + ((c >> 1) & 1)) * s1 + (c & 1) for c in range(8)], device=base.device)
        wx, wy, wz = weight
        ux, uy, uz = 1 - wx, 1 - wy, 1 - wz
        xy = (ux * uy, ux * wy, wx * uy, wx * wy)
        weights = torch.stack([w for p in xy for w in (p * uz, p * wz)], 1)
        # One fused gather and weighted sum over the 8 corners (embedding_bag, as the hash encoder's forward).
        out = F.embedding_bag(base[:, None] + offsets, self.values, per_sample_weights=weights, mode="sum")
        logits = torch.where(known, out[:, 0], EMPTY_LOGIT).to(positions.dtype)
        features = (out[:, 1:] * known[:, None]).to(positions.dtype)
        return logits, features


def _version(grid: OccupancyGrid) -> Tuple[Tensor, int]:
    binaries = grid.binaries
    try:
        return binaries, binaries._version
    except RuntimeError:  # an inference-mode tensor has no version counter: never current (is_current)
        return binaries, -1


def reference_lookup(field_fn: FieldFn, grid: OccupancyGrid, subdivisions: int,
                     point: Tuple[float, float, float]) -> Optional[Tuple[float, Tensor]]:
    """Twin of :meth:`PreviewVolume.lookup` for one point, in float64 from the field itself: the trilinear blend of
    ``field_fn`` at the corners of the point's sub-cell, or None where the point's cell is empty (or outside)."""
    p = torch.tensor([point], dtype=torch.float64)
    flat, inside, fine = grid.locate_xyz(tuple(p[:, i].to(grid.aabbs.dtype) for i in range(3)))
    if not bool(inside[0]) or not bool(grid.binaries.reshape(-1)[flat[0]]):
        return None
    lo, hi = grid.cell_boxes(flat)
    frac = [float(f[0]) - float(torch.clamp(f[0].floor(), 0, grid.resolution - 1)) for f in fine]
    s = subdivisions
    index = [min(int(fr * s), s - 1) for fr in frac]
    total_a, total_f = 0.0, 0.0
    for corner in range(8):
        c = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
        w = 1.0
        vertex = []
        for axis in range(3):
            t = fr_t = frac[axis] * s - index[axis]
            w *= fr_t if c[axis] else 1.0 - t
            vertex.append(float(lo[0, axis]) + (index[axis] + c[axis]) / s * float(hi[0, axis] - lo[0, axis]))
        a, f = field_fn(torch.tensor([vertex], dtype=grid.aabbs.dtype))
        total_a = total_a + w * float(a.reshape(-1)[0])
        total_f = total_f + w * f[0].to(torch.float64)
    return total_a, total_f
