r"""Optical thickness, transmittance and compositing weights from porosity logits, in log space (batched and packed).

A sample ``i`` of a ray covers ``[t_i, t_i + delta_i)`` and carries a logit ``a_i``. With the reference step
``delta0`` (docs/design.md §1, proposal eq. 4):

.. math::

    \tau_i = \frac{\delta_i}{\delta_0}\,\operatorname{softplus}(a_i) = -\log(1 - \rho_i), \qquad
    \rho_i = 1 - e^{-\tau_i} \;(= \sigma(a_i) \text{ when } \delta_i = \delta_0),

    T_i = \prod_{j<i} (1 - \rho_j) = \exp\Big(-\sum_{j<i} \tau_j\Big), \qquad w_i = T_i\,\rho_i,

    C = \sum_i w_i c_i + (1 - \textstyle\sum_i w_i)\,c_{bg}, \qquad \sum_i w_i + T_N = 1.

The fast path works in log space: ``log T`` is an exclusive scan of ``tau``, ``rho = -expm1(-tau)`` (or
``sigmoid(a)`` at ``delta == delta0``), so there is no ``log(0)``, no ``1 - rho`` cancellation and no ``+1e-7`` in a
product; gradients are finite at ``rho = 0`` and ``rho = 1``. The literal ``cumprod`` of ``1 - rho`` is kept as
:func:`reference_weights_from_logits`.

Contract: :func:`tau_from_logits` gives ``tau``; :func:`weights_from_logits` (batched) and
:func:`weights_from_logits_packed` (packed, scanned per ray by :mod:`poro_nerfstudio.rendering.scan`) give
``(weights, transmittance)``; the ``reference_`` functions are their slow, literal twins. Per-ray composites of
the weights (colour, accumulation, depth, background) are in :mod:`poro_nerfstudio.rendering.compositing`.

An *empty* sample (one that changes nothing) is written ``logits = -inf`` or ``deltas = 0``: both give ``tau = 0``
and ``rho = 0`` exactly, with zero gradient. ``logits = +inf`` is an opaque sample and is fine, except together with
``deltas = 0`` (``0 * inf = nan``).

Dtypes: float16 and bfloat16 are accepted, the math runs in float32 inside and weights and transmittance (in
``[0, 1]``) come back in the input dtype; ``tau`` (unbounded) stays in float32. float32 and float64 run in their own
precision. Everything is pure torch and device-agnostic (no nerfacc CUDA).
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.rendering.scan import PackedLayout, check_packed, compute_dtype, packed_layout

# ----------------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------------


def _log_cutoff(dtype: torch.dtype) -> float:
    """``floor(-log(finfo.tiny))``: 87 in float32, 708 in float64 (``exp(-87) = 1.65e-38`` is still a normal float).

    ``exp(-S)`` for larger ``S`` is subnormal or zero, and on x86 CPUs ``exp`` then takes a slow path (measured 75
    ms instead of 0.6 ms on 2M float32 values, at ``S = 88``), as does every product that yields a subnormal. A long
    opaque ray would hit it on almost every sample. So ``T`` with ``S >= 87`` is flushed to exactly 0: absolute
    error below 1.65e-38, and the gradient it drops is as small. The floor (not ``-log(tiny) = 87.34`` itself)
    keeps the float32-rounded cutoff on the normal side.
    """
    return float(math.floor(-math.log(torch.finfo(dtype).tiny)))


def _flushed_exp_neg_(log_transmittance: Tensor) -> Tensor:
    """``exp(-S)`` in place for ``S >= 0``, flushed to 0 where it would be subnormal (see :func:`_log_cutoff`)."""
    cutoff = _log_cutoff(log_transmittance.dtype)
    floor = math.exp(-cutoff)  # exp of the clamped value; threshold_ zeroes every T <= floor.
    return F.threshold_(log_transmittance.clamp_(max=cutoff).neg_().exp_(), floor, 0.0)


def _check_deltas(logits: Tensor, deltas: Optional[Tensor], delta0: float) -> None:
    if not (isinstance(delta0, (int, float)) and math.isfinite(delta0) and delta0 > 0):
        raise ValueError(f"delta0 must be a finite number > 0 (the reference step), got {delta0!r}")
    if deltas is None:
        return
    if not isinstance(deltas, Tensor):
        raise TypeError(f"deltas must be a Tensor or None, got {type(deltas).__name__}")
    try:
        shape = torch.broadcast_shapes(deltas.shape, logits.shape)
    except RuntimeError:
        shape = None
    if shape != logits.shape:
        raise ValueError(
            f"deltas of shape {tuple(deltas.shape)} must broadcast to logits of shape {tuple(logits.shape)} "
            "without enlarging it (nerfstudio's [..., num_samples, 1] deltas: pass deltas[..., 0])"
        )


# ----------------------------------------------------------------------------------------------------------------------
# optical thickness
# ----------------------------------------------------------------------------------------------------------------------


def tau_from_logits(
    logits: Float[Tensor, "*shape"], deltas: Optional[Float[Tensor, "*shape"]] = None, delta0: float = 1.0
) -> Float[Tensor, "*shape"]:
    r"""Optical thickness of each sample, step-aware.

    .. math::

        \tau_i = \frac{\delta_i}{\delta_0}\,\operatorname{softplus}(a_i) = -\log(1 - \rho_i)

    ``deltas=None`` means every step equals ``delta0`` (then ``tau = softplus(logits)``). ``deltas`` must broadcast
    to ``logits``; the result has the shape of ``logits`` and the compute dtype (:func:`scan.compute_dtype`:
    float32 for float16 / bfloat16 inputs, which are not rounded back).

    Example: ``a = 0`` gives ``tau = log 2 = 0.6931`` (``rho = 0.5``); half a step (``delta = delta0 / 2``) gives
    ``tau = 0.3466`` (``rho = 0.2929``), and two such halves compose to ``rho = 0.5`` again.

    Where it breaks: ``softplus`` is linear beyond ``a = 20`` (torch's threshold), exact to float rounding;
    ``a = -inf`` gives ``tau = 0`` with zero gradient; ``a = +inf`` gives ``inf`` (times ``deltas = 0``: ``nan``).
    float16 / bfloat16 come back in float32: ``tau`` is unbounded, and rounded to float16 it was ``inf`` once
    ``(delta / delta0) softplus(a) > 65504`` (``a = 20`` over ``delta = 1e4 delta0``), and 0 below 6e-8 (``a = -20``
    gives ``2.1e-9``); bfloat16 keeps the range but only 8 bits (docs/half_precision.md).
    """
    _check_deltas(logits, deltas, delta0)
    dtype = compute_dtype(logits.dtype, *(() if deltas is None else (deltas.dtype,)))
    tau = F.softplus(logits.to(dtype))
    if deltas is not None:
        tau = tau * (deltas.to(dtype) / delta0)
    return tau


# ----------------------------------------------------------------------------------------------------------------------
# weights and transmittance
# ----------------------------------------------------------------------------------------------------------------------


class _LogSpaceWeights(torch.autograd.Function):
    r"""Fused forward and hand-written backward of the log-space compositing, batched or packed (``layout``).

    Forward, with ``r = delta / delta0`` (``ratio=None``: 1):

    .. math::

        \tau = r\,\operatorname{softplus}(a), \quad S_i = \sum_{j<i}\tau_j, \quad T_i = e^{-S_i}, \quad
        \rho_i = -\operatorname{expm1}(-\tau_i) \;(\sigma(a_i) \text{ when } r = 1), \quad w_i = T_i \rho_i

    Backward, with ``T_{i+1} = T_i (1 - rho_i)`` and cotangents ``gw, gT``:

    .. math::

        \bar\tau_k = \bar w_k T_{k+1} - \sum_{i>k} (\bar w_i w_i + \bar T_i T_i), \qquad
        \bar a_k = \bar\tau_k\, r_k\, \sigma(a_k), \qquad \bar r_k = \bar\tau_k \operatorname{softplus}(a_k)

    (``dT_i / dtau_k = -T_i`` for ``i > k``; ``dw_k / dtau_k = T_k e^{-tau_k} = T_{k+1}``). Every term is a product
    of bounded factors, so it is finite at ``rho = 0`` and ``rho = 1``; the sum over ``i > k`` is a flipped scan,
    never a total minus a prefix. Buffers are reused in place: about half the memory passes of the same equations
    through autograd (measured 1.4x faster at 4096 x 128 and 1.7x at 4096 x 512 on the project's 2-core CPU). Not
    twice differentiable (the MLE and MSE losses need only first derivatives).
    """

    @staticmethod
    def forward(ctx, logits: Tensor, ratio: Optional[Tensor], layout: Optional[PackedLayout]):  # type: ignore[override]
        needs_grad = any(ctx.needs_input_grad)
        tau = F.softplus(logits)
        if ratio is not None:
            tau.mul_(ratio)
        if layout is None:
            after = torch.cumsum(tau, dim=-1)
            before = torch.cat([torch.zeros_like(after[..., :1]), after[..., :-1]], dim=-1)
            # T_{i+1} is T shifted by one, except the last, T_N: only that is kept.
            transmittance_next = _flushed_exp_neg_(after[..., -1:].clone())
            spare = after
        else:
            before = layout.exclusive(tau)
            # T_{i+1} of every sample (a ray's last one is its T_N); only a backward needs it.
            transmittance_next = _flushed_exp_neg_(before + tau) if needs_grad else None
            spare = tau
        transmittance = _flushed_exp_neg_(before)
        if ratio is None:
            rho = torch.sigmoid(logits, out=spare)
        else:
            rho = tau.neg_().expm1_().neg_()
        weights = rho.mul_(transmittance)
        ctx.layout = layout
        ctx.save_for_backward(logits, ratio, weights, transmittance, transmittance_next)
        return weights, transmittance

    @staticmethod
    def backward(ctx, grad_weights: Optional[Tensor], grad_transmittance: Optional[Tensor]):  # type: ignore[override]
        logits, ratio, weights, transmittance, transmittance_next = ctx.saved_tensors
        layout: Optional[PackedLayout] = ctx.layout
        if weights.numel() == 0:
            return torch.zeros_like(logits), None if ratio is None else torch.zeros_like(ratio), None
        if grad_weights is None:
            grad_weights = torch.zeros_like(weights)
        flow = grad_weights * weights
        if grad_transmittance is not None:
            flow.addcmul_(grad_transmittance, transmittance)
        if layout is None:
            scanned = flow.flip(-1).cumsum_(-1)
            grad_tau = flow
            grad_tau[..., :-1] = scanned[..., :-1].flip(-1)
            grad_tau[..., -1] = 0.0
            grad_tau.neg_()
            grad_tau[..., :-1].addcmul_(grad_weights[..., :-1], transmittance[..., 1:])
            grad_tau[..., -1:].addcmul_(grad_weights[..., -1:], transmittance_next)
            spare = scanned
        else:
            grad_tau = layout.reverse_exclusive(flow).neg_().addcmul_(grad_weights, transmittance_next)
            spare = flow
        grad_logits = grad_ratio = None
        if ctx.needs_input_grad[1]:
            grad_ratio = grad_tau * F.softplus(logits)
        if ctx.needs_input_grad[0]:
            grad_logits = grad_tau.mul_(torch.sigmoid(logits, out=spare))
            if ratio is not None:
                grad_logits.mul_(ratio)
        return grad_logits, grad_ratio, None


def _prepare(logits: Tensor, deltas: Optional[Tensor], delta0: float) -> Tuple[Tensor, Optional[Tensor]]:
    """Logits and ``deltas / delta0`` (broadcast to the logits) in the compute dtype."""
    _check_deltas(logits, deltas, delta0)
    dtype = compute_dtype(logits.dtype, *(() if deltas is None else (deltas.dtype,)))
    if deltas is None:
        ratio = None
    else:
        ratio = deltas.to(dtype) if delta0 == 1.0 else deltas.to(dtype) / delta0  # no copy at delta0 = 1
        ratio = ratio.expand(logits.shape).contiguous()
    return logits.to(dtype).contiguous(), ratio


def weights_from_logits(
    logits: Float[Tensor, "*bs num_samples"],
    deltas: Optional[Float[Tensor, "*bs num_samples"]] = None,
    delta0: float = 1.0,
) -> Tuple[Float[Tensor, "*bs num_samples"], Float[Tensor, "*bs num_samples"]]:
    r"""Compositing weights and (exclusive) transmittance along batched rays, in log space.

    .. math::

        T_i = \exp\Big(-\sum_{j<i}\tau_j\Big), \qquad w_i = T_i\,\rho_i, \qquad
        \rho_i = -\operatorname{expm1}(-\tau_i), \qquad \tau_i = \frac{\delta_i}{\delta_0}\operatorname{softplus}(a_i)

    Returns ``(weights, transmittance)``, both ``[*bs, num_samples]`` in the dtype of ``logits``. The final
    transmittance is ``T_N = 1 - weights.sum(-1)`` (equal to rounding) or ``T[..., -1] * (1 - rho[..., -1])``.

    Example (``delta = delta0``): ``a = [0, 0]`` gives ``rho = [0.5, 0.5]``, ``T = [1, 0.5]``, ``w = [0.5, 0.25]``,
    ``T_N = 0.25``; ``a = [-inf, 0, 0]`` (an empty sample first) gives ``w = [0, 0.5, 0.25]``.

    Where it breaks:

    - ``T`` with ``sum tau >= 87`` (float32; 708 in float64) is flushed to exactly 0 (:func:`_log_cutoff`).
    - Gradients are finite and exact at ``rho = 0`` and ``rho = 1`` for finite logits (``+-1e4`` included);
      ``logits = -inf`` gets a zero gradient; ``+inf`` works, but gives a ``nan`` gradient for ``deltas``.
      First derivatives only (a fused backward).
    - Precision: float32 ``sigmoid`` (the ``deltas=None`` path) is within 1.5 ulp (9e-8 absolute near 1), the
      step-aware ``-expm1(-tau)`` within 1 ulp; relative precision holds for tiny weights (1e-7 at ``rho = 1e-13``,
      where ``1 - exp(-x)`` forms give 0).
    - Speed: logits in ``(-104, -87)`` make ``softplus`` subnormal, which x86 computes about 10x slower (only
      those elements; ``-1e4`` is fine).
    """
    if not isinstance(logits, Tensor):
        raise TypeError(f"logits must be a Tensor, got {type(logits).__name__}")
    if logits.dim() < 1:
        raise ValueError("logits must be [*bs, num_samples] with at least one dimension, got a 0-d tensor")
    a, ratio = _prepare(logits, deltas, delta0)
    weights, transmittance = _LogSpaceWeights.apply(a, ratio, None)
    return weights.to(logits.dtype), transmittance.to(logits.dtype)


def weights_from_logits_packed(
    logits: Float[Tensor, "total_samples"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    deltas: Optional[Float[Tensor, "total_samples"]] = None,
    delta0: float = 1.0,
    layout: Optional[PackedLayout] = None,
) -> Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"]]:
    r"""Compositing weights and (exclusive) transmittance of packed samples, in log space.

    Same equations as :func:`weights_from_logits`; the exclusive scan of ``tau`` is segmented per ray
    (:func:`exclusive_cumsum_packed`), so its precision does not depend on ``total_samples``.

    Example: ``logits = [0, 0, 0]``, ``ray_indices = [0, 0, 2]``, ``num_rays = 3`` gives ``w = [0.5, 0.25, 0.5]``,
    ``T = [1, 0.5, 1]``; ray 1 has no samples (accumulation 0).

    ``layout``: the scan layout of ``ray_indices`` when the caller already has it (the sample selection builds the
    kept samples' layout from numbers it reads anyway: :func:`~poro_nerfstudio.rendering.scan.layout_from_counts`);
    None builds and checks it here.

    Where it breaks: as :func:`weights_from_logits`; ``ray_indices`` must be sorted (checked, one device sync, unless
    ``layout`` is given: then it must be that of ``ray_indices``, checked only by its size).
    """
    if not isinstance(logits, Tensor):
        raise TypeError(f"logits must be a Tensor, got {type(logits).__name__}")
    ray_indices = check_packed(logits, ray_indices, num_rays, "logits")
    a, ratio = _prepare(logits, deltas, delta0)
    if layout is None:
        layout = packed_layout(ray_indices, num_rays)
    elif layout.total != ray_indices.numel() or layout.num_rays != num_rays:
        raise ValueError(f"layout is for {layout.total} samples of {layout.num_rays} rays, not "
                         f"{ray_indices.numel()} of {num_rays}: pass the layout of these ray_indices, or None")
    weights, transmittance = _LogSpaceWeights.apply(a, ratio, layout)
    return weights.to(logits.dtype), transmittance.to(logits.dtype)


def reference_weights_from_logits(
    logits: Float[Tensor, "*bs num_samples"],
    deltas: Optional[Float[Tensor, "*bs num_samples"]] = None,
    delta0: float = 1.0,
) -> Tuple[Float[Tensor, "*bs num_samples"], Float[Tensor, "*bs num_samples"]]:
    r"""Slow, literal twin of :func:`weights_from_logits`: the ``cumprod`` of ``1 - rho`` (proposal eq. 4).

    .. math::

        \rho_i = 1 - e^{-\tau_i}, \qquad T_i = \prod_{j<i}(1 - \rho_j), \qquad w_i = \rho_i\,T_i

    Where it breaks (why it is not the fast path): ``1 - rho`` cancels for ``rho`` near 1 (in float32 it is 0 for
    ``a > 17``) and rounds to 1 for ``rho < 6e-8``; products of many such factors drift (relative error up to
    ``num_samples * 6e-8``). ``cumprod``'s gradient divides by its input (slow path at 0).
    """
    _check_deltas(logits, deltas, delta0)
    tau = tau_from_logits(logits, deltas, delta0)
    rho = 1.0 - torch.exp(-tau)
    ones = torch.ones_like(rho[..., :1])
    transmittance = torch.cumprod(torch.cat([ones, 1.0 - rho[..., :-1]], dim=-1), dim=-1)
    return (rho * transmittance).to(logits.dtype), transmittance.to(logits.dtype)


def reference_weights_from_logits_packed(
    logits, ray_indices, num_rays, deltas=None, delta0=1.0
) -> Tuple[Tensor, Tensor]:
    """Slow twin of :func:`weights_from_logits_packed` (its arguments, shapes and outputs):
    :func:`reference_weights_from_logits` ray by ray."""
    weights, transmittance = torch.zeros_like(logits), torch.zeros_like(logits)
    for ray in range(num_rays):
        mask = ray_indices == ray
        if mask.any():
            w, t = reference_weights_from_logits(logits[mask], None if deltas is None else deltas[mask], delta0)
            weights[mask], transmittance[mask] = w, t
    return weights, transmittance
