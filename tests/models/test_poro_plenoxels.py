"""poro-plenoxels' setup: it refuses what it cannot train, before the first step, naming the fix."""

from __future__ import annotations

import pytest
import torch
import torch.distributed as dist
from nerfstudio.data.scene_box import SceneBox

from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY
from poro_nerfstudio.models.poro_plenoxels import PoroPlenoxelsModelConfig


def setup(metadata):
    cfg = PoroPlenoxelsModelConfig(grid_resolutions=(9, 17), grow_steps=(1,))
    return cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.5] * 3, [1.5] * 3])), num_train_data=2, metadata=metadata)


def test_several_processes_are_refused_with_the_fix(monkeypatch):
    """Under DDP (world size 2) the sparse voxel gradients would not be reduced and a grown grid would not be
    followed: refused when the model is built, which the trainer does before any step."""
    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "get_world_size", lambda group=None: 2)
    with pytest.raises(ValueError, match=r"one process only, but this run has 2 .*--machine.num-devices 1"):
        setup({SCENE_BOUNDED_KEY: True})


def test_one_process_and_a_bounded_scene_build():
    model = setup({SCENE_BOUNDED_KEY: True})
    assert model.field.grid_resolution == 9


def test_an_unbounded_scene_is_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"unbounded .*--pipeline.model.bounded True"):
        setup({SCENE_BOUNDED_KEY: False})
