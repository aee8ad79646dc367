"""Runs saved before the stage subpackages still load: their ``config.yml`` names the flat modules of that time
(``poro_nerfstudio.model_config``, ``poro_nerfstudio.data``, ...), and the bundled scene's old path."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest
import yaml

import poro_nerfstudio
from poro_nerfstudio.data.dataparsers import BUNDLED_SCENE, moved_bundled_scene


@pytest.mark.parametrize("old, new", sorted(poro_nerfstudio._MOVED.items()))
def test_an_old_module_name_imports_the_module_it_became(old, new):
    assert importlib.import_module(f"poro_nerfstudio.{old}") is importlib.import_module(f"poro_nerfstudio.{new}")


def test_an_old_runs_config_builds_todays_classes():
    from nerfstudio.plugins.registry import discover_methods

    config = discover_methods()[0]["poro-nerfacto"]
    text = yaml.dump(config)
    old = {"models.poro_nerfacto_config": "model_config", "models.poro_nerfacto": "model",
           "data.dataparsers": "data", "data.datamanager": "datamanager", "engine.trainer": "trainer"}  # fmt: skip
    for new_name, old_name in old.items():
        text = text.replace(f"poro_nerfstudio.{new_name}.", f"poro_nerfstudio.{old_name}.")
    assert re.search(r"poro_nerfstudio\.model_config\.PoroNerfactoModelConfig", text)
    loaded = yaml.load(text, Loader=yaml.Loader)
    assert type(loaded.pipeline.model) is type(config.pipeline.model)
    assert type(loaded.pipeline.datamanager.dataparser) is type(config.pipeline.datamanager.dataparser)
    assert type(loaded) is type(config)


def test_the_bundled_scenes_old_path_is_found_and_others_are_left_alone(tmp_path: Path):
    assert moved_bundled_scene(Path("/somewhere/poro_nerfstudio/scene_data/mic_100")) == BUNDLED_SCENE
    assert moved_bundled_scene(tmp_path / "mic_100") == tmp_path / "mic_100"
    assert moved_bundled_scene(BUNDLED_SCENE) == BUNDLED_SCENE
