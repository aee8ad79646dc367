"""ns-render spiral's steps (nerfstudio 1.1.5 SpiralRender.main) on a stock nerfacto run of the bundled scene, up to
and including get_spiral_path; the datamanager is the single-process one the benchmark harness uses on CPU. Run from
the repository root with PYTHONPATH=. (it imports benchmarks.methods); AFTER_TRAINING_WORK is the scratch folder."""
import sys, traceback
from pathlib import Path
from benchmarks.methods import lpips_stubbed
from nerfstudio.cameras.camera_paths import get_spiral_path
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager
from nerfstudio.utils.eval_utils import eval_setup

import functools, torch
import os  # noqa: E402
WORK = Path(os.environ.get("AFTER_TRAINING_WORK", "."))  # the folder the README run and exports were made in
torch.load = functools.partial(torch.load, weights_only=False)  # our own checkpoint; stock nerfstudio's hold numpy

def vanilla(config):
    config.pipeline.datamanager._target = VanillaDataManager
    return config

with lpips_stubbed():
    _, pipeline, _, _ = eval_setup((WORK / "outputs_nerfacto/ns/nerfacto/run/config.yml"), test_mode="test",
                                   update_config_callback=vanilla)
print("model:", type(pipeline.model).__name__)
camera_start, _ = pipeline.datamanager.eval_dataloader.get_camera(image_idx=0)
print("camera dtypes: c2w", camera_start.camera_to_worlds.dtype, "fx", camera_start.fx.dtype)
try:
    get_spiral_path(camera_start, steps=72, radius=0.1)
    print("SPIRAL OK")
except Exception as e:
    print("SPIRAL FAILED:", type(e).__name__, e)
camera_start.fx = camera_start.fx.float(); camera_start.fy = camera_start.fy.float()
get_spiral_path(camera_start, steps=72, radius=0.1)
print("with fx, fy cast to float32: SPIRAL OK")
