"""InfNormContraction against its reference twin, nerfstudio's SceneContraction(order=inf): bit for bit."""

from __future__ import annotations

import math

import pytest
import torch

from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.utils.math import Gaussians

from poro_nerfstudio.fields.contraction import InfNormContraction


def points(dtype):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4998, 3, generator=gen, dtype=dtype) * torch.logspace(-2, 4, 4998, dtype=dtype)[:, None]
    edges = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.5, 0.5], [0.999, -0.999, 0.2], [1.0000001, 0.0, 0.0],
                          [0.0, 0.0, 0.0], [-3.0, 3.0, 3.0], [1e30, 1.0, -1.0]], dtype=dtype)  # fmt: skip
    return torch.cat([x, edges]).reshape(-1, 7, 3)  # batch dims: the contraction acts on the last axis


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_nerfstudio_bit_for_bit(dtype):
    x = points(dtype)
    ours, theirs = InfNormContraction()(x), SceneContraction(order=float("inf"))(x)
    assert ours.shape == x.shape and ours.dtype == dtype
    assert torch.equal(ours, theirs)
    assert (ours.abs() <= 2).all()  # the whole space lands in [-2, 2]^3
    inside = x.abs().amax(-1) < 1
    assert torch.equal(ours[inside], x[inside])  # the unit cube is left as it is


def test_nan_and_inf_propagate_as_in_nerfstudio():
    x = torch.tensor([[math.nan, 0.0, 0.0], [math.inf, 0.0, 0.0], [0.5, math.nan, 2.0]])
    ours, theirs = InfNormContraction()(x), SceneContraction(order=float("inf"))(x)
    assert torch.equal(ours.isnan(), theirs.isnan())
    assert torch.equal(ours.nan_to_num(7.0), theirs.nan_to_num(7.0))


def test_gaussians_take_nerfstudios_path():
    mean = torch.tensor([[0.2, 0.1, 0.0], [3.0, -1.0, 0.5]])
    cov = torch.eye(3).expand(2, 3, 3) * 0.01
    ours = InfNormContraction()(Gaussians(mean=mean, cov=cov.clone()))
    theirs = SceneContraction(order=float("inf"))(Gaussians(mean=mean, cov=cov.clone()))
    assert torch.equal(ours.mean, theirs.mean) and torch.equal(ours.cov, theirs.cov)


def test_gradients_match_nerfstudio():
    """The normals differentiate through the contraction: amax's gradient is linalg.norm(inf)'s (both route it to
    the largest |x_i|; no ties among random points)."""
    x = points(torch.float64).reshape(-1, 3)[:2000]
    grads = []
    for contraction in (InfNormContraction(), SceneContraction(order=float("inf"))):
        leaf = x.clone().requires_grad_(True)
        (contraction(leaf) * torch.arange(3, dtype=torch.float64)).sum().backward()
        grads.append(leaf.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-12, atol=1e-300)
