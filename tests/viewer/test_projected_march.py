"""Tier 2, the image marcher (poro_nerfstudio/viewer/projected_march.py): the samples of a pinhole image found from the
occupied cells. Reference: ``march_rays`` on nerfstudio's own rays of the same camera (itself tested against the
per-ray loop in test_occupancy.py), which must come out bit for bit; and nerfstudio's ``generate_rays`` for
``pinhole_rays``."""

from __future__ import annotations

import math

import pytest
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType

from poro_nerfstudio.viewer import projected_march
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.marching import march_rays
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid
from poro_nerfstudio.viewer.projected_march import PinholeImage, march_image, pinhole_rays
from tests.sampling.grids import random_sparse_grid


def look_at_camera(eye, target, width: int, height: int, focal: float, cx=None, cy=None, **extra) -> Cameras:
    """A nerfstudio camera at ``eye`` looking at ``target`` (OpenGL: -z forward, y up)."""
    eye, target = torch.tensor(eye, dtype=torch.float32), torch.tensor(target, dtype=torch.float32)
    back = torch.nn.functional.normalize(eye - target, dim=0)
    up = torch.tensor([0.0, 0.0, 1.0]) if abs(float(back[2])) < 0.9 else torch.tensor([0.0, 1.0, 0.0])
    right = torch.nn.functional.normalize(torch.linalg.cross(up, back), dim=0)
    up = torch.linalg.cross(back, right)
    c2w = torch.stack([right, up, back, eye], 1)
    return Cameras(camera_to_worlds=c2w[None], fx=focal, fy=focal * 1.1, cx=width / 2 if cx is None else cx,
                   cy=height / 2 if cy is None else cy, width=width, height=height, camera_type=CameraType.PERSPECTIVE,
                   **extra)


def rays_and_bounds(camera: Cameras, grid: OccupancyGrid, near: float = 0.05):
    """nerfstudio's rays of the camera, clipped to the grid's outer box and a near plane (as the model's _march)."""
    bundle = camera.generate_rays(camera_indices=0)
    o, d = bundle.origins.reshape(-1, 3), bundle.directions.reshape(-1, 3)
    t_min, t_max, hit = ray_aabb_intersect(o, d, grid.aabbs[-1])
    t_min = t_min.clamp(min=near)
    return o, d, t_min, torch.where(hit, t_max, t_min)


def assert_same(a, b) -> None:
    assert a[2].shape == b[2].shape, (a[2].shape, b[2].shape)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


CASES = [  # (levels, res, eye, lattice kwargs)
    (1, 64, (0.3, -3.0, 1.2), dict()),
    (1, 40, (2.5, 1.5, -1.0), dict(cone_angle=0.02)),
    (2, 32, (0.2, -3.5, 0.4), dict()),  # outside both levels
    (2, 32, (0.1, -1.5, 0.2), dict(cone_angle=1 / 64)),  # inside level 1, looking in: cells behind the camera
    (3, 24, (0.05, 0.1, -0.2), dict(cone_angle=1 / 32)),  # inside level 0 (an unbounded capture's camera)
    (2, 32, (1.0, -2.5, 0.5), dict(cone_angle=0.01, shell_cone_angle=0.05)),
]


@pytest.mark.parametrize("levels,res,eye,lattice", CASES)
def test_the_image_march_gives_march_rays_samples_bit_for_bit(levels, res, eye, lattice):
    grid = random_sparse_grid(res, levels, seed=levels * 10 + res)
    camera = look_at_camera(eye, (0.1, 0.0, -0.05), width=37, height=29, focal=30.0, cx=17.3, cy=15.1)
    o, d, t_min, t_max = rays_and_bounds(camera, grid)
    t_max[::7] = t_min[::7]  # rays with nothing to march
    if "shell_cone_angle" in lattice:
        _, t_exit, inside = ray_aabb_intersect(o, d, grid.aabbs[0])
        lattice = dict(lattice, shell_start=torch.where(inside, t_exit, t_min))
    delta0 = 0.013
    ref = march_rays(o, d, t_min, t_max, delta0, grid=grid, **lattice)
    got = march_image(o, d, t_min, t_max, delta0, grid, PinholeImage.from_camera(camera), **lattice)
    assert ref[2].shape[0] > 300 and ref[2].unique().shape[0] > 50  # many rays meet occupied cells
    assert_same(got, ref)


def test_cells_on_pixel_boundaries_and_grazing_rays_lose_no_sample():
    """A camera on the grid's axis, its pixel centres on cell faces' projections, rays along cell faces: the ties
    that the widened footprint and box are for."""
    grid = OccupancyGrid(torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]), resolution=16)
    grid.binaries[0, 4:12:2, 3:13:3, 2:14:4] = True
    grid.binaries[0, 7:9, 7:9, :] = True
    camera = look_at_camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), width=32, height=32, focal=48.0)
    o, d, t_min, t_max = rays_and_bounds(camera, grid)
    ref = march_rays(o, d, t_min, t_max, 0.01, grid=grid)
    assert ref[2].shape[0] > 1000
    assert_same(march_image(o, d, t_min, t_max, 0.01, grid, PinholeImage.from_camera(camera)), ref)


def test_a_smaller_footprint_loses_samples(monkeypatch):
    """The test above can fail: footprints cut by a quarter pixel drop samples (the mutation the pad guards)."""
    grid = random_sparse_grid(64, 1, seed=3)
    camera = look_at_camera((0.3, -3.0, 1.2), (0.0, 0.0, 0.0), width=40, height=40, focal=40.0)
    o, d, t_min, t_max = rays_and_bounds(camera, grid)
    ref = march_rays(o, d, t_min, t_max, 0.013, grid=grid)
    monkeypatch.setattr(projected_march, "PIXEL_PAD", -0.25)
    got = march_image(o, d, t_min, t_max, 0.013, grid, PinholeImage.from_camera(camera))
    assert got[2].shape[0] < ref[2].shape[0]


def test_too_many_pairs_returns_none_and_an_empty_grid_no_samples():
    grid = random_sparse_grid(32, 1, seed=4)
    camera = look_at_camera((0.3, -3.0, 1.2), (0.0, 0.0, 0.0), width=20, height=20, focal=20.0)
    o, d, t_min, t_max = rays_and_bounds(camera, grid)
    image = PinholeImage.from_camera(camera)
    assert march_image(o, d, t_min, t_max, 0.02, grid, image, max_pairs=10) is None
    grid.binaries.zero_()
    t_s, t_e, ray = march_image(o, d, t_min, t_max, 0.02, grid, image)
    assert t_s.shape == t_e.shape == ray.shape == (0,)
    with pytest.raises(ValueError, match="400 rays in pixel order"):
        march_image(o[:10], d[:10], t_min[:10], t_max[:10], 0.02, grid, image)


def test_pinhole_rays_are_nerfstudios():
    camera = look_at_camera((1.0, -2.0, 0.7), (0.0, 0.2, 0.0), width=23, height=17, focal=19.0, cx=11.0, cy=9.4)
    bundle = camera.generate_rays(camera_indices=0)
    origins, directions = pinhole_rays(PinholeImage.from_camera(camera))
    torch.testing.assert_close(origins, bundle.origins.reshape(-1, 3), rtol=0, atol=1e-6)
    torch.testing.assert_close(directions, bundle.directions.reshape(-1, 3), rtol=0, atol=1e-6)


def test_only_undistorted_pinhole_cameras_are_images():
    plain = look_at_camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), width=8, height=6, focal=8.0)
    image = PinholeImage.from_camera(plain)
    assert (image.width, image.height, image.cx, image.cy) == (8, 6, 4.0, 3.0)
    assert math.isclose(image.fy, 8.8, rel_tol=1e-6)
    distorted = look_at_camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), width=8, height=6, focal=8.0,
                               distortion_params=torch.tensor([0.1, 0, 0, 0, 0, 0]))
    assert PinholeImage.from_camera(distorted) is None
    fisheye = Cameras(camera_to_worlds=plain.camera_to_worlds, fx=8.0, fy=8.0, cx=4.0, cy=3.0, width=8, height=6,
                      camera_type=CameraType.FISHEYE)
    assert PinholeImage.from_camera(fisheye) is None
