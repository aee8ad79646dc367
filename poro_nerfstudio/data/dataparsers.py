"""Data: the bundled default scene, and a checked Blender dataparser.

- ``BUNDLED_SCENE``: a 100x100 copy of the CC-0 Blender ``mic`` scene (50 train, 4 val and 25 test views, the test
  views being every 8th of the original 200), made by ``tools/make_bundled_scene.py``. With no ``--data``,
  ``ns-train poro-nerfacto`` trains on it.
- :class:`PoroAutoDataParserConfig`: the method's default; detects a Blender, nerfstudio or COLMAP folder, and checks
  a transforms file and its images before parsing (:mod:`poro_nerfstudio.data.checks`).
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

from poro_nerfstudio.data.checks import check_transforms

BUNDLED_SCENE = Path(__file__).resolve().parent / "scene_data" / "mic_100"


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
    """nerfstudio's Blender parser with input checks, ``test_every`` and float32 intrinsics."""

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
        check_transforms(transforms, image_suffix=".png")  # Blender's file_path has no extension
        outputs = super()._generate_dataparser_outputs(split)
        # nerfstudio's parser passes a numpy float64 focal length, so fx and fy come out float64 beside float32 poses;
        # ns-render spiral then fails in nerfstudio's viewmatrix (torch.cross of float32 and float64).
        cameras = outputs.cameras
        for name in ("fx", "fy", "cx", "cy"):
            setattr(cameras, name, getattr(cameras, name).float())
        if split == "test" and self.config.test_every > 1:
            keep = torch.arange(0, len(outputs.image_filenames), self.config.test_every)
            outputs.image_filenames = [outputs.image_filenames[int(i)] for i in keep]
            outputs.cameras = outputs.cameras[keep]
        return outputs


COLMAP_MODEL_DIRS = ("sparse/0", "colmap/sparse/0", "sparse")
"""Where :class:`PoroAutoDataParserConfig` looks for a COLMAP model (``cameras.bin`` or ``cameras.txt``), in order,
relative to ``--data``: COLMAP's own layout first, then ``ns-process-data``'s."""


def detect_layout(data: Path) -> tuple[str, Path]:
    """Which layout a ``--data`` path holds, and the path to hand to that layout's parser.

    - ``"blender"``: a folder with ``transforms_train.json`` (Blender-synthetic);
    - ``"nerfstudio"``: a folder with ``transforms.json``, or a ``.json`` file (``ns-process-data`` output);
    - ``"colmap"``: a folder with a COLMAP model in one of :data:`COLMAP_MODEL_DIRS` and an ``images/`` folder;
      the returned path is the model folder, relative to ``data``.

    Checked in that order (an ``ns-process-data`` folder holds both ``transforms.json`` and ``colmap/sparse/0``;
    its transforms win, as in nerfstudio). Raises ``ValueError`` naming what it looked for otherwise.

    Example: a folder holding ``sparse/0/cameras.bin`` and ``images/`` -> ``("colmap", Path("sparse/0"))``.
    """
    data = Path(data)
    if data.is_file() and data.suffix == ".json":
        return "nerfstudio", data
    if not data.is_dir():
        raise ValueError(
            f"--data {data} is neither a folder nor a transforms .json file. Pass a Blender scene folder "
            "(transforms_train.json), a nerfstudio capture (transforms.json, e.g. from ns-process-data) or a COLMAP "
            "folder (sparse/0 and images/), or leave --data out to use the bundled mic scene."
        )
    if (data / "transforms_train.json").is_file():
        return "blender", data
    if (data / "transforms.json").is_file():
        return "nerfstudio", data
    for model in COLMAP_MODEL_DIRS:
        if any((data / model / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            if not (data / "images").is_dir():
                raise ValueError(
                    f"--data {data} has a COLMAP model in {model}/ but no images/ folder beside it. Put the images "
                    "COLMAP registered in images/, or pass `colmap --images-path DIR` after the method's options."
                )
            return "colmap", Path(model)
    raise ValueError(
        f"--data {data}: no known layout. Looked for transforms_train.json (Blender), transforms.json (nerfstudio, "
        f"ns-process-data) and a COLMAP model (cameras.bin or cameras.txt in {', '.join(COLMAP_MODEL_DIRS)}). "
        "Run `ns-process-data images --data PHOTOS --output-dir CAPTURE` on a folder of photos first, or name a "
        "dataparser explicitly, e.g. `ns-train poro-nerfacto --data DIR nerfstudio-data`."
    )


def moved_bundled_scene(data: Path) -> Path:
    """The bundled scene, where a run saved before the stage subpackages names it (``poro_nerfstudio/scene_data/
    mic_100``, now ``poro_nerfstudio/data/scene_data/mic_100``); any other path unchanged."""
    if not Path(data).exists() and Path(data).parts[-3:] == ("poro_nerfstudio", "scene_data", "mic_100"):
        return BUNDLED_SCENE
    return data


@dataclass
class PoroAutoDataParserConfig(PoroBlenderDataParserConfig):
    """Reads ``--data`` in whichever layout it holds (see :func:`detect_layout`): Blender, nerfstudio or COLMAP.

    The layout picks the parser, each with its own defaults: :class:`PoroBlender` (white background, ``test_every``),
    nerfstudio's ``nerfstudio-data`` (orientation, centring and scale from the poses; the split from
    ``train_filenames``/``test_filenames`` when the json has them) and nerfstudio's ``colmap`` (every 8th image held
    out). An explicit dataparser subcommand (``blender-data``, ``nerfstudio-data``, ``colmap``, ...) replaces this one.
    """

    _target: Type = field(default_factory=lambda: PoroBlender)

    def resolved(self):
        """The concrete parser config for ``self.data``."""
        self.data = moved_bundled_scene(self.data)
        kind, path = detect_layout(self.data)
        if kind == "blender":
            return PoroBlenderDataParserConfig(data=self.data, alpha_color=self.alpha_color, test_every=self.test_every,
                                               scale_factor=self.scale_factor)
        if kind == "nerfstudio":
            from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

            check_transforms(path if path.suffix == ".json" else path / "transforms.json")

            return NerfstudioDataParserConfig(data=path)
        from nerfstudio.data.dataparsers.colmap_dataparser import ColmapDataParserConfig

        return ColmapDataParserConfig(data=self.data, colmap_path=path)

    def setup(self, **kwargs):
        return self.resolved().setup(**kwargs)


poro_blender_dataparser = DataParserSpecification(
    config=PoroBlenderDataParserConfig(),
    description="Blender-synthetic scenes, checked, with --test-every; defaults to poro_nerfstudio's bundled mic scene.",
)



poro_auto_dataparser = DataParserSpecification(
    config=PoroAutoDataParserConfig(),
    description="poro-nerfacto's default: reads a Blender, nerfstudio (transforms.json) or COLMAP folder, detected.",
)
