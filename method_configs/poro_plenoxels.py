"""The ``poro-plenoxels`` method: registered with nerfstudio through the ``nerfstudio.method_configs`` entry point.

poro-nerfacto's trainer config (:mod:`poro_nerfstudio.method_configs.poro_nerfacto`: CPU defaults, datamanager,
checkpoints, run length) with the voxel model of :class:`poro_nerfstudio.models.poro_plenoxels.PoroPlenoxelsModel` and
one :class:`poro_nerfstudio.engine.row_adam.RowSparseAdam` with exponential decay per grid.
"""

from __future__ import annotations

import copy

from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.plugins.types import MethodSpecification

from poro_nerfstudio.method_configs.poro_nerfacto import poro_nerfacto
from poro_nerfstudio.models.poro_plenoxels import PoroPlenoxelsModelConfig, RowSparseAdamOptimizerConfig


def _grid_optimizer() -> dict:
    return {
        "optimizer": RowSparseAdamOptimizerConfig(lr=0.3, eps=1e-15),  # lego_200, 60 s: 24.8 dB against 0.1's 22.9
        "scheduler": ExponentialDecaySchedulerConfig(lr_final=0.03, max_steps=5000),
    }


_config = copy.deepcopy(poro_nerfacto.config)
_config.method_name = "poro-plenoxels"
_config.pipeline.model = PoroPlenoxelsModelConfig()
_config.optimizers = {
    "voxel_logits": _grid_optimizer(),
    "voxel_sh": _grid_optimizer(),
    "camera_opt": {
        "optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15),
        "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=5000),
    },
}

poro_plenoxels = MethodSpecification(
    config=_config,
    description="A Plenoxel-like voxel grid of porosity logits and SH colour (no MLP) in poro-nerfacto's pipeline; "
    "bounded scenes, CPU.",
)
