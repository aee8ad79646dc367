"""Tests for poro_nerfstudio.rendering.losses, in the four tiers of STYLE.md.

Tolerances (reused below, each with its reason):

- ``F64``: float64 fast path vs the float64 reference. Both compute the same sums in a different order; the
  event costs reach ~1e5 on saturated rays (sums of ``softplus(1e4)``), where one float64 ulp is 1.5e-11, and
  the loss sits within ``temp * log(N + 1)`` of the smallest cost, so its relative error is a few ulps per
  summed term: 1e-9 leaves ~3 orders of headroom and still catches any missing or doubled term.
- ``F32``: float32 fast path vs the float64 reference. float32 ulp is 1.2e-7 relative; the loss sums up to ~10
  terms of that magnitude (rounding grows like the term count), so 1e-5 relative, plus 1e-5 absolute for
  losses near 0.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from poro_nerfstudio.rendering.losses import (
    DEFAULT_EPS,
    _segment_logsumexp_with_extra,
    colour_logits_from_rgb,
    mle_loss,
    mse_loss,
    reference_mle_loss,
)
from poro_nerfstudio.rendering.transmittance import tau_from_logits, weights_from_logits

F64 = dict(rtol=1e-9, atol=1e-9)
F32 = dict(rtol=1e-5, atol=1e-5)
HYP = settings(max_examples=40, deadline=None, derandomize=True)  # derandomized: CI sees the same examples

WHITE = torch.ones(3, dtype=torch.float64)


# ----------------------------------------------------------------------------------------------------------------
# helpers


def _random_packed(counts, seed, extreme=0.0, dtype=torch.float64, deltas=False, gt="random"):
    """A packed batch with ``counts[r]`` samples on ray r; ``extreme`` is the fraction of logits drawn from
    {+-1e4, +-50, +-20} (saturated rho), the rest from N(0, 3^2)."""
    g = torch.Generator().manual_seed(seed)
    num_rays = len(counts)
    ray_indices = torch.repeat_interleave(torch.arange(num_rays), torch.tensor(counts, dtype=torch.long))
    total = int(ray_indices.numel())
    logits = torch.randn(total, generator=g, dtype=torch.float64) * 3.0
    pick = torch.rand(total, generator=g, dtype=torch.float64) < extreme
    choices = torch.tensor([1e4, -1e4, 50.0, -50.0, 20.0, -20.0], dtype=torch.float64)
    logits = torch.where(pick, choices[torch.randint(0, 6, (total,), generator=g)], logits)
    colour_logits = torch.randn(total, 3, generator=g, dtype=torch.float64) * 2.0
    if gt == "random":
        gt_rgb = torch.rand(num_rays, 3, generator=g, dtype=torch.float64)
    else:  # pure white / black pixels, and exact mixtures of 0 and 1 per channel
        gt_rgb = torch.randint(0, 2, (num_rays, 3), generator=g).to(torch.float64)
    background = torch.rand(num_rays, 3, generator=g, dtype=torch.float64)
    d = torch.rand(total, generator=g, dtype=torch.float64) * 2.9 + 0.1 if deltas else None
    cast = lambda t: None if t is None else t.to(dtype)  # noqa: E731
    return dict(
        logits=cast(logits),
        colour_logits=cast(colour_logits),
        gt_rgb=cast(gt_rgb),
        background=cast(background),
        ray_indices=ray_indices,
        num_rays=num_rays,
        deltas=cast(d),
    )


def _as_float64(batch):
    return {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in batch.items()}


def _mle_equal_rays(logits, colour_logits, gt_rgb, background, deltas=None, **kw):
    """:func:`mle_loss` on ``[num_rays, num_samples]`` samples, packed (ray ``r`` holds samples ``r * n .. r * n + n``)."""
    num_rays, n = logits.shape
    ray_indices = torch.arange(num_rays).repeat_interleave(n)
    flat = None if deltas is None else deltas.reshape(-1)
    return mle_loss(logits.reshape(-1), colour_logits.reshape(-1, 3), gt_rgb, background, ray_indices, num_rays,
                    deltas=flat, **kw)  # fmt: skip


def _event_costs_literal(logits, colour_logits, gt_rgb, background, deltas=None, delta0=1.0, s=1.0, eps=DEFAULT_EPS):
    """Event costs [num_rays, num_samples + 1] from the literal cumprod of 1 - rho (DESIGN.md section 2), float64,
    independent of both the fast path and the reference. Moderate logits only (log of a product)."""
    r = torch.ones_like(logits) if deltas is None else deltas / delta0
    rho = 1.0 - torch.exp(-r * F.softplus(logits))
    one_minus = 1.0 - rho
    transmittance = torch.cumprod(torch.cat([torch.ones_like(rho[..., :1]), one_minus], -1), -1)
    weights = rho * transmittance[..., :-1]
    probs = torch.cat([weights, transmittance[..., -1:]], -1)
    z = torch.logit(gt_rgb.clamp(eps, 1 - eps))
    z_bg = torch.logit(background.clamp(eps, 1 - eps)).expand_as(z)
    centres = torch.cat([colour_logits, z_bg[..., None, :]], -2)
    colour = ((z[..., None, :] - centres) ** 2).sum(-1) / (2 * s * s)
    return colour - torch.log(probs), probs, centres, z


# ----------------------------------------------------------------------------------------------------------------
# Tier 1: worked examples


def test_worked_example_two_samples():
    # a = [0, 0] at delta0: tau = log 2 = 0.693147 each; -log rho_i = softplus(0) = 0.693147.
    # z = logit(0.5) = 0; u_0 = 0 -> colour cost 0; u_1 = 1 -> 3 * 1 / 2 = 1.5.
    # L_0 = 0.693147; L_1 = 1.5 + 0.693147 + 0.693147 = 2.886294;
    # L_bg = 3 * logit(0.999)^2 / 2 + 2 log 2 = 3 * 6.906755^2 / 2 + 1.386294 = 72.941187.
    # temp = 1: -log(0.5 + e^-2.886294 + e^-72.94) = -log(0.5 + 0.055783) = 0.587378.
    logits = torch.zeros(2, dtype=torch.float64)
    colour = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    gt = torch.full((1, 3), 0.5, dtype=torch.float64)
    ray_indices = torch.zeros(2, dtype=torch.long)
    got = mle_loss(logits, colour, gt, WHITE, ray_indices, 1)
    expected = -math.log(0.5 + math.exp(-1.5 - 2 * math.log(2)) + math.exp(-1.5 * math.log(999) ** 2 - 2 * math.log(2)))
    assert expected == pytest.approx(0.5873781762781649, abs=1e-15)
    torch.testing.assert_close(got, torch.tensor([expected], dtype=torch.float64), rtol=1e-14, atol=0)  # 2 ulps
    # temp = 0.1: the hard min L_0 = log 2, to 0.1 * log(1 + e^-21.9 + ...) = 3e-11.
    hard = mle_loss(logits, colour, gt, WHITE, ray_indices, 1, temp=0.1)
    assert abs(hard.item() - math.log(2)) < 1e-10
    # float32 gives the same number.
    torch.testing.assert_close(
        mle_loss(logits.float(), colour.float(), gt.float(), torch.ones(3), ray_indices, 1),
        torch.tensor([0.587378]),
        rtol=0,
        atol=1e-6,  # 6-digit printed value, float32 ulp at 0.59 is 6e-8
    )


def test_worked_example_pieces():
    # logit(clamp(1.0)) = logit(0.999) = log(999) = 6.906755; logit(clamp(0)) = -6.906755; logit(0.5) = 0.
    z = colour_logits_from_rgb(torch.tensor([1.0, 0.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(z, torch.tensor([math.log(999), -math.log(999), 0.0], dtype=torch.float64))
    # segment log-sum-exp: values [0, -1] on ray 0 plus its escape term -2 -> log(1 + e^-1 + e^-2) = 0.407606;
    # ray 1 has no samples -> its escape term alone, 3.
    lse = _segment_logsumexp_with_extra(
        torch.tensor([0.0, -1.0], dtype=torch.float64), torch.tensor([-2.0, 3.0], dtype=torch.float64),
        torch.tensor([0, 0]), 2,
    )
    torch.testing.assert_close(lse, torch.tensor([math.log(1 + math.exp(-1) + math.exp(-2)), 3.0], dtype=torch.float64))
    # mse: ((0.5 - 1)^2 + 0 + (0.5 - 0)^2) / 3 = 0.166667.
    got = mse_loss(torch.full((1, 3), 0.5), torch.tensor([[1.0, 0.5, 0.0]]))
    torch.testing.assert_close(got, torch.tensor(0.5 / 3))


def test_empty_ray_keeps_only_the_escape_event():
    # Ray 1 has no samples: L = ||z - logit(bg)||^2 / 2 = 3 * (0 - logit(0.999))^2 / 2 = 71.554893.
    logits = torch.zeros(2, dtype=torch.float64)
    colour = torch.zeros(2, 3, dtype=torch.float64)
    gt = torch.full((2, 3), 0.5, dtype=torch.float64)
    got = mle_loss(logits, colour, gt, WHITE, torch.tensor([0, 0]), 2)
    assert got[1].item() == pytest.approx(1.5 * math.log(999) ** 2, rel=1e-14)


# ----------------------------------------------------------------------------------------------------------------
# Tier 2: reference comparisons in float64 (forward, backward, gradcheck)


@pytest.mark.parametrize("extreme", [0.0, 0.5])
@pytest.mark.parametrize("use_deltas", [False, True])
def test_packed_matches_reference_forward_backward(extreme, use_deltas):
    counts = [0, 1, 5, 3, 12, 0, 7]
    batch = _random_packed(counts, seed=1, extreme=extreme, deltas=use_deltas)
    for key in ("logits", "colour_logits") + (("deltas",) if use_deltas else ()):
        batch[key].requires_grad_(True)
    kw = dict(temp=0.7, s=0.8)
    fast = mle_loss(**batch, **kw)
    ref = reference_mle_loss(**batch, **kw)
    torch.testing.assert_close(fast, ref, **F64)
    if extreme:
        return  # saturated samples give the literal reference NaN gradients (rho = 0); finiteness is tested below
    cotangent = torch.randn(len(counts), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    inputs = [batch[k] for k in ("logits", "colour_logits", "deltas") if torch.is_tensor(batch[k])]
    inputs = [t for t in inputs if t.requires_grad]
    g_fast = torch.autograd.grad(fast, inputs, cotangent)
    g_ref = torch.autograd.grad(ref, inputs, cotangent)
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b, **F64)


def test_long_saturated_rays_match_reference():
    # 256 samples per ray; each ray mixes long runs of rho = 1 (a = 1e4), rho = 0 (a = -1e4) and moderate ones.
    counts = [256, 256, 64]
    batch = _random_packed(counts, seed=3, extreme=0.6)
    batch["logits"][256 : 256 + 100] = -1e4  # a long empty stretch in front of ray 1's samples
    for gt_kind in ("random", "binary"):
        b = _random_packed(counts, seed=3, extreme=0.6, gt=gt_kind)
        b["logits"] = batch["logits"]
        torch.testing.assert_close(mle_loss(**b), reference_mle_loss(**b), **F64)
        torch.testing.assert_close(mle_loss(**b, temp=0.05), reference_mle_loss(**b, temp=0.05), **F64)


def test_gradcheck():
    batch = _random_packed([3, 0, 4], seed=4, deltas=True)
    args = [batch[k].clone().requires_grad_(True) for k in ("logits", "colour_logits", "gt_rgb", "background")]
    d = batch["deltas"].clone().requires_grad_(True)
    ri, n = batch["ray_indices"], batch["num_rays"]

    def packed(a, u, gt, bg, deltas):
        return mle_loss(a, u, gt, bg, ri, n, deltas=deltas, delta0=0.7, temp=0.6, s=1.3)

    # gt and background are clamped data: keep them inside (eps, 1 - eps) so the clamp is not at a kink.
    assert torch.autograd.gradcheck(packed, (*args, d))
    r = _random_packed([5, 5], seed=5, deltas=True)

    def equal_rays(a, u, deltas):
        return _mle_equal_rays(a, u, r["gt_rgb"], r["background"], deltas=deltas, temp=1.4, s=0.6)

    inputs = (
        r["logits"].view(2, 5).clone().requires_grad_(True),
        r["colour_logits"].view(2, 5, 3).clone().requires_grad_(True),
        r["deltas"].view(2, 5).clone().requires_grad_(True),
    )
    assert torch.autograd.gradcheck(equal_rays, inputs)


def test_temp_one_is_the_mixture_negative_log_likelihood():
    # Independent: log(sum_i w_i N(z; u_i, s^2 I) + T_N N(z; logit bg, s^2 I)), weights from the literal cumprod,
    # Gaussian log-densities from torch.distributions; mle_loss drops the normaliser (3/2) log(2 pi s^2).
    r = _random_packed([9] * 6, seed=6, deltas=True)
    a, u = r["logits"].view(6, 9), r["colour_logits"].view(6, 9, 3)
    d = r["deltas"].view(6, 9)
    for s in (0.5, 1.0, 2.0):
        _, probs, centres, z = _event_costs_literal(a, u, r["gt_rgb"], r["background"], d, delta0=0.9, s=s)
        log_density = torch.distributions.Normal(centres, s).log_prob(z[:, None, :]).sum(-1)
        nll = -torch.logsumexp(torch.log(probs) + log_density, -1)
        got = _mle_equal_rays(a, u, r["gt_rgb"], r["background"], deltas=d, delta0=0.9, s=s)
        torch.testing.assert_close(got + 1.5 * math.log(2 * math.pi * s * s), nll, **F64)


def test_hard_min_limit():
    # -temp log(N + 1) <= L(temp) - min_e L_e <= 0, so the gap shrinks at least linearly in temp.
    r = _random_packed([15] * 4, seed=7)
    a, u = r["logits"].view(4, 15), r["colour_logits"].view(4, 15, 3)
    costs, *_ = _event_costs_literal(a, u, r["gt_rgb"], r["background"])
    hard = costs.min(-1).values
    bound = math.log(15 + 1)
    gaps = []
    for temp in (3.0, 1.0, 0.3, 0.1, 0.03, 0.01, 1e-3, 1e-5):
        gap = hard - _mle_equal_rays(a, u, r["gt_rgb"], r["background"], temp=temp)
        # the soft min is below the hard min by at most temp log(N + 1) (float64 rounding at these costs < 1e-12)
        assert torch.all(gap >= -1e-12) and torch.all(gap <= temp * bound + 1e-12), (temp, gap)
        gaps.append(gap.max().item())
    assert gaps[-1] < 1e-4  # at temp = 1e-5, the hard min to 1e-5 * log 16 = 2.8e-5
    assert all(x >= y - 1e-12 for x, y in zip(gaps, gaps[1:]))  # monotone in temp (it is a log-sum-exp)


# ----------------------------------------------------------------------------------------------------------------
# Tier 3: properties (hypothesis)


@HYP
@given(
    counts=st.lists(st.integers(0, 8), min_size=0, max_size=6),
    seed=st.integers(0, 2**31 - 1),
    extreme=st.sampled_from([0.0, 0.3, 1.0]),
    use_deltas=st.booleans(),
    gt_kind=st.sampled_from(["random", "binary"]),
    temp=st.sampled_from([1.0, 0.25, 3.0]),
    s=st.sampled_from([1.0, 0.4, 2.5]),
)
def test_property_matches_reference(counts, seed, extreme, use_deltas, gt_kind, temp, s):
    batch = _random_packed(counts, seed, extreme=extreme, deltas=use_deltas, gt=gt_kind)
    kw = dict(temp=temp, s=s)
    ref = reference_mle_loss(**batch, **kw)
    torch.testing.assert_close(mle_loss(**batch, **kw), ref, **F64)
    b32 = _random_packed(counts, seed, extreme=extreme, deltas=use_deltas, gt=gt_kind, dtype=torch.float32)
    got32 = mle_loss(**b32, **kw)
    assert got32.dtype == torch.float32
    ref32 = reference_mle_loss(**_as_float64(b32), **kw)  # same float32 values, evaluated in float64
    torch.testing.assert_close(got32.double(), ref32, **F32)


@HYP
@given(
    counts=st.lists(st.integers(0, 6), min_size=1, max_size=4),
    seed=st.integers(0, 2**31 - 1),
    where=st.floats(0, 1),
    temp=st.sampled_from([1.0, 0.3]),
)
def test_property_empty_sample_changes_nothing(counts, seed, where, temp):
    # A sample with a = -1e4 has rho = 0 (tau = e^-1e4 underflows to 0 in float64): inserting it anywhere
    # changes neither the transmittance of the others nor the event mixture.
    batch = _random_packed(counts, seed, deltas=True)
    base = mle_loss(**batch, temp=temp)
    total = batch["logits"].numel()
    k = int(where * total)
    ray = int(batch["ray_indices"][k]) if k < total else len(counts) - 1
    ins = lambda t, v: torch.cat([t[:k], v, t[k:]])  # noqa: E731
    grown = dict(batch)
    grown["logits"] = ins(batch["logits"], torch.tensor([-1e4], dtype=torch.float64))
    grown["colour_logits"] = ins(batch["colour_logits"], torch.zeros(1, 3, dtype=torch.float64))
    grown["deltas"] = ins(batch["deltas"], torch.tensor([1.0], dtype=torch.float64))
    grown["ray_indices"] = ins(batch["ray_indices"], torch.tensor([ray]))
    torch.testing.assert_close(mle_loss(**grown, temp=temp), base, rtol=1e-14, atol=1e-14)  # exactly, to rounding


@HYP
@given(
    counts=st.lists(st.integers(1, 6), min_size=1, max_size=4),
    seed=st.integers(0, 2**31 - 1),
    where=st.floats(0, 1),
)
def test_property_splitting_a_sample_changes_nothing_at_temp_one(counts, seed, where):
    # Step-aware porosity: two halves with the same logit and colour stop the ray with total probability
    # (1 - e^-tau/2) + e^-tau/2 (1 - e^-tau/2) = 1 - e^-tau, so the mixture likelihood (temp = 1) is unchanged.
    batch = _random_packed(counts, seed, deltas=True)
    k = min(int(where * batch["logits"].numel()), batch["logits"].numel() - 1)
    dup = lambda t: torch.cat([t[:k], t[k : k + 1], t[k:]])  # noqa: E731
    split = dict(batch)
    for key in ("logits", "colour_logits", "ray_indices"):
        split[key] = dup(batch[key])
    d = dup(batch["deltas"]).clone()
    d[k] = d[k + 1] = batch["deltas"][k] / 2
    split["deltas"] = d
    # float64: the split sums tau in another order and adds one log-sum-exp term; a few ulps of costs ~ 10
    torch.testing.assert_close(mle_loss(**split), mle_loss(**batch), rtol=1e-12, atol=1e-12)


@HYP
@given(
    counts=st.lists(st.integers(0, 64), min_size=0, max_size=4),
    seed=st.integers(0, 2**31 - 1),
    dtype=st.sampled_from([torch.float32, torch.float64, torch.float16, torch.bfloat16]),
    temp=st.sampled_from([1.0, 1e-3]),
    gt_kind=st.sampled_from(["random", "binary"]),
)
def test_property_finite_values_and_gradients(counts, seed, dtype, temp, gt_kind):
    # Saturated rho (a = +-1e4, +-50, +-20 for every sample), pure 0/1 pixels, empty rays, empty batches, half types.
    batch = _random_packed(counts, seed, extreme=1.0, deltas=True, gt=gt_kind, dtype=dtype)
    leaves = [batch[k].requires_grad_(True) for k in ("logits", "colour_logits", "deltas")]
    loss = mle_loss(**batch, temp=temp)
    assert loss.shape == (len(counts),) and loss.dtype == torch.promote_types(dtype, torch.float32)
    assert torch.isfinite(loss).all()
    grads = torch.autograd.grad(loss.sum(), leaves, allow_unused=True)
    assert all(g is None or torch.isfinite(g).all() for g in grads)


def test_empty_batch_and_no_rays():
    empty = dict(
        logits=torch.zeros(0, requires_grad=True),
        colour_logits=torch.zeros(0, 3, requires_grad=True),
        ray_indices=torch.zeros(0, dtype=torch.long),
    )
    gt = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.5, 1.0]], dtype=torch.float64)
    loss = mle_loss(**empty, gt_rgb=gt, background=WHITE, num_rays=2)
    # only the escape events: white pixel on white -> 0; (0, 0.5, 1) on white -> (13.8136^2 + 6.9068^2) / 2
    expected = torch.tensor([0.0, (2 * math.log(999)) ** 2 / 2 + math.log(999) ** 2 / 2], dtype=torch.float64)
    torch.testing.assert_close(loss, expected, rtol=1e-14, atol=0)  # float64 logit(0.999) is good to 1 ulp
    loss.sum().backward()
    assert empty["logits"].grad.shape == (0,)
    none = mle_loss(**{k: v.detach() for k, v in empty.items()}, gt_rgb=gt[:0], background=WHITE, num_rays=0)
    assert none.shape == (0,)
    z = mse_loss(torch.zeros(0, 3, requires_grad=True), torch.zeros(0, 3))
    assert z.item() == 0.0 and z.requires_grad


def test_one_background_equals_it_per_ray():
    r = _random_packed([4, 0, 3, 1, 2, 5], seed=8)
    one_bg = mle_loss(**{**r, "background": WHITE})
    many_bg = mle_loss(**{**r, "background": WHITE.expand(6, 3)})
    torch.testing.assert_close(one_bg, many_bg, rtol=0, atol=0)


def test_mse_matches_nerfacto():
    losses = pytest.importorskip("nerfstudio.model_components.losses")
    g = torch.Generator().manual_seed(9)
    pred = torch.rand(17, 3, generator=g, requires_grad=True)
    gt = torch.rand(17, 3, generator=g)
    ours, theirs = mse_loss(pred, gt), losses.MSELoss()(gt, pred)  # nerfacto's call order
    torch.testing.assert_close(ours, theirs, rtol=0, atol=0)  # the same reduction, bit for bit
    torch.testing.assert_close(torch.autograd.grad(ours, pred)[0], torch.autograd.grad(theirs, pred)[0])


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(temp=0.0), "temp"),
        (dict(temp=-1.0), "temp"),
        (dict(temp=float("nan")), "temp"),
        (dict(s=0.0), "s must"),
        (dict(eps=0.0), "eps"),
        (dict(eps=0.5), "eps"),
        (dict(delta0=0.0), "delta0"),
    ],
)
def test_bad_hyperparameters_raise(kw, match):
    b = _random_packed([2, 1], seed=10)
    with pytest.raises(ValueError, match=match):
        mle_loss(**b, **kw)
    with pytest.raises(ValueError, match=match):
        reference_mle_loss(**b, **kw)


def test_bad_shapes_raise():
    b = _random_packed([2, 1], seed=11, deltas=True)
    with pytest.raises(ValueError, match="deltas.*squeeze"):
        mle_loss(**{**b, "deltas": b["deltas"][:, None]})
    with pytest.raises(ValueError, match="gt_rgb"):
        mle_loss(**{**b, "gt_rgb": torch.ones(2, 4, dtype=torch.float64)})
    with pytest.raises(ValueError, match="background"):
        mle_loss(**{**b, "background": torch.ones(1, 3, dtype=torch.float64)})
    with pytest.raises(ValueError, match="colour_logits"):
        mle_loss(**{**b, "colour_logits": torch.ones(3, dtype=torch.float64)})
    with pytest.raises(ValueError, match="Pack"):
        mle_loss(**{**b, "logits": b["logits"][None]})
    with pytest.raises(ValueError, match="ray_indices"):
        mle_loss(**{**b, "ray_indices": b["ray_indices"].double()})
    with pytest.raises(ValueError, match="pred_rgb"):
        mse_loss(torch.ones(2, 3), torch.ones(3, 3))
    with pytest.raises(TypeError, match="temp"):
        mle_loss(**b, temp="1")


# ----------------------------------------------------------------------------------------------------------------
# Behaviour: MLE makes surfaces, MSE blends


def _toy_fit(kind, colour_logits, gt, steps=300, lr=0.1, init=-3.0):
    """Fit 64 free logits on one ray by Adam; return (event entropy, P(stop at the surface), colour error)."""
    a = torch.full((1, 64), init, requires_grad=True)
    opt = torch.optim.Adam([a], lr=lr)
    white = torch.ones(3)

    def composite(a):
        w, _ = weights_from_logits(a)
        t_n = torch.exp(-tau_from_logits(a).sum(-1))
        return (w[..., None] * torch.sigmoid(colour_logits)).sum(-2) + t_n[..., None] * white, w, t_n

    for _ in range(steps):
        opt.zero_grad()
        loss = mse_loss(composite(a)[0], gt) if kind == "mse" else _mle_equal_rays(a, colour_logits, gt, white).mean()
        loss.backward()
        opt.step()
    with torch.no_grad():
        rgb, w, t_n = composite(a)
        p = torch.cat([w, t_n[..., None]], -1)[0]  # the 65 event probabilities, summing to 1
        entropy = -(p * torch.log(p.clamp_min(1e-30))).sum().item()
    return entropy, p[SURFACE].item(), (rgb - gt).abs().max().item()


SURFACE = 40


def test_mle_makes_a_sharper_surface_than_mse():
    # One ray, 64 samples of free logits from the same near-empty init (a = -3, rho = 0.047); sample 40 carries
    # the target colour, the others random colours (logit std 2), white background for escape. MSE fits the
    # composite by blending many samples; MLE concentrates the ray on the one sample that explains the pixel.
    # Measured (300 Adam steps, lr 0.1; seeds 0, 1, 2): entropy MSE 2.03, 1.82, 1.27 nats, MLE 0.22, 0.14, 0.25;
    # over seeds 0..9 MLE is below MSE in every one (closest: seed 6, MSE 0.67 having also found the surface,
    # MLE 0.15; with 2000 steps seed 0 stays at MSE 2.03 with zero colour error). exp(entropy) is the effective
    # number of events, so the margin log 2 asks MSE to spread over at least twice as many events as MLE, on
    # average over the seeds.
    h_mse, h_mle = [], []
    for seed in (0, 1, 2):
        g = torch.Generator().manual_seed(seed)
        u = torch.randn(1, 64, 3, generator=g) * 2.0
        u[0, SURFACE] = torch.tensor([2.0, -2.0, 0.0])
        gt = torch.sigmoid(u[0, SURFACE])[None]
        e_mse, _, err_mse = _toy_fit("mse", u, gt)
        e_mle, p_surface, err_mle = _toy_fit("mle", u, gt)
        assert err_mse < 0.05  # MSE did fit the pixel (measured <= 0.026): its blur is not a failure to converge
        assert err_mle < 0.02 and p_surface > 0.9  # MLE found the surface (measured p >= 0.957, err <= 0.005)
        assert e_mle < e_mse, (seed, e_mle, e_mse)
        h_mse.append(e_mse)
        h_mle.append(e_mle)
    assert sum(h_mle) / 3 + math.log(2) < sum(h_mse) / 3, (h_mle, h_mse)
