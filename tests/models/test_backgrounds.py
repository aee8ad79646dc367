"""Tier 4, wiring: every ``--pipeline.model.background-color`` the config accepts trains and evaluates under both
losses (a test per option and loss).

Each test trains three steps of poro-nerfacto on the bundled scene (a tiny model: this checks the wiring, not
quality) through :class:`poro_nerfstudio.engine.trainer.PoroTrainer`, whose guard stops on a non-finite loss or gradient,
then renders one evaluation view through nerfstudio's ``get_eval_image_metrics_and_images``. The options are read
from the config (``model_config.BACKGROUNDS``), so a new one gets its tests without an edit here.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import torch

from poro_nerfstudio.models.poro_nerfacto_config import BACKGROUNDS


def trained_pipeline(tmp_path: Path, background: str, loss: str):
    """The pipeline after three training steps with ``background`` and ``loss``, and each step's loss terms."""
    from nerfstudio.plugins.registry import discover_methods

    config = copy.deepcopy(discover_methods()[0]["poro-nerfacto"])
    config.output_dir, config.timestamp, config.vis = tmp_path, "run", "tensorboard"
    config.max_num_iterations, config.steps_per_save = 3, 10**6
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**6
    config.pipeline.datamanager.train_num_rays_per_batch = 256
    model = config.pipeline.model
    model.num_levels, model.grid_resolution, model.delta0 = 4, 16, 0.05
    model.background_color, model.loss = background, loss
    if background == "black":  # the bundled RGBA images, composited on black (on white, black is refused)
        config.pipeline.datamanager.dataparser.alpha_color = "black"
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    losses: dict = {}
    compute = trainer.pipeline.get_train_loss_dict

    def recorded(step: int):
        out = compute(step=step)
        losses[step] = {k: v.detach().clone() for k, v in out[1].items()}
        return out

    trainer.pipeline.get_train_loss_dict = recorded
    trainer.train()
    return trainer.pipeline, losses


@pytest.mark.parametrize("loss", ["mse", "mle"])
@pytest.mark.parametrize("background", BACKGROUNDS)
def test_background_trains_and_evaluates(tmp_path: Path, background: str, loss: str):
    pipeline, losses = trained_pipeline(tmp_path, background, loss)
    assert sorted(losses) == [0, 1, 2]
    for step, terms in losses.items():
        assert terms and all(torch.isfinite(v).all() for v in terms.values()), (step, terms)
    resolved = pipeline.model.background_color
    assert resolved == ("white" if background == "auto" else background), "auto is white on the bounded scene"
    metrics, images = pipeline.get_eval_image_metrics_and_images(step=3)
    assert math.isfinite(metrics["psnr"]) and math.isfinite(metrics["ssim"]), metrics
    image = images["img"]
    height = int(pipeline.datamanager.eval_dataset.cameras.height[0])
    assert image.shape[0] == height and image.shape[-1] == 3 and torch.isfinite(image).all()
