"""A datamanager that records whether a scene is bounded.

:class:`PoroDataManagerConfig` is nerfstudio's ``VanillaDataManager`` (single process, right for a CPU), which also
records in the dataset metadata whether the scene is bounded: true when every training camera lies outside the scene
box, as in object-centric captures (Blender), false when cameras sit inside it (real captures, which nerfstudio's
parsers scale into the box). The model turns contraction, appearance codes and pose refinement on or off from it,
unless the user sets them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

import torch

from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.scene_box import SceneBox

from poro_nerfstudio.data import SCENE_BOUNDED_KEY


def cameras_outside_box(camera_origins: torch.Tensor, scene_box: SceneBox) -> bool:
    """True when every camera origin lies strictly outside the axis-aligned scene box."""
    lo, hi = scene_box.aabb[0].to(camera_origins), scene_box.aabb[1].to(camera_origins)
    inside = ((camera_origins > lo) & (camera_origins < hi)).all(dim=-1)
    return bool(camera_origins.shape[0] > 0 and not inside.any())


@dataclass
class PoroDataManagerConfig(VanillaDataManagerConfig):
    """nerfstudio's single-process datamanager, which also records whether the scene is bounded."""

    _target: Type = field(default_factory=lambda: PoroDataManager)


class PoroDataManager(VanillaDataManager):
    """``VanillaDataManager`` that writes ``poro_scene_bounded`` into the training dataset's metadata."""

    def create_train_dataset(self):
        dataset = super().create_train_dataset()
        origins = dataset.cameras.camera_to_worlds[:, :3, 3]
        dataset.metadata[SCENE_BOUNDED_KEY] = cameras_outside_box(origins, dataset.scene_box)
        return dataset
