"""The stop surprise ``-log rho_i`` of a sample, from its porosity logit, finite at both ends of the range.

The MLE loss (:mod:`poro_nerfstudio.rendering.losses`) charges each termination event ``-log w_i = -log rho_i +
sum_{j<i} tau_j`` (docs/design.md §2). The sum is the renderer's ``tau`` (:mod:`poro_nerfstudio.rendering.transmittance`);
this module gives the first term, whose literal form ``-log(1 - exp(-tau_i))`` is ``+inf`` for a nearly empty
sample (``tau`` underflows) and loses every digit for a nearly full one:

.. math::

    -\\log \\rho_i = -\\log\\big(1 - e^{-\\tau_i}\\big), \\qquad
    \\tau_i = \\frac{\\delta_i}{\\delta_0} \\operatorname{softplus}(a_i)

Worked example: ``a = 0`` at ``delta0`` gives ``softplus(0) = log 2 = 0.693147``; at ``delta0 / 2``,
``-log(1 - 2^-0.5) = 1.227947``; ``a = -1e4`` gives ``1e4 - log(delta / delta0)`` (the literal form: ``+inf``).

Where it breaks: ``deltas == 0`` gives ``+inf`` (an impossible event) and a NaN gradient with respect to that
``delta``. Values are computed in the input dtype; the loss passes float32 or wider.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

_LOG_TINY = -40.0
"""Below ``log(tau) = -40`` (``tau < 4.2e-18``), ``-log(1 - exp(-tau)) = -log(tau) + tau / 2 + O(tau^2)`` is
``-log(tau)`` to 2e-18 absolute, below float64's resolution at 40 (7e-15); and ``log(softplus(a)) = a`` to
``e^a / 2``. -40 is far above float32's subnormal range (``e^-87``), so ``tau`` never underflows on the exact
branch."""

SOFTPLUS_THRESHOLD = 40.0
"""``softplus(x)`` is returned as ``x`` above this. torch's default, 20, drops ``e^-20 = 2e-9``: far above
float64's resolution at 20 (3.6e-15), so ``-log rho = softplus(-a)`` of a nearly empty sample (``a < -20``)
was off by up to 2e-9 in float64. At 40 the dropped ``e^-40 = 4e-18`` is below float64's resolution at 40
(7e-15). float16 / bfloat16 do not overflow in ``exp(x)`` for ``x < 40`` (checked on CPU; the losses compute
in float32 or wider anyway)."""


def _softplus(x: Tensor) -> Tensor:
    return F.softplus(x, beta=1.0, threshold=SOFTPLUS_THRESHOLD)


_LOG2 = math.log(2.0)
"""Switch point of ``log1mexp`` (Maechler 2012): ``expm1`` form below it, ``log1p`` form above it."""


def log_softplus(logits: Float[Tensor, "*shape"]) -> Float[Tensor, "*shape"]:
    """``log(softplus(a)) = log(log(1 + e^a))``, finite for every finite ``a``.

    .. math::

        \\log \\operatorname{softplus}(a) = \\begin{cases} a & a < -40 \\\\
        \\log \\log(1 + e^a) & \\text{otherwise} \\end{cases}

    Example: ``a = 0`` gives ``log(log 2) = -0.366513``; ``a = -1e4`` gives ``-1e4`` where the literal form
    is ``log(0) = -inf`` in float32 and float64. The branch error is ``e^a / 2 < 3e-18``.
    """
    direct = torch.log(_softplus(logits.clamp_min(_LOG_TINY)))
    return torch.where(logits < _LOG_TINY, logits, direct)


def _log1mexp(x: Tensor) -> Tensor:
    """``log(1 - exp(-x))`` for ``x > 0``, accurate at both ends (Maechler 2012); each branch sees a safe input
    so that ``torch.where`` never multiplies an infinite gradient by zero."""
    small = torch.log(-torch.expm1(-x.clamp_max(_LOG2)))
    large = torch.log1p(-torch.exp(-x.clamp_min(_LOG2)))
    return torch.where(x < _LOG2, small, large)


def neg_log_rho_from_logits(
    logits: Float[Tensor, "*shape"], deltas: Optional[Float[Tensor, "*shape"]] = None, delta0: float = 1.0
) -> Float[Tensor, "*shape"]:
    """Stop surprise ``-log rho_i`` of the step-aware porosity, without ``log(0)``.

    .. math::

        -\\log \\rho_i = -\\log\\big(1 - e^{-\\tau_i}\\big), \\qquad
        \\tau_i = \\frac{\\delta_i}{\\delta_0} \\operatorname{softplus}(a_i)

    At ``delta_i == delta0`` (or ``deltas=None``) this is ``softplus(-a_i)`` exactly, and that form is used.
    Otherwise, where ``log tau = log(delta / delta0) + log_softplus(a) < -40``, ``-log rho = -log tau`` (error
    ``tau / 2``); above it ``log1mexp(tau)``. Examples: ``a = 0`` at ``delta0`` gives
    ``log 2 = 0.693147``; ``a = 0, delta = delta0 / 2`` gives ``-log(1 - 2^-0.5) = 1.227947``; ``a = -1e4``
    gives ``1e4 - log(delta / delta0)`` where the literal form is ``+inf``; ``a = +1e4`` gives 0.

    Where it breaks: ``deltas == 0`` gives ``+inf`` (an impossible event, see the module docstring).
    """
    if deltas is None:
        return _softplus(-logits)
    ratio = deltas / delta0
    log_tau = torch.log(ratio) + log_softplus(logits)
    tiny = log_tau < _LOG_TINY
    # tau itself, not exp(log_tau): the round trip through log puts a few ulps of log(tau) into tau, which
    # -log rho ~ e^-tau turns into a 1e-5 relative error at a = 55 in float32. The placeholder 1.0 keeps
    # log1mexp's gradient finite where tau underflows (that branch is not selected there).
    tau = torch.where(tiny, torch.ones_like(log_tau), ratio * _softplus(logits))
    return torch.where(tiny, -log_tau, -_log1mexp(tau))
