"""focus_point and focus_region against scenes whose answer is known by construction."""

from __future__ import annotations

import math

import torch

from nerfstudio.cameras.cameras import Cameras, CameraType

from poro_nerfstudio.data.scene import (
    SCENE_BOUNDED_KEY,
    SCENE_NEAR_KEY,
    SCENE_REGION_KEY,
    SCENE_SPREAD_KEY,
    SURROUND_SPREAD,
    axis_spread,
    cameras_outside_box,
    describe_scene,
    focus_near_plane,
    focus_point,
    focus_region,
)


def look_at(origins: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """OpenGL camera-to-world matrices (looking along -z) from origins towards a target."""
    forward = torch.nn.functional.normalize(target - origins, dim=-1)
    up = torch.tensor([0.0, 0.0, 1.0]).expand_as(forward)
    right = torch.nn.functional.normalize(torch.cross(forward, up, dim=-1), dim=-1)
    true_up = torch.cross(right, forward, dim=-1)
    return torch.stack([right, true_up, -forward, origins], dim=-1)


def pinhole_cameras(c2w: torch.Tensor, camera_type: CameraType = CameraType.PERSPECTIVE) -> Cameras:
    """nerfstudio cameras at these poses: 100x80 px, fx = fy = 100, centred principal point."""
    return Cameras(camera_to_worlds=c2w, fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80,
                   camera_type=camera_type)


def test_describe_scene_writes_what_the_model_reads():
    """An orbit: unbounded, the focus region (tan = max(50, 50) / 100 = 0.5) and its near plane; other camera
    models keep the parser's box."""
    target = torch.tensor([0.0, 0.0, 0.0])
    angles = torch.linspace(0, 2 * math.pi, 9)[:-1]
    origins = torch.stack([0.8 * angles.cos(), 0.8 * angles.sin(), torch.full((8,), 0.3)], dim=-1)
    c2w = look_at(origins, target)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    meta = describe_scene(pinhole_cameras(c2w), box)
    region = focus_region(c2w, torch.full((8,), 0.5))
    torch.testing.assert_close(meta[SCENE_REGION_KEY], region)
    assert meta[SCENE_NEAR_KEY] == focus_near_plane(c2w, region) > 0 and not meta[SCENE_BOUNDED_KEY]
    fisheye = describe_scene(pinhole_cameras(c2w, CameraType.FISHEYE), box)
    assert SCENE_REGION_KEY not in fisheye  # the model keeps the parser's box
    assert fisheye[SCENE_NEAR_KEY] == 0.0


def test_orbit_focus_is_the_target():
    g = torch.Generator().manual_seed(0)
    target = torch.tensor([0.3, -0.2, 0.1])
    angles = torch.rand(30, generator=g) * 2 * math.pi
    origins = target + torch.stack([2 * angles.cos(), 2 * angles.sin(), 0.5 + torch.rand(30, generator=g)], dim=-1)
    c2w = look_at(origins, target)
    f, facing = focus_point(c2w[:, :3, 3], -c2w[:, :3, 2])
    torch.testing.assert_close(f, target, atol=1e-5, rtol=0)
    assert float(facing) == 1.0
    region = focus_region(c2w, torch.full((30,), 0.5))
    half = (origins - target).norm(dim=-1).median() * 0.5
    torch.testing.assert_close(region, torch.stack([target - half, target + half]), atol=1e-5, rtol=0)


def test_forward_facing_focus_is_in_front_of_the_box():
    """Cameras on a plane, all looking at a point 5 units ahead: the region is there, not around the cameras."""
    g = torch.Generator().manual_seed(1)
    origins = torch.cat([torch.rand(20, 2, generator=g) * 2 - 1, torch.zeros(20, 1)], dim=-1)[:, [0, 2, 1]]
    target = torch.tensor([0.0, 5.0, 0.0])
    c2w = look_at(origins, target)
    region = focus_region(c2w, torch.full((20,), 0.6))
    centre = region.mean(dim=0)
    torch.testing.assert_close(centre, target, atol=1e-4, rtol=0)
    assert 2.9 < float(region[1, 0] - centre[0]) < 3.2  # ~5.05 units away x tan 0.6


def test_inward_room_falls_back_to_the_box():
    """Cameras at the centre looking outwards meet behind themselves: keep the parser's box."""
    angles = torch.linspace(0, 2 * math.pi, 13)[:-1]
    origins = 0.1 * torch.stack([angles.cos(), angles.sin(), torch.zeros(12)], dim=-1)
    c2w = look_at(origins, origins * 10)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    assert focus_region(c2w, torch.full((12,), 0.6)) is None
    meta = describe_scene(pinhole_cameras(c2w), box)
    assert SCENE_REGION_KEY not in meta  # the model keeps the parser's box
    assert meta[SCENE_NEAR_KEY] == 0.0 and not meta[SCENE_BOUNDED_KEY]


def test_cameras_outside_box():
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    assert cameras_outside_box(torch.tensor([[2.0, 0, 0], [0, -3.0, 0]]), box)
    assert not cameras_outside_box(torch.tensor([[2.0, 0, 0], [0, 0.5, 0]]), box)


def test_near_plane_is_the_distance_to_the_region():
    """The smallest camera-to-cube distance, on and off the axes; 0 for a camera inside the cube."""
    region = torch.tensor([[-1.0, 4.0, -1.0], [1.0, 6.0, 1.0]])
    pose = lambda origins: look_at(torch.tensor(origins), torch.tensor([0.0, 5.0, 0.0]))  # noqa: E731
    assert abs(focus_near_plane(pose([[0.0, 0.0, 0.0]]), region) - 4.0) < 1e-5
    diagonal = pose([[3.0, 2.0, 3.0], [4.0, 0.0, 0.0]])  # off the axes: (2, 2, 2) from the corner, and (3, 4, 0)
    assert abs(focus_near_plane(diagonal, region) - 12**0.5) < 1e-5
    assert focus_near_plane(pose([[0.5, 4.5, 0.0], [0.0, 0.0, 0.0]]), region) == 0.0


def test_nearly_parallel_axes_fall_back_to_the_box():
    """A forward-facing rig whose axes are parallel up to pose noise has no trustworthy focus point."""
    g = torch.Generator().manual_seed(0)
    origins = torch.cat([torch.rand(20, 1, generator=g) * 2 - 1, torch.zeros(20, 1), torch.rand(20, 1, generator=g)], -1)
    targets = origins + torch.tensor([0.0, 10.0, 0.0]) + 0.05 * torch.randn(20, 3, generator=g)  # ~0.3 deg of noise
    assert focus_region(look_at(origins, targets), torch.full((20,), 0.6)) is None


def test_axis_spread_against_its_closed_form():
    """Parallel axes: 0; two axes 90 degrees apart: sin^2(45 deg) = 0.5; axes on a cone of half-angle 30 degrees about
    z (evenly in azimuth): the principal direction is z, each axis is 30 degrees off it, sin^2 = 0.25."""
    assert axis_spread(torch.tensor([[0.0, 0.0, 1.0]] * 5)) < 1e-12
    assert abs(axis_spread(torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])) - 0.5) < 1e-12
    phi = torch.linspace(0, 2 * math.pi, 13)[:-1].double()
    cone = torch.stack([0.5 * phi.cos(), 0.5 * phi.sin(), torch.full_like(phi, 3**0.5 / 2)], dim=-1)
    assert abs(axis_spread(cone) - 0.25) < 1e-12
    assert axis_spread(torch.zeros(0, 3)) == 0.0


def test_describe_scene_tells_an_orbit_from_a_forward_facing_rig():
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    angles = torch.linspace(0, 2 * math.pi, 9)[:-1]
    orbit = look_at(torch.stack([0.8 * angles.cos(), 0.8 * angles.sin(), torch.full((8,), 0.3)], dim=-1), torch.zeros(3))
    assert describe_scene(pinhole_cameras(orbit), box)[SCENE_SPREAD_KEY] >= SURROUND_SPREAD
    grid = torch.stack(torch.meshgrid(torch.linspace(-0.5, 0.5, 3), torch.linspace(-0.5, 0.5, 3), indexing="ij"), -1)
    flat = grid.reshape(-1, 2)
    rig = torch.stack([flat[:, 0], torch.zeros(9), flat[:, 1]], dim=-1)  # a 3x3 rig in y = 0, looking at a point 4 ahead
    facing = describe_scene(pinhole_cameras(look_at(rig, torch.tensor([0.0, 4.0, 0.0]))), box)
    assert 0 < facing[SCENE_SPREAD_KEY] < SURROUND_SPREAD and SCENE_REGION_KEY in facing


def test_a_subject_before_a_backdrop_gets_the_subject_at_the_cube_centre(tmp_path):
    """The geometry of LLFF's flower, rendered (benchmarks.forward_capture, 64 px, 10 views) and parsed as a user's
    folder is: the optical axes meet at the subject, so the cube is centred on it and holds it, and the backdrop (3x
    farther) lies outside, in the contraction (the rule docs/real_captures.md measured against cubes that hold both)."""
    from benchmarks.forward_capture import BACKDROP, DEPTH, write_capture
    from poro_nerfstudio.data.dataparsers import PoroAutoDataParserConfig

    folder = write_capture(tmp_path / "capture", width=64, views=10, supersample=1)
    outputs = PoroAutoDataParserConfig(data=folder).setup().get_dataparser_outputs("train")
    c2w, scale = outputs.cameras.camera_to_worlds.float(), float(outputs.dataparser_scale)
    region = describe_scene(outputs.cameras, outputs.scene_box.aabb)[SCENE_REGION_KEY]
    forward = torch.nn.functional.normalize((-c2w[:, :3, 2]).mean(0), dim=0)
    front, back = (float((corner - c2w[:, :3, 3].mean(0)) @ forward) for corner in region)
    subject, backdrop = DEPTH * scale, BACKDROP * scale
    assert front < subject < back < backdrop
    assert abs((front + back) / 2 - subject) < 0.1 * subject  # centred where the axes meet (7% behind: jitter)
