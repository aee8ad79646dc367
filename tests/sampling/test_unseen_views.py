"""Tier 1, the unseen-view sampler: its poses are nerfstudio's slerp, its rays nerfstudio's perspective rays.

References: ``nerfstudio.cameras.camera_utils.get_interpolated_poses`` (quaternion slerp) and
``nerfstudio.cameras.cameras.Cameras.generate_rays``, in float64; a slow loop for the nearest cameras.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerfstudio.cameras import camera_utils
from nerfstudio.cameras.cameras import Cameras

from poro_nerfstudio.sampling.unseen_views import (
    UnseenViewSampler, interpolate_poses, nearest_cameras, perspective_rays, rotation_exp, rotation_log,
)  # fmt: skip


def random_rotations(n: int, max_angle: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=g, dtype=torch.float64) * max_angle
    return rotation_exp(axis * angle)


def look_at_poses(n: int, seed: int) -> torch.Tensor:
    """``n`` camera-to-world poses on a sphere cap of radius 3 looking at the origin (OpenGL: the camera looks down -z)."""
    g = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    phi = 0.3 + torch.rand(n, generator=g, dtype=torch.float64) * 0.6
    centre = 3 * torch.stack([phi.sin() * theta.cos(), phi.sin() * theta.sin(), phi.cos()], dim=-1)
    back = centre / centre.norm(dim=-1, keepdim=True)
    right = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(back), back)
    right = right / right.norm(dim=-1, keepdim=True)
    up = torch.linalg.cross(back, right)
    return torch.cat([torch.stack([right, up, back], dim=-1), centre[..., None]], dim=-1)


def test_rotation_exp_and_log_are_inverse_and_give_rotations():
    r = random_rotations(64, 3.0, seed=0)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(r), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(64, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rotation_exp(rotation_log(r)), r, atol=1e-9)
    tiny = random_rotations(8, 1e-7, seed=1)  # the series branches
    assert torch.allclose(rotation_exp(rotation_log(tiny)), tiny, atol=1e-14)


@pytest.mark.parametrize("u", [0.0, 0.3, 0.5, 0.9, 1.0])
def test_interpolated_poses_are_nerfstudios_slerp(u: float):
    poses = look_at_poses(6, seed=2)
    a, b = poses[:3], poses[3:]
    ours = interpolate_poses(a, b, torch.full((3,), u, dtype=torch.float64))
    for i in range(3):
        path = camera_utils.get_interpolated_poses(a[i].numpy(), b[i].numpy(), steps=11)  # u = 0, 0.1, ..., 1
        expected = torch.from_numpy(np.asarray(path[round(u * 10)]))
        assert torch.allclose(ours[i], expected, atol=1e-9), (u, i)


def test_poses_past_the_ends_continue_the_same_geodesic():
    poses = look_at_poses(2, seed=3)
    a, b = poses[:1], poses[1:]
    at = lambda u: interpolate_poses(a, b, torch.tensor([u], dtype=torch.float64))[0]  # noqa: E731
    # R(-0.5) R(0)^T = R(0) R(0.5)^T: equal steps along the same rotation; the centre on the line through both
    assert torch.allclose(at(-0.5)[:, :3] @ at(0.0)[:, :3].T, at(0.0)[:, :3] @ at(0.5)[:, :3].T, atol=1e-12)
    assert torch.allclose(at(1.5)[:, 3], a[0, :, 3] + 1.5 * (b[0, :, 3] - a[0, :, 3]), atol=1e-12)


def test_perspective_rays_are_nerfstudios():
    poses = look_at_poses(3, seed=4)
    intr = torch.tensor([[300.0, 310.0, 99.5, 76.0], [250.0, 250.0, 100.0, 75.0], [400.0, 390.0, 120.0, 60.0]],
                        dtype=torch.float64)
    pixels = torch.tensor([[0.5, 0.5], [17.5, 3.5], [199.5, 149.5]], dtype=torch.float64).expand(3, 3, 2)
    origins, directions = perspective_rays(poses, intr, pixels)
    cams = Cameras(camera_to_worlds=poses, fx=intr[:, :1], fy=intr[:, 1:2], cx=intr[:, 2:3], cy=intr[:, 3:4],
                   width=200, height=150)
    coords = pixels.flip(-1)  # nerfstudio's coords are (y, x)
    ref = cams.generate_rays(camera_indices=torch.arange(3)[:, None, None].expand(3, 3, 1), coords=coords)
    assert torch.allclose(directions, ref.directions.to(torch.float64), atol=1e-6)
    assert torch.allclose(origins, ref.origins.to(torch.float64), atol=1e-6)


def test_nearest_cameras_are_those_of_a_slow_loop():
    centres = torch.randn(9, 3, generator=torch.Generator().manual_seed(5))
    got = nearest_cameras(centres, 3)
    for i in range(9):
        dist = sorted((float((centres[i] - centres[j]).norm()), j) for j in range(9) if j != i)
        assert set(got[i].tolist()) == {j for _, j in dist[:3]}
    assert nearest_cameras(centres[:3], 4).shape == (3, 2)
    with pytest.raises(ValueError, match="at least 2 training cameras"):
        nearest_cameras(centres[:1], 4)


def test_drawn_patches_are_squares_of_neighbouring_pixels_from_poses_between_the_cameras():
    poses = look_at_poses(8, seed=6).float()
    intr = torch.tensor([[200.0, 200.0, 100.0, 75.0]]).expand(8, 4)
    sizes = torch.tensor([[200.0, 150.0]]).expand(8, 2)
    sampler = UnseenViewSampler(poses, intr, sizes, neighbours=3, extrapolation=0.0)
    origins, directions, cams = sampler.draw(5, 4, generator=torch.Generator().manual_seed(7))
    assert origins.shape == directions.shape == (80, 3) and cams.shape == (80,)
    assert torch.allclose(directions.norm(dim=-1), torch.ones(80), atol=1e-6)
    o = origins.reshape(5, 16, 3)
    assert torch.equal(o, o[:, :1].expand_as(o))  # one pose per patch
    c = cams.reshape(5, 16)
    assert torch.equal(c, c[:, :1].expand_as(c)) and 0 <= int(c.min()) and int(c.max()) < 8
    # u in [0, 1]: each pose's centre lies on the segment from camera a to one of a's neighbours
    for p in range(5):
        a = int(c[p, 0])
        centre_a = poses[a, :, 3]
        on_segment = []
        for b in sampler.neighbours[a].tolist():
            d = poses[b, :, 3] - centre_a
            u = float((o[p, 0] - centre_a) @ d / (d @ d))
            on_segment.append(-1e-5 <= u <= 1 + 1e-5 and torch.allclose(centre_a + u * d, o[p, 0], atol=1e-4))
        assert any(on_segment), p
    # neighbouring pixels of a patch: adjacent directions differ by about one pixel's angle (1/200 rad, less by cos^2
    # of the angle off the axis, at most ~27 degrees here)
    d = directions.reshape(5, 4, 4, 3)
    step = (d[:, :, 1:] - d[:, :, :-1]).norm(dim=-1)
    assert torch.allclose(step, torch.full_like(step, 1 / 200), rtol=0.25)
