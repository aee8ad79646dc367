r"""Surface normals of the porosity field: the logit's outward gradient where each ray is expected to end.

.. math::

    x^*_r = o_r + d_r\, \frac{\sum_{i \in r} w_i t_i}{\sum_{i \in r} w_i}, \qquad
    N_r = -\frac{\nabla_x a(x^*_r)}{\lVert \nabla_x a(x^*_r) \rVert + 10^{-10}}, \qquad
    \text{output} = \frac{N_r + 1}{2} \in [0, 1]^3

The logit ``a`` grows into matter (``rho = sigmoid(a)`` is the occupied fraction), so ``-grad a`` points out of the
surface, as nerfacto's normals (``-grad sigma``) do; a monotone map of ``a`` (``sigma = softplus(a) / delta0``) has
the same direction of gradient. The last step is nerfstudio's ``NormalsShader``: ``ns-export pointcloud`` /
``poisson`` read ``outputs["normals"]`` in ``[0, 1]`` and map it back with ``2 n - 1``, at the point
``o + d * depth`` that is ``x*`` itself; ``ns-render`` shows it as an image.

Why the field's gradient and not the depth image's: ``ns-export`` evaluates scattered training rays from the pixel
sampler, not whole images, so neighbouring pixels (whose back-projected points a depth normal is the cross product
of) are not at hand there. Why at ``x*`` and not composited over the samples (nerfacto's ``NormalsRenderer``): the
gradient is taken by central differences over a few ``delta0`` (:func:`central_difference_gradients`,
``normals_step``), six no-grad evaluations of the rho head per point, so once per ray costs a few times less than
once per sample (composited per sample, whole-image rendering took 2.5x as long as without normals on the bundled
mic run; docs/after_training.md), and on an opaque surface both give the normal there. Computed only outside
training (``eval_normals``).

Where it breaks: a ray with accumulation below ``min_accumulation`` gets ``N = 0``, shown as ``0.5`` grey. A ray
that ends partly on two surfaces has ``x*`` between them, where the field's gradient may be small or another
surface's. The hash grid's exact gradient is discontinuous across cell faces; central differences average it over
``2 h``, which also rounds edges thinner than that.

Example: a gradient ``(0, 0, -2)`` at ``x*`` gives ``N = (0, 0, 1)`` and the output ``(0.5, 0.5, 1)``.
"""

from __future__ import annotations

from typing import Callable

import torch
from jaxtyping import Float
from torch import Tensor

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


def surface_normals(
    logit_gradients: Callable[[Tensor], Tensor],
    rays_o: Float[Tensor, "num_rays 3"],
    rays_d: Float[Tensor, "num_rays 3"],
    depth: Float[Tensor, "num_rays 1"],
    accumulation: Float[Tensor, "num_rays 1"],
    min_accumulation: float = 1e-3,
) -> Float[Tensor, "num_rays 3"]:
    """The ``"normals"`` output: outward unit normals at each ray's expected termination point, mapped to [0, 1].

    ``depth`` is the expected depth along ``rays_d`` (``sum w t / sum w``); ``logit_gradients`` maps points to
    gradients of the logit: :func:`central_difference_gradients` of the field's logits, or the exact
    :meth:`~poro_nerfstudio.fields.hash_field.PoroField.logit_gradients`. Rays with ``accumulation <= min_accumulation``
    (1e-3: the gradient there would be of empty space) get the zero normal, 0.5 grey. No gradient flows.
    """
    hit = accumulation[:, 0] > min_accumulation
    normals = torch.zeros_like(rays_o)
    points = rays_o[hit] + rays_d[hit] * depth[hit].detach()
    if points.shape[0] > 0:
        normals[hit] = normals_from_logit_gradients(logit_gradients(points)).to(normals.dtype)
    return ((normals + 1.0) / 2.0).clamp(0.0, 1.0)
