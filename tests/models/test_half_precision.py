r"""float16 and bfloat16 against float64 truth: weights, transmittance, accumulation, composite colour, expected
depth and the MLE loss (issue #13), on non-uniform steps, 16k-sample rays, empty rays and empty batches.

The half-precision inputs are the data: the truth is computed in float64 from the *same* (already rounded) values,
by formulas written here, independent of the code under test. Every tolerance is an error bound derived from the
dtypes' unit roundoffs, element by element, not a tuned number:

- ``u`` = ``eps / 2`` of the output dtype (float16 ``2^-11 = 4.9e-4``, bfloat16 ``2^-8 = 3.9e-3``): rounding a
  float32 result to it once moves a normal value by at most ``u |x|``, a subnormal one by at most half the
  smallest subnormal ``s / 2`` (float16 ``3.0e-8``, bfloat16 ``4.6e-41``).
- ``u32 = 2^-24 = 6.0e-8``: the code computes in float32 (the truth's own float64 error, ``2^-53`` per operation,
  is 9 orders smaller and is folded into ``u32``).

Weights (:func:`weights_bound`). ``tau_j = r_j softplus(a_j)`` is computed with relative error ``<= 4 u32``
(softplus within 2 ulps, the ratio ``delta / delta0`` and the product one rounding each). The prefix sum ``S_i`` of
``i`` non-negative terms, in any order (the packed scan is segmented, the batched one sequential), is within
``(i + 4) u32 S_i`` of the truth, so ``T_i = exp(-S_i)`` (one more ulp for ``exp``) is within
``T_i u32 ((i + 4) S_i + 2)``. ``rho_i = -expm1(-tau_i)`` (or ``sigmoid``) adds at most ``7 u32`` relative (its
sensitivity to ``tau`` is ``tau e^-tau / (1 - e^-tau) <= 1``), and ``w_i = T_i rho_i`` one more. ``T`` is flushed to
0 once ``S >= 87`` (``exp(-87) = 1.6e-38`` absolute). Hence, per element,

.. math::

    |\hat w_i - w_i| \le u\,|w_i| + (1 + u)\,u_{32}\big((i + 4)S_i + 10\big)|w_i| + s/2 + e^{-87}

and the same for ``T_i``.

Composites of the rounded weights (:func:`sum_bound`): ``acc = sum_i w_i`` and ``C = sum_i w_i c_i + (1 - acc) c_bg``
add, per ray, the weights' own errors (``sum_i |dw_i|``, times ``|c_i| <= 1`` and ``c_bg <= 1``), ``n + 2`` float32
roundings of the sum (``(n + 2) u32 (sum_i w_i |c_i| + c_bg (1 + acc))``) and one output rounding. Depth
``d = N / (D + 1e-10)`` with ``dN, dD`` bounded the same way is within ``(dN + d dD) / (D + 1e-10 - dD)`` (when the
denominator stays positive), then clipped (1-Lipschitz) and rounded once.

MLE (:func:`mle_bound`). The loss is computed and returned in float32 from half inputs, so only ``u32`` enters.
Every event cost ``c_k`` is a sum of at most ``n + 8`` non-negative float32 terms (``n`` the ray's sample count),
each within ``4 u32`` relative, except two absolute parts: the logit target ``z = logit(clamp(C))`` is within
``4 u32 (1 + |z|)`` and enters ``(z - u)^2 / 2s^2`` through ``|z - u| / s^2`` per channel, and ``-log rho`` is within
``4 u32`` absolute where ``tau`` is large. With ``|z| <= logit(1 - eps) = 6.9`` and ``|x| <= x^2 + 1/4`` this
gives ``|dc_k| <= 4 (n + 8) u32 (17 c_k + 6 / s^2 + 1)``. The soft minimum ``L = -T log sum_k exp(-c_k / T)`` is
concave in ``c`` with gradient the posterior ``p``, so ``|dL| <= max(p, p') . |dc|``, and
``sum_k p_k c_k = L + T H(p) <= L + T log(n + 1)``:

.. math::

    |\hat L - L| \le 4(n + 8)\,u_{32}\,\big(17 (|L| + T\log(n + 2)) + 6/s^2 + 1\big)\,(1 + 10^{-3})

(``1e-3`` for ``p'`` at the perturbed costs: their relative change is below ``4 (n + 8) u32 * 17 < 1e-3`` here).
These are worst-case bounds; the errors seen are far smaller (docs/half_precision.md). Each can still fail: a
computation carried out in the half dtype, or rounded twice, exceeds them by orders of magnitude (the prefix sum's
error grows with ``u`` instead of ``u32``), and an inf or NaN fails every one.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from poro_nerfstudio.rendering.compositing import DEPTH_EPS, accumulate_along_rays, composite_rgb, expected_depth
from poro_nerfstudio.rendering.losses import DEFAULT_EPS, mle_loss, reference_mle_loss
from poro_nerfstudio.rendering.transmittance import tau_from_logits, weights_from_logits, weights_from_logits_packed

F64 = torch.float64
HALF = [torch.float16, torch.bfloat16]
U32 = 2.0**-24
FLUSH = math.exp(-87.0)  # transmittance._log_cutoff(float32): T below it is flushed to 0
HYP = settings(max_examples=30, deadline=None, derandomize=True)  # derandomized: CI sees the same examples


def unit_roundoff(dtype: torch.dtype) -> float:
    return torch.finfo(dtype).eps / 2.0


def smallest_subnormal(dtype: torch.dtype) -> float:
    return torch.finfo(dtype).tiny * torch.finfo(dtype).eps


# ----------------------------------------------------------------------------------------------------------------
# float64 truth, written from the definitions (docs/design.md §1, §2)


def truth_weights(logits, ray_indices, num_rays, deltas=None, delta0=1.0):
    """Per packed sample, float64: ``(w, T, S, rank)`` with ``S`` the exclusive sum of ``tau`` on its ray and
    ``rank`` its index on the ray. ``softplus(a) = logaddexp(0, a)`` (no threshold), one ray at a time."""
    a = logits.to(F64)
    ratio = torch.ones_like(a) if deltas is None else deltas.to(F64) / delta0
    tau = torch.logaddexp(torch.zeros_like(a), a) * ratio
    before, rank = torch.zeros_like(a), torch.zeros_like(a)
    for ray in range(num_rays):
        idx = torch.nonzero(ray_indices == ray)[:, 0]
        if idx.numel():
            before[idx[1:]] = torch.cumsum(tau[idx], 0)[:-1]  # shifted, not cumsum - tau (no cancellation)
            rank[idx] = torch.arange(idx.numel(), dtype=F64)
    transmittance = torch.exp(-before)
    return transmittance * -torch.expm1(-tau), transmittance, before, rank


def weights_bound(ref, before, rank, dtype):
    """The per-element bound of the module docstring for weights and transmittance rounded to ``dtype``."""
    u = unit_roundoff(dtype)
    return u * ref.abs() + (1 + u) * U32 * ((rank + 4) * before + 10) * ref.abs() + smallest_subnormal(dtype) / 2 + FLUSH


def sum_bound(terms_abs, weight_err, ref, counts, dtype):
    """Per ray: the weights' errors carried through, ``n + 2`` float32 roundings of the sum, one output rounding."""
    u = unit_roundoff(dtype)
    return weight_err + (counts.to(F64) + 2) * U32 * terms_abs + u * ref.abs() + smallest_subnormal(dtype) / 2


def per_ray(values, ray_indices, num_rays):
    """``sum`` of packed ``values`` per ray in float64 (``values`` may have a trailing channel)."""
    out = values.new_zeros((num_rays,) + tuple(values.shape[1:]), dtype=F64)
    return out.index_add(0, ray_indices, values.to(F64))


def random_rays(counts, seed, dtype, extreme=0.3, long_deltas=False):
    """Packed rays: logits from N(-1, 3^2) with a fraction ``extreme`` from {+-30, +-12, -1e4}; non-uniform steps
    ``delta / delta0`` log-uniform in [0.01, 100] (``long_deltas``: some at 1e4, past float16's tau range); colours
    in [0, 1]; sample midpoints increasing along each ray. All rounded to ``dtype`` (the data)."""
    g = torch.Generator().manual_seed(seed)
    ray_indices = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts, dtype=torch.long))
    n = int(ray_indices.numel())
    logits = torch.randn(n, generator=g, dtype=F64) * 3.0 - 1.0
    pick = torch.rand(n, generator=g, dtype=F64) < extreme
    choices = torch.tensor([30.0, -30.0, 12.0, -12.0, -1e4], dtype=F64)
    logits = torch.where(pick, choices[torch.randint(0, 5, (n,), generator=g)], logits)
    deltas = 10.0 ** (torch.rand(n, generator=g, dtype=F64) * 4.0 - 2.0)
    if long_deltas:
        deltas = torch.where(torch.rand(n, generator=g, dtype=F64) < 0.1, torch.full_like(deltas, 1e4), deltas)
    rgb = torch.rand(n, 3, generator=g, dtype=F64)
    t_mids = torch.zeros(n, dtype=F64)
    for ray, count in enumerate(counts):
        idx = torch.nonzero(ray_indices == ray)[:, 0]
        t_mids[idx] = 0.5 + torch.cumsum(torch.rand(count, generator=g, dtype=F64), 0) / max(count, 1) * 4.0
    return dict(
        logits=logits.to(dtype), deltas=deltas.to(dtype), rgb=rgb.to(dtype), t_mids=t_mids.to(dtype),
        ray_indices=ray_indices, num_rays=len(counts), counts=torch.tensor(counts, dtype=torch.long),
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# tau: unbounded, so it is not rounded back to the half dtype


@pytest.mark.parametrize("dtype", HALF)
def test_tau_of_a_long_step_is_finite_and_exact(dtype):
    """``tau = (delta / delta0) softplus(a)``: a = 20 over 1e4 reference steps is 2.0e5 (> 65504, float16's max, where
    the result used to be rounded to inf); a = -20 is 2.06e-9 (float16 flushed it to 0). Float32 result: relative
    error <= 4 u32 (see the module docstring), against ``logaddexp`` in float64."""
    logits = torch.tensor([20.0, -20.0, 0.0, 3.0], dtype=dtype)
    deltas = torch.tensor([1e4, 1.0, 0.5, 2e3], dtype=dtype)
    tau = tau_from_logits(logits, deltas, delta0=1.0)
    assert tau.dtype == torch.float32 and torch.isfinite(tau).all()
    truth = torch.logaddexp(torch.zeros(4, dtype=F64), logits.to(F64)) * deltas.to(F64)
    assert (tau.to(F64) - truth).abs().le(4 * U32 * truth).all(), (tau, truth)
    assert tau_from_logits(logits).dtype == torch.float32


# ----------------------------------------------------------------------------------------------------------------
# weights, transmittance, accumulation, composite and depth from half-precision logits


def check_rendering(rays, dtype, delta0=0.5):
    """Weights (packed and batched where the rays are equally long), transmittance, accumulation, composite over
    white and over a colour, and expected depth, each within its bound of the float64 truth."""
    a, d, ray_indices, num_rays = rays["logits"], rays["deltas"], rays["ray_indices"], rays["num_rays"]
    counts = rays["counts"]
    w, t = weights_from_logits_packed(a, ray_indices, num_rays, d, delta0)
    assert w.dtype == dtype and t.dtype == dtype
    w64, t64, before, rank = truth_weights(a, ray_indices, num_rays, d, delta0)
    bound_w, bound_t = weights_bound(w64, before, rank, dtype), weights_bound(t64, before, rank, dtype)
    assert ((w.to(F64) - w64).abs() <= bound_w).all(), ((w.to(F64) - w64).abs() / bound_w).max()
    assert ((t.to(F64) - t64).abs() <= bound_t).all(), ((t.to(F64) - t64).abs() / bound_t).max()
    if num_rays and bool((counts == counts[0]).all()) and counts[0] > 0:
        shape = (num_rays, int(counts[0]))
        w_b, t_b = weights_from_logits(a.view(shape), d.view(shape), delta0)
        assert ((w_b.reshape(-1).to(F64) - w64).abs() <= bound_w).all()
        assert ((t_b.reshape(-1).to(F64) - t64).abs() <= bound_t).all()

    # accumulation of the rounded weights against the truth's
    weight_err = per_ray(bound_w, ray_indices, num_rays)
    acc64 = per_ray(w64, ray_indices, num_rays)
    acc = accumulate_along_rays(w, None, ray_indices, num_rays)[:, 0]
    assert acc.dtype == dtype and acc.shape == (num_rays,)
    assert ((acc.to(F64) - acc64).abs() <= sum_bound(acc64, weight_err, acc64, counts, dtype)).all()

    # colour over white and over a tensor background: C = sum w c + (1 - acc) bg, training (no clamp)
    rgb64 = rays["rgb"].to(F64)
    for bg in (torch.ones(3, dtype=F64), torch.tensor([0.2, 0.7, 0.4], dtype=F64)):
        colour64 = per_ray(w64[:, None] * rgb64, ray_indices, num_rays) + (1.0 - acc64)[:, None] * bg
        colour = composite_rgb(w, rays["rgb"], bg.to(dtype), ray_indices, num_rays, training=True)
        assert colour.dtype == dtype
        terms = per_ray(w64[:, None] * rgb64, ray_indices, num_rays) + bg * (1.0 + acc64)[:, None]
        bound = sum_bound(terms, 2.0 * weight_err[:, None], colour64, counts[:, None], dtype)
        assert ((colour.to(F64) - colour64).abs() <= bound).all(), ((colour.to(F64) - colour64).abs() / bound).max()

    # expected depth, clipped to the batch's midpoints
    t_mids = rays["t_mids"]
    if t_mids.numel() == 0:
        return
    t64 = t_mids.to(F64)
    num64 = per_ray(w64 * t64, ray_indices, num_rays)
    depth64 = (num64 / (acc64 + DEPTH_EPS)).clamp(t64.min(), t64.max())
    depth = expected_depth(w, t_mids, ray_indices, num_rays)[:, 0]
    assert depth.dtype == dtype and torch.isfinite(depth).all()
    d_num = sum_bound(num64, per_ray(bound_w * t64, ray_indices, num_rays), num64, counts, torch.float32)
    d_den = sum_bound(acc64, weight_err, acc64, counts, torch.float32)
    denominator = acc64 + DEPTH_EPS - d_den
    ok = denominator > 0  # elsewhere the rounded weights can lose the ray entirely: only the clip range is checked
    bound = (d_num + depth64 * d_den) / denominator.clamp_min(1e-300) + unit_roundoff(dtype) * depth64
    assert ((depth.to(F64) - depth64).abs()[ok] <= bound[ok]).all()
    assert (depth.to(F64) >= t64.min()).all() and (depth.to(F64) <= t64.max()).all()


@HYP
@given(
    counts=st.lists(st.integers(0, 48), min_size=0, max_size=6),
    seed=st.integers(0, 2**31 - 1),
    dtype=st.sampled_from(HALF),
    extreme=st.sampled_from([0.0, 0.3, 1.0]),
)
@example(counts=[5, 0, 7, 0], seed=1, dtype=torch.float16, extreme=0.3)  # empty rays beside others (hypothesis
@example(counts=[0, 30, 0], seed=2, dtype=torch.bfloat16, extreme=1.0)  # alone drew them only in empty batches)
def test_property_rendering_half_vs_float64(counts, seed, dtype, extreme):
    """Hypothesis rays (empty rays and empty batches included; saturated and emptied samples; non-uniform steps)."""
    check_rendering(random_rays(counts, seed, dtype, extreme, long_deltas=True), dtype)


@pytest.mark.parametrize("dtype", HALF)
def test_long_rays_half_vs_float64(dtype):
    """Two 16384-sample rays of thin material (a ~ N(-7, 1), steps 0.3-3 delta0: S reaches ~70) and an empty ray
    between them; the float32 prefix-sum term of the bound binds here."""
    g = torch.Generator().manual_seed(5)
    rays = random_rays([16384, 0, 16384], 5, dtype, extreme=0.0)
    n = rays["logits"].numel()
    rays["logits"] = (torch.randn(n, generator=g, dtype=F64) - 7.0).to(dtype)
    rays["deltas"] = (torch.rand(n, generator=g, dtype=F64) * 2.7 + 0.3).to(dtype)
    check_rendering(rays, dtype, delta0=1.0)


@pytest.mark.parametrize("dtype", HALF)
def test_expected_depth_of_half_weights(dtype):
    """Exact half-precision weights in (they are the data): ray 0 has w = [0.25, 0.5] at t = [1, 2] (d = 1.25 / 0.75
    = 5/3), ray 1 has no samples, ray 2 only zero weights, ray 3 one float16-subnormal weight 6e-8 at t = 3 (d =
    6e-8 * 3 / (6e-8 + 1e-10) = 2.995). ``1e-10`` rounds to 0 in float16, which made rays 1 and 2 0 / 0 = NaN;
    in float32 they are 0, clipped to the nearest midpoint. Bound: one output rounding, ``u |d|``, plus float32
    sums of 2 terms (``4 u32 |d|``)."""
    weights = torch.tensor([0.25, 0.5, 0.0, 0.0, 6e-8], dtype=dtype)
    t_mids = torch.tensor([1.0, 2.0, 1.5, 2.5, 3.0], dtype=dtype)
    ray_indices = torch.tensor([0, 0, 2, 2, 3])
    depth = expected_depth(weights, t_mids, ray_indices, 4)[:, 0]
    w64, t64 = weights.to(F64), t_mids.to(F64)
    truth = (per_ray(w64 * t64, ray_indices, 4) / (per_ray(w64, ray_indices, 4) + DEPTH_EPS)).clamp(1.0, 3.0)
    assert depth.dtype == dtype and torch.isfinite(depth).all(), depth
    assert ((depth.to(F64) - truth).abs() <= (unit_roundoff(dtype) + 4 * U32) * truth).all(), (depth, truth)
    assert depth[1].item() == depth[2].item() == 1.0  # empty and zero-weight rays: 0, clipped up to min t
    batched = expected_depth(torch.zeros(2, 3, dtype=dtype), torch.rand(2, 3).to(dtype), near=0.0, far=5.0)
    assert torch.equal(batched, torch.zeros(2, 1, dtype=dtype))
    empty = expected_depth(torch.zeros(0, dtype=dtype), torch.zeros(0, dtype=dtype), torch.zeros(0, dtype=torch.long), 0)
    assert empty.shape == (0, 1) and empty.dtype == dtype


# ----------------------------------------------------------------------------------------------------------------
# the MLE loss from half-precision inputs


def mle_bound(loss64, counts, temp, s=1.0):
    """The module docstring's bound on the float32 MLE loss, per ray."""
    n = counts.to(F64)
    core = 17.0 * (loss64.abs() + temp * torch.log(n + 2.0)) + 6.0 / s**2 + 1.0
    return 4.0 * (n + 8.0) * U32 * core * (1.0 + 1e-3)


def random_mle_batch(counts, seed, dtype, extreme=0.3):
    rays = random_rays(counts, seed, dtype, extreme)
    g = torch.Generator().manual_seed(seed + 1)
    n, num_rays = rays["logits"].numel(), rays["num_rays"]
    return dict(
        logits=rays["logits"], deltas=rays["deltas"], ray_indices=rays["ray_indices"], num_rays=num_rays,
        colour_logits=(torch.randn(n, 3, generator=g, dtype=F64) * 2.0).to(dtype),
        gt_rgb=torch.rand(num_rays, 3, generator=g, dtype=F64).to(dtype),
        background=torch.rand(num_rays, 3, generator=g, dtype=F64).to(dtype),
    ), rays["counts"]  # fmt: skip


def check_mle(batch, counts, temp, delta0=0.5):
    loss = mle_loss(**batch, delta0=delta0, temp=temp)
    assert loss.dtype == torch.float32 and torch.isfinite(loss).all()
    truth = reference_mle_loss(**batch, delta0=delta0, temp=temp)
    err, bound = (loss.to(F64) - truth).abs(), mle_bound(truth, counts, temp)
    assert (err <= bound).all(), (err / bound).max()
    return loss, truth


@HYP
@given(
    counts=st.lists(st.integers(0, 24), min_size=0, max_size=4),
    seed=st.integers(0, 2**31 - 1),
    dtype=st.sampled_from(HALF),
    temp=st.sampled_from([1.0, 1e-3]),
)
@example(counts=[5, 0, 7, 0], seed=1, dtype=torch.float16, temp=1.0)
@example(counts=[0, 20, 0], seed=2, dtype=torch.bfloat16, temp=1e-3)
def test_property_mle_half_vs_float64(counts, seed, dtype, temp):
    """Half inputs (non-uniform steps, saturated samples, empty rays, empty batches) vs the float64 loop twin."""
    batch, counts_t = random_mle_batch(counts, seed, dtype)
    check_mle(batch, counts_t, temp)


@pytest.mark.parametrize("dtype", HALF)
def test_mle_long_ray_half_vs_float64(dtype):
    """One 16384-sample ray of thin material and an empty ray, against the float64 loop twin."""
    batch, counts = random_mle_batch([16384, 0], 9, dtype, extreme=0.0)
    g = torch.Generator().manual_seed(9)
    batch["logits"] = (torch.randn(16384, generator=g, dtype=F64) - 7.0).to(dtype)
    batch["deltas"] = (torch.rand(16384, generator=g, dtype=F64) * 2.7 + 0.3).to(dtype)
    check_mle(batch, counts, 1.0, delta0=1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64])
def test_mle_tiny_temperature_is_the_hard_minimum(dtype):
    """A temperature so small that ``cost / temp`` passes the compute dtype's max for *every* event (costs >= 40,
    temp = 1e-37 in float32, 1e-306 in float64) used to give ``-inf - (-inf) = NaN`` with no error. Shifted by the
    cheapest event, it is that event's cost: the float64 twin at the same temp (float64 does not overflow at
    1e-37), within the float32 bound. Below the dtype's smallest normal number it is a ValueError."""
    compute = torch.float64 if dtype == torch.float64 else torch.float32
    temp = 1e-306 if dtype == torch.float64 else 1e-37
    # Pixels far from every colour (u = -10 for a white pixel: 3 * 16.9^2 / 2 = 428 per event) on a black background.
    logits = torch.tensor([0.0, 2.0, -1.0, 0.5], dtype=dtype)
    batch = dict(
        logits=logits, colour_logits=torch.full((4, 3), -10.0, dtype=dtype), gt_rgb=torch.ones(2, 3, dtype=dtype),
        background=torch.zeros(3, dtype=dtype), ray_indices=torch.tensor([0, 0, 1, 1]), num_rays=2,
    )  # fmt: skip
    loss = mle_loss(**batch, temp=temp)
    assert loss.dtype == compute and torch.isfinite(loss).all(), loss
    hard_min = reference_mle_loss(**batch, temp=1e-30)  # float64: the soft min at 1e-30 is the min to 1e-28
    assert ((loss.to(F64) - hard_min).abs() <= mle_bound(hard_min, torch.tensor([2, 2]), 0.0)).all(), (loss, hard_min)
    assert (hard_min > 40.0).all()  # every event cost / temp overflows the compute dtype
    leaves = [batch["logits"].clone().requires_grad_(), batch["colour_logits"].clone().requires_grad_()]
    grads = torch.autograd.grad(mle_loss(**{**batch, "logits": leaves[0], "colour_logits": leaves[1]}, temp=temp).sum(), leaves)
    assert all(torch.isfinite(g_).all() for g_ in grads)
    with pytest.raises(ValueError, match=r"temp=.* is below the smallest normal"):
        mle_loss(**batch, temp=torch.finfo(compute).tiny / 4)


def test_mle_default_eps_is_the_one_the_bound_assumes():
    assert math.log((1 - DEFAULT_EPS) / DEFAULT_EPS) < 6.91  # |z| <= 6.9 in the MLE bound
