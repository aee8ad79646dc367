"""Every error that names a fix: the fix, typed as the message spells it, gets through ``ns-train``'s own parser and
past the error (docs/bad_input.md).

For each case the bad options raise (the message is read from the exception), the fix is found in the message
exactly as written, then the bad options plus the fix go through the parser ``ns-train`` uses
(``tyro.cli(AnnotatedBaseConfigUnion, args=...)``, where a flag it does not know exits with status 2, "Unrecognized
options"), and the check that raised runs again on the config it built and passes.
"""

from __future__ import annotations

import re
import shlex
from typing import Callable, List

import pytest
import torch
import tyro
from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.data.scene_box import SceneBox

from poro_nerfstudio.data.checks import check_background_matches_images
from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY, SCENE_SPREAD_KEY
from poro_nerfstudio.engine.trainer import dataparser_subcommand
from poro_nerfstudio.models.scene_settings import resolve_scene_settings


def parse(args: List[str]):
    """``ns-train``'s command line, parsed as ``ns-train`` parses it (a SystemExit on an unknown flag)."""
    return tyro.cli(AnnotatedBaseConfigUnion, args=args)


def error_of(build: Callable[[], object]) -> str:
    with pytest.raises(ValueError) as raised:
        build()
    return str(raised.value)


def the_fix(message: str, pattern: str) -> List[str]:
    """The fix as the message spells it (between backticks when it quotes a whole command tail)."""
    found = re.search(pattern, message)
    assert found, f"the message does not name the fix {pattern!r}: {message}"
    return shlex.split(found.group(0).strip("`"))


def test_a_black_background_on_rgba_images_takes_the_dataparser_subcommand_it_names():
    bad = ["poro-nerfacto", "--pipeline.model.background-color", "black"]
    config = parse(bad)
    dataparser = config.pipeline.datamanager.dataparser
    dataset = InputDataset(dataparser.setup().get_dataparser_outputs("train"))
    message = error_of(lambda: check_background_matches_images(
        "black", dataset, dataparser=dataparser_subcommand(dataparser)))
    fix = the_fix(message, r"`poro-data --alpha-color black`")
    fixed = parse(bad + fix)  # the dataparser's options follow its subcommand
    assert fixed.pipeline.datamanager.dataparser.alpha_color == "black"
    dataparser = fixed.pipeline.datamanager.dataparser
    check_background_matches_images("black", InputDataset(dataparser.setup().get_dataparser_outputs("train")))
    with pytest.raises(SystemExit):  # what the message said before: not a flag ns-train knows
        parse(bad + ["--pipeline.datamanager.dataparser.alpha-color", "black"])


@pytest.mark.parametrize("bad, pattern, fix", [
    (["--pipeline.model.loss", "mse", "--pipeline.model.mle-start-step", "100"], r"--pipeline\.model\.loss mle", None),
    (["--pipeline.model.field-activation", "density", "--pipeline.model.loss", "mle"], r"--pipeline\.model\.loss mse",
     None),
    (["--pipeline.model.shell-cone-angle", "0.001", "--pipeline.model.cone-angle", "0.01"],
     r"--pipeline\.model\.shell-cone-angle \(0\.001\) must be 0 \(no shell\)", ["--pipeline.model.shell-cone-angle", "0"]),
])
def test_a_config_error_names_a_flag_that_parses_and_passes(bad, pattern, fix):
    """``fix`` None: the message holds the flag and value to type; else it names the flag and the value in words."""
    from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

    options = {flag.removeprefix("--pipeline.model.").replace("-", "_"): value for flag, value in zip(bad[::2], bad[1::2])}
    options = {k: (float(v) if k.endswith("angle") else int(v) if k.endswith("step") else v) for k, v in options.items()}
    message = error_of(lambda: PoroNerfactoModelConfig(**options))
    if fix is None:
        fix = the_fix(message, pattern)
    assert re.search(pattern, message), message
    parse(["poro-nerfacto", *bad, *fix])  # the later flag wins, as in argparse: no error, no exit


def test_a_shell_finer_than_the_scenes_cone_names_a_fix_that_passes():
    """Found only once the data is read (the scene's own cone angle); the named fix, 0 for no shell, resolves."""
    config = parse(["poro-nerfacto", "--pipeline.model.shell-cone-angle", "0.01"]).pipeline.model
    facing = {SCENE_BOUNDED_KEY: False, SCENE_SPREAD_KEY: 0.0}  # forward-facing: cone angle 1/32
    box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3])).aabb
    message = error_of(lambda: resolve_scene_settings(config, facing, box))
    assert "pass 0 for no shell" in message
    fixed = parse(["poro-nerfacto", "--pipeline.model.shell-cone-angle", "0.01",
                   "--pipeline.model.shell-cone-angle", "0"]).pipeline.model
    assert resolve_scene_settings(fixed, facing, box).shell_cone_angle == 0.0


@pytest.mark.parametrize("fix", [["--pipeline.model.focus-margin", "1"], ["--pipeline.model.focus-region", "False"],
                                 ["--pipeline.model.bounded", "True"], ["--max-skipped-steps", "1"],
                                 ["--load-dir", "outputs/mic/poro-nerfacto/main/nerfstudio_models"]])
def test_every_other_flag_a_message_names_parses(fix):
    """The flags the checkpoint-region, poro-plenoxels, skipped-steps and interrupt messages name, typed as named."""
    method = "poro-plenoxels" if "bounded" in fix[0] else "poro-nerfacto"
    parse([method, *fix])
