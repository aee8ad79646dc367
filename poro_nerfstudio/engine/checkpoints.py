"""Checkpoint files: numpy-free state, the random streams, atomic and durable writes, and what a resume lacks.

:class:`poro_nerfstudio.engine.trainer.PoroTrainer` builds the state (nerfstudio's layout: step, pipeline, optimisers,
schedulers, grad scaler, plus ``rng``) and calls these:

- **No numpy in checkpoints.** nerfstudio's ``ExponentialDecayScheduler`` stores numpy floats in its state dict;
  ``torch.load`` in torch >= 2.6 defaults to ``weights_only=True`` and refuses them, which breaks ``ns-eval``,
  ``ns-render`` and resuming. :func:`to_torch_native` converts every numpy scalar or array before saving.
- **Atomic checkpoints.** :func:`write_checkpoint` writes to a temporary file beside the checkpoint folder, fsyncs
  it, renames it onto ``step-XXXXXXXXX.ckpt`` and fsyncs the folder: a crash mid-write leaves the previous
  checkpoints intact and no partial file where nerfstudio's ``--load-dir`` looks; with
  ``--save-only-latest-checkpoint`` the older ones are deleted only once the new one is durable.
- **The random streams.** :func:`rng_state` and :func:`set_rng_state` save and restore the torch, CUDA, Python and
  numpy streams, so a resumed run draws the same rays, jitter and grid cells as an uninterrupted one.
- **What a resume lacks is named** (:func:`report_missing`) instead of silently left at its initial value.
"""

from __future__ import annotations

import os
import random
import warnings
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np
import torch

from nerfstudio.utils.rich_utils import CONSOLE


def to_torch_native(obj: Any) -> Any:
    """Recursively replace numpy scalars and arrays by Python numbers and tensors (``weights_only``-loadable)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    if isinstance(obj, dict):
        return {k: to_torch_native(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        converted = [to_torch_native(v) for v in obj]
        return type(obj)(converted) if not hasattr(obj, "_fields") else type(obj)(*converted)
    return obj


def rng_state() -> dict:
    """The random streams that decide the next training step, as plain tensors, ints and lists (``weights_only``-
    loadable): torch's CPU generator (nerfstudio's pixel sampler, the marcher's jitter, random backgrounds, the
    occupancy grid's cell draws), every CUDA device's when CUDA is in use, and Python's and numpy's global ones
    (which nerfstudio seeds from ``--machine.seed`` and some of its samplers and dataloaders draw from)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": list(torch.cuda.get_rng_state_all()) if torch.cuda.is_initialized() else [],
        "python": [version, list(internal), gauss],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)],
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned. CUDA streams are restored on the devices this machine has, device
    ``i`` from the checkpoint's ``i``-th stream: a checkpoint of 4 GPUs resumes on 1 (device 0's stream), on 8 (the
    others keep their seeds) or on none (no CUDA stream restored); where the counts differ it warns, since the
    resumed run then draws other CUDA numbers than an uninterrupted one."""
    torch.set_rng_state(state["torch"])
    saved = state["cuda"]
    if saved and torch.cuda.is_available():
        visible = torch.cuda.device_count()
        for device, stream in enumerate(saved[:visible]):
            torch.cuda.set_rng_state(stream, device)
        if len(saved) != visible:
            warnings.warn(f"the checkpoint holds the random streams of {len(saved)} CUDA devices and this machine has "
                          f"{visible}: restored {min(len(saved), visible)} of them.", stacklevel=2)
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def fsync_directory(directory: Path) -> None:
    """Flush a directory's entries (a rename or an unlink in it) to disk; a no-op where directories cannot be opened
    (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_atomically(state: dict, path: Path) -> None:
    """``torch.save`` to ``path`` so that a crash, or a power cut, leaves either the old file or the complete new one.

    The bytes go to a temporary file, which is fsynced, renamed onto ``path``, and then both directories are fsynced
    (the new entry in ``path``'s, the removed temporary name in its parent's): when this returns the new file is
    durable, and only then may the caller delete older checkpoints.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent.parent / f".{path.name}.partial"  # outside the folder that --load-dir lists
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_directory(path.parent)
    fsync_directory(tmp.parent)


def write_checkpoint(state: dict, checkpoint_dir: Path, step: int, only_latest: bool) -> None:
    """``state`` made numpy-free and saved atomically as ``checkpoint_dir/step-XXXXXXXXX.ckpt`` (nerfstudio's name);
    with ``only_latest`` the other checkpoints there are deleted once the new one is durable."""
    ckpt_path = checkpoint_dir / f"step-{step:09d}.ckpt"
    save_atomically(to_torch_native(state), ckpt_path)  # durable when it returns: only then drop the older ones
    if only_latest:
        for f in checkpoint_dir.glob("*.ckpt"):
            if f != ckpt_path:
                f.unlink()
        fsync_directory(checkpoint_dir)


def checkpoint_to_load(load_dir: Optional[Path], load_step: Optional[int], load_checkpoint: Optional[Path]
                       ) -> Optional[Path]:
    """The file nerfstudio's ``Trainer._load_checkpoint`` reads (its rule: ``--load-step`` or the latest in
    ``--load-dir``, else ``--load-checkpoint``), or None."""
    if load_dir is not None:
        step = load_step
        if step is None:
            step = sorted(int(x[x.find("-") + 1 : x.find(".")]) for x in os.listdir(load_dir))[-1]
        return Path(load_dir) / f"step-{step:09d}.ckpt"
    return None if load_checkpoint is None else Path(load_checkpoint)


def report_missing(path: Path, state: dict, model_keys: Iterable[str], optimizers: Iterable[str],
                   schedulers: Optional[Iterable[str]]) -> None:
    """Print what the loaded checkpoint ``state`` lacks: model entries (``model_keys``: the pipeline's state dict
    keys), optimiser groups, and schedulers (None: not loaded, ``--load-scheduler False``). nerfstudio's
    ``Pipeline.load_state_dict`` falls back to ``strict=False`` without a word, and ``load_optimizers`` skips groups
    that are not in the file; these start from their initial values."""
    saved = {k[len("module.") :] if k.startswith("module.") else k for k in state["pipeline"]}
    lacking = {
        "model entries": sorted(set(model_keys) - saved),
        "optimiser groups": sorted(set(optimizers) - set(state["optimizers"])),
        "schedulers": sorted(set(schedulers) - set(state.get("schedulers", {}))) if schedulers is not None else [],
    }
    for what, names in lacking.items():
        if names:
            CONSOLE.print(
                f"[red]{path} has no {what} {', '.join(names[:6])}{' ...' if len(names) > 6 else ''} "
                f"({len(names)}): they start from their initial values, not from the checkpoint."
            )
