r"""Plenoxels' total-variation regulariser on a vertex grid, over a random subset of its vertices.

For a vertex grid of resolution ``R`` in :mod:`poro_nerfstudio.fields.trilinear`'s layout and a set ``S`` of vertices
``v = (i, j, k)`` with ``i, j, k <= R - 2`` (so that the three forward neighbours exist), per channel ``c``:

.. math::

    \Delta_x(v, c) = V[i + 1, j, k, c] - V[i, j, k, c] \quad (\text{likewise } y, z), \qquad
    \mathcal{L}_{TV} = \frac{1}{|S|} \sum_{v \in S} \sum_c
        \sqrt{\Delta_x(v, c)^2 + \Delta_y(v, c)^2 + \Delta_z(v, c)^2 + \epsilon}

Plenoxels' eq. (3) (Fridovich-Keil et al. 2022), with svox2's :math:`\epsilon = 10^{-5}`, which keeps the gradient
finite where the grid is flat (there it is at most :math:`1/\sqrt{\epsilon} = 316` per unit difference) and adds the
constant :math:`C\sqrt{\epsilon}` per vertex. Plenoxels draws ``S`` afresh at each step, a fraction of the grid; the
model draws it uniformly (:func:`random_vertices`), and the loss over all of ``S`` is an unbiased estimate of the
mean over the grid's ``(R - 1)^3`` lower corners.

The differences are in the grid's own units per vertex, not per world unit: a grid resampled to twice the
resolution has half the differences of the same smooth field, so the same weight regularises a finer grid less.

Worked example: ``R = 2``, one channel, vertex values equal to their row ``i + 2 j + 4 k``: at ``v = (0, 0, 0)``
the differences are 1, 2, 4, so ``L = sqrt(21 + 1e-5) = 4.5826``.

Where it breaks: the gradient is that of the gathered rows (sparse with ``sparse=True``); duplicate vertices in
``S`` count twice, as a sample with replacement does. ``R >= 2``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

TV_EPS = 1e-5  # svox2's: finite gradient where the grid is flat


def random_vertices(num: int, resolution: int, device: torch.device | str = "cpu",
                    generator: torch.Generator | None = None) -> Int[Tensor, "num"]:  # fmt: skip
    """``num`` uniform draws (with replacement) among the ``(R - 1)^3`` vertices that have three forward neighbours,
    as flat row indices."""
    side = resolution - 1
    ijk = torch.randint(0, side, (num, 3), device=device, generator=generator)
    return ijk[:, 0] + resolution * (ijk[:, 1] + resolution * ijk[:, 2])


def total_variation(
    values: Float[Tensor, "num_vertices channels"], resolution: int, vertices: Int[Tensor, "num"],
    sparse: bool = True,
) -> Float[Tensor, ""]:
    """The total variation of ``values`` ([R^3, C]) over ``vertices`` (flat rows whose i, j, k are all <= R - 2),
    module docstring; 0 for no vertices. ``sparse``: the gradient with respect to ``values`` is a sparse COO tensor.
    The twin is :func:`reference_total_variation`."""
    if vertices.numel() == 0:
        return values.new_zeros(())
    r = resolution
    rows = vertices[:, None] + torch.tensor([0, 1, r, r * r], device=vertices.device)
    gathered = F.embedding(rows, values, sparse=sparse)  # [num, 4, C]: the vertex, then its x, y, z neighbours
    diffs = gathered[:, 1:, :] - gathered[:, :1, :]
    return torch.sqrt(diffs.square().sum(dim=1) + TV_EPS).sum(dim=-1).mean()


def reference_total_variation(
    values: Float[Tensor, "num_vertices channels"], resolution: int, vertices: Int[Tensor, "num"]
) -> Float[Tensor, ""]:
    """The same sum by a float64 loop over the vertices and channels, on the ``[k, j, i, C]`` view. Slow; tests."""
    r, c = resolution, values.shape[1]
    grid = values.double().reshape(r, r, r, c)
    flats = vertices.tolist()
    total = values.new_zeros((), dtype=torch.float64)
    for flat in flats:
        i, j, k = flat % r, (flat // r) % r, flat // (r * r)
        for ch in range(c):
            here = grid[k, j, i, ch]
            squares = sum((grid[nk, nj, ni, ch] - here) ** 2
                          for nk, nj, ni in ((k, j, i + 1), (k, j + 1, i), (k + 1, j, i)))  # fmt: skip
            total = total + torch.sqrt(squares + TV_EPS)
    return total / max(1, len(flats))

