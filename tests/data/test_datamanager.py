"""The datamanager's batch size follows the device when left unset (``data.datamanager.rays_per_batch_for``)."""

from __future__ import annotations

import pytest
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager

from poro_nerfstudio.data.datamanager import PoroDataManager, PoroDataManagerConfig, rays_per_batch_for


@pytest.mark.parametrize("device, rays", [("cpu", 2048), ("cuda", 4096), ("cuda:1", 4096)])
def test_rays_per_batch_follow_the_device(device, rays):
    assert rays_per_batch_for(device) == rays


@pytest.mark.parametrize("given, device, expected", [(None, "cpu", 2048), (None, "cuda", 4096), (512, "cuda", 512)])
def test_the_datamanager_resolves_the_batch_before_nerfstudio_reads_it(monkeypatch, given, device, expected):
    seen = {}

    def nerfstudios_init(self, config, device="cpu", *args, **kwargs):  # the pixel sampler is built from this value
        seen["rays"], seen["device"] = config.train_num_rays_per_batch, device

    monkeypatch.setattr(VanillaDataManager, "__init__", nerfstudios_init)
    PoroDataManager(PoroDataManagerConfig(train_num_rays_per_batch=given), device=device)
    assert seen == {"rays": expected, "device": device}


def test_train_image_scale_halves_until_the_longer_side_fits():
    from poro_nerfstudio.data.datamanager import train_image_scale

    assert train_image_scale(1600, 1200, 800) == 0.5
    assert train_image_scale(1601, 1200, 800) == 0.25
    assert train_image_scale(504, 378, 800) == 1.0
    assert train_image_scale(800, 800, 800) == 1.0
    assert train_image_scale(4000, 3000, None) == 1.0


def test_a_large_capture_trains_downscaled_and_evaluates_at_its_size(tmp_path, capsys):
    """A 96x72 capture with train_max_side 48: the training images and cameras at half size (the pixels Pillow's
    filter gives), the evaluation images at their own, and the training focal the model reads is the half-size one."""
    import numpy as np
    from PIL import Image

    from benchmarks.forward_capture import write_capture
    from poro_nerfstudio.data.dataparsers import PoroAutoDataParserConfig
    from poro_nerfstudio.data.scene import SCENE_FOCAL_KEY

    folder = write_capture(tmp_path / "capture", width=96, views=10, supersample=1)
    config = PoroDataManagerConfig(dataparser=PoroAutoDataParserConfig(data=folder), train_max_side=48)
    manager = config.setup(device="cpu", test_mode="test")
    printed = " ".join(capsys.readouterr().out.split())
    assert "Training on the images at 0.5 of their size: 48x36 (--pipeline.datamanager.train-max-side 48)" in printed
    train, evaluation = manager.train_dataset, manager.eval_dataset
    assert (int(train.cameras.width[0]), int(train.cameras.height[0])) == (48, 36)
    assert (int(evaluation.cameras.width[0]), int(evaluation.cameras.height[0])) == (96, 72)
    assert train[0]["image"].shape == (36, 48, 3) and evaluation[0]["image"].shape == (72, 96, 3)
    expected = np.asarray(Image.open(train.image_filenames[0]).resize((48, 36), Image.Resampling.BILINEAR)) / 255.0
    np.testing.assert_allclose(train[0]["image"].numpy(), expected, atol=1e-6)
    assert train.metadata[SCENE_FOCAL_KEY] == pytest.approx(float(evaluation.cameras.fx[0]) / 2)
