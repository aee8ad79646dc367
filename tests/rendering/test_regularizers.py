"""The packed O(n) distortion loss against nerfstudio's O(n^2) ``lossfun_distortion`` and a float64 double loop."""

from __future__ import annotations

import pytest
import torch
from nerfstudio.model_components.losses import lossfun_distortion

from poro_nerfstudio.rendering.regularizers import distortion_loss_packed, piecewise_spacing


def test_matches_nerfstudio_on_contiguous_bins():
    g = torch.Generator().manual_seed(3)
    edges = torch.sort(torch.rand(8, 33, generator=g, dtype=torch.float64), dim=-1).values
    w = torch.rand(8, 32, generator=g, dtype=torch.float64)
    w = w / w.sum(-1, keepdim=True) * torch.rand(8, 1, generator=g, dtype=torch.float64)
    expected = lossfun_distortion(edges, w)
    ray_indices = torch.arange(8).repeat_interleave(32)
    ours = distortion_loss_packed(w.reshape(-1), edges[:, :-1].reshape(-1), edges[:, 1:].reshape(-1), ray_indices, 8)
    torch.testing.assert_close(ours, expected, rtol=1e-12, atol=1e-14)


def test_gapped_samples_and_empty_rays_match_a_double_loop():
    g = torch.Generator().manual_seed(4)
    counts = torch.tensor([5, 0, 1, 9])
    ray_indices = torch.arange(4).repeat_interleave(counts)
    n = int(counts.sum())
    starts, ends, w = [], [], torch.rand(n, generator=g, dtype=torch.float64, requires_grad=True)
    for c in counts.tolist():  # sorted intervals with gaps between them
        edges = torch.sort(torch.rand(2 * c, generator=g, dtype=torch.float64)).values
        starts.append(edges[0::2])
        ends.append(edges[1::2])
    starts, ends = torch.cat(starts), torch.cat(ends)
    ours = distortion_loss_packed(w, starts, ends, ray_indices, 4)
    mids = (starts + ends) / 2
    for r in range(4):
        idx = (ray_indices == r).nonzero()[:, 0].tolist()
        ref = sum(w[i] * w[j] * abs(mids[i] - mids[j]) for i in idx for j in idx) + sum(
            w[i] ** 2 * (ends[i] - starts[i]) / 3 for i in idx
        )
        torch.testing.assert_close(ours[r], torch.as_tensor(ref, dtype=torch.float64), rtol=1e-12, atol=1e-14)
    ours.sum().backward()
    assert torch.isfinite(w.grad).all()


def test_worked_example_and_spacing():
    w = torch.tensor([0.5, 0.5], dtype=torch.float64)
    f64 = dict(dtype=torch.float64)
    loss = distortion_loss_packed(w, torch.tensor([0.0, 0.5], **f64), torch.tensor([0.1, 0.6], **f64), torch.tensor([0, 0]), 1)
    assert loss.item() == pytest.approx(0.25 + 0.05 / 3, rel=1e-12)
    s = piecewise_spacing(torch.tensor([0.05, 1.0, 1000.0]), 0.05, 1000.0)
    torch.testing.assert_close(s, torch.tensor([0.0, 0.475 / 0.9745, 1.0]))


def test_depth_smoothness_is_a_slow_loop_over_pixel_pairs():
    from poro_nerfstudio.rendering.regularizers import depth_smoothness_loss

    depth = torch.rand(3, 5, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    total, count = 0.0, 0
    for p in range(3):
        for i in range(4):
            for j in range(4):
                total += float((depth[p, i, j] - depth[p, i + 1, j]) ** 2 + (depth[p, i, j] - depth[p, i, j + 1]) ** 2)
                count += 1
    assert float(depth_smoothness_loss(depth)) == pytest.approx(total / count, rel=1e-12)
    assert float(depth_smoothness_loss(torch.tensor([[[0.0, 1.0], [0.0, 1.0]]]))) == 1.0  # the docstring's example
    assert float(depth_smoothness_loss(torch.full((2, 4, 4), 0.7))) == 0.0
    with pytest.raises(ValueError, match="S >= 2"):
        depth_smoothness_loss(torch.zeros(2, 4, 3))
