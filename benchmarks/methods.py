"""The methods the harness trains, as nerfstudio ``TrainerConfig``\\ s (:func:`build_config`), and the LPIPS stub.

Methods (:data:`METHODS`):

- ``poro-nerfacto-mse`` / ``poro-nerfacto-mle``: the installed ``poro-nerfacto`` entry point with
  ``pipeline.model.loss`` set to ``"mse"`` / ``"mle"``, and its own ``PoroBlenderDataParserConfig`` (a real capture:
  nerfstudio's ``NerfstudioDataParserConfig``).
- ``poro-plenoxels-mse`` / ``poro-plenoxels-mle``: the installed ``poro-plenoxels`` entry point, set up the same way
  (bounded scenes only: a real capture is refused).
- ``nerfacto``: nerfstudio's ``method_configs["nerfacto"]`` with ``pipeline.model.implementation = "torch"``
  (tiny-cuda-nn needs CUDA), ``mixed_precision = False``, and its ``ParallelDataManagerConfig`` (which spawns worker
  processes) replaced by the single-process ``VanillaDataManagerConfig`` with the same ray counts (4096 train and
  eval rays per batch) and ``BlenderDataParserConfig(alpha_color="white")`` (a real capture:
  ``NerfstudioDataParserConfig``). Everything else is nerfacto's default.
- ``nerfacto-tuned``: ``nerfacto`` plus :data:`NERFACTO_TUNED` (a bounded-scene, CPU-sized nerfacto). Its settings
  assume the Blender layout (near/far 2-6, no contraction, white background), so it refuses a real capture.

LPIPS: stock nerfacto builds torchmetrics' LPIPS in ``populate_modules``, which downloads AlexNet weights and crashes
offline. For the nerfacto methods only, and only while their pipeline is built, the class is replaced by a module
that returns 0 (:func:`lpips_stubbed`). nerfacto imports the class inside ``populate_modules``
(``from torchmetrics.image.lpip import ...``), so the stub is set on ``torchmetrics.image.lpip``, where that import
reads it. The harness never reports LPIPS; every nerfacto row says so in ``notes`` (:data:`LPIPS_NOTE`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from pathlib import Path
from typing import Any, Dict, Iterator, Optional

import torch

from benchmarks.scenes import is_real_capture

METHODS = ("poro-nerfacto-mse", "poro-nerfacto-mle", "nerfacto", "nerfacto-tuned", "poro-plenoxels-mse",
           "poro-plenoxels-mle")  # fmt: skip
PORO_METHODS = ("poro-nerfacto-mse", "poro-nerfacto-mle")
PLENOXELS_METHODS = ("poro-plenoxels-mse", "poro-plenoxels-mle")
NERFACTO_METHODS = ("nerfacto", "nerfacto-tuned")

LPIPS_NOTE = "LPIPS stubbed for nerfacto: weights not downloadable offline"
DATAMANAGER_NOTE = "nerfacto's ParallelDataManager replaced by the single-process VanillaDataManager (same ray counts)"

NERFACTO_TUNED: Dict[str, Any] = {
    "pipeline.datamanager.train_num_rays_per_batch": 1024,  # 4x more iterations per second than nerfacto's 4096
    "pipeline.datamanager.eval_num_rays_per_batch": 1024,
    "pipeline.model.num_levels": 12,  # a smaller hash grid: 12 levels of 2^15 entries, 16 to 1024 cells
    "pipeline.model.log2_hashmap_size": 15,
    "pipeline.model.max_res": 1024,  # about 2x the largest benchmark image (400 px), as poro-nerfacto's default
    "pipeline.model.num_proposal_samples_per_ray": (64, 32),  # nerfacto: (256, 96), sized for unbounded scenes
    "pipeline.model.num_nerf_samples_per_ray": 32,  # nerfacto: 48
    "pipeline.model.proposal_initial_sampler": "uniform",  # "piecewise" spaces samples for unbounded scenes
    "pipeline.model.near_plane": 2.0,  # the original NeRF's Blender bounds: cameras at radius 4, objects within 1.3
    "pipeline.model.far_plane": 6.0,
    "pipeline.model.disable_scene_contraction": True,  # bounded synthetic scene: the scene box is the whole world
    "pipeline.model.background_color": "white",  # the ground truth is composited on white
    "pipeline.model.use_appearance_embedding": False,  # synthetic renders: no per-image exposure changes
    "pipeline.model.camera_optimizer.mode": "off",  # Blender poses are exact
}
"""``nerfacto-tuned`` = ``nerfacto`` + these settings (dotted paths into the TrainerConfig)."""


def set_dotted(obj: Any, dotted: str, value: Any) -> None:
    """``set_dotted(cfg, "pipeline.model.num_levels", 12)`` sets ``cfg.pipeline.model.num_levels = 12``; a dict
    on the way is indexed by key (``"optimizers.fields.optimizer.lr"``)."""
    *parents, leaf = dotted.split(".")
    for name in parents:
        if isinstance(obj, dict):
            if name not in obj:
                raise AttributeError(f"no key {name!r} among {sorted(obj)} (from {dotted!r})")
            obj = obj[name]
        else:
            obj = getattr(obj, name)
    if not hasattr(obj, leaf):
        raise AttributeError(f"{type(obj).__name__} has no field {leaf!r} (from {dotted!r})")
    setattr(obj, leaf, value)


def build_config(
    method: str,
    scene: Path,
    output_dir: Path,
    *,
    device: str = "cpu",
    rays_per_batch: Optional[int] = None,
    seed: int = 42,
):
    """The TrainerConfig of ``method`` on the (protocol) ``scene``, writing under ``output_dir``. See the module doc.

    The returned config is a deep copy: nerfstudio's registered configs are never modified.
    """
    if method in PORO_METHODS or method in PLENOXELS_METHODS:
        config = _poro_config(method, Path(scene))
    elif method in NERFACTO_METHODS:
        config = _nerfacto_config(method, Path(scene))
    else:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}.")
    config.method_name = method
    config.output_dir = Path(output_dir)
    config.experiment_name = "ns"
    config.timestamp = "run"
    config.vis = "tensorboard"  # no viewer server; the harness writes no events itself
    config.logging.profiler = "none"
    config.logging.local_writer.enable = False
    config.machine.device_type = device.split(":")[0]
    config.machine.seed = seed
    config.mixed_precision = False
    if rays_per_batch is not None:
        config.pipeline.datamanager.train_num_rays_per_batch = rays_per_batch
        config.pipeline.datamanager.eval_num_rays_per_batch = rays_per_batch
    return config


def _poro_config(method: str, scene: Path):
    from importlib.metadata import entry_points

    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from poro_nerfstudio.data.dataparsers import PoroBlenderDataParserConfig

    name, loss = method.rsplit("-", 1)  # "poro-nerfacto" or "poro-plenoxels", and the loss
    if name == "poro-plenoxels" and is_real_capture(scene):
        raise ValueError(f"{method} is for bounded scenes (a voxel grid over the scene box); {scene} is a real capture.")
    (ep,) = [e for e in entry_points(group="nerfstudio.method_configs") if e.name == name]
    config = copy.deepcopy(ep.load().config)
    config.pipeline.datamanager.dataparser = PoroBlenderDataParserConfig(
        data=scene, alpha_color="white", test_every=1  # protocol_scene already kept every 8th view
    ) if not is_real_capture(scene) else NerfstudioDataParserConfig(data=scene)
    config.pipeline.model.loss = loss
    return config


def _nerfacto_config(method: str, scene: Path):
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
    from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    config = copy.deepcopy(method_configs["nerfacto"])
    parallel = config.pipeline.datamanager
    config.pipeline.datamanager = VanillaDataManagerConfig(
        dataparser=BlenderDataParserConfig(data=scene, alpha_color="white")
        if not is_real_capture(scene) else NerfstudioDataParserConfig(data=scene),
        train_num_rays_per_batch=parallel.train_num_rays_per_batch,
        eval_num_rays_per_batch=parallel.eval_num_rays_per_batch,
    )  # fmt: skip
    config.pipeline.model.implementation = "torch"
    if method == "nerfacto-tuned":
        if is_real_capture(scene):
            raise ValueError(f"nerfacto-tuned is tuned for bounded Blender scenes; {scene} is a real capture.")
        for dotted, value in NERFACTO_TUNED.items():
            set_dotted(config, dotted, value)
    return config


def model_settings(config: Any) -> Dict[str, str]:
    """Every field of ``config.pipeline.model`` as text: a run records them when it starts, and a resume that finds
    others (a default changed since, which the run id cannot see) stops instead of mixing two models in one run."""
    model = config.pipeline.model
    return {f.name: repr(getattr(model, f.name)) for f in dataclasses.fields(model) if f.name != "_target"}


def samples_per_ray_from_config(model_config: Any) -> Dict[str, Optional[float]]:
    """nerfacto's fixed sample counts per ray (its outputs do not report them)."""
    return {
        "samples_per_ray": float(model_config.num_nerf_samples_per_ray),
        "proposal_samples_per_ray": float(sum(model_config.num_proposal_samples_per_ray)),
    }


class _ZeroLPIPS(torch.nn.Module):
    """Stands in for torchmetrics' LPIPS, whose AlexNet weights cannot be downloaded offline: returns 0."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()

    def forward(self, *args: Any, **kwargs: Any) -> torch.Tensor:
        return torch.zeros(())


@contextlib.contextmanager
def lpips_stubbed() -> Iterator[None]:
    """Replace ``torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity`` by :class:`_ZeroLPIPS` inside."""
    import torchmetrics.image.lpip as lpip

    original = lpip.LearnedPerceptualImagePatchSimilarity
    lpip.LearnedPerceptualImagePatchSimilarity = _ZeroLPIPS  # type: ignore[misc]
    try:
        yield
    finally:
        lpip.LearnedPerceptualImagePatchSimilarity = original  # type: ignore[misc]
