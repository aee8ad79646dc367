"""A datamanager that records where the scene is.

:class:`PoroDataManagerConfig` is nerfstudio's ``VanillaDataManager`` (single process, right for a CPU), which also
records in the training dataset's metadata, from the training cameras (:mod:`poro_nerfstudio.data.scene`):

- whether the scene is bounded: true when every training camera lies outside the scene box, as in object-centric
  captures (Blender), false when cameras sit inside it (real captures, which nerfstudio's parsers scale into the
  box). The model turns contraction, appearance codes and its other per-scene defaults on or off from it, unless
  the user sets them;
- the region an unbounded scene's field resolves finely (:func:`poro_nerfstudio.data.scene.focus_region`), and how far
  in front of the cameras that scene starts (:func:`poro_nerfstudio.data.scene.focus_near_plane`).

Its batch size follows the device when left unset (:func:`rays_per_batch_for`). It trains on a capture's images
downscaled by powers of 2 until their longer side is at most ``train_max_side`` (:func:`train_image_scale`; Pillow's
filter, in memory: the capture's folder is not touched), and evaluates on them at their own size.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Type, Union

import torch

from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig

from poro_nerfstudio.data.scene import describe_scene

CPU_RAYS_PER_BATCH = 2048  # on a CPU more, cheaper steps beat fewer big ones early on (docs/defaults.md)
CUDA_RAYS_PER_BATCH = 4096  # nerfacto's


def train_image_scale(width: int, height: int, max_side: Optional[int]) -> float:
    """The factor ``2^-k`` (k >= 0 the least) that brings ``max(width, height)`` to at most ``max_side``; 1 for None.

    Example: DTU's 1600x1200 photos with 800: 0.5 (800x600); horns' 504x378 and Blender's 800x800: 1."""
    scale = 1.0
    while max_side is not None and max(width, height) * scale > max_side:
        scale /= 2
    return scale


def rays_per_batch_for(device: Union[str, torch.device]) -> int:
    """The training batch when ``--pipeline.datamanager.train-num-rays-per-batch`` is unset: 2048 rays on a CPU,
    nerfacto's 4096 on any other device."""
    return CPU_RAYS_PER_BATCH if torch.device(device).type == "cpu" else CUDA_RAYS_PER_BATCH


@dataclass
class PoroDataManagerConfig(VanillaDataManagerConfig):
    """nerfstudio's single-process datamanager, which also records where the scene is."""

    _target: Type = field(default_factory=lambda: PoroDataManager)
    train_num_rays_per_batch: Optional[int] = None  # type: ignore[assignment]
    """Rays per training batch. None: by device, 2048 on a CPU, 4096 (nerfacto's) on a GPU."""
    train_max_side: Optional[int] = 800
    """Train on the images downscaled by powers of 2 until their longer side is at most this many pixels (None: as
    they are); evaluation and ``ns-eval`` keep their size. docs/defaults.md has the measurement."""


class PoroDataManager(VanillaDataManager):
    """``VanillaDataManager`` that writes ``poro_scene_bounded``, ``poro_scene_region`` and ``poro_scene_near`` into
    the training dataset's metadata (:func:`poro_nerfstudio.data.scene.describe_scene`)."""

    def __init__(self, config: PoroDataManagerConfig, device: Union[torch.device, str] = "cpu", *args, **kwargs):
        if config.train_num_rays_per_batch is None:
            config.train_num_rays_per_batch = rays_per_batch_for(device)  # before nerfstudio's pixel sampler reads it
        super().__init__(config, device, *args, **kwargs)

    def create_train_dataset(self):
        outputs = self.train_dataparser_outputs
        factor = self.config.camera_res_scale_factor
        scale = train_image_scale(int(outputs.cameras.width.max() * factor), int(outputs.cameras.height.max() * factor),
                                  self.config.train_max_side)
        dataset = self.dataset_type(dataparser_outputs=outputs, scale_factor=factor * scale)
        if scale != 1.0:
            from nerfstudio.utils.rich_utils import CONSOLE

            CONSOLE.print(f"Training on the images at {scale:g} of their size: {int(dataset.cameras.width[0])}x"
                          f"{int(dataset.cameras.height[0])} (--pipeline.datamanager.train-max-side "
                          f"{self.config.train_max_side}); evaluation at their own size.")
        dataset.metadata.update(describe_scene(dataset.cameras, dataset.scene_box.aabb))
        return dataset
