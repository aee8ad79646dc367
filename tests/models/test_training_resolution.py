"""Cameras finer than the training cameras render at the training density, upsampled (models.training_resolution)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from nerfstudio.cameras.cameras import Cameras

from poro_nerfstudio.data.scene import SCENE_FOCAL_KEY
from poro_nerfstudio.models.training_resolution import TrainingResolutionRender, render_scale, upsample_outputs


def camera(width: int, height: int, fx: float) -> Cameras:
    return Cameras(camera_to_worlds=torch.eye(4)[None, :3], fx=fx, fy=fx, cx=width / 2, cy=height / 2, width=width,
                   height=height)


def test_render_scale_follows_the_focal_ratio():
    assert render_scale(1000.0, 1000.0) == 1.0
    assert render_scale(1400.0, 1000.0) == 1.0  # below 1.5x: every pixel its own ray
    assert render_scale(2000.0, 1000.0) == 0.5
    assert render_scale(4000.0, 1000.0) == 0.25
    assert render_scale(3000.0, 0.0) == 1.0  # no training focal known


def test_bilinear_upsampling_keeps_a_linear_image_and_the_range():
    """A ramp in x is reproduced exactly away from the border (half-pixel centres on both grids), and colours stay in
    [0, 1]; integer outputs pass through."""
    x = (torch.arange(8, dtype=torch.float64) + 0.5) / 8
    ramp = x[None, :, None].expand(4, 8, 1)
    up = upsample_outputs({"rgb": ramp, "ids": torch.zeros(4, 8, 1, dtype=torch.long)}, 8, 16)
    fine = (torch.arange(16, dtype=torch.float64) + 0.5) / 16
    torch.testing.assert_close(up["rgb"][:, 1:-1, 0], fine[1:-1].expand(8, 14))
    assert up["ids"].shape == (4, 8, 1)
    noisy = upsample_outputs({"rgb": torch.rand(5, 7, 3)}, 20, 28)["rgb"]
    assert noisy.min() >= 0 and noisy.max() <= 1 and noisy.shape == (20, 28, 3)


class _Render:
    """nerfstudio's render, recorded: the size of each camera asked for, and an image of that size."""

    def __init__(self):
        self.asked = []

    def get_outputs_for_camera(self, camera, obb_box=None):
        h, w = int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0])
        self.asked.append((w, h, float(camera.fx.reshape(-1)[0])))
        return {"rgb": torch.rand(h, w, 3), "depth": torch.rand(h, w, 1)}


class _Model(TrainingResolutionRender, _Render):
    def __init__(self, train_fx: float, on: bool = True):
        super().__init__()
        self.kwargs = {"metadata": {SCENE_FOCAL_KEY: train_fx}}
        self.config = SimpleNamespace(upsample_finer_cameras=on)


@pytest.mark.parametrize("on", [True, False])
def test_a_full_size_camera_of_a_downscaled_run_renders_at_the_training_density(on):
    model = _Model(train_fx=400.0, on=on)
    out = model.get_outputs_for_camera(camera(160, 120, 800.0))
    assert out["rgb"].shape == (120, 160, 3) and out["depth"].shape == (120, 160, 1)
    assert model.asked == ([(80, 60, 400.0)] if on else [(160, 120, 800.0)])
    model.asked.clear()
    model.get_outputs_for_camera(camera(80, 60, 400.0))  # a camera at the training density: as it is
    assert model.asked == [(80, 60, 400.0)]
