"""Tests for poro_nerfstudio.rendering.compositing (accumulation, colour over a background, expected depth), in the tiers
of STYLE.md, mostly against nerfstudio's renderers and nerfacc; composites as properties of the weights (packed ==
batched, split samples) are tested in test_transmittance.py.
"""

from __future__ import annotations

import math

import nerfacc
import pytest
import torch
from nerfstudio.model_components import renderers as ns_renderers
from tests.rendering.ray_batches import EXACT64, F64, ray_samples

from poro_nerfstudio.rendering.compositing import (
    accumulate_along_rays,
    blend_background,
    blend_background_for_loss_computation,
    composite_rgb,
    expected_depth,
    get_background_color,
    last_sample_per_ray,
)
from poro_nerfstudio.rendering.transmittance import weights_from_logits

# ----------------------------------------------------------------------------------------------------------------
# tier 1: worked examples


def test_worked_example_composites():
    weights, t_mids = torch.tensor([0.5, 0.25]), torch.tensor([1.0, 2.0])
    rgb = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    # 0.5 * red + 0.25 * green + (1 - 0.75) * white = [0.75, 0.5, 0.25].
    torch.testing.assert_close(composite_rgb(weights, rgb, "white"), torch.tensor([0.75, 0.5, 0.25]))
    torch.testing.assert_close(composite_rgb(weights, rgb, "black"), torch.tensor([0.5, 0.25, 0.0]))
    # expected depth: (0.5 * 1 + 0.25 * 2) / 0.75 = 1.3333.
    torch.testing.assert_close(expected_depth(weights, t_mids), torch.tensor([4.0 / 3.0]))
    # RGBA [1, 0, 0, 0.5] over white: [1, 0.5, 0.5].
    torch.testing.assert_close(blend_background(torch.tensor([1.0, 0.0, 0.0, 0.5]), "white"), torch.tensor([1.0, 0.5, 0.5]))


def test_packed_and_empty_ray_depths():
    # ray 0: w = [0.25, 0.5]; ray 1: empty; ray 2: w = [0.1].
    weights = torch.tensor([0.25, 0.5, 0.1])
    t_mids = torch.tensor([1.0, 2.0, 5.0])
    ray_indices = torch.tensor([0, 0, 2])
    # expected depth: ray 0 (0.25 + 1) / 0.75 = 5/3; ray 1: 0 / eps clipped to min t = 1; ray 2: 0.5 / 0.1 = 5.
    torch.testing.assert_close(expected_depth(weights, t_mids, ray_indices, 3), torch.tensor([[5.0 / 3.0], [1.0], [5.0]]))
    torch.testing.assert_close(expected_depth(weights, t_mids, ray_indices, 3, near=0.0, far=4.0), torch.tensor([[5.0 / 3.0], [0.0], [4.0]]))


# ----------------------------------------------------------------------------------------------------------------
# tier 2: nerfstudio semantics of composites and backgrounds


def _ns_renderer(background, training):
    renderer = ns_renderers.RGBRenderer(background_color=background)
    renderer.train(training)
    return renderer


@pytest.mark.parametrize("background", ["white", "black", "random", "last_sample", "tensor"])
@pytest.mark.parametrize("training", [True, False])
def test_composite_rgb_matches_nerfstudio_rgb_renderer(background, training):
    """composite_rgb == RGBRenderer.forward (train: no clamp, no nan_to_num; eval: both), batched and packed.

    Tolerance: float32, atol 1e-6 (the same sums; nerfacc's index_add vs our index_add, ours in float32 too).
    """
    g = torch.Generator().manual_seed(13)
    weights, _ = weights_from_logits(torch.randn(16, 24, generator=g) * 3)
    rgb = torch.rand(16, 24, 3, generator=g) * 1.4 - 0.2  # outside [0, 1], so the eval clamp shows
    rgb[0, 0, 0] = math.nan
    bg = torch.tensor([0.1, 0.6, 0.9]) if background == "tensor" else background
    expected = _ns_renderer(bg, training)(rgb=rgb, weights=weights[..., None])
    ours = composite_rgb(weights, rgb, bg, training=training)
    torch.testing.assert_close(ours, expected, rtol=0, atol=1e-6, equal_nan=True)
    if background == "last_sample":
        with pytest.raises(ValueError, match="last_sample"):
            composite_rgb(weights.reshape(-1), rgb.reshape(-1, 3), bg, torch.arange(16).repeat_interleave(24), 16)
        return
    ray_indices = torch.arange(16).repeat_interleave(24)
    expected_packed = _ns_renderer(bg, training)(
        rgb=rgb.reshape(-1, 3), weights=weights.reshape(-1, 1), ray_indices=ray_indices, num_rays=16
    )
    ours_packed = composite_rgb(weights.reshape(-1), rgb.reshape(-1, 3), bg, ray_indices, 16, training=training)
    torch.testing.assert_close(ours_packed, expected_packed, rtol=0, atol=1e-6, equal_nan=True)


@pytest.mark.parametrize("background", ["white", "black", "random", "last_sample", "tensor"])
def test_blend_background_matches_nerfstudio(background):
    g = torch.Generator().manual_seed(14)
    image = torch.rand(5, 7, 4, generator=g)
    bg = torch.tensor([0.1, 0.6, 0.9]) if background == "tensor" else background
    renderer = _ns_renderer(bg, True)
    torch.testing.assert_close(blend_background(image, bg), renderer.blend_background(image), rtol=0, atol=0)
    assert blend_background(image[..., :3], bg) is image[..., :3] or torch.equal(blend_background(image[..., :3], bg), image[..., :3])


@pytest.mark.parametrize("background", ["white", "black", "random", "last_sample", "tensor"])
@pytest.mark.parametrize("channels", [3, 4])
def test_blend_for_loss_matches_nerfstudio_in_training(background, channels):
    """Training: bit-identical to nerfstudio, random draws included (same seed, same rand_like call)."""
    g = torch.Generator().manual_seed(15)
    pred, acc = torch.rand(32, 3, generator=g), torch.rand(32, 1, generator=g)
    gt = torch.rand(32, channels, generator=g)
    bg = torch.tensor([0.1, 0.6, 0.9]) if background == "tensor" else background
    torch.manual_seed(99)
    expected = _ns_renderer(bg, True).blend_background_for_loss_computation(pred, acc, gt)
    torch.manual_seed(99)
    ours = blend_background_for_loss_computation(pred, acc, gt, bg, training=True)
    for o, e in zip(ours, expected):
        torch.testing.assert_close(o, e, rtol=0, atol=0)


def test_blend_for_loss_random_in_eval_is_black():
    """The one deliberate difference: "random" outside training blends on black (deterministic eval loss)."""
    pred, acc, gt = torch.rand(8, 3), torch.rand(8, 1), torch.rand(8, 4)
    pred_out, gt_out = blend_background_for_loss_computation(pred, acc, gt, "random", training=False)
    assert torch.equal(pred_out, pred)
    torch.testing.assert_close(gt_out, gt[:, :3] * gt[:, 3:], rtol=0, atol=0)
    again = blend_background_for_loss_computation(pred, acc, gt, "random", training=False)
    assert torch.equal(again[1], gt_out)


def test_get_background_color_and_viewer_override():
    expected = ns_renderers.RGBRenderer.get_background_color("white", shape=(4, 3), device=torch.device("cpu"))
    assert torch.equal(get_background_color("white", (4, 3), "cpu"), expected)
    assert get_background_color("black", (2, 3), "cpu", F64).dtype == F64
    per_ray = torch.rand(4, 3)
    assert torch.equal(get_background_color(per_ray, (4, 3), "cpu"), per_ray)
    for bad, error in [("random", ValueError), ("last_sample", ValueError), ("purple", ValueError), (3, TypeError)]:
        with pytest.raises(error):
            get_background_color(bad, (4, 3), "cpu")
    with pytest.raises(ValueError, match="broadcast"):
        get_background_color(torch.rand(5, 3), (4, 3), "cpu")
    # nerfstudio's viewer override replaces the background, as in RGBRenderer.
    blue = torch.tensor([0.0, 0.0, 1.0])
    weights, rgb = torch.tensor([[0.5]]), torch.zeros(1, 1, 3)
    with ns_renderers.background_color_override_context(blue):
        assert composite_rgb(weights, rgb, "white").tolist() == [[0.0, 0.0, 0.5]]
        expected = _ns_renderer("white", False)(rgb=rgb, weights=weights[..., None])
    assert composite_rgb(weights, rgb, "white").tolist() == [[0.5, 0.5, 0.5]]
    assert expected.tolist() == [[0.0, 0.0, 0.5]]


@pytest.mark.parametrize("packed", [False, True])
def test_depths_and_accumulation_match_nerfstudio_and_nerfacc(packed):
    g = torch.Generator().manual_seed(16)
    weights, _ = weights_from_logits(torch.randn(16, 24, generator=g, dtype=F64) * 3)
    deltas = torch.rand(16, 24, generator=g, dtype=F64) + 0.1
    samples = ray_samples(deltas)
    t_mids = ((samples.frustums.starts + samples.frustums.ends) / 2)[..., 0]
    values = torch.rand(16, 24, 5, generator=g, dtype=F64)
    if not packed:
        expected = ns_renderers.DepthRenderer("expected")(weights[..., None], samples)
        torch.testing.assert_close(expected_depth(weights, t_mids), expected, **EXACT64)
        torch.testing.assert_close(accumulate_along_rays(weights, values), nerfacc.accumulate_along_rays(weights, values), **EXACT64)
        return
    ray_indices = torch.arange(16).repeat_interleave(24)
    flat = samples.flatten()
    expected = ns_renderers.DepthRenderer("expected")(weights.reshape(-1, 1), flat, ray_indices=ray_indices, num_rays=16)
    torch.testing.assert_close(expected_depth(weights.reshape(-1), t_mids.reshape(-1), ray_indices, 16), expected, **EXACT64)
    torch.testing.assert_close(
        accumulate_along_rays(weights.reshape(-1), values.reshape(-1, 5), ray_indices, 16),
        nerfacc.accumulate_along_rays(weights.reshape(-1), values.reshape(-1, 5), ray_indices, 16),
        **EXACT64,
    )


# ----------------------------------------------------------------------------------------------------------------
# "last_sample" background in the packed layout


@pytest.mark.parametrize("training", [True, False])
def test_last_sample_background_packed_matches_nerfstudio_batched(training):
    """composite over last_sample_per_ray == nerfstudio's RGBRenderer("last_sample") on the same rays, batched."""
    g = torch.Generator().manual_seed(21)
    weights, _ = weights_from_logits(torch.randn(16, 24, generator=g) * 3)
    rgb = torch.rand(16, 24, 3, generator=g)
    expected = _ns_renderer("last_sample", training)(rgb=rgb, weights=weights[..., None])
    ray_indices = torch.arange(16).repeat_interleave(24)
    background = last_sample_per_ray(rgb.reshape(-1, 3), ray_indices, 16, torch.zeros(16, 3))
    ours = composite_rgb(weights.reshape(-1), rgb.reshape(-1, 3), background, ray_indices, 16, training=training)
    torch.testing.assert_close(ours, expected, rtol=0, atol=1e-6)


def test_last_sample_per_ray_matches_a_loop_with_empty_rays():
    g = torch.Generator().manual_seed(22)
    counts = torch.tensor([3, 0, 1, 0, 5, 2])
    ray_indices = torch.arange(6).repeat_interleave(counts)
    values = torch.rand(int(counts.sum()), 3, generator=g, requires_grad=True)
    empty = torch.full((6, 3), -1.0)
    out = last_sample_per_ray(values, ray_indices, 6, empty)
    for r in range(6):
        mine = (ray_indices == r).nonzero()[:, 0]
        expected = values[mine[-1]] if len(mine) else empty[r]
        assert torch.equal(out[r], expected), r
    out.sum().backward()  # the gradient reaches exactly the last sample of each non-empty ray
    last = torch.tensor([2, 3, 8, 10])
    expected_grad = torch.zeros_like(values)
    expected_grad[last] = 1.0
    assert torch.equal(values.grad, expected_grad)
    none = last_sample_per_ray(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 4, torch.ones(3))
    assert torch.equal(none, torch.ones(4, 3))
