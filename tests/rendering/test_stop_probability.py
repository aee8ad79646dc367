"""Tests for poro_nerfstudio.rendering.stop_probability: worked examples, gradcheck across both branches, and the general
(step-aware) form against the exact ``softplus(-a)`` at ``delta == delta0``."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from poro_nerfstudio.rendering.stop_probability import log_softplus, neg_log_rho_from_logits


def test_worked_examples():
    # log(softplus(0)) = log(log 2) = -0.366513; far left it is the logit itself (literal form gives -inf).
    ls = log_softplus(torch.tensor([0.0, -1e4, 1e4], dtype=torch.float64))
    torch.testing.assert_close(ls, torch.tensor([math.log(math.log(2)), -1e4, math.log(1e4)], dtype=torch.float64))
    assert torch.isinf(torch.log(F.softplus(torch.tensor(-1e4, dtype=torch.float64))))
    # -log rho: a = 0 at delta0 -> log 2; a = 0, delta = delta0 / 2 -> -log(1 - 2^-0.5) = 1.227947;
    # a = -1e4, delta = 0.5 -> 1e4 + log 2 (tau = 0.5 e^-1e4, below float64); a = 1e4 -> 0.
    nlr = neg_log_rho_from_logits(
        torch.tensor([0.0, 0.0, -1e4, 1e4], dtype=torch.float64),
        torch.tensor([1.0, 0.5, 0.5, 0.5], dtype=torch.float64),
    )
    expected = torch.tensor([math.log(2), -math.log(1 - 2**-0.5), 1e4 + math.log(2), 0.0], dtype=torch.float64)
    torch.testing.assert_close(nlr, expected, rtol=1e-15, atol=0)  # 1e4 + log 2 is exact to its last ulp


def test_gradcheck_across_both_branches():
    # The stable -log rho branch (log tau < -40) and the log1mexp switch (tau = log 2) are both crossed here.
    a = torch.tensor([-45.0, -38.0, -0.3665, 0.0, 3.0, 40.0], dtype=torch.float64, requires_grad=True)
    dd = torch.tensor([1.0, 1.0, 1.0, 0.5, 2.0, 1.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(neg_log_rho_from_logits, (a, dd))


def test_neg_log_rho_at_delta0_is_softplus_of_minus_logit():
    # At delta == delta0 the general (log1mexp) path must agree with softplus(-a), the exact form.
    a = torch.cat([torch.linspace(-80, 80, 4001, dtype=torch.float64), torch.tensor([-1e4, -745.0, 700.0, 1e4])])
    general = neg_log_rho_from_logits(a, torch.full_like(a, 0.25), delta0=0.25)
    exact = torch.logaddexp(torch.zeros_like(a), -a)  # softplus(-a) without torch.softplus's x > 20 cut-off
    # float64: tau = softplus(a) carries half an ulp of a (<= 8e-15 near 80), and exp(-tau) turns that into a
    # relative error of the same size: 1e-13 leaves headroom; atol covers the subnormal tail at a = 700.
    torch.testing.assert_close(general, exact, rtol=1e-13, atol=1e-300)
    torch.testing.assert_close(neg_log_rho_from_logits(a), exact, rtol=1e-15, atol=1e-300)  # the exact form
    a32 = torch.linspace(-60, 60, 2001)
    general32 = neg_log_rho_from_logits(a32, torch.ones_like(a32))
    # float32: half an ulp of tau ~ a (6e-8 * 60) becomes a relative error 4e-6 in exp(-tau) at a = 60.
    torch.testing.assert_close(general32, F.softplus(-a32), rtol=1e-5, atol=1e-30)
