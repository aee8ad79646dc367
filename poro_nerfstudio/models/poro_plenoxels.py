"""poro-plenoxels: poro-nerfacto's pipeline on a Plenoxel-like voxel field, with total variation and growth.

One training step is poro-nerfacto's (:mod:`poro_nerfstudio.models.poro_nerfacto`: march in the occupancy grid, select samples in
rounds, composite in log space, MSE or MLE), on :class:`poro_nerfstudio.fields.voxel_field.VoxelField`: the logits and
the SH coefficients are trilinear interpolants of two grids, and the colour is ``sigmoid(SH . Y(d))``. Beside it:

- the loss adds ``tv_logit_mult`` and ``tv_sh_mult`` times the grids' total variation over ``tv_vertices`` random
  vertices each (:func:`poro_nerfstudio.fields.total_variation.total_variation`), in training only;
- a training callback, before each step and before the occupancy grid's update, grows the grid to the resolution
  of the step (:meth:`PoroPlenoxelsModel.resolution_at`) and hands the optimisers the new grids, their moments
  resampled with them (:func:`poro_nerfstudio.engine.row_adam.swap_parameter`); a run resumed past a growth step loads the grown grid, so the
  callback has nothing to do;
- each grid is its own parameter group (``voxel_logits``, ``voxel_sh``) with its own learning rate, for
  :class:`poro_nerfstudio.engine.row_adam.RowSparseAdam`.

The config (:class:`PoroPlenoxelsModelConfig`: every option beyond poro-nerfacto's, checked when built) and the
grids' optimiser config (:class:`RowSparseAdamOptimizerConfig`) follow the model in this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Tuple, Type

import torch.distributed as dist
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.engine.optimizers import OptimizerConfig

from poro_nerfstudio.engine.row_adam import RowSparseAdam, swap_parameter
from poro_nerfstudio.fields.hash_field import initial_logit
from poro_nerfstudio.fields.total_variation import random_vertices, total_variation
from poro_nerfstudio.fields.voxel_field import VoxelField
from poro_nerfstudio.models.poro_nerfacto import PoroNerfactoModel
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

GROUPS = ("voxel_logits", "voxel_sh")
"""The parameter groups, in :meth:`VoxelField.grids`'s order: each needs an optimiser in the method's config."""


class PoroPlenoxelsModel(PoroNerfactoModel):
    """The poro-plenoxels model. See the module docstring."""

    config: "PoroPlenoxelsModelConfig"  # defined below

    def _make_field(self, aabb: Tensor, diagonal: float) -> VoxelField:
        """The voxel field over the scene box, at the first of ``grid_resolutions``; unbounded scenes, and several
        processes (torch.distributed), are refused."""
        cfg = self.config
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            raise ValueError(
                f"poro-plenoxels trains on one process only, but this run has {dist.get_world_size()} "
                "(--machine.num-devices): its voxel grids take sparse gradients, which DistributedDataParallel does "
                "not reduce, and are replaced by larger ones when they grow, which DDP does not follow. Train it with "
                "--machine.num-devices 1, or use poro-nerfacto on several devices."
            )
        if not self.bounded:
            raise ValueError(
                "poro-plenoxels covers the scene box with a voxel grid and has no contraction, but this scene is "
                "unbounded (a training camera lies inside the box: a real capture). Train it with poro-nerfacto, or "
                "pass --pipeline.model.bounded True if the whole scene lies inside the box."
            )
        logit = initial_logit(diagonal, self.delta0, cfg.init_accumulation)
        return VoxelField(aabb, cfg.grid_resolutions[0], sh_degree=cfg.sh_degree, logit_init=logit)

    def field_description(self) -> str:
        res = self.config.grid_resolutions
        return f"voxel grid {res[0]}^3 vertices" + (f", growing to {res[-1]}^3" if len(res) > 1 else "")

    def resolution_at(self, step: int) -> int:
        """The grid's resolution for training step ``step``: ``grid_resolutions[i]`` for the ``i`` growth steps
        ``<= step``."""
        passed = sum(1 for s in self.config.grow_steps if step >= s)
        return self.config.grid_resolutions[passed]

    def update_to_step(self, step: int) -> None:
        """Only the loss's schedule (``mle_start_step``) follows the step alone here: the hash grid's level window
        (poro-nerfacto's) does not exist, and the grid's resolution comes with a checkpoint or from the growth
        callback, which needs the optimisers."""
        self.step = step

    def get_param_groups(self) -> Dict[str, List[Parameter]]:
        param_groups = {name: [grid] for name, grid in zip(GROUPS, self.field.grids())}
        self.camera_optimizer.get_param_groups(param_groups=param_groups)
        return param_groups

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        optimizers = training_callback_attributes.optimizers

        def grow_grid(step: int) -> None:
            target = self.resolution_at(step)
            if self.field.grid_resolution >= target:
                return
            before = self.field.grids()
            resample = self.field.grow(target)
            if optimizers is None:
                return
            for name, old, new in zip(GROUPS, before, self.field.grids()):
                swap_parameter(optimizers.optimizers[name], old, new, resample)
                optimizers.parameters[name] = [new]  # nerfstudio's copy of the groups (gradient clipping reads it)

        growth = TrainingCallback(
            where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], update_every_num_iters=1, func=grow_grid
        )
        return [growth, *super().get_training_callbacks(training_callback_attributes)]

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        cfg = self.config
        if not self.training or cfg.tv_vertices == 0:
            return loss_dict
        r = self.field.grid_resolution
        for key, mult, grid in (("tv_logit_loss", cfg.tv_logit_mult, self.field.logit_grid),
                                ("tv_sh_loss", cfg.tv_sh_mult, self.field.sh_grid)):  # fmt: skip
            if mult > 0:
                vertices = random_vertices(cfg.tv_vertices, r, device=grid.device)
                loss_dict[key] = mult * total_variation(grid, r, vertices)
        return loss_dict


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

    _target: Type = field(default_factory=lambda: PoroPlenoxelsModel)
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
