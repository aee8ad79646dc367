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
