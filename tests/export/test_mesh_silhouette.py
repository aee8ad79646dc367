"""The mesh silhouette rasteriser (poro_nerfstudio.export.mesh_silhouette): a worked example, the literal reference twin,
and a sphere against its analytic image, a disc."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from poro_nerfstudio.export.mesh_silhouette import mesh_silhouette, reference_mesh_silhouette, silhouette_iou

# The camera 4 units out on +z, looking at the origin (OpenGL: it looks along its -z), 64x64 pixels, f = 50.
C2W = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 4.0]])
F, C, SIZE, DIST = 50.0, 32.0, 64, 4.0


def disc(radius_px: float, cu: float = C, cv: float = C, size: int = SIZE) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    return (u - cu) ** 2 + (v - cv) ** 2 <= radius_px**2


def test_worked_example_triangle():
    # Camera at the origin looking down -z; a face at z = -1 with f = 1, c = 0 projects to (u, v) = (x, -y).
    # Corners (0, 0), (4, 0), (0, 4) cover the pixel centres with u + v <= 4: rows 0..3 hold 4, 3, 2, 1 pixels.
    verts = torch.tensor([[0.0, 0.0, -1.0], [4.0, 0.0, -1.0], [0.0, -4.0, -1.0]])
    c2w = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    mask = mesh_silhouette(verts, torch.tensor([[0, 1, 2]]), c2w, 1.0, 1.0, 0.0, 0.0, 6, 6)
    assert mask.sum(dim=1).tolist() == [4, 3, 2, 1, 0, 0]
    assert mask[0, :4].all() and mask[3, 0] and not mask[3, 1]


def test_sphere_silhouette_is_the_analytic_disc():
    # A ball of radius r at distance d subtends the cone of half-angle asin(r / d): a disc of radius
    # f r / sqrt(d^2 - r^2) = 50 / sqrt(15) = 12.91 px. The icosphere (81,920 faces) is inscribed in the ball: its
    # silhouette is at most 0.01% smaller in radius, so only edge pixels can differ.
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    mask = mesh_silhouette(torch.from_numpy(sphere.vertices), torch.from_numpy(sphere.faces), C2W, F, F, C, C,
                           SIZE, SIZE)  # fmt: skip
    expected = disc(F * 1.0 / math.sqrt(DIST**2 - 1.0))
    assert silhouette_iou(mask, expected) > 0.99
    assert abs(int(mask.sum()) - math.pi * 50**2 / 15) < 2 * math.pi * 12.91 * 0.5, "area within half a pixel ring"


def test_off_centre_sphere_moves_with_the_principal_point():
    # The same sphere seen with c = (20, 40): the disc moves there (x and y of the image follow cx, cy).
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    mask = mesh_silhouette(torch.from_numpy(sphere.vertices), torch.from_numpy(sphere.faces), C2W, F, F, 20.0, 40.0,
                           SIZE, SIZE)  # fmt: skip
    assert silhouette_iou(mask, disc(12.91, 20.0, 40.0)) > 0.97
    assert silhouette_iou(mask, disc(12.91, 40.0, 20.0)) < 0.1, "u is the column (cx), v the row (cy)"


def test_fast_matches_the_reference_on_random_faces():
    # Random faces of every size, some partly outside the image, some seen edge-on; small chunks to cross chunks.
    g = torch.Generator().manual_seed(0)
    verts = torch.cat([torch.rand(60, 2, generator=g, dtype=torch.float64) * 3 - 1.5,
                       -(torch.rand(60, 1, generator=g, dtype=torch.float64) * 2 + 2)], dim=1)  # fmt: skip
    faces = torch.randint(0, 60, (40, 3), generator=g)
    faces[0] = torch.tensor([0, 0, 1])  # degenerate: covers nothing
    c2w = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    fast = mesh_silhouette(verts, faces, c2w, 30.0, 30.0, 24.0, 20.0, 48, 40, chunk=97)
    slow = reference_mesh_silhouette(verts, faces, c2w, 30.0, 30.0, 24.0, 20.0, 48, 40)
    assert slow.any() and not slow.all()
    assert torch.equal(fast, slow)


def test_mesh_behind_the_camera_is_refused():
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=5.0)  # contains the camera
    with pytest.raises(ValueError, match="behind the camera"):
        mesh_silhouette(torch.from_numpy(sphere.vertices), torch.from_numpy(sphere.faces), C2W, F, F, C, C, SIZE, SIZE)


def test_iou_examples():
    a = torch.zeros(4, 4, dtype=torch.bool)
    b = a.clone()
    a[:2] = True  # 8 pixels
    b[1:3] = True  # 8 pixels, 4 shared: IoU 4 / 12
    assert silhouette_iou(a, b) == pytest.approx(1 / 3)
    assert silhouette_iou(a, a) == 1.0
    assert silhouette_iou(torch.zeros(2, 2, dtype=torch.bool), torch.zeros(2, 2, dtype=torch.bool)) == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        silhouette_iou(a, torch.zeros(3, 4, dtype=torch.bool))
