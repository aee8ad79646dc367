"""Evaluation of a trained model on the protocol's test views (:func:`evaluate`).

Per view, with ``model.get_outputs_for_camera``:

- test PSNR and SSIM (torchmetrics, ``data_range=1``) against the ground truth (Blender: the RGBA image composited
  on white), the mean of the per-view values; the per-view PSNRs are kept so that two runs can be compared on their
  common views;
- render seconds per view (median over the views);
- samples per ray: poro-nerfacto reports them per pixel (``samples_per_ray`` after skipping and early termination,
  ``marched_samples_per_ray`` before early termination, ``useful_samples_per_ray`` those with weight above 1e-4);
  nerfacto's are fixed by its config (:func:`benchmarks.methods.samples_per_ray_from_config`);
- geometry from the ground-truth alpha (Blender scenes only): silhouette error ``mean |acc - alpha|``, floater mass
  ``mean(acc where alpha == 0)`` (for every method that outputs ``accumulation``), and the mean entropy of the
  termination distribution over object pixels (``alpha > 0.5``; every pixel of a real capture) where the model
  outputs ``weight_entropy`` (poro-nerfacto).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

OBJECT_ALPHA = 0.5  # a pixel is "object" for the entropy mean when its ground-truth alpha is above this
SAMPLE_COUNTS = ("samples_per_ray", "marched_samples_per_ray", "useful_samples_per_ray")
"""Per-pixel sample counts a model may output; each is averaged over the pixels of a view."""


def sync(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA), so that the clock measures it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def load_ground_truth(filename: Path, size: Optional[Tuple[int, int]] = None
                      ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:  # fmt: skip
    """The RGBA PNG ``filename`` as (rgb composited on white [H, W, 3], alpha [H, W]), floats in [0, 1]; an image
    without alpha (a real capture) as (rgb, None): it has no silhouette to score. ``size`` ``(width, height)``: first
    resized as nerfstudio's dataset resizes it for a camera of that size (Pillow's bilinear filter: a training view of
    a run that trains on downscaled images, ``--pipeline.datamanager.train-max-side``)."""
    from PIL import Image

    image = Image.open(filename)
    if size is not None and image.size != tuple(size):
        image = image.resize(tuple(size), resample=Image.Resampling.BILINEAR)
    rgba = torch.from_numpy(np.asarray(image.convert("RGBA"), dtype=np.float32) / 255.0)
    if "A" not in image.getbands():  # a real capture: no silhouette
        return rgba[..., :3], None
    alpha = rgba[..., 3]
    rgb = rgba[..., :3] * alpha[..., None] + (1.0 - alpha[..., None])
    return rgb, alpha


def view_metrics(outputs: Dict[str, torch.Tensor], gt_rgb: torch.Tensor, alpha: Optional[torch.Tensor]
                 ) -> Dict[str, float]:  # fmt: skip
    """One rendered view's metrics (the module doc): ``psnr``, ``ssim``, and those the outputs allow."""
    from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

    rgb = outputs["rgb"].float().cpu().clamp(0.0, 1.0)
    if rgb.shape != gt_rgb.shape:
        raise RuntimeError(f"rendered {tuple(rgb.shape)} but the ground truth is {tuple(gt_rgb.shape)}")
    pred, target = rgb.permute(2, 0, 1)[None], gt_rgb.permute(2, 0, 1)[None]
    out = {
        "psnr": float(peak_signal_noise_ratio(pred, target, data_range=1.0)),
        "ssim": float(structural_similarity_index_measure(pred, target, data_range=1.0)),
    }
    if "accumulation" in outputs and alpha is not None:
        acc = outputs["accumulation"].float().cpu()[..., 0]
        out["silhouette_error"] = float((acc - alpha).abs().mean())
        background = alpha == 0
        out["floater_mass"] = float(acc[background].mean()) if background.any() else 0.0
    if "weight_entropy" in outputs:
        obj = alpha > OBJECT_ALPHA if alpha is not None else torch.ones(rgb.shape[:2], dtype=torch.bool)
        out["weight_entropy"] = float(outputs["weight_entropy"].float().cpu()[..., 0][obj].mean()) if obj.any() else 0.0
    for key in SAMPLE_COUNTS:
        if key in outputs:
            out[key] = float(outputs[key].float().mean())
    return out


@torch.no_grad()
def evaluate(model: Any, dataset: Any, views: Sequence[int]) -> Dict[str, Any]:
    """Render ``views`` of ``dataset`` with ``model`` and measure them against the ground truth. See the module doc."""
    device = torch.device(model.device)
    per_view: List[Dict[str, float]] = []
    seconds = []
    for i in views:
        camera = dataset.cameras[i : i + 1].to(device)
        gt_rgb, alpha = load_ground_truth(dataset.image_filenames[i], (int(camera.width), int(camera.height)))
        sync(device)
        t0 = time.perf_counter()
        outputs = model.get_outputs_for_camera(camera)
        sync(device)
        seconds.append(time.perf_counter() - t0)
        try:
            per_view.append(view_metrics(outputs, gt_rgb, alpha))
        except RuntimeError as exc:
            raise RuntimeError(f"view {i}: {exc}") from None

    def mean(key: str) -> Optional[float]:
        values = [m[key] for m in per_view if key in m]
        return float(statistics.fmean(values)) if values else None

    names = [Path(dataset.image_filenames[i]).stem for i in views]
    return {
        "psnr": mean("psnr"),
        "ssim": mean("ssim"),
        "n_eval_views": len(views),
        "eval_views": ";".join(names),
        "per_view_psnr": ";".join(f"{n}:{m['psnr']:.4f}" for n, m in zip(names, per_view)),
        "render_s_per_view": float(statistics.median(seconds)),
        **{key: mean(key) for key in ("silhouette_error", "floater_mass", "weight_entropy", *SAMPLE_COUNTS)},
    }


def constant_colour_psnr(files: Sequence[Path]) -> float:
    """The test PSNR of the best single colour: each image of ``files`` (read as :func:`load_ground_truth` reads it)
    predicted by one colour, the mean of all their pixels, PSNR per view (``10 log10(1 / MSE)``, data range 1) and
    the mean over the views, as :func:`evaluate` averages a model's.

    This is what a model that learned only the scene's average colour scores: a run that ends at or below it has
    collapsed or not yet learned more than a flat image (the activation summary's "at or below floor"). (The colour
    that maximises the mean of per-view PSNRs differs slightly from the pooled mean; the floor is within a fraction
    of a dB of that maximum.)"""
    images = [load_ground_truth(f)[0].double() for f in files]
    if not images:
        raise ValueError("constant_colour_psnr needs at least one image.")
    colour = torch.cat([im.reshape(-1, 3) for im in images]).mean(dim=0)
    return float(statistics.fmean(float(-10.0 * torch.log10(((im - colour) ** 2).mean())) for im in images))


def parse_per_view(text: Optional[str]) -> Dict[str, float]:
    """``"r_0:25.1;r_8:24.0"`` -> ``{"r_0": 25.1, "r_8": 24.0}``."""
    if not text:
        return {}
    return {k: float(v) for k, v in (item.split(":") for item in str(text).split(";"))}
