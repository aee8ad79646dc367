"""The field's output activation: the raw output ``h`` of the rho MLP, mapped to the logit ``a`` the renderer reads.

The renderer (``docs/design.md`` §1) reads a porosity logit ``a``, with ``tau = (delta / delta0) softplus(a)``. Two
activations produce it, and nothing downstream of ``a`` knows which:

- ``"porosity"`` (the default): ``a = h + b``, ``rho = sigmoid(a)``, with the bias ``b`` of
  :func:`poro_nerfstudio.fields.hash_field.initial_logit`.
- ``"density"`` (nerfacto's): ``sigma = s * trunc_exp(h)`` and ``tau = sigma * delta``, written as the porosity
  logit that gives the same ``tau`` (:func:`density_logit`):

  .. math::

      a = \\operatorname{softplus}^{-1}(\\delta_0 \\sigma) = \\log\\operatorname{expm1}(\\delta_0\\, s\\, e^{h}),
      \\qquad \\frac{\\delta}{\\delta_0}\\operatorname{softplus}(a) = \\sigma\\,\\delta

  so the weights, termination, the occupancy grid (``rho = sigmoid(a) = 1 - exp(-sigma delta0)``, nerfacc's
  occupancy test at step ``delta0``) and the MSE loss see nerfacto's ``tau`` exactly. ``s`` is nerfacto's
  ``average_init_density`` (0.01) and there is no bias: nerfacto's initialisation. Or ``s`` is
  :func:`matched_density_scale`, which gives a fresh field (``h`` near 0) the porosity activation's logits: the two
  activations then differ only in how ``tau`` grows with ``h`` (``e^h`` against ``softplus``), not where it starts.

This lets the density-against-porosity study (issue #15) change the activation and nothing else.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float
from torch import Tensor

ACTIVATIONS = ("porosity", "density")

TRUNC_EXP_LIMIT = 15.0
"""nerfstudio's ``trunc_exp`` (``nerfstudio.field_components.activations``) differentiates ``exp(clamp(h, -15, 15))``:
the forward is ``exp(h)``, the backward saturates beyond ``|h| = 15``."""

LOG_X_LIMIT = 80.0
"""``log(delta0 sigma)`` is clamped to ``[-80, 80]`` in the forward pass: ``e^80 = 5.5e34`` stays finite in float32
and ``e^-80 = 1.8e-35`` stays a normal float32, so ``a`` is finite; beyond these the sample is as opaque or as empty
as a float32 ``tau`` can say (``tau >= 5e34`` or ``<= 2e-35`` per step)."""


class _DensityLogit(torch.autograd.Function):
    """``a = log(expm1(x))``, ``x = exp(clamp(h + log_scale, -80, 80))``, with ``trunc_exp``'s gradient.

    Backward: ``da/dh = (da/dx) (dx/dh)`` with ``da/dx = 1 / (1 - e^-x)`` and ``dx/dh`` taken as ``trunc_exp``'s,
    ``exp(clamp(h, -15, 15) + log_scale)``. Where ``h`` is inside ``(-15, 15)`` the product is ``x / (1 - e^-x)``,
    which is 1 for small ``x`` and ``x`` for large: no cancellation at either end. Computed in float32 (or the
    input's wider dtype); half inputs come back as float32, as ``tau_from_logits`` does.
    """

    @staticmethod
    def forward(ctx, h: Tensor, log_scale: float) -> Tensor:  # type: ignore[override]
        h = h.float() if h.dtype in (torch.float16, torch.bfloat16) else h
        log_x = (h + log_scale).clamp(-LOG_X_LIMIT, LOG_X_LIMIT)
        x = torch.exp(log_x)
        small = x.clamp(max=20.0)
        # log(expm1(x)) as log x + log(expm1(x) / x): no underflow of expm1 for tiny x.
        a = torch.where(x > 20.0, x + torch.log1p(-torch.exp(-x)), log_x + torch.log(torch.expm1(small) / small))
        ctx.save_for_backward(h, x)
        ctx.log_scale = log_scale
        return a

    @staticmethod
    def backward(ctx, grad_a: Tensor):  # type: ignore[override]
        h, x = ctx.saved_tensors
        dx_dh = torch.exp(h.clamp(-TRUNC_EXP_LIMIT, TRUNC_EXP_LIMIT) + ctx.log_scale)
        return grad_a * dx_dh / -torch.expm1(-x), None


def density_logit(
    h: Float[Tensor, "*bs"], delta0: float, average_init_density: float = 0.01
) -> Float[Tensor, "*bs"]:
    """The porosity logit of nerfacto's density ``sigma = s trunc_exp(h)``: ``a = log(expm1(delta0 sigma))``.

    Contract: ``(delta / delta0) softplus(a) = sigma delta`` for every ``delta`` (exact up to float rounding while
    ``h + log(delta0 s)`` is inside ``[-80, 80]``, see :data:`LOG_X_LIMIT`), and ``d a / d h`` is what
    nerfstudio's ``trunc_exp`` gives through the same composition.

    Example: ``delta0 = 0.01``, ``s = 0.01``, ``h = 0``: ``sigma = 0.01``, ``delta0 sigma = 1e-4``,
    ``a = log(expm1(1e-4)) = -9.21029``; ``rho = sigmoid(a) = 1 - exp(-1e-4) = 9.9995e-5``.

    Where it breaks: with the MLE loss, whose ``-log rho`` term has ``d/dh = -(dx/dh) / x``: under ``trunc_exp``'s
    saturated gradient that is ``e^(-15 - h)`` for ``h < -15``, unbounded; the model config refuses that pairing.
    """
    if not (delta0 > 0 and math.isfinite(delta0) and average_init_density > 0 and math.isfinite(average_init_density)):
        raise ValueError(
            f"density_logit needs a positive finite delta0 and average_init_density, got {delta0} and "
            f"{average_init_density}."
        )
    return _DensityLogit.apply(h, math.log(delta0 * average_init_density))


def matched_density_scale(logit_bias: float, delta0: float) -> float:
    """The density scale ``s`` at which ``h = 0`` gives the porosity activation's logit ``b`` (its bias).

    .. math:: s = \\operatorname{softplus}(b) / \\delta_0, \\qquad
        \\log\\operatorname{expm1}(\\delta_0 s e^{0}) = \\log\\operatorname{expm1}(\\operatorname{softplus}(b)) = b

    so ``tau = sigma delta = (delta / delta0) softplus(b)`` at ``h = 0`` under both activations. Near ``h = 0`` they
    have the same slope to within ``x / 2`` (``d a / d h = x / (1 - e^{-x})`` at ``x = softplus(b)``, against 1).

    Example: lego_200 (``b = -6.62``, ``delta0 = 0.0101``): ``s = 1.33e-3 / 0.0101 = 0.131``, 13x nerfacto's 0.01.
    """
    if not (math.isfinite(logit_bias) and delta0 > 0 and math.isfinite(delta0)):
        raise ValueError(f"matched_density_scale needs a finite bias and a positive finite delta0, got {logit_bias}, "
                         f"{delta0}.")
    softplus_b = logit_bias + math.log1p(math.exp(-logit_bias)) if logit_bias > 0 else math.log1p(math.exp(logit_bias))
    return softplus_b / delta0


def reference_density_logit(h: Tensor, delta0: float, average_init_density: float = 0.01) -> Tensor:
    """Twin of :func:`density_logit`, the formula as written, in float64, differentiated by autograd (so with
    ``exp``'s own gradient: it equals the fast path's for ``|h| < 15``)."""
    sigma = average_init_density * torch.exp(h.double())
    return torch.log(torch.expm1(delta0 * sigma))
