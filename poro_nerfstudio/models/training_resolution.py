r"""Whole-image renders of cameras finer than the training cameras: at the training cameras' pixel density, upsampled.

A capture trained on downscaled images (``--pipeline.datamanager.train-max-side``: DTU's 1600x1200 photos train at
800x600) is evaluated by ``ns-eval`` at its own size, 4x the pixels the field was fitted to. The field holds no detail
finer than its training pixels, so rendering every full-size pixel costs 4x the time for an image that is nearly
the bilinear upsampling of the render at the training density. :class:`TrainingResolutionRender` renders a camera
whose focal length in pixels is at least :data:`UPSAMPLE_FROM` times the training cameras' median at
``2^-k`` of its size (``k = round(log2(fx / fx_train))``), then upsamples every image output bilinearly
(``torch.nn.functional.interpolate``, half-pixel centres: nerfstudio's pixel centres) to the size asked for.

What it keeps exact: the size and the camera of every output; colours stay in [0, 1] (a bilinear weight is convex).
What it approximates: each full-size pixel is the bilinear mix of its 4 nearest training-density pixels instead of
its own ray; the cost on dtu_scan65_full is measured in ``docs/real_captures.md``. The viewer's frames are not
touched (the viewer picks its own sizes). Off with ``--pipeline.model.upsample-finer-cameras False``.
"""

from __future__ import annotations

import copy
import math
from typing import Dict

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras

from poro_nerfstudio.data.scene import SCENE_FOCAL_KEY

UPSAMPLE_FROM = 1.5
"""A camera is rendered at the training density when its ``fx`` is at least this times the training cameras'."""


def render_scale(fx: float, train_fx: float) -> float:
    """The factor ``2^-k`` at which a camera of focal length ``fx`` (px) renders, for training cameras of ``train_fx``:
    1 below :data:`UPSAMPLE_FROM`, else ``2^-round(log2(fx / train_fx))``. Example: 1600x1200 photos trained at
    800x600: 0.5."""
    if train_fx <= 0 or fx < UPSAMPLE_FROM * train_fx:
        return 1.0
    return 2.0 ** -round(math.log2(fx / train_fx))


def upsample_outputs(outputs: Dict[str, Tensor], height: int, width: int) -> Dict[str, Tensor]:
    """Every ``[h, w, c]`` floating-point output resized bilinearly to ``[height, width, c]`` (others as they are)."""
    out = {}
    for name, value in outputs.items():
        if isinstance(value, Tensor) and value.dim() == 3 and value.is_floating_point():
            value = torch.nn.functional.interpolate(value.permute(2, 0, 1)[None], size=(height, width),
                                                    mode="bilinear", align_corners=False)[0].permute(1, 2, 0)
        out[name] = value
    return out


class TrainingResolutionRender:
    """Mixed into the model after the viewer's mixin (which renders the viewer's frames itself and passes every other
    call on), before nerfstudio's ``Model``: ``get_outputs_for_camera`` of the module docstring. Reads the model's
    ``config.upsample_finer_cameras`` and the training cameras' focal length from its metadata."""

    @torch.no_grad()
    def get_outputs_for_camera(self, camera: Cameras, obb_box=None) -> Dict[str, Tensor]:
        train_fx = float((self.kwargs.get("metadata") or {}).get(SCENE_FOCAL_KEY, 0.0))
        scale = render_scale(float(camera.fx.reshape(-1)[0]), train_fx)
        if scale == 1.0 or not self.config.upsample_finer_cameras:
            return super().get_outputs_for_camera(camera, obb_box=obb_box)
        height, width = int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0])
        coarse = copy.deepcopy(camera)
        coarse.rescale_output_resolution(scale)
        return upsample_outputs(super().get_outputs_for_camera(coarse, obb_box=obb_box), height, width)
