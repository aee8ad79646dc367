"""A datamanager that records where the scene is.

:class:`PoroDataManagerConfig` is nerfstudio's ``VanillaDataManager`` (single process, right for a CPU), which also
records in the training dataset's metadata, from the training cameras (:mod:`poro_nerfstudio.scene`):

- whether the scene is bounded: true when every training camera lies outside the scene box, as in object-centric
  captures (Blender), false when cameras sit inside it (real captures, which nerfstudio's parsers scale into the
  box). The model turns contraction, appearance codes and pose refinement on or off from it, unless the user sets
  them;
- the region an unbounded scene's field resolves finely (:func:`poro_nerfstudio.scene.focus_region`), and how far
  in front of the cameras that scene starts (:func:`poro_nerfstudio.scene.focus_near_plane`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

import torch

from nerfstudio.cameras.cameras import CameraType
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig

from poro_nerfstudio.scene import (
    SCENE_BOUNDED_KEY,
    SCENE_NEAR_KEY,
    SCENE_REGION_KEY,
    cameras_outside_box,
    focus_near_plane,
    focus_region,
)


@dataclass
class PoroDataManagerConfig(VanillaDataManagerConfig):
    """nerfstudio's single-process datamanager, which also records where the scene is."""

    _target: Type = field(default_factory=lambda: PoroDataManager)


class PoroDataManager(VanillaDataManager):
    """``VanillaDataManager`` that writes ``poro_scene_bounded``, ``poro_scene_region`` and ``poro_scene_near`` into
    the training dataset's metadata."""

    def create_train_dataset(self):
        dataset = super().create_train_dataset()
        cameras = dataset.cameras
        aabb = dataset.scene_box.aabb.float()
        dataset.metadata[SCENE_BOUNDED_KEY] = cameras_outside_box(cameras.camera_to_worlds[:, :3, 3], aabb)
        half_width = torch.maximum(cameras.cx, cameras.width - cameras.cx) / cameras.fx
        half_height = torch.maximum(cameras.cy, cameras.height - cameras.cy) / cameras.fy
        tan_half_fov = torch.maximum(half_width, half_height).reshape(-1).float()
        perspective = bool((cameras.camera_type == CameraType.PERSPECTIVE.value).all())
        # The focus region reads pinhole fields of view; other camera models keep the parser's box.
        region = focus_region(cameras.camera_to_worlds.float(), tan_half_fov, aabb) if perspective else aabb.clone()
        dataset.metadata[SCENE_REGION_KEY] = region
        dataset.metadata[SCENE_NEAR_KEY] = focus_near_plane(
            cameras.camera_to_worlds.float(), region, fallback=bool(torch.equal(region, aabb))
        )
        return dataset
