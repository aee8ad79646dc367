"""Where a scene is, from its training cameras: bounded or not, and the region the field resolves finely.

nerfstudio's parsers scale a real capture so that its *cameras* fill the box ``[-1, 1]^3``. What the cameras look
at can lie well outside it: on LLFF's horns (forward-facing) the subject is 4.4 units in front of cameras that span
2 units, so under nerfacto's contraction of the unit box the whole subject is squeezed into the shell
``|x| in [1.7, 2]`` of the hash grid's domain, and the grid's finest cells sit among the cameras, where nothing is.
:func:`focus_region` moves the finely resolved region onto what the cameras look at.

All of them read only camera poses and intrinsics, so a run and its ``ns-eval`` get the same answer.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import torch
from jaxtyping import Float
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras, CameraType

SCENE_BOUNDED_KEY = "poro_scene_bounded"
"""Dataset metadata key (a bool): written by :class:`poro_nerfstudio.data.datamanager.PoroDataManager`, read by the model."""
SCENE_REGION_KEY = "poro_scene_region"
"""Dataset metadata key (a 2x3 tensor, the focus cube of :func:`focus_region`, present only when there is one):
written by the datamanager, read by the model, which scales it by ``focus_margin``."""
SCENE_NEAR_KEY = "poro_scene_near"
"""Dataset metadata key (a float, :func:`focus_near_plane`): written by the datamanager, read by the model."""
SCENE_SPREAD_KEY = "poro_scene_axis_spread"
"""Dataset metadata key (a float, :func:`axis_spread` of the training cameras): written by the datamanager, read by
the model (``focus_margin``)."""
SURROUND_SPREAD = 0.1
"""An :func:`axis_spread` at least this (the axes' rms angle to the principal viewing direction about 18 degrees or
more) marks a capture that goes around its subject (an orbit, a DTU sphere cap), as opposed to a forward-facing one.
horns: 0.017; dtu_scan65: 0.31."""
SCENE_FOCAL_KEY = "poro_train_focal"
"""Dataset metadata key (a float): the training cameras' median focal length ``fx`` in pixels, at the resolution they
train at; the model renders finer cameras at that density (:mod:`poro_nerfstudio.models.training_resolution`)."""
MIN_FRONT_FRACTION = 0.9
""":func:`focus_region` trusts the focus point when at least this fraction of cameras look towards it."""
MIN_AXIS_SPREAD = 3e-3
""":func:`focus_point` trusts the focus point when the smallest eigenvalue of ``mean_i (I - d_i d_i^T)`` (the mean
squared sine of the axes' angle to that eigenvector) is at least this: about 3 degrees of spread. Nearly parallel
axes meet wherever pose noise puts them. horns: 0.017 (14 degrees of spread), dtu_scan65: 0.31."""


def pinhole_arrays(cameras: Cameras) -> Tuple[Float[Tensor, "n 3 4"], Float[Tensor, "n 4"], Float[Tensor, "n 2"]]:
    """nerfstudio ``Cameras`` as the plain arrays the samplers take: poses ``camera_to_worlds`` [n, 3, 4], intrinsics
    [n, 4] (fx, fy, cx, cy) and image sizes [n, 2] (width, height), in the cameras' pixels."""
    intrinsics = torch.cat([cameras.fx, cameras.fy, cameras.cx, cameras.cy], dim=-1)
    return cameras.camera_to_worlds, intrinsics, torch.cat([cameras.width, cameras.height], dim=-1)


def cameras_outside_box(camera_origins: Float[Tensor, "n 3"], aabb: Float[Tensor, "2 3"]) -> bool:
    """True when every camera origin lies strictly outside the axis-aligned box ``aabb`` (an object-centric scene)."""
    lo, hi = aabb[0].to(camera_origins), aabb[1].to(camera_origins)
    inside = ((camera_origins > lo) & (camera_origins < hi)).all(dim=-1)
    return bool(camera_origins.shape[0] > 0 and not inside.any())


def axis_spread(directions: Float[Tensor, "n 3"]) -> float:
    """How far the cameras' optical axes spread: the smallest eigenvalue of ``mean_i (I - d_i d_i^T)``, the mean
    squared sine of the axes' angle to the principal viewing direction (0 for parallel axes; 2/3 for axes spread
    evenly over the sphere). Float64; 0 for no cameras.

    Example: two axes 90 degrees apart, along x and y: the eigenvalues of ``mean(I - d d^T)`` are 0.5, 0.5 and 1, so
    0.5 (each is 45 degrees from the principal direction, sin^2 = 0.5).
    """
    if directions.shape[0] == 0:
        return 0.0
    d = torch.nn.functional.normalize(directions.double(), dim=-1)
    projectors = torch.eye(3, dtype=torch.float64, device=d.device) - d[:, :, None] * d[:, None, :]
    return float(torch.linalg.eigvalsh(projectors.mean(dim=0))[0])


def focus_point(
    origins: Float[Tensor, "n 3"], directions: Float[Tensor, "n 3"]
) -> tuple[Float[Tensor, "3"], Float[Tensor, ""]]:
    """The point nearest, in least squares, to every camera's optical axis, and the fraction of cameras facing it.

    .. math:: f = \\arg\\min_x \\sum_i \\|(I - d_i d_i^T)(x - o_i)\\|^2
              = \\Big(\\sum_i P_i\\Big)^{-1} \\sum_i P_i o_i, \\qquad P_i = I - d_i d_i^T

    (nerfstudio's ``focus`` centring does the same). Solved in float64. When the axes are (nearly) parallel the
    point is ill-determined (:func:`axis_spread` below :data:`MIN_AXIS_SPREAD`): then the mean
    origin is returned with a facing fraction of 0, so :func:`focus_region` falls back.
    """
    o = origins.double()
    d = torch.nn.functional.normalize(directions.double(), dim=-1)
    projectors = torch.eye(3, dtype=torch.float64, device=o.device) - d[:, :, None] * d[:, None, :]
    a = projectors.sum(dim=0)
    b = (projectors @ o[:, :, None]).sum(dim=0)[:, 0]
    if axis_spread(d) < MIN_AXIS_SPREAD:
        return origins.mean(dim=0), origins.new_zeros(())
    f = torch.linalg.solve(a, b)
    facing = (((f - o) * d).sum(dim=-1) > 0).double().mean()
    return f.to(origins.dtype), facing.to(origins.dtype)


def describe_scene(cameras: Cameras, aabb: Float[Tensor, "2 3"]) -> Dict[str, Any]:
    """The dataset metadata the model reads, from the training cameras and the parser's scene box:

    - :data:`SCENE_BOUNDED_KEY`: :func:`cameras_outside_box`;
    - :data:`SCENE_REGION_KEY`: the focus cube, :func:`focus_region`; absent when there is no trusted focus point
      or the cameras are not all pinhole (the cube reads pinhole fields of view): the model then keeps ``aabb``;
    - :data:`SCENE_NEAR_KEY`: :func:`focus_near_plane` of that cube, or 0 without one;
    - :data:`SCENE_SPREAD_KEY`: :func:`axis_spread` of the cameras' optical axes;
    - :data:`SCENE_FOCAL_KEY`: the cameras' median ``fx``.

    Each camera's larger half-field-of-view tangent is ``max(cx, W - cx) / fx`` or ``max(cy, H - cy) / fy``.
    """
    aabb = aabb.float()
    camera_to_worlds = cameras.camera_to_worlds.float()
    half_width = torch.maximum(cameras.cx, cameras.width - cameras.cx) / cameras.fx
    half_height = torch.maximum(cameras.cy, cameras.height - cameras.cy) / cameras.fy
    tan_half_fov = torch.maximum(half_width, half_height).reshape(-1).float()
    perspective = bool((cameras.camera_type == CameraType.PERSPECTIVE.value).all())
    region = focus_region(camera_to_worlds, tan_half_fov) if perspective else None
    metadata: Dict[str, Any] = {
        SCENE_BOUNDED_KEY: cameras_outside_box(camera_to_worlds[:, :3, 3], aabb),
        SCENE_NEAR_KEY: 0.0 if region is None else focus_near_plane(camera_to_worlds, region),
        SCENE_SPREAD_KEY: axis_spread(-camera_to_worlds[:, :3, 2]),  # OpenGL cameras look along -z
        SCENE_FOCAL_KEY: float(cameras.fx.reshape(-1).median()),
    }
    if region is not None:
        metadata[SCENE_REGION_KEY] = region
    return metadata


def focus_region(
    camera_to_worlds: Float[Tensor, "n 3 4"], tan_half_fov: Float[Tensor, "n"]
) -> Optional[Float[Tensor, "2 3"]]:
    """The cube the field resolves finely in an unbounded scene (contraction maps everything outside it), or None.

    When the cameras look at a common point ``f`` (:func:`focus_point`; at least :data:`MIN_FRONT_FRACTION` of them
    facing it), the cube is centred on ``f`` with half-size ``median_i |f - o_i| * median_i tan(fov_i / 2)``: the
    half-width of a median camera's view at the focus distance, so the subject of a forward-facing capture or an
    orbit falls inside it. Otherwise (cameras inside a room looking out, nearly parallel axes) None: the caller
    keeps the parser's scene box, which holds the cameras.

    ``tan_half_fov`` is each camera's larger half-field-of-view tangent.

    Example: horns under nerfstudio-data's scaling: f = (-0.18, 4.45, -0.01), 4.45 units from the cameras,
    tan = 252 / 421 = 0.60, so the cube is f +- 2.66 (the parser's box [-1, 1]^3 holds the cameras, not the horns).
    """
    origins = camera_to_worlds[:, :3, 3]
    directions = -camera_to_worlds[:, :3, 2]  # OpenGL cameras look along -z
    f, facing = focus_point(origins, directions)
    if float(facing) < MIN_FRONT_FRACTION:
        return None
    half = (f - origins).norm(dim=-1).median() * tan_half_fov.median()
    return torch.stack([f - half, f + half])


def focus_near_plane(camera_to_worlds: Float[Tensor, "n 3 4"], region: Float[Tensor, "2 3"]) -> float:
    """How far in front of the cameras the scene starts, for an unbounded scene with a focus region: the smallest
    distance from a camera to the region's cube (0 when a camera is inside it).

    .. math:: t_{near} = \\min_i \\big\\| \\max(lo - o_i, 0) + \\max(o_i - hi, 0) \\big\\|

    Nothing a camera sees is assumed nearer than the cube it looks at. Without this, a random background lets the
    first steps paint each training image on an opaque layer just in front of its camera, where no other view
    constrains it (dtu_scan65: weight at 0.2-0.4 units from the cameras, the skull 1.15 away). Where it breaks:
    content nearer to a camera than the cube (a floor running under the cameras) is clipped; pass
    ``--pipeline.model.near-plane`` then.

    Example: horns, a cube of half-size 2.66 whose front face is 1.54-1.9 units from the cameras: 1.54 (LLFF's own
    near bound for horns, scaled the same way, is 1.84).
    """
    origins = camera_to_worlds[:, :3, 3]
    lo, hi = region[0].to(origins), region[1].to(origins)
    outside = (lo - origins).clamp(min=0) + (origins - hi).clamp(min=0)
    return float(outside.norm(dim=-1).min())
