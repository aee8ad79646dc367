"""The density activation against nerfstudio's own density path, and the model trained with it.

References: nerfstudio's ``RaySamples.get_weights`` (nerfacto's weights from densities) with its ``trunc_exp``, in
float64; :func:`poro_nerfstudio.fields.activation.reference_density_logit` (the formula, autograd's gradient).
"""

from __future__ import annotations

import math

import pytest
import torch

from nerfstudio.cameras.rays import Frustums, RaySamples
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.field_components.activations import trunc_exp

from poro_nerfstudio.fields.activation import TRUNC_EXP_LIMIT, density_logit, matched_density_scale, reference_density_logit
from poro_nerfstudio.fields.hash_field import PoroField
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig
from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY
from poro_nerfstudio.rendering.transmittance import tau_from_logits, weights_from_logits

DELTA0 = 0.0101
SCALE = 0.01  # nerfacto's average_init_density


def nerfacto_weights(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """nerfstudio's weights for densities ``sigma`` [rays, samples] over steps ``deltas`` (the same shape)."""
    rays, samples = sigma.shape
    starts = torch.cumsum(deltas, dim=-1) - deltas
    frustums = Frustums(
        origins=torch.zeros(rays, samples, 3, dtype=sigma.dtype),
        directions=torch.ones(rays, samples, 3, dtype=sigma.dtype) / math.sqrt(3),
        starts=starts[..., None],
        ends=(starts + deltas)[..., None],
        pixel_area=torch.ones(rays, samples, 1, dtype=sigma.dtype),
    )
    return RaySamples(frustums=frustums, deltas=deltas[..., None]).get_weights(sigma[..., None])[..., 0]


def ray_batch(seed: int, low: float, high: float, rays: int = 16, samples: int = 64):
    g = torch.Generator().manual_seed(seed)
    h = low + (high - low) * torch.rand(rays, samples, generator=g, dtype=torch.float64)
    deltas = DELTA0 * (0.2 + 3 * torch.rand(rays, samples, generator=g, dtype=torch.float64))  # non-uniform steps
    colours = torch.rand(rays, samples, generator=g, dtype=torch.float64)
    return h, deltas, colours


@pytest.mark.parametrize(
    "low, high", [(-12.0, 8.0), (-30.0, -15.5), (15.5, 20.0), (-25.0, 20.0)],
    ids=["inside-trunc", "below-trunc", "above-trunc", "all"],
)
def test_density_weights_and_gradients_equal_nerfactos_for_the_same_sigma(low, high):
    """Weights and d(loss)/dh equal nerfacto's (s trunc_exp(h) through RaySamples.get_weights), including where
    trunc_exp's gradient saturates (|h| > 15): the gradient test fails if the backward used exp's own gradient."""
    h, deltas, colours = ray_batch(0, low, high)
    h_ref = h.clone().requires_grad_(True)
    w_ref = nerfacto_weights(SCALE * trunc_exp(h_ref), deltas)
    (w_ref * colours).sum().backward()

    h_ours = h.clone().requires_grad_(True)
    w_ours, _ = weights_from_logits(density_logit(h_ours, DELTA0, SCALE), deltas, DELTA0)
    (w_ours * colours).sum().backward()

    torch.testing.assert_close(w_ours, w_ref, rtol=1e-10, atol=1e-14)
    scale = h_ref.grad.abs().max().clamp(min=1e-30)
    torch.testing.assert_close(h_ours.grad / scale, h_ref.grad / scale, rtol=1e-8, atol=1e-10)


def test_tau_is_sigma_times_delta_over_the_whole_float32_range():
    """(delta / delta0) softplus(a) = s e^h delta, in float32, from nearly empty to nearly opaque steps."""
    h = torch.linspace(-60.0, 60.0, 2001)
    deltas = torch.full_like(h, 2.5 * DELTA0)
    tau = tau_from_logits(density_logit(h, DELTA0, SCALE), deltas, DELTA0).double()
    expected = SCALE * torch.exp(h.double()) * deltas.double()
    torch.testing.assert_close(tau, expected, rtol=2e-5, atol=0.0)


def test_density_logit_matches_its_twin_and_truncates_its_gradient():
    """Inside |h| < 15 the gradient is exp's (the twin's autograd); outside it is the twin's times
    exp(clamp(h) - h), trunc_exp's saturation. (The twin's expm1 overflows past delta0 s e^h = 709: h < 15.7 here;
    the gradient beyond is compared with nerfstudio's above.)"""
    h = torch.linspace(-40.0, 15.7, 558, dtype=torch.float64)
    fast = h.clone().requires_grad_(True)
    slow = h.clone().requires_grad_(True)
    a = density_logit(fast, DELTA0, SCALE)
    a.sum().backward()
    b = reference_density_logit(slow, DELTA0, SCALE)
    b.sum().backward()
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    saturation = torch.exp(h.clamp(-TRUNC_EXP_LIMIT, TRUNC_EXP_LIMIT) - h)
    torch.testing.assert_close(fast.grad, slow.grad * saturation, rtol=1e-10, atol=0.0)
    assert (saturation[h.abs() > 15.05] != 1).all() and (h > 15.05).any()


def test_density_logit_stays_finite_at_the_extremes_and_for_half_inputs():
    h = torch.tensor([-1e4, -200.0, 0.0, 200.0, 1e4], dtype=torch.bfloat16).requires_grad_(True)
    a = density_logit(h, DELTA0, SCALE)
    assert a.dtype == torch.float32 and torch.isfinite(a).all()
    a.sum().backward()
    assert torch.isfinite(h.grad).all()
    # rho = sigmoid(a) is nerfacc's occupancy test value: 1 - exp(-sigma delta0).
    h0 = torch.tensor([-5.0, 0.0, 5.0, 9.0])
    rho = torch.sigmoid(density_logit(h0, DELTA0, SCALE))
    torch.testing.assert_close(rho, -torch.expm1(-SCALE * torch.exp(h0) * DELTA0), rtol=1e-5, atol=0.0)


def test_field_with_density_activation_gives_the_density_logit_of_its_head():
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    kwargs = dict(aabb=aabb, num_levels=4, log2_hashmap_size=10, max_res=64)
    porosity = PoroField(**kwargs, logit_bias=-3.0)
    density = PoroField(**kwargs, activation="density", delta0=DELTA0, average_init_density=SCALE)
    density.load_state_dict(porosity.state_dict())
    x = torch.rand(100, 3) * 2 - 1
    raw = porosity.logits(x) + 3.0  # the head's raw output h
    torch.testing.assert_close(density.logits(x), density_logit(raw, DELTA0, SCALE))
    with pytest.raises(ValueError, match="activation must be one of"):
        PoroField(**kwargs, activation="sigma")


def test_model_trains_with_the_density_activation():
    """A few optimiser steps on a fixed target: finite losses, the field's parameters move, renders are finite."""
    from tests.models.test_poro_nerfacto import camera_rays

    scene_box = SceneBox(aabb=torch.tensor([[-1.5] * 3, [1.5] * 3]))
    cfg = PoroNerfactoModelConfig(field_activation="density", num_levels=4, log2_hashmap_size=12, max_res=64)
    torch.manual_seed(0)
    model = cfg.setup(scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: True})
    assert model.field.activation == "density"
    rays = camera_rays(16)
    target = {"image": torch.full((rays.shape[0], 3), 0.3)}
    params = [p for group in model.get_param_groups().values() for p in group]
    before = [p.detach().clone() for p in params]
    optimiser = torch.optim.Adam(params, lr=1e-2)
    model.train()
    for _ in range(5):
        outputs = model.get_outputs(rays)
        loss = sum(model.get_loss_dict(outputs, target).values())
        assert torch.isfinite(loss)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert any(not torch.equal(p, q) for p, q in zip(params, before))
    model.eval()
    with torch.no_grad():
        assert torch.isfinite(model.get_outputs(rays)["rgb"]).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(field_activation="density", loss="mle"), "trains with --pipeline.model.loss mse only"),
        (dict(field_activation="sigma"), "field-activation must be 'porosity' or 'density'"),
        (dict(average_init_density=0.0), "average-init-density must be > 0"),
        (dict(density_init="ngp"), "density-init must be 'nerfacto' or 'porosity'"),
    ],
    ids=["density+mle", "unknown", "scale", "init"],
)
def test_bad_activation_settings_fail_when_the_config_is_built(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PoroNerfactoModelConfig(**kwargs)


@pytest.mark.parametrize("bias", [-12.0, -6.62, 0.0, 3.0])
def test_matched_scale_starts_density_where_porosity_starts(bias):
    """At ``h = 0`` the matched scale gives the porosity bias back as the logit, so ``tau`` at every step agrees; the
    scale is checked against softplus written in float64."""
    s = matched_density_scale(bias, DELTA0)
    expected = float(torch.nn.functional.softplus(torch.tensor(bias, dtype=torch.float64))) / DELTA0
    assert s == pytest.approx(expected, rel=1e-12)
    h0 = torch.zeros(4)
    torch.testing.assert_close(density_logit(h0, DELTA0, s), torch.full((4,), bias), rtol=0.0, atol=1e-5)
    deltas = torch.tensor([0.1, 1.0, 10.0, 100.0]) * DELTA0
    torch.testing.assert_close(
        tau_from_logits(density_logit(h0, DELTA0, s), deltas, DELTA0),
        tau_from_logits(torch.full((4,), bias), deltas, DELTA0), rtol=1e-5, atol=0.0,
    )  # fmt: skip


def test_model_density_init_porosity_uses_the_matched_scale():
    """``density_init="porosity"`` hands the field softplus(b) / delta0 (b: the porosity bias this model computes);
    "nerfacto" hands it ``average_init_density``. A fresh density field then renders the porosity field's logits where
    its head outputs 0."""
    scene_box = SceneBox(aabb=torch.tensor([[-1.5] * 3, [1.5] * 3]))
    small = dict(num_levels=4, log2_hashmap_size=12, max_res=64)
    meta = {SCENE_BOUNDED_KEY: True}
    porosity = PoroNerfactoModelConfig(**small).setup(scene_box=scene_box, num_train_data=4, metadata=meta)
    b = porosity.field.logit_bias
    for init, scale in (("nerfacto", 0.01), ("porosity", math.log1p(math.exp(b)) / porosity.delta0)):
        cfg = PoroNerfactoModelConfig(**small, field_activation="density", density_init=init)
        model = cfg.setup(scene_box=scene_box, num_train_data=4, metadata=meta)
        assert model.field.average_init_density == pytest.approx(scale, rel=1e-9), init
    last = model.field.mlp_base[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()  # h = 0 everywhere
    x = torch.rand(50, 3) * 3 - 1.5
    torch.testing.assert_close(model.field.logits(x), torch.full((50,), float(b)), rtol=0.0, atol=1e-4)
