r"""The Plenoxel-like porosity field: a dense vertex grid of porosity logits and spherical-harmonic colour, no MLP.

Two grids of the same resolution ``R`` over the scene box, in :mod:`poro_nerfstudio.fields.trilinear`'s layout (vertices
at the cell corners, the box's faces included): ``logit_grid`` [R^3, 1] and ``sh_grid`` [R^3, 3 K] with
``K = sh_degree^2`` coefficients per colour channel. At a world point ``p`` with ``x = (p - lo) / (hi - lo)``:

.. math::

    a(x) = \mathrm{tri}(A, x), \qquad \rho(x) = \sigma(a(x)), \qquad
    u_c(x, d) = \sum_{k < K} \mathrm{tri}(H, x)_{c K + k} \, Y_k(d), \qquad c = \sigma(u)

``a`` is the porosity logit of ``docs/design.md`` §1 (the trilinear interpolant of the logits, not of rho or of a
density); ``Y_k`` are :func:`poro_nerfstudio.fields.spherical_harmonics.spherical_harmonics` of the unit view direction
(``sh_degree`` 3 is Plenoxels' "degree 2": 9 coefficients); ``u`` is the colour's logit, which the MLE loss reads.
It has :class:`poro_nerfstudio.fields.hash_field.PoroField`'s interface (``logits``, ``logits_and_features``, ``rho``,
``colour_logits``, ``logit_gradients``, ``aabb``), the interpolated SH coefficients standing in for the geometry
features, so the model's marcher, sample selection, renderer and losses run on it unchanged.

Initialisation: every logit is ``logit_init`` (the model passes :func:`poro_nerfstudio.fields.hash_field.initial_logit`, so a
fresh field accumulates 0.5 over the box's diagonal, as poro-nerfacto's does); every SH coefficient is 0 (grey).

Coarse to fine: :meth:`VoxelField.grow` resamples both grids to a finer resolution, as new parameters that an
optimiser takes over with :func:`poro_nerfstudio.engine.row_adam.swap_parameter`, exactly when ``new - 1`` is a multiple of
``R - 1``
(:func:`poro_nerfstudio.fields.trilinear.resample_grid`). A checkpoint loads into a field of any resolution: the load
resizes the grids to the checkpoint's (``resolution`` is a buffer in the state dict).

Where it breaks: bounded scenes only (no contraction: positions are clamped onto the box, so the field is constant
outside it). Gradients with respect to the grids are sparse COO tensors (an optimiser for them:
:class:`poro_nerfstudio.engine.row_adam.RowSparseAdam`). The interpolant is piecewise trilinear, so its position gradient
jumps across cell faces. Memory: ``4 (1 + 3 K) R^3`` bytes (0.87 GB at ``R = 257``, ``K = 4``; 1.9 GB at
``K = 9``), plus twice that for Adam's moments and ``8 R^3`` for its step counts.
"""

from __future__ import annotations

from typing import Optional

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from poro_nerfstudio.fields.spherical_harmonics import spherical_harmonics
from poro_nerfstudio.fields.trilinear import (
    check_resolution, corner_indices_and_weights, interpolate_corners, resample_grid, trilinear,
)


class VoxelField(nn.Module):
    """Trilinear grids of porosity logits and SH colour coefficients (module docstring).

    Args:
        aabb: box ``[[x0, y0, z0], [x1, y1, z1]]`` the grid spans.
        resolution: vertices per axis, ``R >= 2``.
        sh_degree: spherical-harmonic bands of the colour (1-5; ``sh_degree^2`` coefficients per channel).
        logit_init: every logit's initial value.
    """

    def __init__(self, aabb: Float[Tensor, "2 3"], resolution: int, sh_degree: int = 3, logit_init: float = 0.0) -> None:
        super().__init__()
        check_resolution(resolution)
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.register_buffer("resolution", torch.tensor(resolution, dtype=torch.int64))
        self.sh_degree = sh_degree
        self.num_coefficients = sh_degree**2
        self.logit_grid = nn.Parameter(torch.full((resolution**3, 1), float(logit_init)))
        self.sh_grid = nn.Parameter(torch.zeros(resolution**3, 3 * self.num_coefficients))
        self.register_load_state_dict_pre_hook(VoxelField._resize_to_checkpoint)

    @property
    def grid_resolution(self) -> int:
        return int(self.resolution)

    def grids(self) -> tuple[nn.Parameter, nn.Parameter]:
        """The two parameters, logits first."""
        return self.logit_grid, self.sh_grid

    def normalize_positions(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs 3"]:
        """World positions to the grid's ``[0, 1]^3`` (clamped)."""
        return ((positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])).clamp(0.0, 1.0)

    def _interpolate(self, grids: tuple[Tensor, ...], positions: Tensor) -> tuple[Tensor, ...]:
        """Each grid's interpolant at ``positions``; the corners and weights are computed once for all of them."""
        x = self.normalize_positions(positions).reshape(-1, 3)
        r = self.grid_resolution
        idx, weights = corner_indices_and_weights(x, r)
        return tuple(
            interpolate_corners(grid, idx, weights, r).reshape(*positions.shape[:-1], grid.shape[1]) for grid in grids
        )

    def logits_and_features(
        self, positions: Float[Tensor, "*bs 3"]
    ) -> tuple[Float[Tensor, "*bs"], Float[Tensor, "*bs sh_channels"]]:
        """The porosity logit ``a`` and the interpolated SH coefficients (the colour head's "geometry features")."""
        logits, features = self._interpolate((self.logit_grid, self.sh_grid), positions)
        return logits[..., 0], features

    def logits(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs"]:
        """The porosity logit ``a``, the trilinear interpolant of ``logit_grid``."""
        return self._interpolate((self.logit_grid,), positions)[0][..., 0]

    def rho(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs"]:
        """``rho = sigmoid(a)``: the occupied fraction of a reference step, in [0, 1]. The occupancy grid reads it."""
        return torch.sigmoid(self.logits(positions))

    def logit_gradients(self, positions: Float[Tensor, "n 3"]) -> Float[Tensor, "n 3"]:
        r""":math:`\nabla_x a(x)` in world positions, exactly (autograd through the trilinear weights), whatever the
        caller's grad mode; the grids get no gradient. Piecewise constant in each cell's fractions' directions, it
        jumps across cell faces, and is zero outside the box (positions are clamped)."""
        with torch.enable_grad():
            x = positions.detach().requires_grad_(True)
            u = self.normalize_positions(x).reshape(-1, 3)
            a = trilinear(self.logit_grid.detach(), u, self.grid_resolution, sparse=False)
            (grad,) = torch.autograd.grad(a.sum(), x)
        return grad.detach()

    def colour_logits(
        self,
        geo_features: Float[Tensor, "n sh_channels"],
        directions: Float[Tensor, "n 3"],
        camera_indices: Optional[Int[Tensor, "n"]] = None,
    ) -> Float[Tensor, "n 3"]:
        """``u_c = sum_k H_{cK+k} Y_k(d)``, the colour's logit (the colour is ``sigmoid(u)``); ``directions`` unit.
        ``camera_indices`` is accepted for :class:`~poro_nerfstudio.fields.hash_field.PoroField`'s interface and unused (no
        appearance codes)."""
        basis = spherical_harmonics(directions, self.sh_degree).to(geo_features.dtype)  # [n, K]
        coefficients = geo_features.reshape(-1, 3, self.num_coefficients)
        return torch.einsum("nck,nk->nc", coefficients, basis)

    @torch.no_grad()
    def grow(self, new_resolution: int):
        """Resample both grids to ``new_resolution`` (module docstring) as new parameters, and return the resampling,
        ``rows [R^3, C] -> rows [R'^3, C]``, so that an optimiser's state can follow
        (:func:`poro_nerfstudio.engine.row_adam.swap_parameter`).

        New ``nn.Parameter`` objects, not new ``.data`` in the old ones: a graph of the last step (nerfstudio's loop
        keeps its loss until the next step) holds the old parameters' gradient accumulators, which check the
        gradient's shape against the one they were made for."""
        old = self.grid_resolution
        if not new_resolution > old:
            raise ValueError(f"new_resolution must exceed the current {old}, got {new_resolution}")

        def resample(rows: Tensor) -> Tensor:
            return resample_grid(rows, old, new_resolution)

        self.logit_grid = nn.Parameter(resample(self.logit_grid.data))
        self.sh_grid = nn.Parameter(resample(self.sh_grid.data))
        self.resolution.fill_(new_resolution)
        return resample

    @staticmethod
    def _resize_to_checkpoint(module: "VoxelField", state_dict, prefix, *_) -> None:
        """Before loading: give the grids the checkpoint's resolution (their values come from it next). In place
        (``.data``), so that an optimiser built before the load (a resumed run's) keeps the parameters; nothing has
        been differentiated yet at that point (see :meth:`grow`)."""
        key = prefix + "resolution"
        if key not in state_dict:
            return
        saved = int(state_dict[key])
        if saved != module.grid_resolution:
            for grid in module.grids():
                grid.data = grid.data.new_empty(saved**3, grid.shape[1])
                grid.grad = None
            module.resolution.fill_(saved)
