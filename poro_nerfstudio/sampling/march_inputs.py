"""The marchers' input checks: every argument of ``march_rays`` (and the viewer's ``march_image``) checked once.

Shared by :func:`poro_nerfstudio.sampling.marching.march_rays`, :func:`~poro_nerfstudio.sampling.marching.reference_march_rays`
and :func:`poro_nerfstudio.viewer.projected_march.march_image`, which take the same arguments. Each error names the
argument, what was expected, what came and the fix.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def is_positive_int(value) -> bool:
    """An int >= 1 that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def validate_march_inputs(rays_o, rays_d, t_min, t_max, delta0, grid, jitter, cone_angle, max_samples_per_chunk,
                           shell_start=None, shell_cone_angle=0.0):
    """Raise a ValueError naming the argument and the fix for any input :func:`~poro_nerfstudio.sampling.marching.march_rays` cannot take (shared with
    :func:`poro_nerfstudio.viewer.projected_march.march_image`, which takes the same arguments)."""
    if rays_o.ndim != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(
            f"rays_o and rays_d must both have shape [num_rays, 3], got {tuple(rays_o.shape)} and "
            f"{tuple(rays_d.shape)}; flatten batch dims first, e.g. rays_o.reshape(-1, 3)."
        )
    num_rays = rays_o.shape[0]
    if t_min.shape != (num_rays,) or t_max.shape != (num_rays,):
        raise ValueError(
            f"t_min and t_max must have shape [num_rays] = [{num_rays}], got {tuple(t_min.shape)} and "
            f"{tuple(t_max.shape)}."
        )
    tensors = (rays_o, rays_d, t_min, t_max)
    if not all(x.is_floating_point() for x in tensors) or len({x.dtype for x in tensors}) != 1:
        raise TypeError(
            f"rays_o, rays_d, t_min, t_max must share one floating dtype, got {[x.dtype for x in tensors]}; "
            "cast them, e.g. t_min.to(rays_o.dtype)."
        )
    if len({x.device for x in tensors}) != 1 or (grid is not None and grid.binaries.device != rays_o.device):
        raise ValueError(
            f"rays and grid must be on one device, got rays on {rays_o.device}"
            + (f" and the grid on {grid.binaries.device}" if grid is not None else "")
            + "; move them with .to(device)."
        )
    if not (isinstance(delta0, (int, float)) and math.isfinite(delta0) and delta0 > 0):
        raise ValueError(f"delta0 must be a positive finite step length in world units, got {delta0!r}.")
    if not (isinstance(cone_angle, (int, float)) and math.isfinite(cone_angle) and cone_angle >= 0):
        raise ValueError(f"cone_angle must be a finite number >= 0 (0: uniform steps), got {cone_angle!r}.")
    if not (isinstance(shell_cone_angle, (int, float)) and math.isfinite(shell_cone_angle) and shell_cone_angle >= 0):
        raise ValueError(f"shell_cone_angle must be a finite number >= 0 (0: no shell), got {shell_cone_angle!r}.")
    if 0 < shell_cone_angle < cone_angle:
        raise ValueError(
            f"shell_cone_angle ({shell_cone_angle!r}) must be >= cone_angle ({cone_angle!r}): the shell is marched "
            "with coarser steps than the region inside it, or pass 0 for no shell."
        )
    if shell_cone_angle > cone_angle:  # a shell (equal angles: the two-phase lattice, shell_start unused)
        ok = isinstance(shell_start, Tensor) and shell_start.shape == (num_rays,) and shell_start.dtype == t_min.dtype
        if not ok or shell_start.device != t_min.device:
            raise ValueError(
                f"shell_cone_angle > cone_angle needs shell_start, a [num_rays] = [{num_rays}] tensor of t_min's dtype "
                "and device (where each ray leaves the finely resolved region), got "
                + (f"shape {tuple(shell_start.shape)}, {shell_start.dtype} on {shell_start.device}"
                   if isinstance(shell_start, Tensor) else repr(shell_start)) + "."
            )
        if num_rays > 0 and not torch.isfinite(shell_start).all():
            raise ValueError("shell_start must be finite (use the ray's t_min for a ray that starts in the shell).")
    if not is_positive_int(max_samples_per_chunk):
        raise ValueError(f"max_samples_per_chunk must be a positive int, got {max_samples_per_chunk!r}.")
    if isinstance(jitter, Tensor):
        if jitter.shape != (num_rays,):
            raise ValueError(
                f"jitter as a tensor must have shape [num_rays] = [{num_rays}], got {tuple(jitter.shape)}."
            )
        if num_rays > 0 and not ((jitter >= 0) & (jitter < 1)).all():
            raise ValueError("jitter offsets must lie in [0, 1) (a fraction of delta0), e.g. torch.rand(num_rays).")
    elif not isinstance(jitter, bool):
        raise TypeError(
            f"jitter must be a bool or a [num_rays] tensor of offsets in [0, 1), got {type(jitter).__name__}."
        )
