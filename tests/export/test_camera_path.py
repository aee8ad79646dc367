"""Tests for poro_nerfstudio.export.camera_path: the spiral is nerfstudio's, the orbit looks at the cameras' focus, and the
JSON reads back through nerfstudio's own get_path_from_json to the same cameras."""

from __future__ import annotations

import math

import torch
from nerfstudio.cameras.camera_paths import get_path_from_json, get_spiral_path
from nerfstudio.cameras.cameras import Cameras

from poro_nerfstudio.export.camera_path import camera_path_dict, look_at, orbit_poses, spiral_poses


def _ring_of_cameras(n: int = 12, radius: float = 4.0, height: float = 1.0) -> torch.Tensor:
    """Blender-like cameras on a ring at ``height`` above the z = 0 plane, all looking at the origin."""
    theta = torch.arange(n) * (2 * math.pi / n) + 0.3
    positions = torch.stack([radius * torch.cos(theta), radius * torch.sin(theta), torch.full((n,), height)], -1)
    return look_at(positions, torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))


def test_spiral_matches_nerfstudios_get_spiral_path():
    # nerfstudio's own function works when the camera's intrinsics are float32; it is the reference.
    c2w = _ring_of_cameras()[3]
    camera = Cameras(fx=80.0, fy=90.0, cx=50.0, cy=50.0, camera_to_worlds=c2w[None])
    theirs = get_spiral_path(camera, steps=30, radius=0.1).camera_to_worlds
    ours = spiral_poses(c2w, focal=80.0, steps=30, radius=0.1, up="nerfstudio")
    # float32 (theirs) against float64 rounded to float32 (ours): a few float32 ulps of coordinates ~4.
    torch.testing.assert_close(ours, theirs, rtol=0, atol=2e-6)


def test_spiral_keeps_a_forward_facing_camera_upright():
    """An LLFF-like camera (looking along world +y with world z up, so its own z axis is horizontal): with
    ``up="camera"`` every pose's up vector stays within a few degrees of the start camera's; nerfstudio's choice
    tilts it by ~90 degrees or more (the upside-down horns spiral), which the second assert checks so that the test
    fails if the two choices were swapped."""
    c2w = look_at(torch.tensor([[0.0, -3.0, 0.0]]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))[0]
    start_up = c2w[:, 1]
    ours = spiral_poses(c2w, focal=80.0, steps=24, radius=0.1)
    cos = (ours[:, :, 1] @ start_up).clamp(-1, 1)
    assert torch.rad2deg(torch.arccos(cos)).max() < 5.0
    theirs = spiral_poses(c2w, focal=80.0, steps=24, radius=0.1, up="nerfstudio")
    assert torch.rad2deg(torch.arccos((theirs[:, :, 1] @ start_up).clamp(-1, 1))).max() > 45.0
    # the path itself (positions, look-at point) is the same either way
    torch.testing.assert_close(ours[:, :, 3], theirs[:, :, 3])


def test_spiral_accepts_a_float64_focal_length_where_nerfstudios_fails():
    c2w = _ring_of_cameras()[0]
    focal = torch.tensor([80.0], dtype=torch.float64)  # what nerfstudio's Blender parser gives
    poses = spiral_poses(c2w, focal=float(focal), steps=8, radius=0.1)
    assert poses.dtype == torch.float32 and poses.shape == (8, 3, 4) and torch.isfinite(poses).all()


def test_orbit_circles_the_focus_at_the_cameras_radius_and_height():
    cameras = _ring_of_cameras(radius=4.0, height=1.0)
    poses = orbit_poses(cameras, steps=16)
    positions = poses[:, :, 3]
    torch.testing.assert_close(positions[:, :2].norm(dim=-1), torch.full((16,), 4.0), rtol=0, atol=1e-5)
    torch.testing.assert_close(positions[:, 2], torch.full((16,), 1.0), rtol=0, atol=1e-5)
    # Each looks at the origin (-z forward), with its x axis horizontal (no roll).
    forward = -poses[:, :, 2]
    torch.testing.assert_close(forward, -positions / positions.norm(dim=-1, keepdim=True), rtol=0, atol=1e-5)
    assert poses[:, 2, 0].abs().max() < 1e-5
    rotations = poses[:, :, :3]
    torch.testing.assert_close(rotations @ rotations.transpose(1, 2), torch.eye(3).expand(16, 3, 3), rtol=0, atol=1e-5)


def test_camera_path_json_reads_back_through_nerfstudio():
    poses = _ring_of_cameras()[:5]
    path = camera_path_dict(poses, fy=120.0, width=160, height=100, seconds=2.0)
    cameras = get_path_from_json(path)
    torch.testing.assert_close(cameras.camera_to_worlds, poses, rtol=0, atol=1e-6)
    torch.testing.assert_close(cameras.fy[:, 0].float(), torch.full((5,), 120.0), rtol=1e-6, atol=0)  # float64 there
    assert int(cameras.width[0]) == 160 and int(cameras.height[0]) == 100 and path["fps"] == 2.5
