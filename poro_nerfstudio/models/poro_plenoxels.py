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
"""

from __future__ import annotations

from typing import Dict, List

from torch import Tensor
from torch.nn import Parameter

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation

from poro_nerfstudio.fields.hash_field import initial_logit
from poro_nerfstudio.models.poro_nerfacto import PoroNerfactoModel
from poro_nerfstudio.models.poro_plenoxels_config import PoroPlenoxelsModelConfig
from poro_nerfstudio.engine.row_adam import swap_parameter
from poro_nerfstudio.fields.total_variation import random_vertices, total_variation
from poro_nerfstudio.fields.voxel_field import VoxelField

GROUPS = ("voxel_logits", "voxel_sh")
"""The parameter groups, in :meth:`VoxelField.grids`'s order: each needs an optimiser in the method's config."""


class PoroPlenoxelsModel(PoroNerfactoModel):
    """The poro-plenoxels model. See the module docstring."""

    config: PoroPlenoxelsModelConfig

    def _make_field(self, aabb: Tensor, diagonal: float) -> VoxelField:
        """The voxel field over the scene box, at the first of ``grid_resolutions``; unbounded scenes are refused."""
        cfg = self.config
        if not self.bounded:
            raise ValueError(
                "poro-plenoxels covers the scene box with a voxel grid and has no contraction, but this scene is "
                "unbounded (a training camera lies inside the box: a real capture). Train it with poro-nerfacto, or "
                "pass --pipeline.model.bounded True if the whole scene lies inside the box."
            )
        logit = initial_logit(diagonal, self.delta0, cfg.init_accumulation)
        return VoxelField(aabb, cfg.grid_resolutions[0], sh_degree=cfg.sh_degree, logit_init=logit)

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
