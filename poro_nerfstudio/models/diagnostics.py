"""What the model reports beside the composite: sample counts per ray, export-only outputs, and the metrics.

:class:`poro_nerfstudio.models.poro_nerfacto.PoroNerfactoModel` composites a batch of rays (its ``get_outputs``); the functions
here read what that produced. :func:`sample_counts` runs on every batch (the counts feed the training metrics and
``ns-eval``); :func:`export_outputs` only when rendering with ``eval_normals`` (``ns-export``, displays);
:func:`sample_metrics` and :func:`image_metrics` summarise them for nerfstudio's metric dicts. Nothing here changes
what is rendered or trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, Optional

import torch
from torch import Tensor, nn

from poro_nerfstudio.rendering import compositing

from poro_nerfstudio.rendering import normals
from poro_nerfstudio.sampling.packed_samples import PackedSamples

USEFUL_WEIGHT = 1e-4  # a sample "counts" when its weight is above this: the same as nerfacc's early-stop transmittance


def lpips_weights_available() -> bool:
    """Whether torchvision's AlexNet weights, which torchmetrics' LPIPS needs, are already on this machine."""
    checkpoints = Path(torch.hub.get_dir()) / "checkpoints"
    return any(checkpoints.glob("alexnet-owt-*.pth"))


@torch.no_grad()
def sample_counts(
    marched: PackedSamples, kept: PackedSamples, weights: Tensor, accumulation: Tensor
) -> Dict[str, Tensor]:
    """Per ray: samples marched, evaluated (kept), useful (weight above ``USEFUL_WEIGHT``), and the entropy of the
    termination distribution ``p = w / acc`` (sharper surfaces: lower), each [num_rays, 1].

    .. math::

        H_r = -\\sum_i p_i \\log p_i = \\log \\mathrm{acc}_r - \\frac{1}{\\mathrm{acc}_r} \\sum_i w_i \\log w_i

    Example: one ray with weights ``[0.5, 0.5]`` (acc 1) has entropy ``log 2 = 0.693``; a ray with no samples 0.
    """
    num_rays = kept.num_rays
    def counted(idx: Tensor, where: Optional[Tensor] = None) -> Tensor:  # per-ray counts, with no host sync
        ones = torch.ones(idx.shape[0], dtype=weights.dtype, device=idx.device) if where is None else where.to(weights.dtype)
        return torch.zeros(num_rays, dtype=weights.dtype, device=idx.device).index_add_(0, idx, ones)[:, None]

    w = weights.detach()
    per_ray = lambda v: compositing.accumulate_along_rays(v, None, ray_indices=kept.ray_indices, num_rays=num_rays)  # noqa: E731
    acc = accumulation.detach()
    wlogw = per_ray(torch.special.xlogy(w, w))
    entropy = torch.where(acc > 0, torch.log(acc.clamp(min=1e-30)) - wlogw / acc.clamp(min=1e-30), 0.0)
    return {
        "marched_samples_per_ray": counted(marched.marched_ray_indices),
        "samples_per_ray": counted(kept.ray_indices),
        "useful_samples_per_ray": counted(kept.ray_indices, w > USEFUL_WEIGHT),
        "weight_entropy": entropy,
    }


def export_outputs(
    field: nn.Module, kept: PackedSamples, weights: Tensor, accumulation: Tensor, t_far: Tensor, normals_step: float,
    with_normals: bool = True,
) -> Dict[str, Tensor]:
    """The outputs only exports and displays read (never in training): "normals", the logit's outward gradient at
    each ray's expected termination point (:mod:`poro_nerfstudio.rendering.normals`; central differences of ``normals_step``
    world units, or the exact gradient for 0), and "depth_with_background", each escaping ray ending at ``t_far``
    [num_rays] (:func:`poro_nerfstudio.rendering.compositing.expected_depth_with_background`).

    ``field`` is the model's :class:`poro_nerfstudio.fields.hash_field.PoroField` (its ``logits`` and ``logit_gradients``),
    ``kept`` the composited samples and ``weights``, ``accumulation`` their composite. ``with_normals=False`` skips
    the normals' field evaluations (most of this function's cost) and fills "normals" with NaN, so that the keys stay
    the same: for viewer frames that do not display them (:mod:`poro_nerfstudio.viewer.render_thread`).
    """
    packed = dict(ray_indices=kept.ray_indices, num_rays=kept.num_rays)
    with torch.no_grad():
        depth_bg = compositing.expected_depth_with_background(weights, kept.t_mids, t_far[:, None], **packed)
    if not with_normals:
        return {"normals": torch.full_like(kept.rays_o, float("nan")), "depth_with_background": depth_bg}
    with torch.no_grad():
        depth = compositing.expected_depth(weights, kept.t_mids, near=0.0, **packed)  # unclipped at the far end
    if normals_step > 0:
        gradients = lambda x: normals.central_difference_gradients(field.logits, x, normals_step)  # noqa: E731
    else:
        gradients = field.logit_gradients
    return {
        "normals": normals.surface_normals(gradients, kept.rays_o, kept.rays_d, depth, accumulation),
        "depth_with_background": depth_bg,
    }


def sample_metrics(outputs: Dict[str, Tensor]) -> Dict[str, Tensor]:
    """Batch means of :func:`sample_counts`: samples per ray marched and evaluated, and the fraction of marched
    samples that were useful (0 when nothing was marched)."""
    marched = outputs["marched_samples_per_ray"]
    return {
        "samples_per_ray_marched": marched.mean(),
        "samples_per_ray": outputs["samples_per_ray"].mean(),
        "useful_sample_fraction": outputs["useful_samples_per_ray"].sum() / marched.sum().clamp(min=1),
    }


def image_metrics(
    gt_rgb: Tensor, outputs: Dict[str, Tensor], psnr: Callable, ssim: Callable, lpips: Optional[Callable],
    occupancy_fraction: float,
) -> Dict[str, float]:
    """ns-eval's numbers for one image [H, W, 3]: PSNR, SSIM, :func:`sample_metrics`, the grid's occupied fraction,
    and LPIPS where its weights are on this machine (``lpips`` not None)."""
    gt = torch.moveaxis(gt_rgb, -1, 0)[None, ...]
    pred = torch.moveaxis(outputs["rgb"], -1, 0)[None, ...]
    metrics = {"psnr": float(psnr(gt, pred).item()), "ssim": float(ssim(gt, pred))}
    metrics.update({name: float(value) for name, value in sample_metrics(outputs).items()})
    metrics["occupancy_fraction"] = occupancy_fraction
    if lpips is not None:
        metrics["lpips"] = float(lpips(gt.clamp(0, 1), pred.clamp(0, 1)))
    return metrics
