"""Tests for poro_nerfstudio.rendering.scan (segmented exclusive scans of packed samples), in the tiers of STYLE.md; the
scan's worked example, gradcheck and argument errors are tested with the weights in test_transmittance.py.
"""

from __future__ import annotations

import math

import pytest
import torch
from tests.rendering.ray_batches import random_packed

from poro_nerfstudio.rendering.scan import exclusive_cumsum_packed, reference_exclusive_cumsum_packed


# ----------------------------------------------------------------------------------------------------------------
# tier 2/3: packed scans, long batches, ray-length skew


def test_segmented_scan_matches_loop_reference_under_skew():
    """Ray lengths 0..16384 in one batch (several pieces per ray, two levels of pieces) against the per-ray loop.

    Tolerance atol 2e-12: the same sums of up to 16384 terms of size <= ~10, in a different order (pieces, then
    piece totals): rounding up to 16384 * 1.1e-16 = 1.8e-12 in the worst case; rtol 1e-12 as EXACT64.
    """
    counts = [0, 3, 16384, 1, 0, 700, 2, 5000, 0]
    values, ray_indices = random_packed(counts, 7)
    values = values.abs().requires_grad_()
    out = exclusive_cumsum_packed(values, ray_indices, len(counts))
    reference = reference_exclusive_cumsum_packed(values.detach(), ray_indices, len(counts))
    torch.testing.assert_close(out, reference, rtol=1e-12, atol=2e-12)
    cotangent = torch.randn_like(values)
    (grad,) = torch.autograd.grad(out, values, cotangent)
    expected = torch.zeros_like(values)
    for ray in range(len(counts)):
        c = cotangent[ray_indices == ray]
        expected[ray_indices == ray] = torch.cat([c.flip(0).cumsum(0).flip(0)[1:], c.new_zeros(1)])[: c.numel()]
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=2e-12)


def test_global_float32_scan_cancels_and_segmented_does_not():
    """The measurement behind the segmented scan: 1e6 packed samples, tau ~ U(0, 2) (sum ~ 1e6).

    A global float32 cumsum minus per-ray offsets keeps only eps32 * prefix = 6e-8 * 1e6 = 0.06 of absolute
    precision: measured max error ~5e-2 on per-ray sums of ~250. The segmented scan stays at float32 rounding of
    the per-ray sum (relative 1e-7; asserted < 1e-6). Reference: the float64 global scan (error 1e-16 * 1e6 = 1e-10).
    """
    g = torch.Generator().manual_seed(8)
    num_rays = 4096
    counts = torch.randint(1, 488, (num_rays,), generator=g)
    ray_indices = torch.repeat_interleave(torch.arange(num_rays), counts)
    values = torch.rand(ray_indices.numel(), generator=g) * 2
    assert ray_indices.numel() > 990_000
    truth = exclusive_cumsum_packed(values.double(), ray_indices, num_rays, method="float64")
    scale = truth.abs() + 1.0
    global32 = exclusive_cumsum_packed(values, ray_indices, num_rays, method="float32_global")
    segmented = exclusive_cumsum_packed(values, ray_indices, num_rays)
    assert ((global32.double() - truth).abs() / scale).max() > 1e-4
    assert ((segmented.double() - truth).abs() / scale).max() < 1e-6


def test_segmented_scan_independent_of_neighbouring_rays():
    """A ray's scan is the same bit for bit whatever precedes it: here 1e6 samples of tau = 1e30, or inf."""
    values, ray_indices = random_packed([5, 7], 9, dtype=torch.float32)
    values = values.abs()
    alone = exclusive_cumsum_packed(values, ray_indices, 2)
    for huge in (1e30, math.inf):
        prefix = torch.full((1_000_000,), huge)
        combined = exclusive_cumsum_packed(torch.cat([prefix, values]), torch.cat([torch.zeros(1_000_000, dtype=torch.long), ray_indices + 1]), 3)
        assert torch.equal(combined[1_000_000:], alone)
    # The float64 global scan does depend on them: inf - inf = nan for every later ray.
    combined = exclusive_cumsum_packed(torch.cat([torch.full((3,), math.inf), values]), torch.cat([torch.zeros(3, dtype=torch.long), ray_indices + 1]), 3, method="float64")
    assert torch.isnan(combined[3:]).any()


def _same_layout(a, b):
    assert (a.width, a.num_pieces, a.shift) == (b.width, b.num_pieces, b.shift)
    assert torch.equal(a.write, b.write) and torch.equal(a.first_piece, b.first_piece)
    assert (a.child is None) == (b.child is None)


@pytest.mark.parametrize("counts", [[3, 0, 5, 1], [0, 1, 300, 2, 0, 7, 0, 4], [0, 0, 9], [40] * 8 + [2000]])
def test_a_layout_built_from_read_stats_is_the_checked_one(counts):
    """layout_from_counts (what the sample selection uses, with layout_stats read among its own numbers) must build
    the layout packed_layout builds and checks, skewed rays (pieces, a child layout) included."""
    from poro_nerfstudio.rendering.scan import layout_from_counts, layout_stats, packed_layout

    _, ray_indices = random_packed(counts, 0)
    counts_t = torch.tensor(counts)
    for max_total in (ray_indices.numel(), 4 * ray_indices.numel() + 3):  # the caller's bound may be loose
        values = layout_stats(counts_t, max_total).tolist()
        _same_layout(layout_from_counts(ray_indices, len(counts), counts_t, values, max_total),
                     packed_layout(ray_indices, len(counts)))


def test_a_skewed_layout_costs_one_host_sync():
    """The pieces' count of a skewed layout comes back with the sort and range checks (it used to be a second read,
    ``int(pieces.sum())``)."""
    from benchmarks.host_syncs import HostSyncCounter
    from poro_nerfstudio.rendering.scan import packed_layout

    _, ray_indices = random_packed([40] * 8 + [2000], 0)
    with HostSyncCounter() as syncs:
        layout = packed_layout(ray_indices, 9)
    assert layout.child is not None, "the case must be skewed"
    assert syncs.count == 1, syncs.sites


@pytest.mark.parametrize("seed", range(3))
def test_indices_where_is_nonzero_without_a_sync(seed):
    from benchmarks.host_syncs import HostSyncCounter
    from poro_nerfstudio.rendering.scan import indices_where

    g = torch.Generator().manual_seed(seed)
    for n, p in ((0, 0.5), (1, 1.0), (1000, 0.0), (1000, 0.3), (1000, 1.0)):
        mask = torch.rand(n, generator=g) < p
        count = int(mask.sum())
        with HostSyncCounter() as syncs:
            got = indices_where(mask, count)
        assert syncs.count == 0, syncs.sites
        assert torch.equal(got, torch.nonzero(mask)[:, 0])
