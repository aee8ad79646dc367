r"""Surface normals of the porosity field: per sample from the logit's gradient, per ray composited by the weights.

.. math::

    n_i = -\frac{\nabla_x a(x_i)}{\lVert \nabla_x a(x_i) \rVert}, \qquad
    N_r = \frac{\sum_{i \in r} w_i n_i}{\lVert \sum_{i \in r} w_i n_i \rVert + 10^{-10}}, \qquad
    \text{output} = \frac{N_r + 1}{2} \in [0, 1]^3

The logit ``a`` grows into matter (``rho = sigmoid(a)`` is the occupied fraction), so ``-grad a`` points out of the
surface, as nerfacto's normals (``-grad sigma``) do; a monotone map of ``a`` (``sigma = softplus(a) / delta0``) has
the same direction of gradient, so the normal is the one nerfacto would take from the equivalent density. The last
step is nerfstudio's ``NormalsShader``: ``ns-export pointcloud`` / ``poisson`` read ``outputs["normals"]`` in
``[0, 1]`` and map it back with ``2 n - 1``; ``ns-render`` shows it as an image.

Why the field's gradient and not the depth image's: ``ns-export`` evaluates scattered training rays from the pixel
sampler, not whole images, so neighbouring pixels (whose back-projected points a depth normal is the cross product
of) are not at hand there; the gradient is defined per ray. The model takes it by central differences over a few
``delta0`` (:func:`central_difference_gradients`, ``normals_step``): six no-grad evaluations of the rho head per
surviving sample, so it computes normals only outside training (``eval_normals``).

Where it breaks: a sample where the gradient vanishes (flat field, outside the box) contributes a zero normal; a ray
whose weighted sum vanishes (no samples, or opposite normals cancelling) gets ``N = 0``, shown as ``0.5`` grey.
The hash grid's exact gradient is discontinuous across cell faces, so exact single-sample normals are
noisy; central differences average the gradient over ``2 h``, which also rounds edges thinner than that.

Example: two samples of one ray with ``w = [0.75, 0.25]``, normals ``[0, 0, 1]`` and ``[1, 0, 0]``: the sum is
``[0.25, 0, 0.75]``, ``N = [0.316, 0, 0.949]``, output ``[0.658, 0.5, 0.974]``.
"""

from __future__ import annotations

from typing import Callable

import torch
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.compositing import accumulate_along_rays

NORMALIZE_EPS = 1e-10  # nerfstudio's safe_normalize: a zero vector stays zero instead of becoming NaN


def central_difference_gradients(
    logits: Callable[[Tensor], Tensor], positions: Float[Tensor, "n 3"], step: float, chunk: int = 1 << 16
) -> Float[Tensor, "n 3"]:
    r"""The gradient of ``logits`` at ``positions`` by central differences of half-width ``step`` (world units).

    .. math:: g_k(x) = \frac{a(x + h e_k) - a(x - h e_k)}{2h}

    Six no-grad evaluations per point, ``chunk`` points at a time (bounds the probes' memory: six times the
    encoder's working set). This is the gradient of the field averaged over ``2h`` along each axis: the hash
    grid's exact gradient jumps across cell faces, and on the bundled mic run its normals were 46 degrees (median)
    from the rendered depth map's, against 16 degrees here at ``h = 4 delta0`` (docs/after_training.md).

    Where it breaks: ``O(h^2)`` from the field's curvature; one-sided within ``h`` of the box faces (the field
    clamps positions onto the box). Example: ``a(x) = 1 - |x|`` at ``x = (0.3, 0, 0.4)``, ``h = 0.01``:
    ``(-0.6, 0, -0.8)`` to 1e-4.
    """
    if not step > 0:
        raise ValueError(f"step must be > 0 (world units), got {step}")
    out = positions.new_empty(positions.shape)
    offsets = torch.eye(3, dtype=positions.dtype, device=positions.device) * step
    with torch.no_grad():
        for start in range(0, positions.shape[0], chunk):
            x = positions[start : start + chunk, None, :]
            probes = torch.cat([x + offsets, x - offsets], dim=1).reshape(-1, 3)
            a = logits(probes).reshape(-1, 6)
            out[start : start + chunk] = (a[:, :3] - a[:, 3:]) / (2.0 * step)
    return out


def normals_from_logit_gradients(gradients: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs 3"]:
    """Unit outward normals ``-g / |g|`` from logit gradients ``g``; a zero gradient gives a zero normal."""
    return -gradients / (gradients.norm(dim=-1, keepdim=True) + NORMALIZE_EPS)


def composite_normals(
    weights: Float[Tensor, "total_samples"],
    normals: Float[Tensor, "total_samples 3"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
) -> Float[Tensor, "num_rays 3"]:
    """Each ray's weighted sum of sample normals, normalised (nerfstudio's ``NormalsRenderer``, packed samples)."""
    summed = accumulate_along_rays(weights, normals, ray_indices=ray_indices, num_rays=num_rays)
    return summed / (summed.norm(dim=-1, keepdim=True) + NORMALIZE_EPS)


def reference_composite_normals(
    weights: Float[Tensor, "total_samples"],
    normals: Float[Tensor, "total_samples 3"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
) -> Float[Tensor, "num_rays 3"]:
    """:func:`composite_normals` as a float64 loop over rays: the twin the tests compare with."""
    out = torch.zeros(num_rays, 3, dtype=torch.float64)
    for r in range(num_rays):
        mine = ray_indices == r
        total = (weights[mine].double()[:, None] * normals[mine].double()).sum(dim=0)
        norm = float(total.norm())
        out[r] = total / (norm + NORMALIZE_EPS)
    return out


def rendered_normals(
    logit_gradients: Callable[[Tensor], Tensor],
    positions: Float[Tensor, "total_samples 3"],
    weights: Float[Tensor, "total_samples"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
) -> Float[Tensor, "num_rays 3"]:
    """The ``"normals"`` output: composited outward normals mapped to ``[0, 1]`` (nerfstudio's convention).

    ``logit_gradients`` maps positions to gradients of the logit: :func:`central_difference_gradients` of the
    field's logits, or the exact :meth:`~poro_nerfstudio.field.PoroField.logit_gradients`. No gradient flows
    to the weights (the output is for export and display, not for a loss).
    """
    normals = normals_from_logit_gradients(logit_gradients(positions))
    per_ray = composite_normals(weights.detach(), normals, ray_indices, num_rays)
    return ((per_ray + 1.0) / 2.0).clamp(0.0, 1.0)
