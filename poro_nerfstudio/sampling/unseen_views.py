"""Rays of unseen views: small square patches of pinhole cameras posed between the training cameras (RegNeRF's
unobserved viewpoints, Niemeyer et al. 2022), for a prior that the training images do not constrain
(:func:`poro_nerfstudio.rendering.regularizers.depth_smoothness_loss`).

A pose is drawn as follows: a training camera ``a`` at random, one of its ``neighbours`` nearest training cameras
``b`` (by camera centre), and ``u ~ U(-extrapolation, 1 + extrapolation)``; the pose is the geodesic interpolation

.. math::

    c(u) = (1 - u)\\, c_a + u\\, c_b, \\qquad R(u) = R_a \\exp\\big(u \\log(R_a^\\top R_b)\\big),

which is quaternion slerp (nerfstudio's ``camera_utils.get_interpolated_poses``, tested against it) written with
Rodrigues' formula so that ``u`` is a tensor and may leave ``[0, 1]``: with ``extrapolation > 0`` the poses reach a
little beyond the capture's edge, where test views far from every training camera lie. The patch's camera has
``a``'s intrinsics; its top-left pixel is uniform over the image, and its rays are nerfstudio's perspective rays
(``Cameras.generate_rays``: pixel centres, OpenGL axes; tested against it).

Where it breaks: the rotation log is undefined at 180 degrees (two neighbouring cameras facing opposite ways), where
the rotation of ``b`` is taken as it is; distortion parameters and fisheye models are ignored (a patch is a pinhole
view of the scene, not of the photo); the cameras' poses are read once, so a camera optimiser's refinements do not
move the patches.
"""

from __future__ import annotations

from typing import Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor


def _skew(v: Tensor) -> Tensor:
    """[..., 3] -> the cross-product matrices [..., 3, 3]."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def rotation_log(r: Float[Tensor, "*b 3 3"]) -> Float[Tensor, "*b 3"]:
    """The axis-angle vector ``theta * axis`` of each rotation (``theta`` in [0, pi)); near 0, the first-order
    ``vee((R - R^T) / 2)``."""
    cos = ((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    vee = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1) / 2
    sin = torch.sin(theta)
    scale = torch.where(sin > 1e-6, theta / sin.clamp(min=1e-6), 1.0 + theta**2 / 6)  # theta / sin theta
    return vee * scale[..., None]


def rotation_exp(w: Float[Tensor, "*b 3"]) -> Float[Tensor, "*b 3 3"]:
    """Rodrigues' formula ``I + sin(t)/t K + (1 - cos t)/t^2 K^2``, ``K = [w]x``, ``t = |w|`` (series near 0)."""
    t = w.norm(dim=-1)[..., None, None]
    k = _skew(w)
    small = t < 1e-4
    a = torch.where(small, 1 - t**2 / 6, torch.sin(t) / t.clamp(min=1e-4))
    b = torch.where(small, 0.5 - t**2 / 24, (1 - torch.cos(t)) / (t.clamp(min=1e-4) ** 2))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def interpolate_poses(
    c2w_a: Float[Tensor, "n 3 4"], c2w_b: Float[Tensor, "n 3 4"], u: Float[Tensor, "n"]
) -> Float[Tensor, "n 3 4"]:
    """The module docstring's pose ``(R(u), c(u))`` for each pair; ``u`` 0 gives ``a``, 1 gives ``b``."""
    ra, rb = c2w_a[:, :3, :3], c2w_b[:, :3, :3]
    rel = rotation_log(ra.transpose(-1, -2) @ rb)
    rot = ra @ rotation_exp(rel * u[:, None])
    centre = c2w_a[:, :3, 3] + u[:, None] * (c2w_b[:, :3, 3] - c2w_a[:, :3, 3])
    return torch.cat([rot, centre[..., None]], dim=-1)


def nearest_cameras(centres: Float[Tensor, "n 3"], k: int) -> Int[Tensor, "n k"]:
    """Each camera's ``k`` nearest other cameras by centre (fewer cameras: all the others, ``k`` clipped)."""
    n = centres.shape[0]
    if n < 2:
        raise ValueError(f"Unseen-view patches need at least 2 training cameras to pose between, got {n}.")
    dist = torch.cdist(centres, centres)
    dist.fill_diagonal_(float("inf"))
    return dist.topk(min(k, n - 1), dim=1, largest=False).indices


def perspective_rays(
    c2w: Float[Tensor, "n 3 4"], intrinsics: Float[Tensor, "n 4"], pixels: Float[Tensor, "n p 2"]
) -> Tuple[Float[Tensor, "n p 3"], Float[Tensor, "n p 3"]]:
    """nerfstudio's perspective rays (origins, unit directions) through ``pixels`` (x, y, pixel centres at +0.5)
    of cameras ``c2w`` with ``intrinsics`` (fx, fy, cx, cy): ``d = R [(x - cx)/fx, -(y - cy)/fy, -1]``."""
    fx, fy, cx, cy = (intrinsics[:, i, None] for i in range(4))
    x, y = pixels[..., 0], pixels[..., 1]
    local = torch.stack([(x - cx) / fx, -(y - cy) / fy, -torch.ones_like(x)], dim=-1)
    directions = local @ c2w[:, :3, :3].transpose(-1, -2)
    directions = directions / directions.norm(dim=-1, keepdim=True)
    return c2w[:, None, :3, 3].expand_as(directions), directions


class UnseenViewSampler:
    """Draws square patches of rays from poses between the training cameras (module docstring).

    Args:
        camera_to_worlds: the training cameras' poses [n, 3, 4] (nerfstudio's ``Cameras.camera_to_worlds``).
        intrinsics: [n, 4] fx, fy, cx, cy; ``sizes``: [n, 2] width, height, in the same pixels.
        neighbours: how many nearest cameras a pose may be drawn towards.
        extrapolation: how far past either camera ``u`` may reach (0: between the two only).
    """

    def __init__(self, camera_to_worlds: Tensor, intrinsics: Tensor, sizes: Tensor, neighbours: int = 4,
                 extrapolation: float = 0.5) -> None:
        self.c2w = camera_to_worlds[:, :3, :4].float()
        self.intrinsics = intrinsics.float()
        self.sizes = sizes.float()
        self.neighbours = nearest_cameras(self.c2w[:, :3, 3], neighbours)
        self.extrapolation = float(extrapolation)

    def to(self, device: torch.device) -> "UnseenViewSampler":
        self.c2w, self.intrinsics, self.sizes, self.neighbours = (
            t.to(device) for t in (self.c2w, self.intrinsics, self.sizes, self.neighbours))
        return self

    def draw(self, num_patches: int, patch_size: int, generator: torch.Generator | None = None
             ) -> Tuple[Float[Tensor, "r 3"], Float[Tensor, "r 3"], Int[Tensor, "r"]]:
        """``num_patches`` patches of ``patch_size`` x ``patch_size`` rays: origins, directions and the index of the
        training camera ``a`` each was posed from (whose intrinsics it has), ``r = num_patches * patch_size**2`` rows
        in patch-major, then row-major pixel order (:func:`~poro_nerfstudio.rendering.regularizers.depth_smoothness_loss`
        reshapes them so)."""
        dev = self.c2w.device
        rand = lambda *shape: torch.rand(*shape, device=dev, generator=generator)  # noqa: E731
        n, k = self.neighbours.shape
        a = (rand(num_patches) * n).long().clamp(max=n - 1)
        b = self.neighbours[a, (rand(num_patches) * k).long().clamp(max=k - 1)]
        u = (rand(num_patches) * (1 + 2 * self.extrapolation) - self.extrapolation).to(self.c2w.dtype)
        c2w = interpolate_poses(self.c2w[a], self.c2w[b], u)
        size = self.sizes[a]
        corner = torch.floor(rand(num_patches, 2) * (size - patch_size).clamp(min=0) + 0.5)
        offsets = torch.arange(patch_size, device=dev, dtype=self.c2w.dtype) + 0.5
        ys, xs = torch.meshgrid(offsets, offsets, indexing="ij")
        grid = torch.stack([xs, ys], dim=-1).reshape(1, -1, 2)
        origins, directions = perspective_rays(c2w, self.intrinsics[a], corner[:, None, :] + grid)
        cams = a[:, None].expand(num_patches, patch_size * patch_size)
        return origins.reshape(-1, 3), directions.reshape(-1, 3), cams.reshape(-1)
