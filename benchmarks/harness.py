"""Benchmark harness: train nerfstudio methods in-process for fixed training-time budgets and evaluate them.

A *run* is one method on one scene. It trains through nerfstudio's own objects (``TrainerConfig.setup`` and
``Trainer.setup``), one iteration at a time, as ``Trainer.train`` does minus the viewer and the logging, and the
clock (``time.perf_counter``) runs around exactly one iteration:

.. code-block:: text

    pipeline.train(); BEFORE_TRAIN_ITERATION callbacks; trainer.train_iteration(step); AFTER_TRAIN_ITERATION callbacks

At each *point* (cumulative training seconds, or iterations with ``unit="steps"``) the clock stops and the run is
evaluated on the benchmark protocol's test views (white background, every 8th of the 200 Blender test views, 25
views, the same for every method; a per-method subset of them where evaluation is slow):

- test PSNR and SSIM (torchmetrics, ``data_range=1``) against the RGBA ground truth composited on white, the mean
  of the per-view values; the per-view PSNRs are kept so that two runs can be compared on their common views;
- render seconds per view (median over the views, with ``model.get_outputs_for_camera``);
- training rays per second since the previous point;
- samples per ray: poro-nerfacto reports them per pixel (``samples_per_ray`` after skipping and early termination,
  ``marched_samples_per_ray`` before early termination, ``useful_samples_per_ray`` those with weight above 1e-4);
  nerfacto's are fixed by its config;
- geometry from the ground-truth alpha: silhouette error ``mean |acc - alpha|``, floater mass ``mean(acc where
  alpha == 0)`` (for every method that outputs ``accumulation``), and the mean entropy of the termination
  distribution over object pixels (``alpha > 0.5``) where the model outputs ``weight_entropy`` (poro-nerfacto).

Methods (:data:`METHODS`):

- ``poro-nerfacto-mse`` / ``poro-nerfacto-mle``: the installed ``poro-nerfacto`` entry point with
  ``pipeline.model.loss`` set to ``"mse"`` / ``"mle"``, and its own ``PoroBlenderDataParserConfig``.
- ``nerfacto``: nerfstudio's ``method_configs["nerfacto"]`` with ``pipeline.model.implementation = "torch"``
  (tiny-cuda-nn needs CUDA), ``mixed_precision = False``, and its ``ParallelDataManagerConfig`` (which spawns worker
  processes) replaced by the single-process ``VanillaDataManagerConfig`` with the same ray counts (4096 train and
  eval rays per batch) and ``BlenderDataParserConfig(alpha_color="white")``. Everything else is nerfacto's default.
- ``nerfacto-tuned``: ``nerfacto`` plus :data:`NERFACTO_TUNED` (a bounded-scene, CPU-sized nerfacto).

LPIPS: stock nerfacto builds torchmetrics' LPIPS in ``populate_modules``, which downloads AlexNet weights and crashes
offline. For the nerfacto methods only, and only while their pipeline is built, the class is replaced by a module
that returns 0 (:func:`lpips_stubbed`). nerfacto imports the class inside ``populate_modules``
(``from torchmetrics.image.lpip import ...``), so the stub is set on ``torchmetrics.image.lpip``, where that import
reads it. The harness never reports LPIPS; every nerfacto row says so in ``notes`` (:data:`LPIPS_NOTE`).

Host memory: poro-nerfacto's model applies :func:`poro_nerfstudio.host_memory.retain_freed_memory` (glibc keeps freed
memory for reuse: 1.37x over the first 160 training steps on lego_200, ``results/host_memory.md``). The
setting is process-wide and cannot be undone, so in one harness process a nerfacto run after a poro-nerfacto run
would have it and one before would not. The harness applies it at the start of every run, for every method, so that
all of them train under the same malloc whatever their order; nerfacto's run id records it (``host_memory`` in its
fingerprint), so nerfacto rows measured before (without it) are not taken for rows measured with it.

Resume and skip: each run has a folder under ``runs_dir`` holding ``state.json`` (steps done, cumulative training
seconds, the rows evaluated so far) and the checkpoint of its last point, both written atomically (a temporary file
and ``os.replace``). A run whose requested points are all evaluated is skipped without building anything; an
interrupted run resumes from its last point's checkpoint (the training time since that point is lost, not counted);
asking for later points extends a finished run. A point earlier than the run's progress cannot be evaluated any more
and is reported as not evaluated. Settings that change results (method, scene, rays, seed, device, views, unit,
overrides) are hashed into the run folder's name, so a changed setting starts a new run instead of resuming a
different one. The model's defaults are not in the name, but each run records every model setting when it starts
(``model_settings`` in ``state.json``): a run whose settings differ from the method's now, because a default changed,
stops with the fields named, whether it would be resumed or only reported. The code is not checked: each row records
the commit it was evaluated at, and a run whose rows come from another commit is reused with a warning (delete its
folder to retrain).

Where it breaks: the clock measures wall time on a machine other processes may share; wrap every timing run in
``flock /tmp/poro_bench.lock``. A resumed run re-seeds its random state, so it is not bit-identical to an
uninterrupted one. Points are reached at iteration boundaries, so a row's ``train_time_s`` is above its point by up
to one iteration; curves and ratios use ``train_time_s``. The first iteration carries one-off costs (lazy
initialisation; poro-nerfacto's first occupancy-grid update visits every cell) and took 20-60 s on the shared 2-core
machine, so a tiny budget can be passed by one iteration: such a point is not evaluated and the reports say so.

Usage (the quick mode trains every method on the bundled 100x100 mic scene for 20 s and 40 s)::

    flock /tmp/poro_bench.lock .venv/bin/python benchmarks/harness.py --quick
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import datetime
import gc
import hashlib
import io
import json
import math
import os
import platform
import random
import re
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA_ROOT = REPO.parent / "shared" / "data"  # the scenes' folder beside the repo; pass --data-root to change
DEFAULT_RUNS_DIR = REPO / "benchmarks" / "runs"  # git-ignored: checkpoints and per-run state
DEFAULT_RESULTS_DIR = REPO / "benchmarks" / "results"

METHODS = ("poro-nerfacto-mse", "poro-nerfacto-mle", "nerfacto", "nerfacto-tuned")
PORO_METHODS = ("poro-nerfacto-mse", "poro-nerfacto-mle")
NERFACTO_METHODS = ("nerfacto", "nerfacto-tuned")

METHOD_COLOURS = {"poro-nerfacto-mse": "C0", "poro-nerfacto-mle": "C1", "nerfacto": "C2", "nerfacto-tuned": "C3"}
PROTOCOL_EVERY = 8  # the benchmark protocol: every 8th of the 200 Blender test views (r_0, r_8, ..., r_192)
PROTOCOL_VIEWS = 25  # 200 / 8
OBJECT_ALPHA = 0.5  # a pixel is "object" for the entropy mean when its ground-truth alpha is above this
LPIPS_NOTE = "LPIPS stubbed for nerfacto: weights not downloadable offline"
DATAMANAGER_NOTE = "nerfacto's ParallelDataManager replaced by the single-process VanillaDataManager (same ray counts)"

BENCHMARK_POINTS_S = "60,120,300,600,1200,1800"  # the scoreboard's and the ablation's default points: shared runs
QUICK_POINTS_S = (20.0, 40.0)  # quick mode: two tiny budgets, enough to see every stage run once per method
QUICK_EVAL_VIEWS = {"poro-nerfacto-mse": 2, "poro-nerfacto-mle": 2, "nerfacto": 1, "nerfacto-tuned": 1}
"""Quick-mode views per method: stock nerfacto renders a 100x100 view in about 20 s on a 2-core CPU (measured)."""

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

CSV_FIELDS = (
    "run_id", "scene", "resolution", "method", "point", "unit", "step", "train_time_s", "psnr", "ssim",
    "n_eval_views", "eval_views", "per_view_psnr", "render_s_per_view", "train_rays_per_s", "rays_per_batch",
    "samples_per_ray", "marched_samples_per_ray", "proposal_samples_per_ray", "silhouette_error", "floater_mass",
    "weight_entropy", "train_loss", "train_psnr", "device", "resumes", "commit", "notes", "useful_samples_per_ray",
)  # fmt: skip


def log(message: str) -> None:
    """Progress to stderr (the scripts' stdout holds their tables)."""
    print(f"[harness] {message}", file=sys.stderr, flush=True)


# -- atomic files -----------------------------------------------------------------------------------------------------
def write_atomically(path: Path, write: Callable[[io.BufferedWriter], None]) -> None:
    """Write ``path`` through a temporary file beside it and ``os.replace``: a crash leaves the old file or the new."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    write_atomically(path, lambda f: f.write(json.dumps(obj, indent=1, sort_keys=True).encode()))


def write_text(path: Path, text: str) -> None:
    write_atomically(path, lambda f: f.write(text.encode()))


def write_csv(path: Path, rows: Sequence[Dict[str, Any]]) -> None:
    """Write ``rows`` with the columns of :data:`CSV_FIELDS`, atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: format_value(row.get(k)) for k in CSV_FIELDS})
    write_text(path, buf.getvalue())


TEXT_FIELDS = frozenset({"run_id", "scene", "resolution", "method", "unit", "eval_views", "per_view_psnr", "device",
                         "commit", "notes"})  # fmt: skip
"""CSV columns read back as text even when they look like numbers (a commit such as ``9960937``)."""


def read_csv(path: Path) -> List[Dict[str, Any]]:
    """Read a CSV written by :func:`write_csv`: empty fields come back as None, :data:`TEXT_FIELDS` as text, the
    others as floats (text where they are not numbers)."""
    with open(path, newline="") as f:
        return [{k: (v or None) if k in TEXT_FIELDS else parse_value(v) for k, v in row.items()}
                for row in csv.DictReader(f)]  # fmt: skip


def format_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def parse_value(v: str) -> Any:
    if v == "":
        return None
    try:
        return float(v)
    except ValueError:
        return v


# -- the protocol's scene and views -----------------------------------------------------------------------------------
def _view_number(file_path: str) -> Optional[int]:
    m = re.search(r"r_(\d+)$", file_path)
    return int(m.group(1)) if m else None


def is_real_capture(scene: Path) -> bool:
    """A nerfstudio-data capture (``transforms.json`` with a test list), read by ``nerfstudio-data`` as it is."""
    return (Path(scene) / "transforms.json").is_file() and not (Path(scene) / "transforms_train.json").is_file()


def protocol_scene(scene: Path, cache_dir: Path) -> Path:
    """A folder that reads as ``scene`` with only the protocol's test views: every 8th of the 200 (r_0, r_8, ...).

    The folder holds symlinks to ``scene``'s image folders and its train/val transforms, and a filtered
    ``transforms_test.json``. Views are picked by their Blender name ``r_<n>`` with ``n % 8 == 0``, so a scene whose
    test split already holds only those (lego_400, the bundled mic) keeps all of them. Every method reads this
    folder, so every method sees the same views.
    """
    scene = Path(scene).resolve()
    if is_real_capture(scene):
        return scene  # its transforms.json lists the test images: every method reads the same ones
    transforms = scene / "transforms_test.json"
    if not transforms.is_file():
        raise ValueError(f"scene {scene} has no transforms_test.json; pass a Blender-synthetic scene folder.")
    meta = json.loads(transforms.read_text())
    numbers = [_view_number(fr["file_path"]) for fr in meta["frames"]]
    if any(n is None for n in numbers):
        raise ValueError(
            f"{transforms}: test frames must be named r_<n> (Blender layout) to pick the protocol's every "
            f"{PROTOCOL_EVERY}th view; got e.g. {meta['frames'][0]['file_path']!r}."
        )
    meta["frames"] = [fr for fr, n in zip(meta["frames"], numbers) if n % PROTOCOL_EVERY == 0]
    out = cache_dir / f"{scene.name}_every{PROTOCOL_EVERY}"
    out.mkdir(parents=True, exist_ok=True)
    for entry in scene.iterdir():
        if entry.name == "transforms_test.json":
            continue
        link = out / entry.name
        if link.is_symlink() and link.resolve() == entry.resolve():
            continue
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(entry.resolve(), target_is_directory=entry.is_dir())
    text = json.dumps(meta, indent=1)
    if not (out / "transforms_test.json").is_file() or (out / "transforms_test.json").read_text() != text:
        write_text(out / "transforms_test.json", text)
    return out


def protocol_view_names(scene: Path) -> List[str]:
    """Names (``r_<n>``) of the protocol's test views of ``scene``, in order."""
    meta = json.loads((Path(scene) / "transforms_test.json").read_text())
    names = [Path(fr["file_path"]).name for fr in meta["frames"]]
    return [n for n in names if (_view_number(n) or 0) % PROTOCOL_EVERY == 0]


def select_views(n: int, total: int) -> List[int]:
    """``n`` evenly spaced indices among ``total`` views: 5 of 25 gives [0, 5, 10, 15, 20]; n >= total gives all."""
    if n < 1:
        raise ValueError(f"eval_views must be >= 1, got {n}.")
    if n >= total:
        return list(range(total))
    return [i * total // n for i in range(n)]


# -- configs ----------------------------------------------------------------------------------------------------------
def set_dotted(obj: Any, dotted: str, value: Any) -> None:
    """``set_dotted(cfg, "pipeline.model.num_levels", 12)`` sets ``cfg.pipeline.model.num_levels = 12``."""
    *parents, leaf = dotted.split(".")
    for name in parents:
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
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    if method in PORO_METHODS:
        from importlib.metadata import entry_points

        from poro_nerfstudio.data import PoroBlenderDataParserConfig

        (ep,) = [e for e in entry_points(group="nerfstudio.method_configs") if e.name == "poro-nerfacto"]
        config = copy.deepcopy(ep.load().config)
        config.pipeline.datamanager.dataparser = PoroBlenderDataParserConfig(
            data=Path(scene), alpha_color="white", test_every=1  # protocol_scene already kept every 8th view
        ) if not is_real_capture(scene) else NerfstudioDataParserConfig(data=Path(scene))
        config.pipeline.model.loss = method.rsplit("-", 1)[1]
    elif method in NERFACTO_METHODS:
        from nerfstudio.configs.method_configs import method_configs
        from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
        from nerfstudio.data.dataparsers.blender_dataparser import BlenderDataParserConfig

        config = copy.deepcopy(method_configs["nerfacto"])
        parallel = config.pipeline.datamanager
        config.pipeline.datamanager = VanillaDataManagerConfig(
            dataparser=BlenderDataParserConfig(data=Path(scene), alpha_color="white")
            if not is_real_capture(scene) else NerfstudioDataParserConfig(data=Path(scene)),
            train_num_rays_per_batch=parallel.train_num_rays_per_batch,
            eval_num_rays_per_batch=parallel.eval_num_rays_per_batch,
        )
        config.pipeline.model.implementation = "torch"
        if method == "nerfacto-tuned":
            if is_real_capture(scene):
                raise ValueError(f"nerfacto-tuned is tuned for bounded Blender scenes; {scene} is a real capture.")
            for dotted, value in NERFACTO_TUNED.items():
                set_dotted(config, dotted, value)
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


# -- a run ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One method on one scene, evaluated at ``points``."""

    scene: Path
    """A Blender-synthetic scene folder (``transforms_{train,val,test}.json`` and RGBA PNGs)."""
    method: str
    """One of :data:`METHODS`."""
    points: Tuple[float, ...]
    """Cumulative training seconds (``unit="s"``) or iterations (``unit="steps"``) at which to evaluate."""
    unit: Literal["s", "steps"] = "s"
    """What ``points`` count."""
    eval_views: int = PROTOCOL_VIEWS
    """How many of the 25 protocol views to evaluate on (evenly spaced, :func:`select_views`)."""
    rays_per_batch: Optional[int] = None
    """Training (and eval) rays per batch. None: the method's own (4096 for poro-nerfacto and nerfacto)."""
    seed: int = 42
    """nerfstudio's machine seed."""
    device: str = "cpu"
    """torch device to train and render on."""
    overrides: Tuple[Tuple[str, Any], ...] = ()
    """Extra config settings, ``(("pipeline.model.num_levels", 4), ...)`` (dotted paths into the TrainerConfig),
    applied last. Part of the run's identity. The smoke test uses them to shrink the model."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"RunSpec.method must be one of {METHODS}, got {self.method!r}.")
        if self.unit not in ("s", "steps"):
            raise ValueError(f"RunSpec.unit must be 's' or 'steps', got {self.unit!r}.")
        if not self.points or any(not p > 0 for p in self.points) or list(self.points) != sorted(set(self.points)):
            raise ValueError(f"RunSpec.points must be positive and increasing, got {self.points}.")
        if self.unit == "steps" and any(p != int(p) for p in self.points):
            raise ValueError(f"RunSpec.points must be whole iterations with unit='steps', got {self.points}.")

    @property
    def scene_name(self) -> str:
        return Path(self.scene).resolve().name

    def fingerprint(self) -> Dict[str, Any]:
        """The settings that change a run's results (not the points, which only say how far to go)."""
        return {
            "scene": str(Path(self.scene).resolve()),
            "method": self.method,
            "unit": self.unit,
            "eval_views": self.eval_views,
            "rays_per_batch": self.rays_per_batch,
            "seed": self.seed,
            "device": self.device,
            "tuned": NERFACTO_TUNED if self.method == "nerfacto-tuned" else None,
            # nerfacto rows measured before the harness retained freed memory for every method have no such key
            **({"host_memory": "retain_freed_memory"} if self.method in NERFACTO_METHODS else {}),
            "overrides": [list(kv) for kv in self.overrides],
        }

    @property
    def run_id(self) -> str:
        digest = hashlib.sha1(json.dumps(self.fingerprint(), sort_keys=True, default=str).encode()).hexdigest()[:8]
        return f"{self.scene_name}__{self.method}__{digest}"


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def load_ground_truth(filename: Path) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The RGBA PNG ``filename`` as (rgb composited on white [H, W, 3], alpha [H, W]), floats in [0, 1]; an image
    without alpha (a real capture) as (rgb, None): it has no silhouette to score."""
    from PIL import Image

    image = Image.open(filename)
    rgba = torch.from_numpy(np.asarray(image.convert("RGBA"), dtype=np.float32) / 255.0)
    if "A" not in image.getbands():  # a real capture: no silhouette
        return rgba[..., :3], None
    alpha = rgba[..., 3]
    rgb = rgba[..., :3] * alpha[..., None] + (1.0 - alpha[..., None])
    return rgb, alpha


def samples_per_ray_from_config(model_config: Any) -> Dict[str, Optional[float]]:
    """nerfacto's fixed sample counts per ray (its outputs do not report them)."""
    return {
        "samples_per_ray": float(model_config.num_nerf_samples_per_ray),
        "proposal_samples_per_ray": float(sum(model_config.num_proposal_samples_per_ray)),
    }


@torch.no_grad()
def evaluate(model: Any, dataset: Any, views: Sequence[int]) -> Dict[str, Any]:
    """Render ``views`` of ``dataset`` with ``model`` and measure them against the ground truth. See the module doc."""
    from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

    device = torch.device(model.device)
    psnrs, ssims, seconds, sil, floaters, entropies = [], [], [], [], [], []
    spr, marched, useful = [], [], []
    for i in views:
        gt_rgb, alpha = load_ground_truth(dataset.image_filenames[i])
        camera = dataset.cameras[i : i + 1].to(device)
        _sync(device)
        t0 = time.perf_counter()
        outputs = model.get_outputs_for_camera(camera)
        _sync(device)
        seconds.append(time.perf_counter() - t0)
        rgb = outputs["rgb"].float().cpu().clamp(0.0, 1.0)
        if rgb.shape != gt_rgb.shape:
            raise RuntimeError(f"view {i}: rendered {tuple(rgb.shape)} but the ground truth is {tuple(gt_rgb.shape)}")
        pred, target = rgb.permute(2, 0, 1)[None], gt_rgb.permute(2, 0, 1)[None]
        psnrs.append(float(peak_signal_noise_ratio(pred, target, data_range=1.0)))
        ssims.append(float(structural_similarity_index_measure(pred, target, data_range=1.0)))
        if "accumulation" in outputs and alpha is not None:
            acc = outputs["accumulation"].float().cpu()[..., 0]
            sil.append(float((acc - alpha).abs().mean()))
            background = alpha == 0
            floaters.append(float(acc[background].mean()) if background.any() else 0.0)
        if "weight_entropy" in outputs:
            obj = alpha > OBJECT_ALPHA if alpha is not None else torch.ones(rgb.shape[:2], dtype=torch.bool)
            entropies.append(float(outputs["weight_entropy"].float().cpu()[..., 0][obj].mean()) if obj.any() else 0.0)
        if "samples_per_ray" in outputs:
            spr.append(float(outputs["samples_per_ray"].float().mean()))
        if "marched_samples_per_ray" in outputs:
            marched.append(float(outputs["marched_samples_per_ray"].float().mean()))
        if "useful_samples_per_ray" in outputs:
            useful.append(float(outputs["useful_samples_per_ray"].float().mean()))
    mean = lambda xs: float(statistics.fmean(xs)) if xs else None  # noqa: E731
    names = [Path(dataset.image_filenames[i]).stem for i in views]
    return {
        "psnr": mean(psnrs),
        "ssim": mean(ssims),
        "n_eval_views": len(views),
        "eval_views": ";".join(names),
        "per_view_psnr": ";".join(f"{n}:{p:.4f}" for n, p in zip(names, psnrs)),
        "render_s_per_view": float(statistics.median(seconds)),
        "silhouette_error": mean(sil),
        "floater_mass": mean(floaters),
        "weight_entropy": mean(entropies),
        "samples_per_ray": mean(spr),
        "marched_samples_per_ray": mean(marched),
        "useful_samples_per_ray": mean(useful),
    }


def parse_per_view(text: Optional[str]) -> Dict[str, float]:
    """``"r_0:25.1;r_8:24.0"`` -> ``{"r_0": 25.1, "r_8": 24.0}``."""
    if not text:
        return {}
    return {k: float(v) for k, v in (item.split(":") for item in str(text).split(";"))}


def _progress(state: Dict[str, Any], unit: str) -> float:
    return state["train_time_s"] if unit == "s" else state["steps_done"]


def _save_checkpoint(trainer: Any, run_dir: Path, steps_done: int) -> str:
    """nerfstudio's checkpoint layout, numpy-free (``weights_only``-loadable), written atomically."""
    from poro_nerfstudio.trainer import to_torch_native

    pipeline = trainer.pipeline.module if hasattr(trainer.pipeline, "module") else trainer.pipeline
    state = {
        "step": steps_done - 1,
        "pipeline": pipeline.state_dict(),
        "optimizers": {k: v.state_dict() for k, v in trainer.optimizers.optimizers.items()},
        "schedulers": {k: v.state_dict() for k, v in trainer.optimizers.schedulers.items()},
        "scalers": trainer.grad_scaler.state_dict(),
    }
    name = f"step-{steps_done:09d}.ckpt"
    write_atomically(run_dir / name, lambda f: torch.save(to_torch_native(state), f))
    return name


def _load_checkpoint(trainer: Any, path: Path) -> None:
    """The inverse of :func:`_save_checkpoint`, as nerfstudio's ``Trainer._load_checkpoint`` does it."""
    loaded = torch.load(path, map_location="cpu", weights_only=True)
    trainer.pipeline.load_pipeline(loaded["pipeline"], loaded["step"])
    trainer.optimizers.load_optimizers(loaded["optimizers"])
    trainer.optimizers.load_schedulers(loaded["schedulers"])
    trainer.grad_scaler.load_state_dict(loaded["scalers"])


def model_settings(config: Any) -> Dict[str, str]:
    """Every field of ``config.pipeline.model`` as text: a run records them when it starts, and a resume that finds
    others (a default changed since, which the run id cannot see) stops instead of mixing two models in one run."""
    model = config.pipeline.model
    return {f.name: repr(getattr(model, f.name)) for f in dataclasses.fields(model) if f.name != "_target"}


def train_iteration(trainer: Any, step: int) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """One training iteration as ``Trainer.train`` runs it, minus the viewer and the logging (the module doc's
    clock runs around exactly this): ``pipeline.train()``, the BEFORE_TRAIN_ITERATION callbacks,
    ``trainer.train_iteration(step)``, the AFTER_TRAIN_ITERATION callbacks. Returns the loss and the metrics."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    trainer.pipeline.train()
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    loss, _, metrics_dict = trainer.train_iteration(step)
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
    return loss, metrics_dict


def run(spec: RunSpec, runs_dir: Path, on_row: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
    """Train and evaluate ``spec`` up to its last point, resuming or skipping as the module doc says.

    Returns the run's state: ``rows`` (one dict per evaluated point, :data:`CSV_FIELDS`), ``status`` ("skipped",
    "trained" or "resumed"), ``steps_done``, ``train_time_s`` and ``skipped_points`` (points already passed).
    """
    from poro_nerfstudio.host_memory import retain_freed_memory

    retain_freed_memory()  # every method, before anything is built: see the module doc ("Host memory")
    run_dir = Path(runs_dir) / spec.run_id
    state_path = run_dir / "state.json"
    if state_path.is_file():
        state = json.loads(state_path.read_text())
        if state["fingerprint"] != json.loads(json.dumps(spec.fingerprint(), default=str)):
            raise RuntimeError(f"{state_path} belongs to other settings; delete {run_dir} or use another --runs-dir.")
    else:
        state = {"run_id": spec.run_id, "fingerprint": spec.fingerprint(), "steps_done": 0, "train_time_s": 0.0,
                 "rows": [], "checkpoint": None, "resumes": 0}  # fmt: skip
    scene = protocol_scene(spec.scene, Path(runs_dir) / "scenes")
    config = build_config(
        spec.method, scene, run_dir / "nerfstudio", device=spec.device, rays_per_batch=spec.rays_per_batch,
        seed=spec.seed,
    )  # fmt: skip
    for dotted, value in spec.overrides:
        set_dotted(config, dotted, value)
    settings = model_settings(config)
    if "model_settings" not in state:  # a new run, or one from before the harness recorded them: these are its settings
        state["model_settings"] = settings
        if state_path.is_file():  # recorded now, so that a later change of defaults is caught even if it never resumes
            write_json(state_path, state)
    elif state["model_settings"] != settings:
        changed = sorted(k for k in set(settings) | set(state["model_settings"])
                         if settings.get(k) != state["model_settings"].get(k))  # fmt: skip
        raise RuntimeError(
            f"{run_dir} was trained with other model settings than {spec.method}'s now (the defaults changed?): "
            + ", ".join(f"{k}: {state['model_settings'].get(k)} then, {settings.get(k)} now" for k in changed)
            + f". Delete {run_dir} to retrain it, or pin the old values with overrides (a new run id)."
        )
    commits = {r.get("commit") for r in state["rows"]} - {current_commit()}
    if commits:
        log(f"{spec.run_id}: rows from commit(s) {sorted(map(str, commits))}, now {current_commit()}; the CSV's "
            f"commit column says which is which. Delete {run_dir} to retrain from scratch.")
    done = {float(r["point"]) for r in state["rows"]}
    progress = _progress(state, spec.unit)
    pending = [float(p) for p in spec.points if float(p) not in done and float(p) > progress]
    state["skipped_points"] = [float(p) for p in spec.points if float(p) not in done and float(p) <= progress]
    for p in state["skipped_points"]:
        log(f"{spec.run_id}: point {p:g} {spec.unit} is behind the run's progress ({progress:g}); not evaluated.")
    if not pending:
        log(f"{spec.run_id}: no requested point is left to evaluate; skipped.")
        state["status"] = "skipped"
        return state

    _seed_everything(spec.seed + state["resumes"])
    stub = lpips_stubbed() if spec.method in NERFACTO_METHODS else contextlib.nullcontext()
    with stub:
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup(test_mode="test")  # the eval dataset is the (protocol) test split
    from nerfstudio.utils import writer

    writer.EVENT_WRITERS.clear()  # the harness logs no events; stops later runs' setup writing into this run's log
    for stale in run_dir.glob("step-*.ckpt"):  # left by a crash between a checkpoint and its state.json
        if stale.name != state["checkpoint"]:
            stale.unlink()
    resumed = state["steps_done"] > 0
    if resumed:
        _load_checkpoint(trainer, run_dir / state["checkpoint"])
        state["resumes"] += 1
        log(f"{spec.run_id}: resumed at step {state['steps_done']}, {state['train_time_s']:.1f} s of training.")
    state["status"] = "resumed" if resumed else "trained"
    pipeline = trainer.pipeline
    device = torch.device(pipeline.device)
    dataset = pipeline.datamanager.eval_dataset
    views = select_views(spec.eval_views, len(dataset))
    rays_per_batch = config.pipeline.datamanager.train_num_rays_per_batch
    resolution = f"{int(dataset.cameras.height[0])}x{int(dataset.cameras.width[0])}"

    for point in pending:
        if _progress(state, spec.unit) >= point:  # one iteration went past this point and the previous one
            state["skipped_points"].append(point)
            log(f"{spec.run_id}: point {point:g} {spec.unit} was passed by the iteration that reached the previous "
                f"point ({_progress(state, spec.unit):g}); not evaluated.")
            continue
        steps0, time0 = state["steps_done"], state["train_time_s"]
        losses, train_psnrs = [], []
        while _progress(state, spec.unit) < point:
            step = state["steps_done"]
            t0 = time.perf_counter()
            loss, metrics_dict = train_iteration(trainer, step)
            _sync(device)
            state["train_time_s"] += time.perf_counter() - t0
            state["steps_done"] += 1
            losses.append(float(loss.detach()))
            if "psnr" in metrics_dict:
                train_psnrs.append(float(metrics_dict["psnr"].detach()))
        pipeline.eval()
        metrics = evaluate(pipeline.model, dataset, views)
        pipeline.train()
        if spec.method in NERFACTO_METHODS:
            metrics.update(samples_per_ray_from_config(config.pipeline.model))
        interval_s = state["train_time_s"] - time0
        row = {
            **dict.fromkeys(CSV_FIELDS),
            "run_id": spec.run_id,
            "scene": spec.scene_name,
            "resolution": resolution,
            "method": spec.method,
            "point": point,
            "unit": spec.unit,
            "step": state["steps_done"],
            "train_time_s": state["train_time_s"],
            **metrics,
            "train_rays_per_s": rays_per_batch * (state["steps_done"] - steps0) / max(interval_s, 1e-9),
            "rays_per_batch": rays_per_batch,
            "train_loss": float(statistics.fmean(losses)),
            "train_psnr": float(statistics.fmean(train_psnrs)) if train_psnrs else None,
            "device": str(device),
            "resumes": state["resumes"],
            "commit": current_commit(),
            "notes": f"{LPIPS_NOTE}; {DATAMANAGER_NOTE}" if spec.method in NERFACTO_METHODS else "",
        }
        old = state["checkpoint"]
        state["checkpoint"] = _save_checkpoint(trainer, run_dir, state["steps_done"])
        state["rows"].append(row)
        write_json(state_path, state)
        if old and old != state["checkpoint"]:
            (run_dir / old).unlink(missing_ok=True)
        log(f"{spec.run_id}: {point:g} {spec.unit}: step {row['step']}, PSNR {row['psnr']:.2f} dB "
            f"on {row['n_eval_views']} views, {row['train_rays_per_s']:.0f} rays/s")  # fmt: skip
        if on_row is not None:
            on_row(row)
    del trainer, pipeline
    gc.collect()  # free this run's model and optimiser state before the next run is built
    return state


@dataclass
class Results:
    """What :func:`run_many` returns."""

    rows: List[Dict[str, Any]]
    """One dict per run and evaluated point (the keys of :data:`CSV_FIELDS`), for the requested points only."""
    errors: Dict[str, str] = field(default_factory=dict)
    """Failed runs: run_id -> the exception."""
    unevaluated: Dict[str, List[float]] = field(default_factory=dict)
    """Requested points a run could not be evaluated at (it was already past them): run_id -> points."""


def baseline_rows_from_csv(path: Path) -> Dict[str, List[Dict[str, Any]]]:
    """The nerfacto and nerfacto-tuned rows of a CSV written by :func:`write_csv`, by run id (for :func:`run_many`)."""
    if not Path(path).is_file():
        raise SystemExit(f"--baseline-rows {path}: no such file; pass a CSV the harness wrote (for instance the "
                         "committed benchmarks/results/scoreboard.csv), or leave the flag out to train the baselines.")
    out: Dict[str, List[Dict[str, Any]]] = {}
    for row in read_csv(path):
        if row.get("method") in NERFACTO_METHODS:
            out.setdefault(str(row["run_id"]), []).append(row)
    return out


def run_many(
    specs: Sequence[RunSpec], runs_dir: Path, csv_path: Optional[Path] = None, keep_going: bool = True,
    baseline_rows: Optional[Dict[str, List[Dict[str, Any]]]] = None,
) -> Results:  # fmt: skip
    """Run ``specs`` in order; rewrite ``csv_path`` (atomically) with every spec's rows after each new row.

    With ``keep_going`` a failing run is logged, recorded in ``errors``, and the others still run.

    ``baseline_rows`` (:func:`baseline_rows_from_csv`): rows of nerfacto and nerfacto-tuned runs measured earlier,
    perhaps on another checkout, by run id. A baseline spec with no folder under ``runs_dir`` whose run id has a row
    at every one of its points is reported from them instead of being trained (hours of CPU for stock nerfacto);
    each row keeps the commit it was measured at. The run id covers the scene's path, the method, views, rays per
    batch, seed, device and the tuned settings, and nerfacto's defaults are nerfstudio's (1.1.5, as installed), so
    this package's changes do not change what those rows measured; the harness's evaluation code could, and the
    commit column says which code evaluated each row. poro-nerfacto rows are never reused this way: its defaults are
    this package's and change with it.
    """
    states: Dict[str, Dict[str, Any]] = {}
    errors: Dict[str, str] = {}
    unevaluated: Dict[str, List[float]] = {}

    def collect() -> List[Dict[str, Any]]:
        rows = []
        for spec in specs:
            wanted = {float(p) for p in spec.points}
            rows += [{k: r.get(k) for k in CSV_FIELDS} for r in states.get(spec.run_id, {}).get("rows", [])
                     if float(r["point"]) in wanted]  # fmt: skip
        return rows

    for spec in specs:  # rows of runs done earlier, so the CSV is whole from the first write
        path = Path(runs_dir) / spec.run_id / "state.json"
        if path.is_file():
            states[spec.run_id] = json.loads(path.read_text())

    def on_row(row: Dict[str, Any]) -> None:
        states.setdefault(row["run_id"], {"rows": []})
        if row not in states[row["run_id"]]["rows"]:
            states[row["run_id"]]["rows"].append(row)
        if csv_path is not None:
            write_csv(csv_path, collect())

    reused = set()
    for spec in specs:  # baselines measured earlier, in the CSV from its first write too
        reusable = (baseline_rows or {}).get(spec.run_id, [])
        if spec.method in NERFACTO_METHODS and spec.run_id not in states and reusable:
            by_point = {float(r["point"]): r for r in reusable}
            if all(float(p) in by_point for p in spec.points):
                rows = [by_point[float(p)] for p in spec.points]
                states[spec.run_id] = {"rows": rows, "status": "reused", "skipped_points": []}
                reused.add(spec.run_id)
                log(f"{spec.run_id}: no run folder; {len(rows)} rows reused from --baseline-rows (commits "
                    f"{sorted({str(r.get('commit')) for r in rows})}), not trained.")
            else:
                log(f"{spec.run_id}: --baseline-rows has points {sorted(by_point)}, not all of {list(spec.points)}; "
                    "training it.")
    if reused and csv_path is not None:  # a crash in the first run must not leave a CSV without the baselines
        write_csv(csv_path, collect())

    for spec in specs:
        if spec.run_id in reused:
            continue
        try:
            states[spec.run_id] = run(spec, runs_dir, on_row=on_row)
            if states[spec.run_id]["skipped_points"]:
                unevaluated[spec.run_id] = states[spec.run_id]["skipped_points"]
        except Exception as exc:  # noqa: BLE001 -- one broken method must not lose a night of the others' runs
            if not keep_going:
                raise
            errors[spec.run_id] = f"{type(exc).__name__}: {exc}"
            log(f"{spec.run_id}: FAILED: {errors[spec.run_id]}")
    rows = collect()
    if csv_path is not None:
        write_csv(csv_path, rows)
    return Results(rows=rows, errors=errors, unevaluated=unevaluated)


def problems_markdown(results: Results) -> str:
    """The failed runs and the points not evaluated, as Markdown (empty when there are none)."""
    text = ""
    if results.errors:
        text += "\n**Failed runs:**\n\n" + "".join(f"- {k}: {v}\n" for k, v in results.errors.items())
    if results.unevaluated:
        text += ("\n**Points not evaluated** (one training iteration went past them, or the run was already past "
                 "them):\n\n" + "".join(f"- {k}: {', '.join(f'{p:g}' for p in v)}\n"
                                         for k, v in results.unevaluated.items()))  # fmt: skip
    return text


def print_summary(results: Results, written: Sequence[Path], seconds: float) -> int:
    """Print the results table, the files written and the failures; return the exit status (1 if any failed)."""
    print(results_table(results.rows))
    print("\n".join(f"wrote {p}" for p in written))
    print(f"wall time {seconds:.0f} s (training, evaluation, setup and reports)")
    for run_id, points in results.unevaluated.items():
        print(f"not evaluated {run_id}: points {', '.join(f'{p:g}' for p in points)}")
    for run_id, err in results.errors.items():
        print(f"FAILED {run_id}: {err}")
    return 1 if results.errors else 0


# -- facts for report headers -----------------------------------------------------------------------------------------
def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def current_commit() -> str:
    """The repo's short commit, plus " (with uncommitted changes)" when a file outside ``benchmarks/results/``
    differs from it or is new and not git-ignored (a new module runs too)."""
    commit = _git("rev-parse", "--short", "HEAD").strip() or "unknown"
    changed = [line[3:] for line in _git("status", "--porcelain").splitlines() if line.strip()]
    if any(not path.strip('"').startswith("benchmarks/results/") for path in changed):
        commit += " (with uncommitted changes)"
    return commit


def machine_facts() -> Dict[str, str]:
    """Commit, machine, software and date, for the header of every table (DESIGN.md §6)."""
    commit = current_commit()
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        ns_version = version("nerfstudio")
    except PackageNotFoundError:
        ns_version = "not installed"
    return {
        "commit": commit,
        "machine": f"{os.cpu_count()} cores ({torch.get_num_threads()} torch threads), {cpu}",
        "torch": torch.__version__,
        "nerfstudio": ns_version,
        "dtype": str(torch.get_default_dtype()).replace("torch.", ""),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
    }


def markdown_header(title: str, facts: Dict[str, str], extra: Iterable[str] = ()) -> str:
    lines = [f"# {title}", ""]
    lines += [f"- {k}: `{v}`" if k == "command" else f"- {k}: {v}" for k, v in facts.items()]
    lines += [f"- {e}" for e in extra]
    return "\n".join(lines) + "\n"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    out = ["", "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]  # "": a blank line
    for r in rows:
        out.append("| " + " | ".join("" if v is None else str(v) for v in r) + " |")
    return "\n".join(out) + "\n"


def fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


# -- reports shared by the scripts ------------------------------------------------------------------------------------
def quiet_warnings() -> None:
    """Silence the third-party deprecation chatter a run prints at every step (for the command-line scripts)."""
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)


def group_rows(rows: Iterable[Dict[str, Any]]) -> Dict[Tuple[str, str], List[Dict[str, Any]]]:
    """Rows by (scene, method), each list in training-time order."""
    out: Dict[Tuple[str, str], List[Dict[str, Any]]] = {}
    for r in rows:
        out.setdefault((r["scene"], r["method"]), []).append(r)
    return {k: sorted(v, key=lambda r: float(r["train_time_s"])) for k, v in out.items()}


def psnr_on_views(row: Dict[str, Any], views: Optional[Sequence[str]] = None) -> Optional[float]:
    """The row's mean PSNR over ``views`` (view names), from its per-view PSNRs; None if it lacks one of them."""
    if views is None:
        return row["psnr"]
    per_view = parse_per_view(row.get("per_view_psnr"))
    if not all(v in per_view for v in views):
        return None
    return float(statistics.fmean(per_view[v] for v in views))


def eval_view_names(row: Dict[str, Any]) -> List[str]:
    return str(row["eval_views"]).split(";") if row.get("eval_views") else []


def plot_panels(path: Path, title: str, panels: Sequence[Dict[str, Any]]) -> None:
    """One figure, one panel per dict: ``{"title", "ylabel", "series": {label: [(seconds, value), ...]}}``, and
    optionally ``"xlabel"`` (default: training time) and ``"logy"``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = min(len(panels), 2)
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(7.0, 5.6 * ncols), 0.6 + 3.8 * nrows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, panel in zip(axes.flat, panels):
        for label, points in panel["series"].items():
            points = [(x, y) for x, y in points if y is not None]
            if points:
                xs, ys = zip(*points)
                ax.plot(xs, ys, marker="o", label=label, color=METHOD_COLOURS.get(label))
        ax.set_xlabel(panel.get("xlabel", "training time (s)"))
        ax.set_ylabel(panel["ylabel"])
        ax.set_title(panel["title"])
        if panel.get("logy"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_atomically(Path(path), lambda f: f.write(buf.getvalue()))


def protocol_notes(specs: Sequence[RunSpec]) -> List[str]:
    """The lines every report states: the protocol, the views and points of each method, and what was changed."""
    real = [spec for spec in specs if is_real_capture(spec.scene)]
    notes = []
    if len(real) < len(specs):
        notes.append(
            "protocol (Blender scenes): white background, every 8th test view (25 views, r_0, r_8, ..., r_192), the "
            "same views for every method; a method evaluated on fewer views uses an evenly spaced subset of them"
        )
    if real:
        notes.append(
            "protocol (real captures): the json's test images, nerfstudio-data's own scale and orientation, no "
            "background colour; a method evaluated on fewer views uses an evenly spaced subset of them"
        )
    notes += [
        "timing: training only (one iteration: pipeline.train, callbacks, train_iteration), single process; "
        "evaluation, checkpoints and setup are off the clock",
    ]
    seen = set()
    for spec in specs:
        if spec.method in seen:
            continue
        seen.add(spec.method)
        rays = spec.rays_per_batch or "the method's own"
        notes.append(f"{spec.method}: points {', '.join(f'{p:g}' for p in spec.points)} {spec.unit}, "
                     f"{spec.eval_views} of {'the test' if is_real_capture(spec.scene) else PROTOCOL_VIEWS} views, "
                     f"rays per batch {rays}, device {spec.device}")
    if any(m in seen for m in NERFACTO_METHODS):
        notes += [LPIPS_NOTE, DATAMANAGER_NOTE + "; pipeline.model.implementation = torch; mixed_precision off"]
    if "nerfacto-tuned" in seen:
        tuned = ", ".join(f"{k.removeprefix('pipeline.')}={v}" for k, v in NERFACTO_TUNED.items())
        notes.append(f"nerfacto-tuned = nerfacto + {tuned}")
    return notes


# -- command line -----------------------------------------------------------------------------------------------------
def parse_method_map(items: Sequence[str], cast: Callable[[str], Any], flag: str) -> Dict[Tuple[str, str], Any]:
    """``["nerfacto=5", "lego_400:nerfacto=1"]`` -> ``{("", "nerfacto"): 5, ("lego_400", "nerfacto"): 1}``.

    A ``SCENE:`` prefix limits a value to one scene (by folder name); without it the value is for every scene.
    Method names are checked; scene names are checked against the scenes by :func:`specs_from_args`.
    """
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        scene, _, method = key.rpartition(":")
        if not sep or method not in METHODS:
            raise SystemExit(f"{flag} takes [SCENE:]METHOD=VALUE with METHOD in {METHODS}; got {item!r}.")
        out[(scene, method)] = cast(value)
    return out


def per_scene(values: Dict[Tuple[str, str], Any], scene: str, method: str, default: Any) -> Any:
    """The value for ``method`` on ``scene``: the scene's own, else the all-scenes one, else ``default``."""
    return values.get((scene, method), values.get(("", method), default))


def parse_points(text: str) -> Tuple[float, ...]:
    """``"60,120,300"`` -> ``(60.0, 120.0, 300.0)``."""
    return tuple(float(x) for x in text.split(",") if x.strip())


def add_common_arguments(parser: argparse.ArgumentParser, default_points: str, methods_help: Optional[str]) -> None:
    """The flags the harness, the scoreboard and the ablation share (``--methods`` only with a ``methods_help``)."""
    parser.add_argument("--quick", action="store_true", help="tiny budgets on the bundled scene (a smoke test)")
    parser.add_argument("--scenes", nargs="+", default=None, help="scene names under --data-root, or scene folders")
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT, help="folder holding the scenes")
    if methods_help is not None:
        parser.add_argument("--methods", nargs="+", default=None, choices=METHODS, help=methods_help)
    parser.add_argument("--time-points", default=default_points,
                        help="comma-separated training seconds, for every method without its own default or "
                             "--method-time-points (the scoreboard's nerfacto methods default to 300,900,1800)")
    parser.add_argument("--method-time-points", nargs="*", default=[], metavar="[SCENE:]METHOD=T1,T2",
                        help="per-method (and per-scene) time points, e.g. nerfacto=600,1800 lego_400:nerfacto=300")
    parser.add_argument("--eval-views", type=int, default=PROTOCOL_VIEWS, help="protocol views per evaluation")
    parser.add_argument("--method-eval-views", nargs="*", default=[], metavar="[SCENE:]METHOD=N",
                        help="per-method (and per-scene) views, e.g. nerfacto=5 lego_400:nerfacto=1")
    parser.add_argument("--skip", nargs="*", default=[], metavar="SCENE:METHOD",
                        help="method and scene pairs not to run, e.g. lego_400:poro-nerfacto-mle")
    parser.add_argument("--unit", choices=("s", "steps"), default="s", help="what the time points count")
    parser.add_argument("--rays-per-batch", type=int, default=None, help="override every method's rays per batch")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_RESULTS_DIR)  # fmt: skip


def specs_from_args(args: argparse.Namespace, methods: Sequence[str], default_scenes: Sequence[str],
                    default_method_points: Dict[str, str], default_method_views: Dict[str, int]) -> List[RunSpec]:
    """RunSpecs for every scene of the parsed arguments and every one of ``methods``.

    ``--quick`` overrides scenes, points and views: the bundled scene, :data:`QUICK_POINTS_S`, :data:`QUICK_EVAL_VIEWS`.
    """
    if args.quick:
        from poro_nerfstudio.data import BUNDLED_SCENE

        return [
            RunSpec(scene=BUNDLED_SCENE, method=m, points=QUICK_POINTS_S, unit="s", eval_views=QUICK_EVAL_VIEWS[m],
                    rays_per_batch=args.rays_per_batch, seed=args.seed, device=args.device)
            for m in methods
        ]  # fmt: skip
    scenes = [resolve_scene(n, args.data_root) for n in (args.scenes or list(default_scenes))]
    points = {("", m): p for m, p in default_method_points.items()}
    points.update(parse_method_map(args.method_time_points, str, "--method-time-points"))
    views = {("", m): v for m, v in default_method_views.items()}
    views.update(parse_method_map(args.method_eval_views, int, "--method-eval-views"))
    skip = set()
    for item in args.skip:
        scene, _, method = item.rpartition(":")
        if not scene or method not in METHODS:
            raise SystemExit(f"--skip takes SCENE:METHOD with METHOD in {METHODS}; got {item!r}.")
        skip.add((scene, method))
    scene_names = {s.resolve().name for s in scenes}
    for scene, _ in [k for k in (*points, *views) if k[0]] + list(skip):
        if scene not in scene_names:
            raise SystemExit(f"scene {scene!r} in a per-scene setting is not one of the scenes {sorted(scene_names)}.")
    specs = []
    for s in scenes:
        name = s.resolve().name
        specs += [
            RunSpec(scene=s, method=m, points=parse_points(per_scene(points, name, m, args.time_points)),
                    unit=args.unit, eval_views=per_scene(views, name, m, args.eval_views),
                    rays_per_batch=args.rays_per_batch, seed=args.seed, device=args.device)
            for m in methods
            if (name, m) not in skip
        ]  # fmt: skip
    return specs


def resolve_scene(name: str, data_root: Path) -> Path:
    """A scene folder given as a path or as a name under ``data_root``; exits with the fix if it is not a Blender
    scene (no ``transforms_train.json``)."""
    scene = Path(name) if Path(name).is_dir() else Path(data_root) / name
    if not (scene / "transforms_train.json").is_file() and not is_real_capture(scene):
        raise SystemExit(f"scene {scene} is neither a Blender scene folder (transforms_train.json) nor a real "
                         "capture (transforms.json); pass scene folders, or names under --data-root.")
    return scene


def results_table(rows: Sequence[Dict[str, Any]]) -> str:
    """Every row, quality and speed columns, as Markdown."""
    header = ["scene", "method", "point", "step", "train s", "PSNR", "SSIM", "views", "sil. err", "floaters",
              "entropy", "rays/s", "render s/view", "samples/ray"]  # fmt: skip
    body = [
        [r["scene"], r["method"], fmt(r["point"], 0), int(r["step"]), fmt(r["train_time_s"], 1), fmt(r["psnr"]),
         fmt(r["ssim"], 3), int(r["n_eval_views"]), fmt(r["silhouette_error"], 3), fmt(r["floater_mass"], 3),
         fmt(r["weight_entropy"], 2), fmt(r["train_rays_per_s"], 0), fmt(r["render_s_per_view"], 2),
         fmt(r["samples_per_ray"], 1)]
        for r in rows
    ]  # fmt: skip
    return markdown_table(header, body)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_arguments(parser, default_points="60,120,300", methods_help=f"default: all of {METHODS}")
    parser.add_argument("--csv", type=Path, default=None, help="CSV to write (default: RUNS_DIR/harness.csv)")
    args = parser.parse_args(argv)
    quiet_warnings()
    specs = specs_from_args(args, args.methods or METHODS, ["mic_200"], {}, {})
    t0 = time.perf_counter()
    csv_path = args.csv or args.runs_dir / "harness.csv"
    results = run_many(specs, args.runs_dir, csv_path)
    return print_summary(results, [csv_path], time.perf_counter() - t0)


if __name__ == "__main__":
    sys.exit(main())
