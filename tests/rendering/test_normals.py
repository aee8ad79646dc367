"""Tests for poro_nerfstudio.rendering.normals and the model's after-training outputs ("normals", "depth_with_background",
RGBA), in the tiers of STYLE.md: worked examples, float64 references (a loop over rays, the hash field's exact
gradient against finite differences), and the model's normals on an analytic ball against the ball's own normals.
"""

from __future__ import annotations

import math

import pytest
import torch
from tests.models.test_poro_nerfacto import BOX, DELTA0, BallField, camera_rays, make_model, render

from poro_nerfstudio.rendering.compositing import composite_rgb, expected_depth_with_background, rgba_from_composite
from poro_nerfstudio.fields.hash_field import PoroField
from poro_nerfstudio.rendering.normals import central_difference_gradients, surface_normals

# ----------------------------------------------------------------------------------------------------------------
# tier 1: worked examples


def test_worked_example_normals():
    # Ray 0 ends at depth 2 along x from the origin, where the gradient is (0, 0, -2): N = (0, 0, 1), output
    # (0.5, 0.5, 1). Ray 1 has accumulation 1e-4 (below 1e-3): N = 0, output grey.
    seen = []

    def gradients(points):
        seen.append(points)
        return torch.tensor([[0.0, 0.0, -2.0]]).expand(points.shape[0], 3)

    rays_o, rays_d = torch.zeros(2, 3), torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    out = surface_normals(gradients, rays_o, rays_d, torch.tensor([[2.0], [3.0]]), torch.tensor([[0.9], [1e-4]]))
    torch.testing.assert_close(out, torch.tensor([[0.5, 0.5, 1.0], [0.5, 0.5, 0.5]]))
    torch.testing.assert_close(torch.cat(seen), torch.tensor([[2.0, 0.0, 0.0]]))  # only ray 0, at o + d * depth


def test_worked_example_central_differences():
    # a(x) = 1 - |x|: gradient -x / |x| = (-0.6, 0, -0.8) at (0.3, 0, 0.4); O(h^2) curvature error < 1e-4 at h = 0.01.
    x = torch.tensor([[0.3, 0.0, 0.4]], dtype=torch.float64)
    g = central_difference_gradients(lambda p: 1.0 - p.norm(dim=-1), x, step=0.01)
    torch.testing.assert_close(g, torch.tensor([[-0.6, 0.0, -0.8]], dtype=torch.float64), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="step must be > 0"):
        central_difference_gradients(lambda p: p[:, 0], x, step=0.0)


def test_worked_example_depth_with_background_and_rgba():
    # ray 0: w = [0.5, 0.25], t = [1, 2], far 4 -> 0.5 + 0.5 + 0.25 * 4 = 2; ray 1: empty -> its far bound, 7.
    weights, t_mids, ray_indices = torch.tensor([0.5, 0.25]), torch.tensor([1.0, 2.0]), torch.tensor([0, 0])
    depth = expected_depth_with_background(weights, t_mids, torch.tensor([[4.0], [7.0]]), ray_indices, 2)
    torch.testing.assert_close(depth, torch.tensor([[2.0], [7.0]]))
    # C = [1, 0.5, 0.5] over white at acc 0.5: straight colour [1, 0, 0], alpha 0.5.
    rgba = rgba_from_composite(torch.tensor([1.0, 0.5, 0.5]), torch.tensor([0.5]), torch.ones(3))
    torch.testing.assert_close(rgba, torch.tensor([1.0, 0.0, 0.0, 0.5]))


# ----------------------------------------------------------------------------------------------------------------
# tier 2: float64 references


def test_exact_gradient_of_the_hash_field_matches_finite_differences_in_float64():
    # A small random field in float64. Within one cell of every level the encoding is a trilinear polynomial, so
    # central differences with h = 1e-7 are exact to O(h^2 * curvature) + O(eps / h) ~ 1e-9 relative; a probe
    # pair that straddles a cell face (chance ~ 2 h res per axis and level: 1e-5 here) would differ by O(1).
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.5] * 3, [1.5] * 3])
    field = PoroField(aabb=aabb, num_levels=4, log2_hashmap_size=10, min_res=4, max_res=32, hidden_dim=16).double()
    with torch.no_grad():
        field.encoding.table.uniform_(-1.0, 1.0)  # a rough field: gradients of order 1-100, not ~0
    positions = (torch.rand(200, 3, dtype=torch.float64) * 2 - 1) * 1.4
    exact = field.logit_gradients(positions)
    numeric = central_difference_gradients(field.logits, positions, step=1e-7)
    scale = exact.abs().max()
    assert scale > 0.1, "the test field must have a gradient to compare"
    torch.testing.assert_close(numeric, exact, rtol=1e-5, atol=1e-6 * float(scale))
    assert field.encoding.table.grad is None, "no gradient may be left on the table"


# ----------------------------------------------------------------------------------------------------------------
# the model's outputs on an analytic ball: its normals, depth and alpha are known


def _angles_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


@pytest.mark.parametrize("normals_step", [4.0, 0.0], ids=["central-differences", "exact"])
def test_model_normals_on_a_ball_point_out_of_it(normals_step: float):
    ball = BallField(sharpness=200.0)
    model = make_model(ball, skip_empty_space=False, normals_step=normals_step)
    if normals_step == 0.0:  # BallField has no hash grid: give it the exact gradient by autograd
        def exact(x):
            with torch.enable_grad():
                x = x.detach().requires_grad_(True)
                return torch.autograd.grad(ball.logits(x).sum(), x)[0]

        ball.logit_gradients = exact
    rays = camera_rays(40)
    out = render(model, rays, training=False)
    assert out["normals"].min() >= 0.0 and out["normals"].max() <= 1.0, "ns-export asserts normals in [0, 1]"
    hit = out["accumulation"][:, 0] > 0.99
    assert 30 < int(hit.sum()) < 40 * 40 - 30, "some rays hit the ball and some miss it"
    points = rays.origins + rays.directions * out["depth"]
    truth = points - ball.centre  # the ball's outward normal at the expected termination point
    angles = _angles_deg(out["normals"] * 2 - 1, truth)[hit]
    # The gradient of k (r0 - |x - c|) is radial everywhere, so at the expected termination point the normal is the
    # ball's there, up to O(h^2) of central differences; inward normals (a sign slip) would be 180 degrees.
    assert float(angles.max()) < 3.0, angles.max()


def test_normals_and_depth_with_background_are_never_computed_in_training(monkeypatch):
    import poro_nerfstudio.rendering.normals as normals_module
    from poro_nerfstudio.rendering import compositing

    def must_not_run(*args, **kwargs):
        raise AssertionError("an after-training output was computed in training")

    ball = BallField()
    model = make_model(ball, skip_empty_space=False)
    ball.logit_gradients = must_not_run
    for module, name in ((normals_module, "central_difference_gradients"), (normals_module, "surface_normals"),
                         (compositing, "expected_depth_with_background")):  # fmt: skip
        monkeypatch.setattr(module, name, must_not_run)
    out = render(model, camera_rays(8), training=True)
    assert "normals" not in out and "depth_with_background" not in out
    with pytest.raises(AssertionError, match="after-training output"):  # the patches are the ones eval would call
        render(model, camera_rays(8), training=False)
    off = make_model(BallField(), skip_empty_space=False, eval_normals=False)
    assert "normals" not in render(off, camera_rays(8), training=False)


def test_depth_with_background_ends_escaping_rays_at_the_box_exit():
    ball = BallField()
    model = make_model(ball, skip_empty_space=False)
    rays = camera_rays(16)
    out = render(model, rays, training=False)
    miss = out["accumulation"][:, 0] < 1e-3
    hit = out["accumulation"][:, 0] > 0.999
    assert miss.any() and hit.any()
    # A miss reaches the far side of the Blender box: the exit of the slab test, found here independently.
    o, d = rays.origins[miss].double(), rays.directions[miss].double()
    exits = torch.maximum((BOX - o) / d, (-BOX - o) / d).min(dim=-1).values  # slab test: the nearest far face
    torch.testing.assert_close(out["depth_with_background"][miss, 0].double(), exits, rtol=0, atol=5 * DELTA0)
    # An opaque ray's is its expected depth (to float32 rounding of the accumulation, 1e-3 of a ~4 unit depth).
    torch.testing.assert_close(out["depth_with_background"][hit], out["depth"][hit], rtol=0, atol=5e-3)


def test_rgba_image_has_the_accumulation_as_alpha_and_undoes_the_white_background():
    ball = BallField()
    model = make_model(ball, skip_empty_space=False)
    model.eval()
    out = render(model, camera_rays(16), training=False)
    rgba = model.get_rgba_image(out)
    torch.testing.assert_close(rgba[:, 3:], out["accumulation"])
    # Re-composited over white, the straight colour gives back the rendered one where alpha is not ~0.
    again = rgba[:, :3] * rgba[:, 3:] + (1 - rgba[:, 3:])
    seen = rgba[:, 3] > 0.05
    torch.testing.assert_close(again[seen], out["rgb"][seen], rtol=0, atol=1e-5)


def test_rgba_from_composite_inverts_composite_rgb_in_float64():
    torch.manual_seed(1)
    num_rays, total = 6, 30
    ray_indices = torch.sort(torch.randint(0, num_rays, (total,)))[0]
    weights = torch.rand(total, dtype=torch.float64) * 0.15
    colours = torch.rand(total, 3, dtype=torch.float64)
    background = torch.tensor([0.2, 0.7, 1.0], dtype=torch.float64)
    rgb = composite_rgb(weights, colours, background, ray_indices=ray_indices, num_rays=num_rays, training=True)
    acc = torch.zeros(num_rays, 1, dtype=torch.float64).index_add(0, ray_indices, weights[:, None])
    straight = torch.zeros(num_rays, 3, dtype=torch.float64).index_add(0, ray_indices, weights[:, None] * colours)
    rgba = rgba_from_composite(rgb, acc, background)
    has = acc[:, 0] > 0
    torch.testing.assert_close(rgba[has, :3], (straight[has] / acc[has]).clamp(0, 1), rtol=0, atol=1e-12)
    assert math.isclose(float(rgba[:, 3].sum()), float(acc.sum()))
