"""The ``poro-plenoxels`` method: registered with nerfstudio through the ``nerfstudio.method_configs`` entry point.

poro-nerfacto's trainer, datamanager and CPU defaults (see :mod:`poro_nerfstudio.method_configs.poro_nerfacto`) with
the voxel field of :class:`poro_nerfstudio.plenoxels_model.PoroPlenoxelsModel`; its two grids each have their own
:class:`poro_nerfstudio.row_adam.RowSparseAdam` and exponential decay.
"""

from __future__ import annotations

from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from poro_nerfstudio.data import PoroAutoDataParserConfig
from poro_nerfstudio.datamanager import PoroDataManagerConfig
from poro_nerfstudio.method_configs.poro_nerfacto import MAX_ITERATIONS
from poro_nerfstudio.plenoxels_config import PoroPlenoxelsModelConfig, RowSparseAdamOptimizerConfig
from poro_nerfstudio.trainer import PoroTrainerConfig

poro_plenoxels = MethodSpecification(
    config=PoroTrainerConfig(
        method_name="poro-plenoxels",
        steps_per_eval_batch=500,
        steps_per_eval_image=500,
        steps_per_eval_all_images=1_000_000,  # whole-split evaluation is ns-eval's job, not training's
        steps_per_save=500,
        max_num_iterations=MAX_ITERATIONS,
        mixed_precision=False,
        save_only_latest_checkpoint=True,
        pipeline=VanillaPipelineConfig(
            datamanager=PoroDataManagerConfig(
                dataparser=PoroAutoDataParserConfig(),
                train_num_rays_per_batch=2048,
                eval_num_rays_per_batch=4096,
            ),
            model=PoroPlenoxelsModelConfig(),
        ),
        optimizers={
            "voxel_logits": {
                "optimizer": RowSparseAdamOptimizerConfig(lr=0.3, eps=1e-15),  # lego_200, 60 s: 24.8 dB against 0.1's 22.9
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=0.03, max_steps=5000),
            },
            "voxel_sh": {
                "optimizer": RowSparseAdamOptimizerConfig(lr=0.3, eps=1e-15),  # lego_200, 60 s: 24.8 dB against 0.1's 22.9
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=0.03, max_steps=5000),
            },
            "camera_opt": {
                "optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=5000),
            },
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 13, quit_on_train_completion=True),
        vis="tensorboard",
    ),
    description="A Plenoxel-like voxel grid of porosity logits and SH colour (no MLP) in poro-nerfacto's pipeline; "
    "bounded scenes, CPU.",
)
