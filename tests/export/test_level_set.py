"""The level-set mesh (poro_nerfstudio.export.level_set) against an analytic field: a ball of radius R, whose rho = 0.5
surface is the sphere |x| = R exactly. The end-to-end run of the command is in test_after_training.py."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from poro_nerfstudio.export.level_set import extract_level_set, level_set_mesh, sample_grid

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
RADIUS = 0.6
SHARPNESS = 20.0  # logit slope per unit length: rho goes 0.12 -> 0.88 over +-0.1 around the sphere


def ball_logits(x: torch.Tensor, centre=(0.0, 0.0, 0.0), radius: float = RADIUS) -> torch.Tensor:
    return SHARPNESS * (radius - (x - torch.tensor(centre)).norm(dim=-1))


class BallField(nn.Module):
    """A PoroField stand-in: a ball's logits; the colour head shows the view direction, c = (1 - d) / 2."""

    def __init__(self, centre=(0.0, 0.0, 0.0), radius: float = RADIUS):
        super().__init__()
        self.register_buffer("aabb", AABB.clone())
        self.centre, self.radius = centre, radius

    def logits_and_features(self, x):
        return ball_logits(x, self.centre, self.radius), x

    def rho(self, x):
        return torch.sigmoid(self.logits_and_features(x)[0])

    def colour_logits(self, features, directions, camera_indices=None):
        colour = (1.0 - directions) / 2
        return torch.logit(colour.clamp(1e-6, 1 - 1e-6))


def test_grid_is_the_box_corners_and_the_field_at_them():
    # resolution 3 on [-1, 1]^3: coordinates {-1, 0, 1}; the centre vertex is the origin, rho = sigmoid(20 * 0.6).
    rho = sample_grid(BallField().rho, AABB, 3, chunk=5)  # chunk smaller than a slab: one slab per call
    assert rho.shape == (3, 3, 3)
    np.testing.assert_allclose(rho[1, 1, 1], 1 / (1 + math.exp(-12.0)), rtol=1e-6)
    corner = 1 / (1 + math.exp(-SHARPNESS * (RADIUS - math.sqrt(3))))
    np.testing.assert_allclose(rho[0, 0, 0], corner, rtol=1e-5)
    np.testing.assert_allclose(rho[2, 1, 0], 1 / (1 + math.exp(-SHARPNESS * (RADIUS - math.sqrt(2)))), rtol=1e-5)


@pytest.mark.parametrize("resolution", [33, 64])
def test_ball_mesh_lies_on_the_sphere_and_is_closed(resolution: int):
    mesh = extract_level_set(BallField().rho, AABB, resolution, level=0.5)
    voxel = 2.0 / (resolution - 1)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - RADIUS).max() < voxel, "every vertex within one voxel of the sphere"
    assert mesh.is_watertight
    # Outward winding: positive volume, near the ball's (the chords cut inside: a little less).
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * RADIUS**3, rel=0.03)
    radial = mesh.vertices / r[:, None]
    assert (np.einsum("ij,ij->i", mesh.vertex_normals, radial) > 0.95).all(), "normals point outwards"


def test_other_level_is_the_other_sphere():
    # rho = 0.9 <=> a = log 9 <=> |x| = R - log(9) / 20 = 0.490
    mesh = extract_level_set(BallField().rho, AABB, 64, level=0.9)
    expected = RADIUS - math.log(9.0) / SHARPNESS
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - expected).max() < 2.0 / 63


def test_object_cut_by_the_box_is_closed_on_the_box_face():
    # A ball centred on the x = 1 face: half of it is inside the box. Without the rho = 0 pad the mesh is open there.
    field = BallField(centre=(1.0, 0.0, 0.0))
    mesh = extract_level_set(field.rho, AABB, 48, level=0.5)
    assert mesh.is_watertight
    assert mesh.vertices[:, 0].max() == pytest.approx(1.0, abs=1e-6), "the cap lies on the box face"
    assert mesh.volume == pytest.approx(2 / 3 * math.pi * RADIUS**3, rel=0.05)


def test_vertex_colours_look_along_the_reversed_normal():
    mesh = level_set_mesh(SimpleNamespace(field=BallField()), resolution=33)
    colours = mesh.visual.vertex_colors[:, :3] / 255.0
    # d = -n, and the stub's colour is (1 - d) / 2 = (1 + n) / 2; uint8 rounding: 0.5 / 255.
    np.testing.assert_allclose(colours, (1.0 + mesh.vertex_normals) / 2, atol=0.5 / 255 + 1e-6)
    assert (mesh.visual.vertex_colors[:, 3] == 255).all()


@pytest.mark.parametrize("level", [0.0, 1.0, -0.2, 1.5, float("nan")])
def test_level_outside_the_unit_interval_is_refused(level):
    with pytest.raises(ValueError, match=r"level must be in \(0, 1\)"):
        extract_level_set(BallField().rho, AABB, 8, level=level)


def test_no_crossing_is_a_clear_error():
    empty = lambda x: torch.full(x.shape[:-1], 0.01)  # noqa: E731
    with pytest.raises(ValueError, match=r"no surface at rho = 0.5: rho on the 8\^3 grid is in \[0.01, 0.01\]"):
        extract_level_set(empty, AABB, 8, level=0.5)


def test_a_model_without_a_porosity_field_is_refused():
    with pytest.raises(TypeError, match="no porosity field"):
        level_set_mesh(SimpleNamespace(field=nn.Linear(3, 1)), resolution=8)
