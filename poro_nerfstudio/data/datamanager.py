"""A datamanager that records where the scene is.

:class:`PoroDataManagerConfig` is nerfstudio's ``VanillaDataManager`` (single process, right for a CPU), which also
records in the training dataset's metadata, from the training cameras (:mod:`poro_nerfstudio.data.scene`):

- whether the scene is bounded: true when every training camera lies outside the scene box, as in object-centric
  captures (Blender), false when cameras sit inside it (real captures, which nerfstudio's parsers scale into the
  box). The model turns contraction, appearance codes and its other per-scene defaults on or off from it, unless
  the user sets them;
- the region an unbounded scene's field resolves finely (:func:`poro_nerfstudio.data.scene.focus_region`), and how far
  in front of the cameras that scene starts (:func:`poro_nerfstudio.data.scene.focus_near_plane`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig

from poro_nerfstudio.data.scene import describe_scene


@dataclass
class PoroDataManagerConfig(VanillaDataManagerConfig):
    """nerfstudio's single-process datamanager, which also records where the scene is."""

    _target: Type = field(default_factory=lambda: PoroDataManager)


class PoroDataManager(VanillaDataManager):
    """``VanillaDataManager`` that writes ``poro_scene_bounded``, ``poro_scene_region`` and ``poro_scene_near`` into
    the training dataset's metadata (:func:`poro_nerfstudio.data.scene.describe_scene`)."""

    def create_train_dataset(self):
        dataset = super().create_train_dataset()
        dataset.metadata.update(describe_scene(dataset.cameras, dataset.scene_box.aabb))
        return dataset
