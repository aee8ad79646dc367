r"""A triangle mesh's silhouette seen from a pinhole camera, and the IoU of two silhouettes.

A pixel is in the silhouette when its centre falls inside the projection of at least one triangle (no depth test is
needed for a silhouette: it is the union of the projected triangles). Cameras follow nerfstudio's convention:
``camera_to_world`` is the OpenGL pose (the camera looks along its -z, y up) and a camera-frame point
:math:`(x, y, z)`, :math:`z < 0`, lands at

.. math::

    u = c_x + f_x \frac{x}{-z}, \qquad v = c_y - f_y \frac{y}{-z}

with pixel ``(i, j)`` (row ``i``, column ``j``) centred at ``(u, v) = (j + 0.5, i + 0.5)``, as nerfstudio's rays are.
:func:`mesh_silhouette` rasterises every triangle over the pixel centres of its bounding box (vectorised: one
candidate per (triangle, pixel) pair; marching-cubes triangles at 256^3 cover about one pixel each at 100-200 px,
so the candidates number about the triangles); :func:`reference_mesh_silhouette` tests every pixel against every
triangle, for the tests.

Where it breaks: every vertex must be in front of the camera (``z < -1e-6``): a triangle crossing the camera plane
projects to no finite triangle, and this raises ``ValueError``. A pixel centre exactly on an edge counts as inside
(edge functions >= 0), so a pixel centre on an edge shared by two triangles is counted once, never missed.
Degenerate (zero-area) projected triangles cover nothing.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

BEHIND = -1e-6  # camera-frame z above this is on or behind the camera plane: no finite projection


def project(vertices: Float[Tensor, "n 3"], camera_to_world: Float[Tensor, "3 4"], fx: float, fy: float, cx: float,
            cy: float) -> Float[Tensor, "n 2"]:  # fmt: skip
    """Pixel coordinates ``(u, v)`` of world points (module doc), in float64. Raises if a point is not in front."""
    c2w = camera_to_world.double()
    rotation, centre = c2w[:, :3], c2w[:, 3]
    local = (vertices.double() - centre) @ rotation  # world -> camera: R^T (x - t), written row-wise
    if local.shape[0] and float(local[:, 2].max()) > BEHIND:
        raise ValueError("a mesh vertex is on or behind the camera plane (camera-frame z >= 0); the silhouette "
                         "rasteriser needs the whole mesh in front of every camera.")
    depth = -local[:, 2]
    return torch.stack([cx + fx * local[:, 0] / depth, cy - fy * local[:, 1] / depth], dim=-1)


def _edge(a: Tensor, b: Tensor, p: Tensor) -> Tensor:
    """Twice the signed area of (a, b, p): positive when p is left of a -> b."""
    return (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])


def _inside(tri: Float[Tensor, "k 3 2"], p: Float[Tensor, "k 2"]) -> Bool[Tensor, "k"]:
    """Whether each point is inside (or on the boundary of) its triangle, whichever the triangle's winding."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e0, e1, e2 = _edge(a, b, p), _edge(b, c, p), _edge(c, a, p)
    area = _edge(a, b, c)
    sign = torch.sign(area)
    return (area != 0) & (e0 * sign >= 0) & (e1 * sign >= 0) & (e2 * sign >= 0)


def mesh_silhouette(vertices: Float[Tensor, "n 3"], faces: Int[Tensor, "f 3"], camera_to_world: Float[Tensor, "3 4"],
                    fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                    chunk: int = 1 << 20) -> Bool[Tensor, "height width"]:  # fmt: skip
    """The pixels whose centre lies in the projection of a face (module doc), as a ``[height, width]`` bool mask.

    Example: a face with projected corners (0, 0), (4, 0), (0, 4) covers the 10 pixel centres with
    ``u + v <= 4`` (``(0.5, 0.5)``, ..., ``(3.5, 0.5)``, ``(0.5, 3.5)``): rows 0-3 hold 4, 3, 2, 1 pixels.
    """
    uv = project(vertices, camera_to_world, fx, fy, cx, cy)
    tri = uv[faces.long()]  # [f, 3, 2]
    # Pixel centres j + 0.5 inside [min, max]: j from ceil(min - 0.5) to floor(max - 0.5), clipped to the image.
    lo = torch.ceil(tri.amin(dim=1) - 0.5)
    hi = torch.floor(tri.amax(dim=1) - 0.5)
    lo = torch.maximum(lo, torch.zeros(2, dtype=lo.dtype)).long()
    hi = torch.minimum(hi, torch.tensor([width - 1, height - 1], dtype=hi.dtype)).long()
    span = (hi - lo + 1).clamp(min=0)  # [f, 2]: columns, rows
    counts = span[:, 0] * span[:, 1]
    mask = torch.zeros(height * width, dtype=torch.bool)
    keep = counts > 0
    tri, lo, span, counts = tri[keep], lo[keep], span[keep], counts[keep]
    # Candidates in chunks of faces, so that a few huge faces do not make one huge allocation.
    ends = torch.cumsum(counts, 0)
    start = 0
    while start < len(counts):
        base = int(ends[start - 1]) if start else 0
        stop = int(torch.searchsorted(ends, torch.tensor(base + chunk), right=True).clamp(min=start + 1))
        c = counts[start:stop]
        face = torch.repeat_interleave(torch.arange(start, stop), c)
        offset = torch.arange(int(c.sum())) - torch.repeat_interleave(torch.cumsum(c, 0) - c, c)
        cols = lo[face, 0] + offset % span[face, 0]
        rows = lo[face, 1] + offset // span[face, 0]
        centres = torch.stack([cols, rows], dim=-1).double() + 0.5
        hit = _inside(tri[face], centres)
        mask[(rows * width + cols)[hit]] = True
        start = stop
    return mask.reshape(height, width)


def reference_mesh_silhouette(vertices: Float[Tensor, "n 3"], faces: Int[Tensor, "f 3"],
                              camera_to_world: Float[Tensor, "3 4"], fx: float, fy: float, cx: float, cy: float,
                              width: int, height: int) -> Bool[Tensor, "height width"]:  # fmt: skip
    """:func:`mesh_silhouette`, literally: every pixel centre against every face (small meshes and images only)."""
    uv = project(vertices, camera_to_world, fx, fy, cx, cy)
    tri = uv[faces.long()]
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    centres = torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1).double() + 0.5
    mask = torch.zeros(height * width, dtype=torch.bool)
    for t in tri:
        mask |= _inside(t.expand(len(centres), 3, 2), centres)
    return mask.reshape(height, width)


def silhouette_iou(predicted: Bool[Tensor, "h w"], target: Bool[Tensor, "h w"]) -> float:
    """``|P and T| / |P or T|``; 1.0 when both are empty (they agree). Masks must have the same shape."""
    if predicted.shape != target.shape:
        raise ValueError(f"silhouettes differ in shape: {tuple(predicted.shape)} and {tuple(target.shape)}")
    union = int((predicted | target).sum())
    return 1.0 if union == 0 else int((predicted & target).sum()) / union


def camera_silhouette(mesh, cameras, index: int) -> Bool[Tensor, "height width"]:
    """:func:`mesh_silhouette` of a ``trimesh.Trimesh`` from nerfstudio's ``cameras[index]`` (a ``Cameras``)."""
    cam = cameras[index]
    return mesh_silhouette(
        torch.tensor(np.array(mesh.vertices)), torch.tensor(np.array(mesh.faces)),  # trimesh's arrays are read-only
        cam.camera_to_worlds, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
        int(cam.width), int(cam.height),
    )  # fmt: skip
