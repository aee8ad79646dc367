"""select_samples keeps exactly the samples a full no-grad pass would keep; thin_samples matches its loop twin."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.rendering.transmittance import weights_from_logits_packed
from poro_nerfstudio.sampling.sample_selection import (
    reference_select_samples,
    reference_thin_samples,
    select_and_evaluate,
    select_for_shading,
    select_samples,
    thin_samples,
)


def packed_rays(seed: int, num_rays: int = 64, max_len: int = 300):
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_len, (num_rays,), generator=g)
    counts[:3] = torch.tensor([0, 1, max_len])  # an empty ray, a one-sample ray, a long one
    ray_indices = torch.arange(num_rays).repeat_interleave(counts)
    total = int(counts.sum())
    positions = torch.rand(total, 3, generator=g)
    deltas = torch.rand(total, generator=g) * 0.02 + 0.001
    return positions, ray_indices, num_rays, deltas


def field(scale: float, seed: int):
    """A smooth logit field with opaque and transparent regions; counts its evaluations."""
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(3, 4, generator=g)
    calls = {"points": 0}

    def logits_fn(x):
        calls["points"] += x.shape[0]
        return scale * torch.sin(x @ w * 6).sum(-1) - 4.0

    return logits_fn, calls


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("scale, early_stop_eps, min_weight", [(3.0, 1e-4, 0.0), (3.0, 1e-4, 1e-3), (0.5, 1e-4, 0.0),
                                                            (3.0, 0.0, 1e-3), (8.0, 1e-2, 0.0)])
def test_same_mask_as_one_full_pass(seed, scale, early_stop_eps, min_weight):
    positions, ray_indices, num_rays, deltas = packed_rays(seed)
    fn, calls = field(scale, seed)
    fast = select_samples(fn, positions, ray_indices, num_rays, deltas, 0.01, early_stop_eps, min_weight)
    evaluated = calls["points"]
    ref = reference_select_samples(fn, positions, ray_indices, num_rays, deltas, 0.01, early_stop_eps, min_weight)
    assert fast.dtype == torch.bool and fast.shape == ref.shape
    # Partial sums in another order may flip a sample sitting exactly on a threshold; allow a handful in 10^4.
    assert (fast != ref).sum().item() <= max(1, ref.numel() // 10_000)
    assert evaluated <= positions.shape[0]
    if (early_stop_eps > 0 or min_weight > 0) and scale >= 3.0:  # min_weight alone also ends a ray (below w_min)
        assert evaluated < 0.8 * positions.shape[0], "rays that terminate must not evaluate all their samples"


@pytest.mark.parametrize("seed", range(2))
def test_min_weight_ends_rays_where_transmittance_falls_below_it(seed):
    """With w_min > eps_stop a ray stops at T < w_min (every later sample has w < w_min): fewer evaluations than with
    w_min = 0 and the same eps_stop, and still the full pass's mask (the test above)."""
    positions, ray_indices, num_rays, deltas = packed_rays(seed)
    counted = []
    for min_weight in (0.0, 1e-3):
        fn, calls = field(3.0, seed)
        select_samples(fn, positions, ray_indices, num_rays, deltas, 0.01, 1e-4, min_weight, first_round=4)
        counted.append(calls["points"])
    assert counted[1] < counted[0], counted


def test_worked_example_opaque_ray_stops_in_first_round():
    n = 1000
    positions = torch.zeros(n, 3)
    ray_indices = torch.zeros(n, dtype=torch.long)
    calls = []

    def opaque(x):
        calls.append(x.shape[0])
        return torch.full((x.shape[0],), 10.0)  # tau = 10 per step: T < 1e-4 after the first sample

    keep = select_samples(opaque, positions, ray_indices, 1, torch.full((n,), 0.01), 0.01, 1e-4, 0.0, first_round=32)
    assert calls == [32]
    assert keep.nonzero()[:, 0].tolist() == [0]


def test_nothing_to_select():
    fn, _ = field(1.0, 0)
    empty = torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 4, torch.zeros(0)
    assert select_samples(fn, *empty, 0.01) is None
    positions, ray_indices, num_rays, deltas = packed_rays(0)
    assert select_samples(fn, positions, ray_indices, num_rays, deltas, 0.01, 0.0, 0.0) is None


# -- the per-ray budget ----------------------------------------------------------------------------------------------
def packed_intervals(seed: int, num_rays: int = 40, max_len: int = 400):
    """Sorted intervals per ray, with gaps between them (the skipped empty cells)."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_len, (num_rays,), generator=g)
    counts[:4] = torch.tensor([0, 1, max_len, 48])
    ray_indices = torch.arange(num_rays).repeat_interleave(counts)
    steps = torch.rand(ray_indices.shape[0], generator=g) * 0.02 + 0.001
    gaps = torch.rand(ray_indices.shape[0], generator=g) * 0.05 * (torch.rand(ray_indices.shape[0], generator=g) < 0.1)
    t_ends = torch.cumsum(steps + gaps, 0)
    return ray_indices, t_ends - steps, t_ends, num_rays


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("budget", [1, 7, 48])
def test_thin_samples_matches_the_loop(seed, budget):
    ray_indices, t_starts, t_ends, num_rays = packed_intervals(seed)
    got = thin_samples(ray_indices, t_starts, t_ends, num_rays, budget)
    want = reference_thin_samples(ray_indices, t_starts, t_ends, num_rays, budget)
    torch.testing.assert_close(got[0], want[0])
    for g, w in zip(got[1:], want[1:]):
        torch.testing.assert_close(g.double(), w, rtol=1e-5, atol=1e-5)
    kept = torch.bincount(ray_indices[got[0]], minlength=num_rays)
    counts = torch.bincount(ray_indices, minlength=num_rays)
    assert bool((kept <= budget).all()) and bool((kept == counts.clamp(max=budget)).logical_or(counts > budget).all())


@pytest.mark.parametrize("seed", range(3))
def test_jittered_thinning_keeps_each_run_and_its_length(seed):
    """With jitter every representative lies in its run and each ray's summed step length is unchanged."""
    ray_indices, t_starts, t_ends, num_rays = packed_intervals(seed)
    rep, deltas, starts, ends = thin_samples(ray_indices, t_starts, t_ends, num_rays, 16, jitter=True)
    assert bool((t_starts[rep] >= starts).all()) and bool((t_ends[rep] <= ends).all())
    assert bool((rep[1:] > rep[:-1]).all())  # still sorted by ray
    per_ray = lambda values, idx: torch.zeros(num_rays, dtype=torch.float64).index_add_(0, idx, values.double())  # noqa: E731
    torch.testing.assert_close(per_ray(deltas, ray_indices[rep]), per_ray(t_ends - t_starts, ray_indices))


def test_thinning_is_exact_for_a_constant_field():
    """tau is linear in the step length, so a ray through a constant rho composites to the same accumulation."""
    ray_indices, t_starts, t_ends, num_rays = packed_intervals(0)
    rep, deltas, _, _ = thin_samples(ray_indices, t_starts, t_ends, num_rays, 5, jitter=True)
    full, _ = weights_from_logits_packed(torch.full_like(t_starts, -3.0), ray_indices, num_rays, t_ends - t_starts, 0.01)
    thin, _ = weights_from_logits_packed(torch.full_like(deltas, -3.0), ray_indices[rep], num_rays, deltas, 0.01)
    acc = lambda w, idx: torch.zeros(num_rays, dtype=torch.float64).index_add_(0, idx, w.double())  # noqa: E731
    torch.testing.assert_close(acc(thin, ray_indices[rep]), acc(full, ray_indices), rtol=1e-4, atol=1e-5)


def test_no_thinning_under_budget():
    ray_indices, t_starts, t_ends, num_rays = packed_intervals(1, max_len=30)
    assert thin_samples(ray_indices, t_starts, t_ends, num_rays, 48) is None
    assert thin_samples(ray_indices, t_starts, t_ends, num_rays, 0) is None


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("early_stop_eps, min_weight", [(1e-4, 0.0), (1e-4, 1e-3), (0.0, 0.0)])
def test_select_and_evaluate_returns_the_field_at_the_kept_samples(seed, early_stop_eps, min_weight):
    """The rendering path keeps the selection pass's outputs: they must be the field's outputs at the kept samples
    (evaluated afresh, one pass), in packed order, and the mask must be select_samples' mask."""
    positions, ray_indices, num_rays, deltas = packed_rays(seed)
    logits_fn, _ = field(3.0, seed)
    g = torch.Generator().manual_seed(100 + seed)
    proj = torch.randn(3, 5, generator=g)

    def field_fn(x):  # features that differ per point, so a misplaced row is visible
        return logits_fn(x), torch.cos(x @ proj)

    keep, logits, features = select_and_evaluate(
        field_fn, positions, ray_indices, num_rays, deltas, 0.01, early_stop_eps, min_weight
    )
    mask = select_samples(logits_fn, positions, ray_indices, num_rays, deltas, 0.01, early_stop_eps, min_weight)
    if mask is None:
        mask = torch.ones(positions.shape[0], dtype=torch.bool)
    assert torch.equal(keep, mask)
    fresh_logits, fresh_features = field_fn(positions[keep])
    assert logits.shape == fresh_logits.shape and features.shape == fresh_features.shape
    torch.testing.assert_close(logits, fresh_logits, rtol=0, atol=1e-6)
    torch.testing.assert_close(features, fresh_features, rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_positions_select_the_float32_mask(dtype):
    """tau_from_logits returns float32 for half logits; the per-ray tau sums must accept it (index_add_ into a half
    buffer raised) and keep float32's mask up to samples on a threshold."""
    positions, ray_indices, num_rays, deltas = packed_rays(0)
    fn, _ = field(3.0, 0)
    half_fn = lambda x: fn(x.float()).to(dtype)  # noqa: E731
    mask = select_samples(half_fn, positions.to(dtype), ray_indices, num_rays, deltas.to(dtype), 0.01, 1e-4, 0.0)
    ref = select_samples(half_fn, positions.to(dtype).float(), ray_indices, num_rays, deltas.to(dtype).float(), 0.01,
                         1e-4, 0.0)
    assert (mask != ref).sum().item() <= max(1, ref.numel() // 1000)


def reference_select_for_shading(logits, ray_indices, num_rays, deltas, delta0, eps, min_weight):
    """select_for_shading's mask and weights by a float64 loop over each ray's samples."""
    keep = torch.zeros(logits.shape[0], dtype=torch.bool)
    weights = torch.zeros(logits.shape[0], dtype=torch.float64)
    for r in range(num_rays):
        idx = torch.nonzero(ray_indices == r)[:, 0].tolist()
        tau_sum, alive = 0.0, []
        for i in idx:
            tau = deltas[i].item() / delta0 * torch.nn.functional.softplus(logits[i].double()).item()
            t = torch.exp(torch.tensor(-tau_sum, dtype=torch.float64)).item()
            w = t * -torch.expm1(torch.tensor(-tau, dtype=torch.float64)).item()
            if t >= eps:
                alive.append((i, w))
            tau_sum += tau
        if not alive:
            continue
        largest = max(w for _, w in alive)
        kept = [(i, w) for i, w in alive if w >= min_weight or w == largest]
        scale = sum(w for _, w in alive) / sum(w for _, w in kept)
        for i, w in kept:
            keep[i], weights[i] = True, w * scale
    return keep, weights


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("min_weight", [0.0, 1e-2, 0.2])
def test_select_for_shading_matches_its_loop_and_keeps_each_rays_accumulation(seed, min_weight):
    positions, ray_indices, num_rays, deltas = packed_rays(seed, num_rays=24, max_len=60)
    logits_fn, _ = field(scale=4.0, seed=seed)
    features_fn = lambda x: (logits_fn(x), x * 2)  # noqa: E731
    keep, logits, features, weights = select_for_shading(features_fn, positions, ray_indices, num_rays, deltas,
                                                         0.01, early_stop_eps=1e-4, min_weight=min_weight)
    ref_keep, ref_weights = reference_select_for_shading(logits_fn(positions), ray_indices, num_rays, deltas, 0.01,
                                                         1e-4, min_weight)
    assert torch.equal(keep, ref_keep)
    torch.testing.assert_close(weights.double(), ref_weights[keep], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(logits, logits_fn(positions)[keep])
    torch.testing.assert_close(features, positions[keep] * 2)
    # the kept weights carry the accumulation of every sample above the transmittance cut
    w_all, t_all = weights_from_logits_packed(logits_fn(positions), ray_indices, num_rays, deltas=deltas, delta0=0.01)
    alive = torch.zeros(num_rays).index_add_(0, ray_indices, torch.where(t_all >= 1e-4, w_all, 0.0))
    shaded = torch.zeros(num_rays).index_add_(0, ray_indices[keep], weights)
    torch.testing.assert_close(shaded, alive, rtol=1e-5, atol=1e-6)
    if min_weight > 0:
        assert keep.sum() < (t_all >= 1e-4).sum()  # some samples are dropped, so the rescaling is exercised


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("max_len", [5, 300])
def test_kept_indices_and_layout_are_those_of_the_mask(seed, max_len):
    """select_kept's indices are the mask's, and its layout (built from numbers read with the rounds') is the one the
    renderer would build and check from the kept ray indices; the rounds read once each, and not at all for a round
    that the longest ray shows would be empty (max_len 5: one round of 8 covers every ray)."""
    from benchmarks.host_syncs import HostSyncCounter
    from poro_nerfstudio.rendering.scan import packed_layout
    from poro_nerfstudio.sampling.sample_selection import select_kept

    positions, ray_indices, num_rays, deltas = packed_rays(seed, max_len=max_len)
    fn, _ = field(3.0, seed)
    with HostSyncCounter() as syncs:
        kept = select_kept(fn, positions, ray_indices, num_rays, deltas, 0.01, 1e-4, 1e-3)
    rounds = syncs.count - 1  # one read for the kept samples
    assert torch.equal(kept.mask, select_samples(fn, positions, ray_indices, num_rays, deltas, 0.01, 1e-4, 1e-3))
    assert torch.equal(kept.indices, torch.nonzero(kept.mask)[:, 0])
    assert bool((kept.indices[1:] > kept.indices[:-1]).all()), "indices sorted and distinct (packed order)"
    ref = packed_layout(ray_indices[kept.indices], num_rays)
    assert (kept.layout.width, kept.layout.num_pieces, kept.layout.shift) == (ref.width, ref.num_pieces, ref.shift)
    assert torch.equal(kept.layout.write, ref.write)
    longest = max(1, int(torch.bincount(ray_indices).max()))
    most = 1 + max(0, (longest + 7) // 8).bit_length()  # rounds of 8, 16, 32, ... cover 8 (2^r - 1)
    assert 1 <= rounds <= most, syncs.sites
    if max_len == 5:
        assert rounds == 1, syncs.sites
