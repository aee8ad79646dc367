"""Data: the bundled default scene, and a checked Blender dataparser.

- ``BUNDLED_SCENE``: a 100x100 copy of the CC-0 Blender ``mic`` scene (50 train, 4 val and 25 test views, the test
  views being every 8th of the original 200), made by ``tools/make_bundled_scene.py``. With no ``--data``,
  ``ns-train poro-nerfacto`` trains on it.
- :class:`PoroBlenderDataParserConfig` (``poro-blender-data``): nerfstudio's Blender parser, plus a clear error when the
  data folder or a ``transforms_<split>.json`` is missing, and ``test_every`` to evaluate on every n-th test view
  (the project's benchmark protocol is every 8th).

This module must not import nerfstudio's datamanagers: nerfstudio imports it while it discovers dataparsers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Type

import torch

from nerfstudio.data.dataparsers.blender_dataparser import Blender, BlenderDataParserConfig
from nerfstudio.plugins.registry_dataparser import DataParserSpecification

BUNDLED_SCENE = Path(__file__).resolve().parent / "scene_data" / "mic_100"
SCENE_BOUNDED_KEY = "poro_scene_bounded"  # dataset metadata key: written by PoroDataManager, read by the model


@dataclass
class PoroBlenderDataParserConfig(BlenderDataParserConfig):
    """Blender-synthetic data (``transforms_{train,val,test}.json`` and RGBA PNGs), checked, with test subsampling."""

    _target: Type = field(default_factory=lambda: PoroBlender)
    data: Path = BUNDLED_SCENE
    """Folder with transforms_train.json, transforms_val.json and transforms_test.json. Default: the bundled mic scene."""
    test_every: int = 1
    """Keep every n-th view of the test split (8 gives the project's 25-view benchmark protocol on Blender scenes)."""

    def __post_init__(self) -> None:
        if self.test_every < 1:
            raise ValueError(f"--pipeline.datamanager.dataparser.test-every must be >= 1, got {self.test_every}.")


class PoroBlender(Blender):
    """nerfstudio's Blender parser with input checks and ``test_every``."""

    config: PoroBlenderDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train"):
        data = Path(self.data)
        if not data.is_dir():
            raise ValueError(
                f"--data {data} is not a folder. Pass a Blender-synthetic scene folder (one holding "
                "transforms_train.json), or leave --data out to use the bundled mic scene."
            )
        transforms = data / f"transforms_{split}.json"
        if not transforms.is_file():
            raise ValueError(
                f"--data {data} has no {transforms.name}; a Blender-synthetic scene folder needs "
                "transforms_train.json, transforms_val.json and transforms_test.json. For other captures pick "
                "another dataparser, e.g. `ns-train poro-nerfacto --data DIR nerfstudio-data`."
            )
        outputs = super()._generate_dataparser_outputs(split)
        if split == "test" and self.config.test_every > 1:
            keep = torch.arange(0, len(outputs.image_filenames), self.config.test_every)
            outputs.image_filenames = [outputs.image_filenames[int(i)] for i in keep]
            outputs.cameras = outputs.cameras[keep]
        return outputs


poro_blender_dataparser = DataParserSpecification(
    config=PoroBlenderDataParserConfig(),
    description="Blender-synthetic scenes, checked, with --test-every; defaults to poro_nerfstudio's bundled mic scene.",
)


