"""select_samples (rounds that stop at termination) keeps exactly the samples a full no-grad pass would keep."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.sample_selection import reference_select_samples, select_samples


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
    if early_stop_eps > 0 and scale >= 3.0:
        assert evaluated < 0.8 * positions.shape[0], "rays that terminate must not evaluate all their samples"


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
