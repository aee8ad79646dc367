"""poro-plenoxels' model config (every option beyond poro-nerfacto's, checked when built) and its grids' optimiser.

The model is :class:`poro_nerfstudio.models.poro_plenoxels.PoroPlenoxelsModel`: poro-nerfacto's marcher, occupancy grid,
sample selection, renderer and losses on a :class:`poro_nerfstudio.fields.voxel_field.VoxelField` instead of the hash grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Tuple, Type

from nerfstudio.engine.optimizers import OptimizerConfig

from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig
from poro_nerfstudio.engine.row_adam import RowSparseAdam


def _model_class() -> Type:
    from poro_nerfstudio.models.poro_plenoxels import PoroPlenoxelsModel  # the model imports this module

    return PoroPlenoxelsModel


@dataclass
class RowSparseAdamOptimizerConfig(OptimizerConfig):
    """:class:`poro_nerfstudio.engine.row_adam.RowSparseAdam` (Adam on the touched rows of a sparse gradient) for the
    voxel grids; ``max_norm`` (gradient clipping) is not supported for sparse gradients and must stay None."""

    _target: Type = RowSparseAdam


@dataclass
class PoroPlenoxelsModelConfig(PoroNerfactoModelConfig):
    """poro-plenoxels: a dense voxel grid of porosity logits and SH colour (no MLP) in poro-nerfacto's pipeline.

    Everything of :class:`~poro_nerfstudio.models.poro_nerfacto_config.PoroNerfactoModelConfig` applies (marching, occupancy grid,
    sample selection, backgrounds, losses) except its hash-grid and MLP options (``num_levels`` ...
    ``hidden_dim_color``, ``field_activation``, appearance codes, ``hash_anneal_*``), which this field does not have.
    Bounded scenes only (Blender's): a real capture is refused at setup (use poro-nerfacto).

    Coarse to fine: the grid starts at ``grid_resolutions[0]`` vertices per axis and is resampled to the next
    resolution at each step of ``grow_steps`` (:meth:`poro_nerfstudio.fields.voxel_field.VoxelField.grow`; exact when each
    ``R' - 1`` is a multiple of the previous ``R - 1``); the optimiser's moments follow the grid.
    """

    _target: Type = field(default_factory=_model_class)
    sh_degree: int = 2
    """Spherical-harmonic bands of the colour: 2 is Plenoxels' degree 1 (4 coefficients per colour channel; 12 grid
    channels against 27 for Plenoxels' degree 2, ``sh_degree`` 3). Chosen for speed on a CPU (docs/design.md)."""
    grid_resolutions: Tuple[int, ...] = (65, 129, 257)
    """Vertices per axis of the voxel grid, coarse to fine (each > the previous one, >= 2). Each ``R - 1`` a multiple
    of the previous one's keeps growth exact."""
    grow_steps: Tuple[int, ...] = (150, 400)
    """Steps at which the grid grows to the next of ``grid_resolutions`` (one fewer than them, increasing). Sized for
    a 10-minute CPU run on lego_200 (about 1,500 steps; docs/design.md)."""
    tv_logit_mult: float = 1e-4
    """Weight of the total variation of the logit grid (:mod:`poro_nerfstudio.fields.total_variation`); 0: none."""
    tv_sh_mult: float = 1e-4
    """Weight of the total variation of the SH grid (summed over its channels); 0: none."""
    tv_vertices: int = 1 << 14
    """Vertices drawn at random per step for each total-variation term (Plenoxels: a fraction of the grid)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        res = tuple(self.grid_resolutions)
        bad = any(isinstance(r, bool) or not isinstance(r, int) or r < 2 for r in res)
        if not res or bad or list(res) != sorted(set(res)):
            raise ValueError(
                f"--pipeline.model.grid-resolutions must be increasing ints >= 2 (vertices per axis), got {res}; "
                "e.g. 65 129 257."
            )
        steps = tuple(self.grow_steps)
        if len(steps) != len(res) - 1 or any(s < 1 for s in steps) or list(steps) != sorted(set(steps)):
            raise ValueError(
                f"--pipeline.model.grow-steps must be {len(res) - 1} increasing steps >= 1 (one per growth between "
                f"--pipeline.model.grid-resolutions {res}), got {steps}."
            )
        for name in ("tv_logit_mult", "tv_sh_mult"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"--pipeline.model.{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}.")
        if self.tv_vertices < 0:
            raise ValueError(f"--pipeline.model.tv-vertices must be >= 0, got {self.tv_vertices}.")
        if self.field_activation != "porosity" or self.use_appearance_embedding:
            raise ValueError(
                "poro-plenoxels' voxel field has porosity logits and no appearance codes: leave "
                "--pipeline.model.field-activation at porosity and --pipeline.model.use-appearance-embedding False."
            )
        if self.bounded is False:
            raise ValueError(
                "poro-plenoxels is for bounded scenes (a voxel grid over the scene box, no contraction): "
                "--pipeline.model.bounded False is not supported. Use poro-nerfacto for real captures."
            )
