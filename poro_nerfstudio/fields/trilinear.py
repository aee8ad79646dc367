r"""Trilinear interpolation on a dense vertex grid stored as rows, its coarse-to-fine resampling, and their twins.

A grid of resolution ``R`` holds ``R^3`` *vertices* (cell corners, not cell centres) spanning the unit cube:
vertex ``(i, j, k)`` sits at ``x = (i, j, k) / (R - 1)``, and its values are row ``i + R (j + R k)`` of a
``[R^3, C]`` tensor (x fastest, z slowest; ``values.view(R, R, R, C)`` is indexed ``[k, j, i]``). A point
``x in [0, 1]^3`` has the cell coordinate ``u = x (R - 1)``, the lower corner ``i_0 = clamp(floor(u), 0, R - 2)`` and
the fraction ``f = u - i_0 in [0, 1]`` per axis; its value is

.. math::

    v(x) = \sum_{b \in \{0,1\}^3} \Big(\prod_{a \in \{x,y,z\}} (1 - f_a)^{1 - b_a} f_a^{b_a}\Big)\, V[i_0 + b]

which is ``torch.nn.functional.grid_sample(..., align_corners=True)`` (the reference twin,
:func:`reference_trilinear`, in float64). Outside the cube the caller clamps ``x`` onto it, so the field extends
constantly (``grid_sample``'s ``padding_mode="border"``); this module clamps too.

Fast path (:func:`trilinear`): the 8 corner rows are gathered with flat indices by ``torch.nn.functional.embedding``;
with ``sparse=True`` the gradient with respect to the grid is a sparse COO tensor with one row per (point, corner)
(uncoalesced), so a step costs memory and time in the points touched, not in ``R^3``.
:class:`poro_nerfstudio.engine.row_adam.RowSparseAdam` consumes it. The gradient with respect to ``x`` flows through the
weights (the fractions), so :func:`trilinear` is differentiable in positions too (piecewise linear: it jumps across
cell faces).

Worked example (``R = 2``, one channel, the 8 vertices valued by their row index 0..7): ``x = (0.25, 0.5, 1)`` has
``f = (0.25, 0.5, 1)``, so only the ``z = 1`` face counts, ``v = 0.375 * 4 + 0.125 * 5 + 0.375 * 6 + 0.125 * 7 = 5.25``
(``= 4 + 0.25 * 1 + 0.5 * 2``: the field is linear in the row index here).

Where it breaks: flat indices are int64 (``R`` up to 2^21); the weights are in the positions' dtype, the values in
the grid's, so a float32 grid gives float32 values whatever ``x`` is. ``R >= 2``.
"""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor


def check_resolution(resolution: int) -> None:
    """A vertex grid's resolution must be an int >= 2 (vertices per axis); anything else is a ValueError."""
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 2:
        raise ValueError(f"resolution must be an int >= 2 (vertices per axis), got {resolution!r}")


def corner_indices_and_weights(
    x: Float[Tensor, "n 3"], resolution: int
) -> Tuple[Int[Tensor, "n 8"], Float[Tensor, "n 8"]]:
    """The 8 corner rows of each point's cell and their trilinear weights (module docstring), corner ``b`` being
    ``dx + 2 dy + 4 dz``. ``x`` is clamped onto ``[0, 1]^3``; the weights are differentiable in ``x``."""
    check_resolution(resolution)
    r = resolution
    u = x.clamp(0.0, 1.0) * (r - 1)
    lower = u.detach().floor().clamp(0, r - 2)
    frac = u - lower  # d frac / d u = 1: the positions' gradient goes through here
    lower = lower.long()
    base = lower[:, 0] + r * (lower[:, 1] + r * lower[:, 2])
    offsets = torch.tensor([dx + r * (dy + r * dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)],
                           device=x.device)  # fmt: skip
    pairs = torch.stack([1.0 - frac, frac], dim=-1)  # [n, 3, 2]: the weights of the lower and upper vertex
    wx, wy, wz = pairs.unbind(1)
    weights = (wz[:, :, None, None] * wy[:, None, :, None] * wx[:, None, None, :]).reshape(-1, 8)
    return base[:, None] + offsets, weights


def trilinear(
    values: Float[Tensor, "num_vertices channels"], x: Float[Tensor, "n 3"], resolution: int, sparse: bool = True
) -> Float[Tensor, "n channels"]:
    """The trilinear interpolant of the vertex grid ``values`` ([R^3, C], module layout) at ``x`` in ``[0, 1]^3``.

    ``sparse``: the gradient with respect to ``values`` is a sparse COO tensor (one row per point and corner,
    uncoalesced) instead of a dense ``[R^3, C]`` one. The twin is :func:`reference_trilinear`.
    """
    return interpolate_corners(values, *corner_indices_and_weights(x, resolution), resolution, sparse=sparse)


def interpolate_corners(
    values: Float[Tensor, "num_vertices channels"],
    idx: Int[Tensor, "n 8"],
    weights: Float[Tensor, "n 8"],
    resolution: int,
    sparse: bool = True,
) -> Float[Tensor, "n channels"]:
    """:func:`trilinear` from :func:`corner_indices_and_weights`' output for ``resolution``, so that several grids
    of one resolution interpolated at the same points compute their corners once."""
    if values.shape[0] != resolution**3:
        raise ValueError(f"values must have resolution**3 = {resolution**3} rows, got {tuple(values.shape)}")
    corners = F.embedding(idx, values, sparse=sparse)  # [n, 8, C]
    return torch.bmm(weights.to(corners.dtype)[:, None, :], corners)[:, 0, :]


def reference_trilinear(
    values: Float[Tensor, "num_vertices channels"], x: Float[Tensor, "n 3"], resolution: int
) -> Float[Tensor, "n channels"]:
    """The same interpolant by ``torch.nn.functional.grid_sample`` (``align_corners=True``, border padding), in
    float64, with a dense gradient. Slow; tests."""
    r, c = resolution, values.shape[1]
    volume = values.double().reshape(r, r, r, c).permute(3, 0, 1, 2)[None]  # [1, C, D=z, H=y, W=x]
    grid = (x.double().clamp(0.0, 1.0) * 2.0 - 1.0).reshape(1, -1, 1, 1, 3)  # (x, y, z) -> (W, H, D)
    out = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(c, -1).T


def _resample_axis(values: Tensor, dim: int, new_size: int) -> Tensor:
    """Linear resampling of ``values`` along ``dim`` from its ``n`` vertices to ``new_size``, both spanning [0, 1]."""
    n = values.shape[dim]
    u = torch.arange(new_size, dtype=torch.float64, device=values.device) * (n - 1) / (new_size - 1)
    lower = u.floor().clamp(0, n - 2).long()
    frac = (u - lower).to(values.dtype)
    shape = [1] * values.dim()
    shape[dim] = new_size
    frac = frac.reshape(shape)
    return torch.lerp(values.index_select(dim, lower), values.index_select(dim, lower + 1), frac)


def resample_grid(
    values: Float[Tensor, "num_vertices channels"], resolution: int, new_resolution: int
) -> Float[Tensor, "new_num_vertices channels"]:
    r"""The grid's trilinear interpolant sampled at the vertices of a grid of ``new_resolution`` (coarse-to-fine growth).

    Separable: linear resampling along x, then y, then z, which is the trilinear interpolant at the new vertices
    (its weights are products of the 1-D ones). The new grid's interpolant equals the old one exactly (to rounding)
    when ``new_resolution - 1`` is a multiple of ``resolution - 1`` (every new cell lies inside one old cell, where
    the old field is trilinear); otherwise the two differ inside a cell by at most the spread of the old cell's
    corner values, :math:`\max V - \min V` over the 8 corners. Example: 65 -> 129 -> 257 is exact.

    Peak memory: the output plus the intermediate after two axes, ``R R'^2 C`` values.
    """
    check_resolution(resolution)
    check_resolution(new_resolution)
    r, c = resolution, values.shape[1]
    out = values.reshape(r, r, r, c)
    for dim in (2, 1, 0):  # x, y, z in the [z, y, x, C] view
        out = _resample_axis(out, dim, new_resolution)
    return out.reshape(new_resolution**3, c)
