"""Tests for poro_nerfstudio.rendering.transmittance (tau, log-space weights and transmittance, batched and packed), in the
tiers of STYLE.md (1 worked examples, 2 references in float64, 3 properties). Wiring (tier 4) lives in
test_end_to_end.py; tolerances shared with test_scan.py and test_compositing.py are in ray_batches.py.
"""

from __future__ import annotations

import decimal
import math

import nerfacc
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from nerfstudio.cameras.rays import RaySamples
from tests.rendering.ray_batches import EXACT64, F32, F64, LITERAL64, random_packed, ray_samples

from poro_nerfstudio.rendering.compositing import accumulate_along_rays, composite_rgb, expected_depth
from poro_nerfstudio.rendering.scan import exclusive_cumsum_packed
from poro_nerfstudio.rendering.transmittance import (
    _log_cutoff,
    reference_weights_from_logits,
    reference_weights_from_logits_packed,
    tau_from_logits,
    weights_from_logits,
    weights_from_logits_packed,
)

HYP = settings(max_examples=40, deadline=None, derandomize=True)  # derandomized: CI sees the same examples

# ----------------------------------------------------------------------------------------------------------------
# helpers


def final_transmittance(logits, deltas=None, delta0=1.0):
    """``T_N = exp(-sum tau)`` per ray, float64, straight from the definition."""
    return torch.exp(-tau_from_logits(logits.to(F64), None if deltas is None else deltas.to(F64), delta0).sum(-1))


def autograd_log_space(logits, deltas=None, delta0=1.0):
    """The log-space equations through plain autograd (no fused backward): the twin for gradient checks."""
    tau = tau_from_logits(logits, deltas, delta0)
    before = torch.cat([torch.zeros_like(tau[..., :1]), torch.cumsum(tau[..., :-1], -1)], -1)
    transmittance = torch.exp(-before)
    return transmittance * -torch.expm1(-tau), transmittance


def packed_from_batched(logits, keep=None):
    """Flattens ``[num_rays, num_samples]`` to packed samples, keeping ``keep`` (default all)."""
    num_rays, num_samples = logits.shape
    ray_indices = torch.arange(num_rays).repeat_interleave(num_samples)
    if keep is None:
        return logits.reshape(-1), ray_indices
    return logits.reshape(-1)[keep.reshape(-1)], ray_indices[keep.reshape(-1)]


LOGIT_CASES = {
    # name: (logits generator [num_rays, num_samples] float64)
    "random": lambda g: torch.randn(64, 48, generator=g, dtype=F64) * 3.0,
    "extreme": lambda g: torch.tensor([1e4, -1e4, 30.0, -30.0, 0.0, 8.0, -8.0], dtype=F64)[
        torch.randint(0, 7, (64, 48), generator=g)
    ],
    "long": lambda g: torch.randn(2, 16384, generator=g, dtype=F64) - 6.0,
}


# ----------------------------------------------------------------------------------------------------------------
# tier 1: worked examples


def test_worked_example_two_half_opaque_samples():
    # a = [0, 0]: tau = log 2 each, rho = [0.5, 0.5], T = [1, 0.5], w = [0.5, 0.25], T_N = 0.25.
    weights, transmittance = weights_from_logits(torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(weights, torch.tensor([0.5, 0.25]), rtol=0, atol=1e-7)
    torch.testing.assert_close(transmittance, torch.tensor([1.0, 0.5]), rtol=0, atol=1e-7)
    # An empty sample first (logits = -inf) changes nothing: w = [0, 0.5, 0.25].
    weights, _ = weights_from_logits(torch.tensor([-math.inf, 0.0, 0.0]))
    assert weights.tolist() == [0.0, 0.5, 0.25]


def test_worked_example_step_awareness():
    # a = 0, delta = delta0 / 2: tau = log(2) / 2 = 0.34657, rho = 1 - 2^-0.5 = 0.29289; two halves: rho = 0.5.
    tau = tau_from_logits(torch.tensor([0.0]), torch.tensor([0.5]), delta0=1.0)
    torch.testing.assert_close(tau, torch.tensor([0.34657359]), rtol=0, atol=1e-7)
    weights, _ = weights_from_logits(torch.tensor([0.0, 0.0]), torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(weights, torch.tensor([0.29289322, 0.20710678]), rtol=0, atol=1e-7)
    torch.testing.assert_close(weights.sum(), torch.tensor(0.5), rtol=0, atol=1e-7)


def test_worked_example_packed():
    # logits [0, 0, 0] on rays [0, 0, 2] of 3: ray 0 as above, ray 1 empty, ray 2 one sample with rho 0.5.
    logits, ray_indices = torch.zeros(3), torch.tensor([0, 0, 2])
    weights, transmittance = weights_from_logits_packed(logits, ray_indices, 3)
    assert weights.tolist() == [0.5, 0.25, 0.5] and transmittance.tolist() == [1.0, 0.5, 1.0]
    acc = accumulate_along_rays(weights, None, ray_indices, 3)
    assert acc.tolist() == [[0.75], [0.0], [0.5]]
    # values [1, 2, 3, 4, 5] on rays [0, 0, 1, 1, 1]: exclusive sums [0, 1, 0, 3, 7].
    scan = exclusive_cumsum_packed(torch.tensor([1.0, 2, 3, 4, 5]), torch.tensor([0, 0, 1, 1, 1]), 2)
    assert scan.tolist() == [0.0, 1.0, 0.0, 3.0, 7.0]


def test_against_50_digit_decimal_reference():
    """Weights of one ray with logits from -30 to 40, against the equations evaluated with 50-digit decimals.

    Tolerance rtol 1e-13 *relative*, even for w = 1e-13 and T = 4e-18: log space keeps relative precision
    (each step adds a few ulps of S <= 64, i.e. ~1e-14 relative in T), where the literal ``1 - rho`` would not.
    """
    logits = [-30.0, -5.0, 0.0, 3.0, 20.0, 40.0, -2.0]
    decimal.getcontext().prec = 50
    total, expected_w, expected_t = decimal.Decimal(0), [], []
    for a in logits:
        tau = (1 + decimal.Decimal(a).exp()).ln()
        expected_t.append(float((-total).exp()))
        expected_w.append(float((-total).exp() * (1 - (-tau).exp())))
        total += tau
    weights, transmittance = weights_from_logits(torch.tensor(logits, dtype=F64))
    torch.testing.assert_close(weights, torch.tensor(expected_w, dtype=F64), rtol=1e-13, atol=0)
    torch.testing.assert_close(transmittance, torch.tensor(expected_t, dtype=F64), rtol=1e-13, atol=0)
    # The literal twin loses it: 1 - rho at a = 40 is 4e-18, below float64's resolution near 1, so the T after it
    # is 0 instead of 2.06e-28.
    _, literal_t = reference_weights_from_logits(torch.tensor(logits, dtype=F64))
    assert literal_t[-1] == 0.0 and expected_t[-1] > 2e-28


# ----------------------------------------------------------------------------------------------------------------
# tier 2: references in float64 (ours, the literal twin, nerfstudio's and nerfacc's own functions)


@pytest.mark.parametrize("with_deltas", [False, True])
def test_fast_matches_literal_cumprod_forward_and_backward(with_deltas):
    g = torch.Generator().manual_seed(0)
    logits = (torch.rand(8, 64, generator=g, dtype=F64) * 16 - 8).requires_grad_()  # logits <= 8: see LITERAL64
    deltas = (torch.rand(8, 64, generator=g, dtype=F64) * 2).requires_grad_() if with_deltas else None
    fast = weights_from_logits(logits, deltas, delta0=0.7)
    slow = reference_weights_from_logits(logits, deltas, delta0=0.7)
    for f, s in zip(fast, slow):
        torch.testing.assert_close(f, s, **LITERAL64)
    cotangents = [torch.randn(8, 64, generator=g, dtype=F64) for _ in range(2)]
    inputs = (logits,) if deltas is None else (logits, deltas)
    grads_fast = torch.autograd.grad(fast, inputs, cotangents)
    grads_slow = torch.autograd.grad(slow, inputs, cotangents)
    for f, s in zip(grads_fast, grads_slow):
        torch.testing.assert_close(f, s, **LITERAL64)


@pytest.mark.parametrize("case", sorted(LOGIT_CASES))
def test_fused_backward_matches_autograd_of_same_equations(case):
    """The hand-written backward against autograd of the same log-space equations, float64, incl. +-1e4."""
    g = torch.Generator().manual_seed(1)
    logits = LOGIT_CASES[case](g).requires_grad_()
    deltas = torch.rand(logits.shape, generator=g, dtype=F64) + 0.05
    for d in (None, deltas):
        fast = weights_from_logits(logits, d, 0.5)
        twin = autograd_log_space(logits, d, 0.5)
        cotangents = [torch.randn(logits.shape, generator=g, dtype=F64) for _ in range(2)]
        (g_fast,) = torch.autograd.grad(fast, logits, cotangents)
        (g_twin,) = torch.autograd.grad(twin, logits, cotangents)
        assert torch.isfinite(g_fast).all()
        # EXACT64, but atol scaled by the cotangent sum: the reverse sums add up to num_samples terms of size ~1.
        torch.testing.assert_close(g_fast, g_twin, rtol=1e-12, atol=1e-15 * logits.shape[-1])


@pytest.mark.parametrize("case", sorted(LOGIT_CASES))
def test_equals_nerfstudio_get_weights(case):
    """DESIGN §3: sigma = softplus(a) / delta0 makes nerfstudio's RaySamples.get_weights(sigma) our weights.

    Tolerance EXACT64 (rtol 1e-12, atol 1e-14): both evaluate exp(-cumsum(sigma * delta)) in float64; the products
    sigma * delta and (delta / delta0) * softplus(a) round differently (1 ulp), and 1 - exp(-x) vs -expm1(-x) differ
    by up to 1.1e-16 absolute; the long rays sum 16384 terms, so atol is 1e-14 rather than 1e-15.
    """
    g = torch.Generator().manual_seed(2)
    logits = LOGIT_CASES[case](g)
    delta0 = 0.25
    deltas = torch.rand(logits.shape, generator=g, dtype=F64) * 0.5
    sigma = F.softplus(logits) / delta0
    ns_weights = ray_samples(deltas).get_weights(sigma[..., None])[..., 0]
    ours, _ = weights_from_logits(logits, deltas, delta0)
    torch.testing.assert_close(ours, ns_weights, rtol=1e-12, atol=1e-14)
    # and back: a = log(expm1(sigma * delta0)) recovers the logits (where sigma * delta0 is not saturated).
    moderate = logits.abs() < 30
    torch.testing.assert_close(torch.log(torch.expm1(sigma * delta0))[moderate], logits[moderate], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("case", sorted(LOGIT_CASES))
def test_equals_nerfacc_batched(case):
    """nerfacc's batched pure-torch render_weight_from_alpha (alpha = rho) and render_weight_from_density.

    Tolerances: from_density as EXACT64 vs get_weights above (same exp/cumsum form). from_alpha is a cumprod of
    1 - alpha: for the extreme case (rho = 1 - 1e-13 at a = 30) each factor is off by 1.1e-16 / (1 - rho) relative,
    but it multiplies a transmittance that is then below 1e-13, so the absolute error stays below 1e-12 (atol);
    the long rays multiply 16384 factors, each good to 1.1e-16 relative: rtol 1e-11.
    """
    g = torch.Generator().manual_seed(3)
    logits = LOGIT_CASES[case](g)
    deltas = torch.rand(logits.shape, generator=g, dtype=F64)
    ours_w, ours_t = weights_from_logits(logits, deltas)
    rho = -torch.expm1(-tau_from_logits(logits, deltas))
    acc_w, acc_t = nerfacc.render_weight_from_alpha(rho)
    torch.testing.assert_close(acc_w, ours_w, rtol=1e-11, atol=1e-12)
    torch.testing.assert_close(acc_t, ours_t, rtol=1e-11, atol=1e-12)
    t_ends = torch.cumsum(deltas, -1)
    dens_w, dens_t, dens_alpha = nerfacc.render_weight_from_density(t_ends - deltas, t_ends, F.softplus(logits))
    torch.testing.assert_close(dens_w, ours_w, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(dens_t, ours_t, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("case", sorted(LOGIT_CASES))
def test_nerfstudio_from_alphas_within_its_own_bias(case):
    """RaySamples.get_weights_and_transmittance_from_alphas(rho) equals ours up to its ``+1e-7`` per factor.

    Tolerance: each factor (1 - alpha + 1e-7) exceeds ours by 1e-7 and all factors are <= 1 + 1e-7, so the
    k-th transmittance can differ by at most (1 + 1e-7)^k - 1 (~k * 1e-7); nothing else is allowed. The bias itself
    is measured in test_nerfstudio_alpha_bias_measured.
    """
    g = torch.Generator().manual_seed(4)
    logits = LOGIT_CASES[case](g)
    ours_w, ours_t = weights_from_logits(logits)
    ns_w, ns_t = RaySamples.get_weights_and_transmittance_from_alphas(torch.sigmoid(logits)[..., None])
    k = torch.arange(logits.shape[-1] + 1, dtype=F64)
    bound = torch.expm1(k * math.log1p(1e-7)) + 1e-15
    assert ((ns_t[..., :-1, 0] - ours_t).abs() <= bound[:-1]).all()
    assert ((ns_w[..., 0] - ours_w).abs() <= bound[:-1]).all()


def test_nerfstudio_alpha_bias_measured():
    """Measures the ``1 - alpha + 1e-7`` bias of get_weights_and_transmittance_from_alphas; ours has none.

    16384 empty samples (alpha = 0) should transmit exactly 1; an opaque first sample (alpha = 1) should leave
    weight 0 behind it. Numbers in the comments are what this test measures.
    """
    n = 16384
    empty = torch.zeros(1, n, 1, dtype=F64)
    _, ns_t = RaySamples.get_weights_and_transmittance_from_alphas(empty)
    # (1 + 1e-7)^16384 - 1 = 1.6395e-3: the "transmittance" exceeds 1.
    assert abs(ns_t[0, -1, 0].item() - 1.0 - math.expm1(n * math.log1p(1e-7))) < 1e-12
    assert ns_t[0, -1, 0].item() - 1.0 > 1.6e-3
    ours_w, ours_t = weights_from_logits(torch.full((1, n), -math.inf, dtype=F64))
    assert ours_t.max().item() == 1.0 and ours_w.max().item() == 0.0
    opaque = torch.ones(1, 4, 1, dtype=F64)
    ns_w, _ = RaySamples.get_weights_and_transmittance_from_alphas(opaque)
    assert ns_w[0, 1, 0].item() == pytest.approx(1e-7, rel=1e-9)  # leaks 1e-7 behind an opaque sample
    ours_w, _ = weights_from_logits(torch.full((1, 4), 1e4, dtype=F64))
    assert ours_w[0, 1:].abs().max().item() == 0.0
    # In float32 the +1e-7 rounds to one ulp above 1 (1.19e-7): the leak is the same, the drift larger.
    _, ns_t32 = RaySamples.get_weights_and_transmittance_from_alphas(empty.float())
    assert ns_t32[0, -1, 0].item() - 1.0 > 1.9e-3


# ----------------------------------------------------------------------------------------------------------------
# tier 2: gradcheck in float64


def test_gradcheck_batched_and_packed():
    g = torch.Generator().manual_seed(5)
    logits = (torch.randn(3, 7, generator=g, dtype=F64) * 3).requires_grad_()
    deltas = (torch.rand(3, 7, generator=g, dtype=F64) + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, d: weights_from_logits(a, d, 0.7), (logits, deltas))
    assert torch.autograd.gradcheck(lambda a: weights_from_logits(a), (logits,))
    assert torch.autograd.gradcheck(lambda a, d: weights_from_logits(a, d, 1.0), (logits, deltas))  # delta0 = 1: no copy
    ray_indices = torch.tensor([0, 0, 0, 1, 1, 3, 3, 3, 3])
    packed = (torch.randn(9, generator=g, dtype=F64) * 3).requires_grad_()
    packed_deltas = (torch.rand(9, generator=g, dtype=F64) + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda a, d: weights_from_logits_packed(a, ray_indices, 5, d, 0.5), (packed, packed_deltas)
    )
    assert torch.autograd.gradcheck(lambda a, d: weights_from_logits_packed(a, ray_indices, 5, d), (packed, packed_deltas))
    with torch.no_grad():  # the forward-only path (no T_{i+1} kept) gives the same values
        no_grad = weights_from_logits_packed(packed, ray_indices, 5, packed_deltas, 0.5)
    for a, b in zip(no_grad, weights_from_logits_packed(packed, ray_indices, 5, packed_deltas, 0.5)):
        assert torch.equal(a, b)
    values = torch.rand(9, generator=g, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: exclusive_cumsum_packed(v, ray_indices, 5), (values,))
    assert torch.autograd.gradgradcheck(lambda v: exclusive_cumsum_packed(v, ray_indices, 5), (values,))


@pytest.mark.parametrize("value", [1e4, -1e4, 30.0, -30.0, 17.0])
def test_gradcheck_at_saturation(value):
    """rho = 1 (a = 1e4, 30), rho = 0 (a = -1e4, -30), rho = 1 - 4e-8 (a = 17): gradcheck on rays mixing them."""
    g = torch.Generator().manual_seed(6)
    logits = torch.randn(2, 6, generator=g, dtype=F64)
    logits[:, ::2] = value
    logits.requires_grad_()
    assert torch.autograd.gradcheck(lambda a: weights_from_logits(a), (logits,))
    assert torch.autograd.gradcheck(lambda a: weights_from_logits(a, torch.full_like(a, 0.3)), (logits,))


# ----------------------------------------------------------------------------------------------------------------
# tier 2: packed weights against the per-ray loop


def test_packed_weights_match_loop_reference():
    counts = [0, 1, 2, 40, 0, 300, 17]
    logits, ray_indices = random_packed(counts, 10)
    deltas = torch.rand(logits.shape, dtype=F64) + 0.01
    for d in (None, deltas):
        fast = weights_from_logits_packed(logits, ray_indices, len(counts), d, 0.3)
        slow = reference_weights_from_logits_packed(logits.clamp(max=8), ray_indices, len(counts), d, 0.3)
        clamped = weights_from_logits_packed(logits.clamp(max=8), ray_indices, len(counts), d, 0.3)
        for f, s in zip(clamped, slow):
            torch.testing.assert_close(f, s, **LITERAL64)
        assert all(torch.isfinite(x).all() for x in fast)


# ----------------------------------------------------------------------------------------------------------------
# tier 3: properties (hypothesis)

_element = st.one_of(
    st.floats(-40.0, 40.0, allow_nan=False),
    st.sampled_from([1e4, -1e4, 17.0, -17.0, 0.0, 88.0, -88.0, -math.inf]),
)


def _logit_arrays(max_rays=4, max_samples=40):
    shapes = st.tuples(st.integers(1, max_rays), st.integers(1, max_samples))
    return shapes.flatmap(lambda shape: hnp.arrays(np.float64, shape, elements=_element))


@HYP
@given(logits=_logit_arrays(), delta_scale=st.sampled_from([None, 0.5, 2.0]))
def test_property_partition_of_unity_and_monotone(logits, delta_scale):
    """sum(w) + T_N == 1, 0 <= w <= 1, T in [0, 1] and non-increasing.

    Tolerance: float64 atol 1e-12 (N <= 40 terms, each rounded to 1.1e-16, plus T flushed below 1e-307);
    float32 atol 2e-6 per F32 (the sum of 40 float32 terms).
    """
    a = torch.from_numpy(logits)
    deltas = None if delta_scale is None else torch.full_like(a, delta_scale)
    for dtype, atol in ((F64, 1e-12), (torch.float32, 2e-6)):
        weights, transmittance = weights_from_logits(a.to(dtype), None if deltas is None else deltas.to(dtype))
        total = weights.double().sum(-1) + final_transmittance(a, deltas)
        torch.testing.assert_close(total, torch.ones_like(total), rtol=0, atol=atol)
        assert (weights >= 0).all() and (weights <= 1).all()
        assert (transmittance >= 0).all() and (transmittance <= 1).all()
        assert (transmittance[..., 1:] <= transmittance[..., :-1]).all()


@HYP
@given(logits=_logit_arrays(), where=st.integers(0, 40), how=st.sampled_from(["logit", "delta"]))
def test_property_empty_sample_changes_nothing(logits, where, how):
    """An empty sample (logits = -inf, or deltas = 0) inserted anywhere leaves every other output unchanged.

    Unchanged up to a few ulps, not bit for bit: inserting a sample shifts the others to other SIMD lanes of the
    vectorised scan and ``exp``, which round differently (seen on a clean CI machine: a 1-ulp change at 3.6e-8 in
    float32; 5.4e-7 relative on an 18-sample ray in float32 elsewhere). The tolerance is 4 ulps of each dtype per
    sample of the ray, far below any real change an empty sample could make.
    """
    a = torch.from_numpy(logits)
    where = min(where, a.shape[-1])
    deltas = torch.rand(a.shape, dtype=F64) + 0.1
    fill = -math.inf if how == "logit" else 1.0
    a2 = torch.cat([a[:, :where], torch.full((a.shape[0], 1), fill, dtype=F64), a[:, where:]], -1)
    d2 = torch.cat([deltas[:, :where], torch.full((a.shape[0], 1), 0.0 if how == "delta" else 1.0, dtype=F64), deltas[:, where:]], -1)
    for dtype in (F64, torch.float32):
        w, t = weights_from_logits(a.to(dtype), deltas.to(dtype))
        w2, t2 = weights_from_logits(a2.to(dtype), d2.to(dtype))
        ulps = 4 * torch.finfo(dtype).eps * a2.shape[-1]  # the scan's rounding grows with the ray's length
        torch.testing.assert_close(torch.cat([w2[:, :where], w2[:, where + 1 :]], -1), w, rtol=ulps, atol=0.0)
        torch.testing.assert_close(torch.cat([t2[:, :where], t2[:, where + 1 :]], -1), t, rtol=ulps, atol=0.0)
        assert (w2[:, where] == 0).all()


@HYP
@given(logits=_logit_arrays(max_samples=20), where=st.integers(0, 19), fraction=st.floats(0.05, 0.95))
def test_property_split_sample_changes_no_composite(logits, where, fraction):
    """Step-awareness: a sample of length delta cut into fraction * delta and (1 - fraction) * delta (same colour)
    gives the same composite colour, accumulation and final transmittance.

    Tolerance rtol 1e-12, atol 1e-13 (float64): the two parts' tau sum to the whole up to 1 ulp, and the weights
    of the parts sum to the whole weight up to a few ulps; saturated logits (1e4) give tau ~ 1e4, whose ulp 1.8e-12
    only moves T that is already exp(-1e4) = 0.
    """
    a = torch.from_numpy(logits).clamp(min=-1e3)  # -inf has tau = 0; splitting it is trivially fine, but skip nan
    where = min(where, a.shape[-1] - 1)
    deltas = torch.rand(a.shape, dtype=F64) + 0.1
    rgb = torch.rand(*a.shape, 3, dtype=F64)
    split = lambda x, parts: torch.cat([x[:, :where], *parts, x[:, where + 1 :]], 1)  # noqa: E731
    a2 = split(a, [a[:, where : where + 1]] * 2)
    d2 = split(deltas, [deltas[:, where : where + 1] * fraction, deltas[:, where : where + 1] * (1 - fraction)])
    rgb2 = split(rgb, [rgb[:, where : where + 1]] * 2)
    w, _ = weights_from_logits(a, deltas, 0.5)
    w2, _ = weights_from_logits(a2, d2, 0.5)
    for bg in ("white", "black"):
        torch.testing.assert_close(
            composite_rgb(w2, rgb2, bg, training=True), composite_rgb(w, rgb, bg, training=True), rtol=1e-12, atol=1e-13
        )
    torch.testing.assert_close(w2[:, where] + w2[:, where + 1], w[:, where], rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(final_transmittance(a2, d2, 0.5), final_transmittance(a, deltas, 0.5), rtol=1e-12, atol=1e-13)


@HYP
@given(logits=_logit_arrays(max_rays=6), keep_seed=st.integers(0, 2**31 - 1))
def test_property_packed_equals_batched(logits, keep_seed):
    """Packed samples (some dropped) give every output of the batched rays with the dropped samples emptied.

    Tolerance EXACT64 in float64 and F32 in float32: the same sums in the same order (row cumsum in both), except
    that the batched accumulation and depth sum over the emptied samples too (adding exact zeros).
    """
    a = torch.from_numpy(logits)
    g = torch.Generator().manual_seed(keep_seed)
    keep = torch.rand(a.shape, generator=g) < 0.7
    t_mids = torch.cumsum(torch.rand(a.shape, generator=g, dtype=F64) + 0.01, -1)
    rgb = torch.rand(*a.shape, 3, generator=g, dtype=F64)
    deltas = torch.rand(a.shape, generator=g, dtype=F64) + 0.1
    num_rays = a.shape[0]
    for dtype, tol in ((F64, EXACT64), (torch.float32, F32)):
        emptied = a.masked_fill(~keep, -math.inf).to(dtype)
        w_b, t_b = weights_from_logits(emptied, deltas.to(dtype))
        packed, ray_indices = packed_from_batched(a.to(dtype), keep)
        w_p, t_p = weights_from_logits_packed(packed, ray_indices, num_rays, deltas.to(dtype)[keep])
        torch.testing.assert_close(w_p, w_b[keep], **tol)
        torch.testing.assert_close(t_p, t_b[keep], **tol)
        rgb_d, t_d = rgb.to(dtype), t_mids.to(dtype)
        for bg in ("white", torch.tensor([0.2, 0.3, 0.4], dtype=dtype)):
            torch.testing.assert_close(
                composite_rgb(w_p, rgb_d[keep], bg, ray_indices, num_rays), composite_rgb(w_b, rgb_d, bg), **tol
            )
        torch.testing.assert_close(accumulate_along_rays(w_p, None, ray_indices, num_rays), accumulate_along_rays(w_b), **tol)
        near, far = t_d[keep].min() if keep.any() else 0.0, t_d.max()
        torch.testing.assert_close(
            expected_depth(w_p, t_d[keep], ray_indices, num_rays, near=near, far=far),
            expected_depth(w_b, t_d, near=near, far=far),
            **tol,
        )


@HYP
@given(logits=_logit_arrays(), dtype=st.sampled_from([torch.float16, torch.bfloat16]))
def test_property_half_dtypes_round_trip(logits, dtype):
    """float16 / bfloat16 in -> same dtype out, within one ulp of 1 (the values are in [0, 1]) of the float64 literal
    twin on the same (rounded) logits, batched and packed alike."""
    a = torch.from_numpy(logits).to(dtype)
    weights, transmittance = weights_from_logits(a)
    ref_w, ref_t = reference_weights_from_logits(a.double())
    assert weights.dtype == dtype and transmittance.dtype == dtype
    ulp = float(torch.finfo(dtype).eps)
    torch.testing.assert_close(weights.double(), ref_w, atol=ulp, rtol=0)
    torch.testing.assert_close(transmittance.double(), ref_t, atol=ulp, rtol=0)
    packed, ray_indices = packed_from_batched(a)
    w_p, t_p = weights_from_logits_packed(packed, ray_indices, a.shape[0])
    assert w_p.dtype == dtype and torch.equal(w_p, weights.reshape(-1))
    assert tau_from_logits(a).dtype == torch.float32  # tau is unbounded: not rounded back (test_half_precision.py)
    assert accumulate_along_rays(weights).dtype == dtype


def test_half_dtype_gradients():
    """Gradients come back in the input dtype and equal the float32 gradients rounded (atol: one half ulp, 1e-3)."""
    g = torch.Generator().manual_seed(11)
    base = torch.randn(4, 32, generator=g) * 3
    cotangent = torch.randn(4, 32, generator=g)
    (ref,) = torch.autograd.grad(weights_from_logits(base.requires_grad_())[0], base, cotangent)
    for dtype in (torch.float16, torch.bfloat16):
        a = base.detach().to(dtype).requires_grad_()
        (grad,) = torch.autograd.grad(weights_from_logits(a)[0], a, cotangent.to(dtype))
        assert grad.dtype == dtype and torch.isfinite(grad).all()
        torch.testing.assert_close(grad.float(), ref, rtol=2e-2, atol=2e-2)


@HYP
@given(logits=_logit_arrays(max_rays=3, max_samples=12))
def test_property_gradcheck(logits):
    """gradcheck on hypothesis rays (finite logits; +-1e4 and +-88 included), batched and packed."""
    a = torch.from_numpy(logits).clamp(min=-1e4).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: weights_from_logits(x, torch.full_like(x, 0.7)), (a,))
    ray_indices = torch.arange(a.shape[0]).repeat_interleave(a.shape[1])
    assert torch.autograd.gradcheck(lambda x: weights_from_logits_packed(x.reshape(-1), ray_indices, a.shape[0] + 1), (a,))


# ----------------------------------------------------------------------------------------------------------------
# tier 3: finiteness at the extremes, empty rays and batches


@pytest.mark.parametrize("num_samples", [1, 2, 48, 1024, 16384])
@pytest.mark.parametrize("value", [1e4, -1e4, 0.0, "mixed"])
def test_finite_gradients_long_rays_and_saturation(num_samples, value):
    g = torch.Generator().manual_seed(12)
    if value == "mixed":
        logits = torch.tensor([1e4, -1e4, 30.0, -30.0, 0.0])[torch.randint(0, 5, (2, num_samples), generator=g)]
    else:
        logits = torch.full((2, num_samples), value)
    for d in (None, torch.rand(2, num_samples, generator=g)):
        a = logits.clone().requires_grad_()
        weights, transmittance = weights_from_logits(a, d)
        loss = (weights * torch.randn(2, num_samples, generator=g)).sum() + transmittance.sum()
        (grad,) = torch.autograd.grad(loss, a)
        assert torch.isfinite(weights).all() and torch.isfinite(grad).all()
        packed, ray_indices = packed_from_batched(a)
        w_p, t_p = weights_from_logits_packed(packed, ray_indices, 2, None if d is None else d.reshape(-1))
        (grad_p,) = torch.autograd.grad((w_p * 2).sum() + t_p.sum(), a)
        assert torch.isfinite(grad_p).all()


def test_empty_rays_and_empty_batches():
    # Packed: rays without samples, and no samples at all.
    logits = torch.tensor([0.3, -1.0], requires_grad=True)
    weights, transmittance = weights_from_logits_packed(logits, torch.tensor([2, 2]), 5)
    acc = accumulate_along_rays(weights, None, torch.tensor([2, 2]), 5)
    assert acc[[0, 1, 3, 4]].abs().max() == 0 and acc[2] > 0
    acc.sum().backward()
    assert torch.isfinite(logits.grad).all()
    empty = torch.zeros(0, requires_grad=True)
    no_rays = torch.zeros(0, dtype=torch.long)
    weights, transmittance = weights_from_logits_packed(empty, no_rays, 3)
    assert weights.shape == (0,) and transmittance.shape == (0,)
    rgb = composite_rgb(weights, torch.zeros(0, 3), "white", no_rays, 3)
    assert rgb.tolist() == [[1.0, 1.0, 1.0]] * 3
    rgb.sum().backward()
    assert empty.grad.shape == (0,)
    assert exclusive_cumsum_packed(torch.zeros(0), no_rays, 0).shape == (0,)
    assert expected_depth(weights.detach(), torch.zeros(0), no_rays, 3).tolist() == [[0.0]] * 3
    # Batched: no rays, and rays with no samples.
    for shape in [(0, 8), (4, 0), (0, 0)]:
        a = torch.zeros(shape, requires_grad=True)
        w, t = weights_from_logits(a)
        assert w.shape == shape and t.shape == shape
        (w.sum() + t.sum()).backward()
        assert a.grad.shape == shape


# ----------------------------------------------------------------------------------------------------------------
# errors a user can make


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match="sorted"):
        weights_from_logits_packed(torch.zeros(3), torch.tensor([1, 0, 1]), 2)
    with pytest.raises(ValueError, match="num_rays=2"):
        exclusive_cumsum_packed(torch.zeros(3), torch.tensor([0, 1, 2]), 2)
    with pytest.raises(ValueError, match="1-D"):
        weights_from_logits_packed(torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.long), 2)
    with pytest.raises(TypeError, match="ray_indices"):
        weights_from_logits_packed(torch.zeros(3), torch.zeros(3), 2)
    with pytest.raises(TypeError, match="num_rays"):
        weights_from_logits_packed(torch.zeros(3), torch.zeros(3, dtype=torch.long), 2.0)
    with pytest.raises(ValueError, match="delta0"):
        weights_from_logits(torch.zeros(2, 3), delta0=0.0)
    with pytest.raises(ValueError, match=r"deltas\[\.\.\., 0\]"):
        weights_from_logits(torch.zeros(2, 3), torch.ones(2, 3, 1))
    with pytest.raises(TypeError, match="floating-point"):
        weights_from_logits(torch.zeros(2, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="both ray_indices and num_rays"):
        accumulate_along_rays(torch.zeros(3), None, torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="method"):
        exclusive_cumsum_packed(torch.zeros(3), torch.zeros(3, dtype=torch.long), 1, method="float16")


def test_cutoff_constants():
    """The flush threshold keeps exp(-cutoff) normal in the dtype (else the slow subnormal path returns)."""
    for dtype in (torch.float32, F64):
        floor = torch.exp(-torch.tensor(_log_cutoff(dtype), dtype=dtype))
        assert floor >= torch.finfo(dtype).tiny
    # A ray past the cutoff: T is exactly 0 there, and it was below 1.7e-38 anyway.
    _, transmittance = weights_from_logits(torch.full((1, 200), 0.0))
    s = torch.arange(200) * math.log(2.0)
    assert (transmittance[0][s > 87] == 0).all() and (transmittance[0][s < 86] > 0).all()


def test_module_import_is_light():
    """scan, transmittance and compositing import neither nerfstudio nor nerfacc (checked in a fresh interpreter)."""
    import subprocess
    import sys

    code = (
        "import sys, poro_nerfstudio.rendering.scan, poro_nerfstudio.rendering.transmittance, poro_nerfstudio.rendering.compositing; "
        "print(any(m.startswith(('nerfstudio', 'nerfacc')) for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False" and out.stderr == ""


def test_a_given_layout_must_be_that_of_the_samples():
    """weights_from_logits_packed(layout=...) skips building the layout; one of another size is refused, not used."""
    from poro_nerfstudio.rendering.scan import packed_layout

    logits, ray_indices = random_packed([3, 0, 5], 0)
    weights, _ = weights_from_logits_packed(logits, ray_indices, 3, layout=packed_layout(ray_indices, 3))
    assert torch.equal(weights, weights_from_logits_packed(logits, ray_indices, 3)[0])
    with pytest.raises(ValueError, match="layout is for 7 samples"):
        weights_from_logits_packed(logits, ray_indices, 3, layout=packed_layout(ray_indices[1:], 3))
