"""The distortion regulariser of mip-NeRF 360 (nerfacto's ``distortion_loss``) on packed, possibly gapped samples.

Each sample ``i`` of a ray covers ``[s_i^0, s_i^1)`` in a normalised ray coordinate ``s`` with midpoint ``m_i`` and
weight ``w_i``. The loss penalises weight spread along the ray (fog, floaters) and is zero for a single opaque sample:

.. math::

    \\mathcal{L} = \\sum_{i,j} w_i w_j \\lvert m_i - m_j \\rvert + \\frac13 \\sum_i w_i^2 (s_i^1 - s_i^0)
    = 2 \\sum_i w_i \\big(m_i W_{<i} - (wm)_{<i}\\big) + \\frac13 \\sum_i w_i^2 (s_i^1 - s_i^0)

with ``W_{<i}`` and ``(wm)_{<i}`` per-ray exclusive prefix sums of ``w`` and ``w m`` (samples sorted by ``t``), so it
costs O(samples) instead of nerfstudio's O(samples^2) per ray (``lossfun_distortion``, which it equals on contiguous
bins). The marcher's samples may have gaps (skipped cells); the formula holds for any sorted intervals.

``s`` is nerfacto's spacing for unbounded scenes (``UniformLinDispPiecewiseSampler``): ``g(t) = t / 2`` below 1 and
``1 - 1 / (2 t)`` beyond, normalised to ``[0, 1]`` between the near and far planes, so distant samples, which the
contraction squeezes together, are not penalised for their large ``t``.

Where it breaks: ``t`` must be positive and sorted within each ray; the loss scale depends on the spacing (nerfacto's
multiplier, 0.002, assumes this one).
"""

from __future__ import annotations

import torch
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.rendering.compositing import accumulate_along_rays
from poro_nerfstudio.rendering.scan import exclusive_cumsum_packed


def piecewise_spacing(t: Tensor, near: float, far: float) -> Tensor:
    """nerfacto's normalised ray coordinate: ``(g(t) - g(near)) / (g(far) - g(near))`` with ``g`` as above.

    Example: ``near = 0.05, far = 1000``: ``t = 1`` gives ``(0.5 - 0.025) / (0.9995 - 0.025) = 0.4874``.
    """
    g = lambda x: torch.where(x < 1, x / 2, 1 - 1 / (2 * x))  # noqa: E731
    lo, hi = g(torch.tensor(float(near), device=t.device)), g(torch.tensor(float(far), device=t.device))
    return (g(t) - lo) / (hi - lo)


def distortion_loss_packed(
    weights: Float[Tensor, "total_samples"],
    s_starts: Float[Tensor, "total_samples"],
    s_ends: Float[Tensor, "total_samples"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
) -> Float[Tensor, "num_rays"]:
    """The distortion loss of each ray (module docstring); 0 for rays with no samples. Differentiable in ``weights``.

    Example: one ray, two samples ``[0, 0.1)`` and ``[0.5, 0.6)`` of weight 0.5 each: inter ``2 * 0.25 * 0.5 =
    0.25``, intra ``(0.25 * 0.1 + 0.25 * 0.1) / 3 = 0.01667``: 0.26667.
    """
    mids = (s_starts + s_ends) / 2
    w_before = exclusive_cumsum_packed(weights, ray_indices, num_rays)
    wm_before = exclusive_cumsum_packed(weights * mids, ray_indices, num_rays)
    per_sample = 2 * weights * (mids * w_before - wm_before) + weights**2 * (s_ends - s_starts) / 3
    return accumulate_along_rays(per_sample, None, ray_indices=ray_indices, num_rays=num_rays)[:, 0]


def depth_smoothness_loss(depth: Float[Tensor, "num_patches size size"]) -> Tensor:
    """RegNeRF's depth smoothness on rendered patches (Niemeyer et al. 2022, eq. 4, as its code averages it): the mean
    over patches and pixels ``(i, j) < (S - 1, S - 1)`` of

    .. math::

        (d_{i,j} - d_{i+1,j})^2 + (d_{i,j} - d_{i,j+1})^2 .

    It is zero for a constant patch and penalises the depth jumps of floaters and fog in views no training image
    sees. Depth should be in a bounded coordinate (poro-nerfacto gives the expected ``piecewise_spacing``, the
    background at the ray's far end), or distant content dominates. Needs ``S >= 2``.

    Example: the patch ``[[0, 1], [0, 1]]`` has one pixel pair term ``(0 - 0)^2 + (0 - 1)^2 = 1``: 1.
    """
    if depth.ndim != 3 or depth.shape[1] != depth.shape[2] or depth.shape[1] < 2:
        raise ValueError(f"depth must be [num_patches, S, S] with S >= 2, got {tuple(depth.shape)}")
    down = depth[:, :-1, :-1] - depth[:, 1:, :-1]
    right = depth[:, :-1, :-1] - depth[:, :-1, 1:]
    return (down**2 + right**2).mean()
