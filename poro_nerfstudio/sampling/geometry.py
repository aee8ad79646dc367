"""Ray, box and frustum geometry on plain tensors: where rays meet boxes, and which grid cells cameras see.

Contract: :func:`ray_aabb_intersect` gives each ray its ``[t_min, t_max]`` in an axis-aligned box (the interval that
:func:`poro_nerfstudio.sampling.marching.march_rays` marches); :func:`enlarge_aabb` scales a box about its centre (the
cascade of :class:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid`); :func:`cells_seen_by_cameras` tests the cells of such
a cascade against camera frusta (:meth:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.mark_invisible_cells`). No state,
no gradients needed; device-agnostic torch.
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
from jaxtyping import Bool, Float
from torch import Tensor


def ray_aabb_intersect(
    rays_o: Float[Tensor, "num_rays 3"],
    rays_d: Float[Tensor, "num_rays 3"],
    aabb: Float[Tensor, "6"],
    near_plane: float = 0.0,
) -> Tuple[Float[Tensor, "num_rays"], Float[Tensor, "num_rays"], Bool[Tensor, "num_rays"]]:
    """Where each ray enters and leaves an axis-aligned box (the slab test), clipped to ``t >= near_plane``.

    .. math::

        t_{\\min} = \\max\\Big(\\text{near},\\
            \\max_i \\min\\big(\\tfrac{lo_i - o_i}{d_i}, \\tfrac{hi_i - o_i}{d_i}\\big)\\Big),
        \\qquad
        t_{\\max} = \\min_i \\max\\big(\\tfrac{lo_i - o_i}{d_i}, \\tfrac{hi_i - o_i}{d_i}\\big),
        \\qquad \\text{hit} = t_{\\max} > t_{\\min}

    A direction component equal to 0 (or -0) gives no constraint on that axis when the origin lies within the
    slab ``lo_i <= o_i <= hi_i`` and a miss otherwise (the literal formula would give ``0 * inf = nan``).
    A miss returns ``t_min == t_max == near_plane`` (an empty interval), so it can go straight to
    :func:`poro_nerfstudio.sampling.marching.march_rays`, which emits nothing for it. Rays starting inside the box get
    ``t_min = near_plane``.

    Example: ``rays_o = (-3, 0, 0)``, ``rays_d = (1, 0, 0)``, box ``[-1, 1]^3`` -> ``t_min = 2, t_max = 4, hit``.

    Where it breaks: ``rays_d`` need not be unit length (``t`` is in units of ``rays_d``), but a ray whose whole
    direction is 0 and whose origin is inside the box gets ``t_max = inf``. Not differentiable (no-grad use).
    nerfstudio's ``AABBBoxCollider`` computes the same interval on a ``RayBundle`` but returns no hit mask and
    pads misses to ``far = near + 1e-6``; this function works on plain tensors and is what the marcher uses.
    """
    if rays_o.ndim != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(
            f"rays_o and rays_d must both have shape [num_rays, 3], got {tuple(rays_o.shape)} and "
            f"{tuple(rays_d.shape)}; flatten batch dims first, e.g. rays_o.reshape(-1, 3)."
        )
    if aabb.numel() != 6:
        raise ValueError(
            f"aabb must hold 6 numbers (xmin, ymin, zmin, xmax, ymax, zmax), got shape {tuple(aabb.shape)}."
        )
    aabb = aabb.reshape(6).to(device=rays_o.device, dtype=rays_o.dtype)
    lo, hi = aabb[:3], aabb[3:]
    zero = rays_d == 0
    t1 = (lo - rays_o) / rays_d
    t2 = (hi - rays_o) / rays_d
    inside_slab = (rays_o >= lo) & (rays_o <= hi)
    inf = torch.full_like(t1, math.inf)
    t_near_axis = torch.where(zero, torch.where(inside_slab, -inf, inf), torch.minimum(t1, t2))
    t_far_axis = torch.where(zero, torch.where(inside_slab, inf, -inf), torch.maximum(t1, t2))
    t_min = t_near_axis.amax(dim=-1).clamp(min=near_plane)
    t_max = t_far_axis.amin(dim=-1)
    hit = t_max > t_min
    miss = torch.full_like(t_min, near_plane)
    return torch.where(hit, t_min, miss), torch.where(hit, t_max, miss), hit


def enlarge_aabb(aabb: Float[Tensor, "6"], factor: float) -> Float[Tensor, "6"]:
    """The box scaled by ``factor`` about its centre (nerfacc's ``_enlarge_aabb``)."""
    centre, half = (aabb[:3] + aabb[3:]) / 2, (aabb[3:] - aabb[:3]) / 2
    return torch.cat([centre - half * factor, centre + half * factor])


def cells_seen_by_cameras(
    aabbs: Float[Tensor, "levels 6"],
    resolution: int,
    camera_to_worlds: Float[Tensor, "num_cameras 3 4"],
    intrinsics: Float[Tensor, "num_cameras 4"],
    image_sizes: Float[Tensor, "num_cameras 2"],
    chunk_size: int = 2**16,
) -> Bool[Tensor, "levels resolution resolution resolution"]:
    """Which cells of a cascade of boxes some camera sees (conservative): the mask behind
    :meth:`poro_nerfstudio.sampling.occupancy_grid.OccupancyGrid.mark_invisible_cells`.

    Level ``l`` is the box ``aabbs[l]`` cut into ``resolution^3`` cells, indexed ``[l, i, j, k]`` along x, y, z.
    A cell is visible when its bounding sphere (centre ``p``, radius ``r``: half the cell's diagonal) meets
    some camera's frustum. In camera coordinates ``(x, y, -z)`` (OpenGL: the camera looks down ``-z``), with
    ``z = -(R^T (p - o))_z`` the depth,

    .. math::

        z > -r, \\qquad -\\frac{r f_x}{z_+} \\le c_x + f_x \\frac{x}{z_+} \\le W + \\frac{r f_x}{z_+}
        \\text{ (and the same in } y), \\qquad z_+ = \\max(z, r)

    so a cell straddling an image border or the camera plane counts as visible.

    Args:
        aabbs: the boxes of the levels, ``(xmin, ymin, zmin, xmax, ymax, zmax)`` each.
        resolution: cells per side and level.
        camera_to_worlds: OpenGL camera-to-world matrices (nerfstudio's ``Cameras.camera_to_worlds``).
        intrinsics: ``(fx, fy, cx, cy)`` per camera, in pixels.
        image_sizes: ``(width, height)`` per camera, in pixels.
        chunk_size: cells per batch (memory is ``chunk_size x num_cameras`` floats, a few times).
    """
    c2w = camera_to_worlds.to(aabbs)
    rot, origin = c2w[:, :3, :3], c2w[:, :3, 3]
    fx, fy, cx, cy = (intrinsics.to(aabbs)[:, i] for i in range(4))
    width, height = image_sizes.to(aabbs)[:, 0], image_sizes.to(aabbs)[:, 1]
    res = resolution
    levels, cells_per_level = aabbs.shape[0], res**3
    idx = torch.arange(cells_per_level, device=aabbs.device)
    ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], dim=-1).to(aabbs.dtype)
    visible = torch.zeros(levels, res, res, res, dtype=torch.bool, device=aabbs.device)
    for lvl in range(levels):
        aabb = aabbs[lvl]
        size = (aabb[3:] - aabb[:3]) / res
        radius = 0.5 * float(size.norm())
        flat = visible[lvl].reshape(-1)
        for start in range(0, cells_per_level, chunk_size):
            centres = aabb[:3] + (ijk[start : start + chunk_size] + 0.5) * size  # [m, 3]
            local = torch.einsum("cji,mcj->mci", rot, centres[:, None, :] - origin[None])  # R^T (p - o)
            depth = -local[..., 2]
            zpos = depth.clamp(min=radius)
            pad_x, pad_y = radius * fx / zpos, radius * fy / zpos
            u = cx + fx * local[..., 0] / zpos
            v = cy - fy * local[..., 1] / zpos
            seen = (
                (depth > -radius)
                & (u >= -pad_x) & (u <= width + pad_x)
                & (v >= -pad_y) & (v <= height + pad_y)
            )
            flat[start : start + chunk_size] = seen.any(dim=1)
    return visible
