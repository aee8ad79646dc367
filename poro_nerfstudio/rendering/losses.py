"""Photometric losses for the porosity model: MSE on the composite, and the event maximum likelihood (MLE).

MSE compares the composited colour with the pixel, as nerfacto does. MLE (docs/design.md §2, the proposal's
equation (5) corrected) explains a ray's colour by *one* event: the ray stops in sample ``i`` (probability
``w_i``) and shows that sample's colour, or it escapes (probability ``T_N``) and shows the background. Colours
are compared in logit space, ``z = logit(clamp(C_gt, eps, 1 - eps))`` against the colour head's pre-sigmoid
output ``u_i``:

.. math::

    L_i &= \\frac{\\lVert z - u_i \\rVert^2}{2 s^2} - \\log w_i,
    \\qquad -\\log w_i = -\\log \\rho_i + \\sum_{j<i} \\tau_j \\\\
    L_{bg} &= \\frac{\\lVert z - \\operatorname{logit}(bg) \\rVert^2}{2 s^2} + \\sum_j \\tau_j \\\\
    L &= -T \\log \\Big( \\sum_i e^{-L_i / T} + e^{-L_{bg} / T} \\Big)

with ``T = temp``. At ``temp = 1`` this is the exact negative log-likelihood of the event mixture
``sum_i w_i N(z; u_i, s^2 I) + T_N N(z; logit(bg), s^2 I)`` less its Gaussian normaliser
``(3/2) log(2 pi s^2)`` (a constant: ``L + 1.5 * log(2 * pi * s**2)`` is the full NLL of ``z``). As
``temp -> 0`` it tends to the proposal's hard minimum ``min(L_0, ..., L_bg)`` from below, with
``min - temp * log(N + 1) <= L <= min``.

Worked example (one ray, two samples at ``delta0``, ``a = [0, 0]``, grey pixel ``C_gt = 0.5`` so ``z = 0``,
``u_0 = (0, 0, 0)``, ``u_1 = (1, 1, 1)``, white background, ``s = 1``, ``eps = 1e-3``)::

    tau    = softplus(0) = log 2 = 0.693147 per sample;  -log rho_i = softplus(-0) = 0.693147
    L_0    = 0   + 0.693147                     = 0.693147
    L_1    = 1.5 + 0.693147 + 0.693147          = 2.886294
    L_bg   = 3 * logit(0.999)^2 / 2 + 2 log 2   = 3 * 6.906755^2 / 2 + 1.386294 = 72.941187
    temp=1:   L = -log(e^-0.693147 + e^-2.886294 + e^-72.94) = -log(0.5 + 0.055783) = 0.587378
    temp=0.1: L = 0.693147 (the hard min, to 3e-11)

Where it breaks:

- ``deltas`` must be positive. A zero-length sample is an impossible event (``L_i = +inf``): the forward value
  stays right (the soft minimum ignores it) but a gradient with respect to that ``delta`` is NaN.
- float16 / bfloat16 inputs are computed and returned in float32: a long saturated ray sums ``tau`` past the
  float16 range (64 samples at ``a = 1e4`` give 6.4e5 > 65504).
- ``temp`` far below the spread of the event costs makes the loss the hard minimum, whose gradient reaches one
  event only. Values and gradients stay finite for any ``temp`` down to the compute dtype's smallest normal number
  (``-cost / temp`` is never formed: the costs are shifted by their minimum first); a smaller ``temp`` raises
  ``ValueError`` (docs/half_precision.md).
- Packed ``ray_indices`` must be sorted and lie in ``[0, num_rays)``: ``scan.exclusive_cumsum_packed``
  checks both (one device sync) and raises ``ValueError``.
- ``tau`` comes from ``transmittance.tau_from_logits`` (torch's ``softplus``, linear above ``a = 20``): in float64
  it is off by ``e^-a <= 2e-9`` for ``20 < a < 37``, a relative error below 1e-10 of the costs it enters.
  ``-log rho_i`` comes from ``stop_probability.neg_log_rho_from_logits``, exact at both ends.
"""

from __future__ import annotations

import math
from typing import Optional, Union

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.rendering.scan import exclusive_cumsum_packed
from poro_nerfstudio.rendering.stop_probability import SOFTPLUS_THRESHOLD, neg_log_rho_from_logits
from poro_nerfstudio.rendering.transmittance import tau_from_logits

DEFAULT_EPS = 1e-3
"""Clamp for ``logit(C_gt)`` and ``logit(bg)``. ``logit(1 - 1e-3) = 6.9068``: finite for the exactly-white Blender
background, and reachable by a colour head whose sigmoid still has slope ``1e-3``. It is below half an 8-bit step
(``1 / 510 = 1.96e-3``), so the clamp moves only the levels 0 and 255 and keeps them apart from levels 1 and 254."""

DEFAULT_S = 1.0
"""Standard deviation of the colour residual, in logit units. At 1 a miss of one logit unit per channel costs
0.5 nats, the scale of one sample's ``softplus`` opacity terms, so neither term drowns the other at the start.
A knob for the lead to tune."""

DEFAULT_TEMP = 1.0
"""Soft-minimum temperature. 1 is the exact mixture likelihood, which gives every event a gradient in proportion
to its posterior; the proposal's hard minimum (``temp -> 0``) trains one event per ray and cannot pull weight
towards a surface that is not yet the best event."""

def _positive_float(name: str, value: float, hint: str, upper: float = math.inf) -> None:
    """Raise TypeError / ValueError unless ``0 < value < upper`` is a finite real number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise TypeError(f"{name} must be a float ({hint}); got {type(value).__name__} {value!r}.")
    if not (math.isfinite(float(value)) and 0.0 < float(value) < upper):
        bound = f"0 < {name} < {upper}" if math.isfinite(upper) else f"a finite {name} > 0"
        raise ValueError(f"{name} must satisfy {bound} ({hint}); got {value!r}.")


def _check_hyper(temp: float, s: float, eps: float, delta0: float) -> None:
    """Raise for a hyperparameter outside its domain, naming it, the domain and a sane value."""
    _positive_float("temp", temp, "1.0 = exact likelihood, -> 0 = the proposal's hard min")
    _positive_float("s", s, "the colour standard deviation in logit units, e.g. 1.0")
    _positive_float("eps", eps, "the colour clamp, e.g. 1e-3", upper=0.5)
    _positive_float("delta0", delta0, "the reference step length of the porosity, e.g. the marching step")


def _check_temp(temp: float, dtype: torch.dtype) -> None:
    """Raise ValueError for a ``temp`` below the smallest normal number of the compute dtype.

    The soft minimum is computed as ``m - temp * log(sum_k exp(-(L_k - m) / temp))`` with ``m = min_k L_k``, so
    every ``(L_k - m) / temp`` is ``>= 0`` (``+inf`` at worst, giving ``exp = 0``) and the cheapest event gives
    ``exp(0) = 1``: finite for any ``temp`` the dtype can hold. Below ``finfo(dtype).tiny`` (1.2e-38 in float32)
    ``temp`` is subnormal or rounds to 0, and ``0 / 0`` would be NaN.
    """
    tiny = torch.finfo(dtype).tiny
    if float(temp) < tiny:
        raise ValueError(
            f"temp={temp!r} is below the smallest normal {dtype} number ({tiny:.3g}): the loss is computed in {dtype} "
            f"and cannot divide by it. Use temp >= {tiny:.3g} (the loss is then the hard minimum of the event costs "
            "to within temp * log(N + 1)), or float64 inputs."
        )


def _check_packed(
    logits: Tensor,
    colour_logits: Tensor,
    gt_rgb: Tensor,
    background: Tensor,
    ray_indices: Tensor,
    num_rays: int,
    deltas: Optional[Tensor],
) -> None:
    """Raise ValueError for packed MLE inputs of the wrong shape or type, naming the argument and the fix."""
    if logits.dim() != 1:
        raise ValueError(
            f"logits must be packed, shape (total_samples,); got {tuple(logits.shape)}. "
            "Pack [num_rays, num_samples] samples first: flatten them and give each its ray index (nerfacc's layout)."
        )
    if tuple(colour_logits.shape) != (logits.shape[0], 3):
        raise ValueError(
            f"colour_logits must have shape ({logits.shape[0]}, 3) (pre-sigmoid RGB per sample); "
            f"got {tuple(colour_logits.shape)}."
        )
    if tuple(ray_indices.shape) != tuple(logits.shape) or ray_indices.dtype.is_floating_point:
        raise ValueError(
            f"ray_indices must be an integer tensor of shape {tuple(logits.shape)}; got "
            f"{ray_indices.dtype} {tuple(ray_indices.shape)}."
        )
    if not isinstance(num_rays, int) or num_rays < 0:
        raise ValueError(f"num_rays must be an int >= 0 (gt_rgb.shape[0]); got {num_rays!r}.")
    if tuple(gt_rgb.shape) != (num_rays, 3):
        raise ValueError(
            f"gt_rgb must have shape {(num_rays, 3)} (one RGB per ray); got {tuple(gt_rgb.shape)}. "
            "Drop an alpha channel before the loss (gt_rgb[..., :3] after blending)."
        )
    if tuple(background.shape) not in ((3,), (num_rays, 3)):
        raise ValueError(f"background must have shape (3,) or {(num_rays, 3)}; got {tuple(background.shape)}.")
    if deltas is not None and deltas.shape != logits.shape:
        raise ValueError(
            f"deltas must have the shape of logits, {tuple(logits.shape)}; got {tuple(deltas.shape)}. "
            "nerfstudio's RaySamples.deltas carries a trailing 1: pass deltas.squeeze(-1)."
        )


def _compute_dtype(*tensors: Tensor) -> torch.dtype:
    """The common floating dtype, at least float32 (see "where it breaks" in the module docstring)."""
    dtype = torch.float32
    for t in tensors:
        dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def colour_logits_from_rgb(rgb: Float[Tensor, "*bs 3"], eps: float = DEFAULT_EPS) -> Float[Tensor, "*bs 3"]:
    """Logit-space target colour ``z = logit(clamp(rgb, eps, 1 - eps))``.

    .. math::

        z = \\log \\frac{c}{1 - c}, \\qquad c = \\min(\\max(rgb, \\epsilon), 1 - \\epsilon)

    Example: ``rgb = 1.0`` (a Blender background) gives ``logit(0.999) = 6.906755``; ``rgb = 0.5`` gives 0.
    Where it breaks: the clamp has zero gradient outside ``[eps, 1 - eps]`` (the target is data, so no loss).
    """
    return torch.logit(rgb.clamp(eps, 1.0 - eps))


def _segment_logsumexp_with_extra(
    values: Float[Tensor, "total_samples"],
    extra: Float[Tensor, "num_rays"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
) -> Float[Tensor, "num_rays"]:
    """Per ray, ``log(exp(extra_r) + sum_{k: ray_k = r} exp(values_k))``, stably.

    .. math::

        \\operatorname{lse}_r = m_r + \\log\\Big(e^{x_r - m_r} + \\sum_{k \\in r} e^{v_k - m_r}\\Big),
        \\qquad m_r = \\max(x_r, \\max_{k \\in r} v_k)

    ``m`` is detached: the identity holds for any finite ``m``, so its gradient is exactly zero, and detaching
    avoids ``amax``'s tie-splitting gradient. Each ray has its ``extra`` term (the escape event), so ``m_r`` is
    finite, the sum is at least 1 and the log never sees 0, including rays with no samples.
    Example: ``values = [0, -1]`` on ray 0, ``extra = [-2]`` gives ``log(1 + e^-1 + e^-2) = 0.407606``.
    """
    m = extra.detach().scatter_reduce(0, ray_indices, values.detach(), reduce="amax", include_self=True)
    total = torch.exp(extra - m).index_add(0, ray_indices, torch.exp(values - m[ray_indices]))
    return m + torch.log(total)


def mse_loss(pred_rgb: Float[Tensor, "num_rays 3"], gt_rgb: Float[Tensor, "num_rays 3"]) -> Float[Tensor, ""]:
    """Mean squared error over rays and channels, as nerfacto's ``MSELoss()(gt_rgb, pred_rgb)``.

    .. math::

        \\mathcal{L}_{MSE} = \\frac{1}{3 R} \\sum_{r, c} (C_{r,c} - \\bar C_{r,c})^2

    Example: ``pred = [[0.5, 0.5, 0.5]]``, ``gt = [[1, 0.5, 0]]`` gives ``(0.25 + 0 + 0.25) / 3 = 0.166667``.
    Where it breaks: nowhere in range; an empty batch (``num_rays = 0``) gives 0 with a zero gradient, where
    ``torch.nn.MSELoss`` gives NaN (0 / 0).
    """
    if pred_rgb.shape != gt_rgb.shape:
        raise ValueError(
            f"pred_rgb and gt_rgb must have the same shape (num_rays, 3); got {tuple(pred_rgb.shape)} and "
            f"{tuple(gt_rgb.shape)}. Blend an RGBA target onto the background first."
        )
    if pred_rgb.numel() == 0:
        return (pred_rgb - gt_rgb).sum() * 0.0
    return F.mse_loss(pred_rgb, gt_rgb)


def mle_loss(
    logits: Float[Tensor, "total_samples"],
    colour_logits: Float[Tensor, "total_samples 3"],
    gt_rgb: Float[Tensor, "num_rays 3"],
    background: Union[Float[Tensor, "num_rays 3"], Float[Tensor, "3"]],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    deltas: Optional[Float[Tensor, "total_samples"]] = None,
    delta0: float = 1.0,
    temp: float = DEFAULT_TEMP,
    s: float = DEFAULT_S,
    eps: float = DEFAULT_EPS,
) -> Float[Tensor, "num_rays"]:
    """Per-ray event MLE loss on packed samples (nerfacc layout; ``ray_indices`` non-decreasing).

    .. math::

        L_r = -T \\log \\Big( \\sum_{i \\in r} e^{-L_i / T} + e^{-L_{bg,r} / T} \\Big), \\quad
        L_i = \\frac{\\lVert z_r - u_i \\rVert^2}{2 s^2} - \\log \\rho_i + \\sum_{j<i,\\, j \\in r} \\tau_j,
        \\quad L_{bg,r} = \\frac{\\lVert z_r - \\operatorname{logit}(bg_r) \\rVert^2}{2 s^2} + \\sum_{j \\in r} \\tau_j

    ``colour_logits`` are the colour head's pre-sigmoid outputs ``u_i``; ``z = logit(clamp(gt_rgb, eps, 1 - eps))``
    and ``logit(bg)`` uses the same clamp. A ray with no samples keeps only its escape event:
    ``L_r = ||z_r - logit(bg_r)||^2 / (2 s^2)``. See the module docstring for a worked example, the constant that
    ``temp = 1`` drops, and where it breaks. Returns one loss per ray (take ``.mean()`` for the batch).

    Args:
        logits: porosity logits ``a_i``.
        colour_logits: pre-sigmoid colours ``u_i``.
        gt_rgb: pixel colours in ``[0, 1]``.
        background: the escape colour in ``[0, 1]``, per ray or one for all.
        ray_indices: the ray of each sample.
        num_rays: number of rays, ``gt_rgb.shape[0]``.
        deltas: sample lengths; ``None`` means every sample is ``delta0`` long.
        delta0: reference step of the porosity (docs/design.md §1).
        temp: soft-minimum temperature, ``> 0``; 1 = likelihood, ``-> 0`` = hard min.
        s: colour standard deviation in logit units, ``> 0``.
        eps: colour clamp, ``0 < eps < 0.5``.
    """
    _check_hyper(temp, s, eps, delta0)
    _check_packed(logits, colour_logits, gt_rgb, background, ray_indices, num_rays, deltas)

    dtype = _compute_dtype(logits, colour_logits, gt_rgb, background)
    _check_temp(temp, dtype)
    logits, colour_logits = logits.to(dtype), colour_logits.to(dtype)
    deltas = None if deltas is None else deltas.to(dtype)
    ray_indices = ray_indices.long()

    tau = tau_from_logits(logits, deltas, delta0)
    tau_before = exclusive_cumsum_packed(tau, ray_indices, num_rays)
    tau_total = tau.new_zeros(num_rays).index_add(0, ray_indices, tau)

    z = colour_logits_from_rgb(gt_rgb.to(dtype), eps)
    z_bg = colour_logits_from_rgb(background.to(dtype), eps).expand(num_rays, 3)
    inv_two_s2 = 1.0 / (2.0 * s * s)

    stop_cost = (
        (z[ray_indices] - colour_logits).square().sum(-1) * inv_two_s2
        + neg_log_rho_from_logits(logits, deltas, delta0)
        + tau_before
    )
    escape_cost = (z - z_bg).square().sum(-1) * inv_two_s2 + tau_total
    # Shift by each ray's cheapest event before dividing by temp (see _check_temp): -cost / temp overflows to -inf
    # for every event once cost / temp > finfo.max, and the log-sum-exp of all -inf is NaN.
    m = escape_cost.detach().scatter_reduce(0, ray_indices, stop_cost.detach(), reduce="amin", include_self=True)
    shifted = _segment_logsumexp_with_extra(
        -(stop_cost - m[ray_indices]) / temp, -(escape_cost - m) / temp, ray_indices, num_rays
    )
    return m - temp * shifted


def reference_mle_loss(logits, colour_logits, gt_rgb, background, ray_indices, num_rays, deltas=None, delta0=1.0,
                       temp=DEFAULT_TEMP, s=DEFAULT_S, eps=DEFAULT_EPS) -> Float[Tensor, "num_rays"]:
    """Slow float64 twin of :func:`mle_loss`: enumerate every event of every ray in a Python loop (test oracle).

    Arguments, their shapes and defaults: those of :func:`mle_loss`.

    For each ray and each of its samples, in order: ``tau_i = (delta_i / delta0) softplus(a_i)``,
    ``rho_i = 1 - exp(-tau_i)`` (as ``-expm1(-tau_i)``), ``log w_i = log rho_i + sum_{j<i} log(1 - rho_j)``
    with ``log(1 - rho_j) = -tau_j`` (its definition; ``log1p(-rho)`` loses every digit once ``rho`` rounds
    to 1). Event cost = colour cost - log probability; the escape event has probability
    ``T_N = prod_j (1 - rho_j)``; ``L = -temp * logsumexp(-costs / temp)`` over the ray's list of events.
    Differentiable (autograd through the loop). Where it breaks: ``a < -745`` or so gives ``rho = 0`` and an
    infinite event cost: the forward value is still right, the gradient is NaN. Returns float64.
    """
    _check_hyper(temp, s, eps, delta0)
    f64 = torch.float64
    a = logits.to(f64)
    u = colour_logits.to(f64)
    d = torch.full_like(a, delta0) if deltas is None else deltas.to(f64)
    z = torch.logit(gt_rgb.to(f64).clamp(eps, 1.0 - eps))
    bg = background.to(f64).expand(num_rays, 3)
    z_bg = torch.logit(bg.clamp(eps, 1.0 - eps))
    losses = []
    for r in range(num_rays):
        log_transmittance = torch.zeros((), dtype=f64, device=a.device)
        costs = []
        for i in torch.nonzero(ray_indices == r).flatten().tolist():
            tau_i = (d[i] / delta0) * F.softplus(a[i], beta=1.0, threshold=SOFTPLUS_THRESHOLD)
            rho_i = -torch.expm1(-tau_i)
            log_w_i = torch.log(rho_i) + log_transmittance
            colour_cost = ((z[r] - u[i]) ** 2).sum() / (2.0 * s**2)
            costs.append(colour_cost - log_w_i)
            log_transmittance = log_transmittance - tau_i
        costs.append(((z[r] - z_bg[r]) ** 2).sum() / (2.0 * s**2) - log_transmittance)
        losses.append(-temp * torch.logsumexp(-torch.stack(costs) / temp, dim=0))
    if not losses:
        return torch.zeros(0, dtype=f64, device=a.device)
    return torch.stack(losses)
