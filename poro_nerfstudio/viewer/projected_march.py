r"""The marcher for one pinhole image, driven by the occupied cells instead of the rays.

:func:`poro_nerfstudio.sampling.marching.march_rays` walks every ray through the grid; its cost grows with the rays and the
empty space they cross (on the bundled mic's 200x200 view at the viewer's preview step: 40k rays, 3M candidate
steps, 129k samples). When all rays are the pixels of one pinhole image, the same samples can be found from the
other side: project each occupied cell into the image, and only the pixels under its footprint can have samples in
it. :func:`march_image` does that and returns exactly :func:`~poro_nerfstudio.sampling.marching.march_rays`' output for
those rays (``jitter=False``: rendering), its twin and its test reference.

Per occupied cell ``c`` (a box ``[lo_c, hi_c]`` at its level of the grid):

1. its 8 corners in camera space, projected; the pixels whose centres fall in the corners' bounding box, widened by
   :data:`PIXEL_PAD` pixels, are its candidate rays (a box in front of the camera projects inside the convex hull of
   its corners; a cell reaching behind the camera plane takes every pixel);
2. per (cell, ray) pair, the ray's entry and exit ``[t_0, t_1]`` of the box widened by :data:`BOX_PAD` of a cell
   (the slab test), and the lattice steps ``k`` whose midpoints may lie in it (``Lattice.count_below`` with one
   step of slack on each side);
3. per candidate ``(ray, k)``, the marcher's own test on the same float values, ``mid_k < t_max`` and the midpoint's
   cell (:meth:`~poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.cell_index_xyz`) occupied, plus: that cell is ``c``. A step
   is emitted by the pair of the one cell its midpoint falls in, so none is emitted twice; the widened footprint and
   box make the candidates a superset of the marcher's samples;
4. the samples sorted by ray, then step.

Cost: the projected area of the occupied cells (pairs) and their steps, not the image's empty space. It pays off
for a sparse grid seen from outside (a bounded scene); an unbounded scene's cells around the camera cover the whole
image, so the caller asks for ``None`` above ``max_pairs`` pairs and falls back to ``march_rays``.

Where it breaks: only a pinhole camera without distortion, whose rays are nerfstudio's (pixel ``(row, col)`` is ray
``row * width + col``, through the pixel's centre, the camera looking down its -z axis with y up); a ray that is
not (any other ray bundle) may lose samples, which the tests against ``march_rays`` on nerfstudio's own rays would
show. ``PIXEL_PAD`` covers rounding between the projection here and nerfstudio's ray generation, not a different
camera model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.sampling.march_inputs import validate_march_inputs
from poro_nerfstudio.sampling.marching import march_lattice
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid

PIXEL_PAD = 0.01
"""Pixels added on each side of a cell's projected bounding box: rounding between the projection here (float64) and
nerfstudio's ray generation (float32) is ~1e-4 pixel."""

BOX_PAD = 1e-3
"""A cell's box is widened by this fraction of its size for the slab test (float32 rounding is ~1e-7 of a cell)."""

_TINY = 1e-30
"""Direction components below this are replaced by it in the slab test (no 0 / 0; float32 holds 1e-30)."""

_BEHIND = 1e-6
"""A cell with a corner at camera depth below this (world units) takes every pixel."""


@dataclass(frozen=True)
class PinholeImage:
    """The pixel grid whose rays :func:`march_image` marches: nerfstudio's pinhole camera, without distortion.

    ``camera_to_world`` is nerfstudio's [3, 4] (the camera looks down -z, y up); ray ``row * width + col`` goes from
    its translation through pixel ``(row, col)``'s centre ``(col + 0.5, row + 0.5)``."""

    camera_to_world: Float[Tensor, "3 4"]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_camera(cls, camera) -> Optional["PinholeImage"]:
        """The image of a single nerfstudio ``Cameras``, or None if it is not one undistorted perspective camera."""
        from nerfstudio.cameras.cameras import CameraType

        if camera.shape not in ((), (1,)) or int(camera.camera_type.reshape(-1)[0]) != CameraType.PERSPECTIVE.value:
            return None
        distortion = camera.distortion_params
        if distortion is not None and bool((distortion != 0).any()):
            return None
        scalar = lambda x: float(x.reshape(-1)[0])  # noqa: E731
        return cls(camera.camera_to_worlds.reshape(3, 4), scalar(camera.fx), scalar(camera.fy), scalar(camera.cx),
                   scalar(camera.cy), int(camera.width.reshape(-1)[0]), int(camera.height.reshape(-1)[0]))


def pinhole_rays(image: PinholeImage) -> Tuple[Float[Tensor, "num_rays 3"], Float[Tensor, "num_rays 3"]]:
    """The image's rays in pixel order, as nerfstudio's ``Cameras.generate_rays`` makes them for a pinhole camera
    (origins at the camera, unit directions through the pixel centres; the same values up to float32 rounding of
    the rotation's sums), in a few whole-image ops."""
    c2w = image.camera_to_world
    dtype, device = c2w.dtype, c2w.device
    y = torch.arange(image.height, dtype=dtype, device=device) + 0.5
    x = torch.arange(image.width, dtype=dtype, device=device) + 0.5
    u = ((x - image.cx) / image.fx).expand(image.height, image.width).reshape(-1)
    v = (-(y - image.cy) / image.fy)[:, None].expand(image.height, image.width).reshape(-1)
    rotation = c2w[:, :3]
    directions = torch.stack([u, v, -torch.ones_like(u)], -1) @ rotation.t()
    directions = directions / directions.norm(dim=-1, keepdim=True)
    return c2w[:, 3].expand(directions.shape).contiguous(), directions


def _footprints(grid: OccupancyGrid, cells: Int[Tensor, "n"], image: PinholeImage) -> Tuple[Tensor, ...]:
    """Per cell: its world box (float64 ``lo``, ``hi``) and the first and last candidate column and row (inclusive,
    clipped to the image; ``last < first`` when it falls outside)."""
    lo, hi = grid.cell_boxes(cells)
    c2w = image.camera_to_world.to(torch.float64)
    bits = torch.tensor([[(c >> s) & 1 for s in (2, 1, 0)] for c in range(8)], dtype=torch.bool, device=lo.device)
    corner = torch.where(bits, hi[:, None], lo[:, None])  # [n, 8, 3]: corner c takes hi on the axes of c's bits
    cam = (corner - c2w[:, 3]) @ c2w[:, :3]  # R^T (p - o), the camera frame
    depth = -cam[..., 2]
    front = (depth > _BEHIND).all(1)
    safe = torch.where(depth > _BEHIND, depth, 1.0)
    u = image.cx + image.fx * cam[..., 0] / safe
    v = image.cy - image.fy * cam[..., 1] / safe
    bounds = []
    for coord, size_px in ((u, image.width), (v, image.height)):
        first = torch.ceil(coord.amin(1) - 0.5 - PIXEL_PAD)  # pixel centres at x + 0.5 in [amin - pad, amax + pad]
        last = torch.floor(coord.amax(1) - 0.5 + PIXEL_PAD)
        first = torch.where(front, first, 0.0).clamp(min=0, max=size_px)
        last = torch.where(front, last, size_px - 1.0).clamp(min=-1, max=size_px - 1)
        bounds += [first.long(), last.long()]
    return (lo, hi, *bounds)


def _expand(counts: Tensor) -> Tuple[Tensor, Tensor]:
    """For ``counts[i]`` items per group: each item's group and its rank within the group."""
    group = torch.repeat_interleave(torch.arange(counts.shape[0], device=counts.device), counts)
    first = torch.cumsum(counts, 0) - counts
    return group, torch.arange(group.shape[0], device=counts.device) - first.index_select(0, group)


@torch.no_grad()
def march_image(
    rays_o: Float[Tensor, "num_rays 3"],
    rays_d: Float[Tensor, "num_rays 3"],
    t_min: Float[Tensor, "num_rays"],
    t_max: Float[Tensor, "num_rays"],
    delta0: float,
    grid: OccupancyGrid,
    image: PinholeImage,
    cone_angle: float = 0.0,
    shell_start: Optional[Float[Tensor, "num_rays"]] = None,
    shell_cone_angle: float = 0.0,
    max_pairs: Optional[int] = None,
) -> Optional[Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"], Int[Tensor, "total_samples"]]]:
    """:func:`~poro_nerfstudio.sampling.marching.march_rays` (``jitter=False``) for the rays of one pinhole image: the same
    ``(t_starts, t_ends, ray_indices)``, found from the occupied cells (module docstring), or None when the cells'
    footprints hold more than ``max_pairs`` (cell, pixel) pairs (then ``march_rays`` is the cheaper call).

    ``rays_o``, ``rays_d`` must be ``image``'s rays in its pixel order (``num_rays = width * height``); the other
    arguments are ``march_rays``'.
    """
    num_rays = rays_o.shape[0]
    if num_rays != image.width * image.height:
        raise ValueError(f"march_image needs the image's {image.width}x{image.height} = "
                         f"{image.width * image.height} rays in pixel order, got {num_rays}.")
    validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, False, cone_angle, 1, shell_start,
                           shell_cone_angle)
    lattice, valid = march_lattice(t_min, t_max, delta0, False, cone_angle, shell_start, shell_cone_angle)
    dtype, device = t_min.dtype, t_min.device
    cells = torch.nonzero(grid.binaries.reshape(-1))[:, 0]
    if max_pairs is not None and cells.shape[0] > max_pairs:  # every cell in view would take a pair or more
        return None
    lo, hi, c0, c1, r0, r1 = _footprints(grid, cells, image)
    ncol, nrow = (c1 - c0 + 1).clamp(min=0), (r1 - r0 + 1).clamp(min=0)
    per_cell = ncol * nrow
    total = int(per_cell.sum())
    if max_pairs is not None and total > max_pairs:
        return None
    # Pairs (cell, ray) under each footprint.
    pc, rank = _expand(per_cell)
    ncol_p = ncol.index_select(0, pc)
    row = r0.index_select(0, pc) + torch.div(rank, ncol_p, rounding_mode="floor")
    col = c0.index_select(0, pc) + rank % ncol_p
    ray = row * image.width + col
    # Slab test against the widened box, per axis (a superset: the exact test comes last).
    pad = (hi - lo) * BOX_PAD
    lo, hi = (lo - pad).to(dtype), (hi + pad).to(dtype)
    axes_o = [rays_o[:, i].contiguous() for i in range(3)]
    axes_d = [rays_d[:, i].contiguous() for i in range(3)]
    t_in, t_out = t_min.index_select(0, ray), t_max.index_select(0, ray)
    for i in range(3):
        o, d = axes_o[i].index_select(0, ray), axes_d[i].index_select(0, ray)
        inv = 1.0 / torch.where(d.abs() < _TINY, _TINY, d)
        ta = (lo[:, i].contiguous().index_select(0, pc) - o) * inv
        tb = (hi[:, i].contiguous().index_select(0, pc) - o) * inv
        t_in = torch.maximum(t_in, torch.minimum(ta, tb))
        t_out = torch.minimum(t_out, torch.maximum(ta, tb))
    hit = torch.nonzero((t_out >= t_in) & valid.index_select(0, ray))[:, 0]
    pc, ray, t_in, t_out = pc.index_select(0, hit), ray.index_select(0, hit), t_in.index_select(0, hit), t_out.index_select(0, hit)
    # Candidate steps of each pair: midpoints in [t_in, t_out), one step of slack on each side (count_below is
    # within one step, as march_rays allows); the exact test below drops the extras.
    sub = lattice.subset(ray)
    k_first = (sub.count_below(t_in) - 1).clamp(min=0)
    k_last = sub.count_below(t_out) + 1
    steps = (k_last - k_first).clamp(min=0)
    pair, k_rank = _expand(steps)
    cell, ray = cells.index_select(0, pc.index_select(0, pair)), ray.index_select(0, pair)
    k = (k_first.index_select(0, pair) + k_rank).to(dtype)
    params = lattice.gather(ray)
    t_s, t_e = lattice.at(params, k), lattice.at(params, k + 1)
    mid = (t_s + t_e) * 0.5
    xyz = tuple(o.index_select(0, ray) + mid * d.index_select(0, ray) for o, d in zip(axes_o, axes_d))
    flat, inside = grid.cell_index_xyz(xyz)
    keep = (mid < t_max.index_select(0, ray)) & inside & (flat == cell)
    kept = torch.nonzero(keep)[:, 0]
    ray, k, t_s, t_e = ray.index_select(0, kept), k.index_select(0, kept), t_s.index_select(0, kept), t_e.index_select(0, kept)
    span = int(k.max().item()) + 1 if k.numel() else 1
    order = torch.argsort(ray * span + k.long())
    return t_s.index_select(0, order), t_e.index_select(0, order), ray.index_select(0, order)
