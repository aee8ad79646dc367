"""The ``poro-nerfacto`` method: registered with nerfstudio through the ``nerfstudio.method_configs`` entry point.

Defaults suit a CPU: a single-process datamanager, no mixed precision, TensorBoard logging instead of the web viewer,
and the bundled 100x100 mic scene when no ``--data`` is given. ``--machine.device-type`` stays ``cuda`` so that a GPU
is used where there is one; :class:`poro_nerfstudio.engine.trainer.PoroTrainer` falls back to the CPU where there is none.
"""

from __future__ import annotations

from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from poro_nerfstudio.data.dataparsers import PoroAutoDataParserConfig
from poro_nerfstudio.data.datamanager import PoroDataManagerConfig
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig
from poro_nerfstudio.engine.adam_config import AdamBetasOptimizerConfig
from poro_nerfstudio.engine.trainer import PoroTrainerConfig

MAX_ITERATIONS = 6000
"""Cap on the automatic training length (``PoroTrainerConfig.train_epochs``: 2 passes over the training pixels,
at least 1000 iterations): the bundled scene trains 1000 iterations, lego_200 3,907, a 500 px real capture of
50 images the cap (about 45 min on 2 CPU cores at poro-nerfacto's ~0.45 s per step there)."""

poro_nerfacto = MethodSpecification(
    config=PoroTrainerConfig(
        method_name="poro-nerfacto",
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
                train_num_rays_per_batch=None,  # by device: 2048 on a CPU, 4096 on a GPU (rays_per_batch_for)
                eval_num_rays_per_batch=4096,
            ),
            model=PoroNerfactoModelConfig(),
        ),
        optimizers={
            "fields": {
                "optimizer": AdamBetasOptimizerConfig(lr=1e-2, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-3, max_steps=5000),
            },
            "camera_opt": {
                "optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=5000),
            },
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 13, quit_on_train_completion=True),
        vis="tensorboard",
    ),
    description="nerfacto with an optical-porosity field, an occupancy grid and no proposal networks; fast on CPU.",
)
