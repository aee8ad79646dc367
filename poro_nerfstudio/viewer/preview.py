"""The viewer's moving frames: how poro-nerfacto renders a frame for nerfstudio's viewer (a mixin of the model).

nerfstudio's viewer renders whole images through ``Model.get_outputs_for_camera`` on its render thread
(:mod:`poro_nerfstudio.viewer.render_thread` tells which frame it is asking for). The resting frame, and every other caller
(``ns-render``, ``ns-eval``, ``ns-export``), gets the exact render. A moving frame, the small preview drawn while
the camera moves and replaced by the resting frame once it stops, is rendered with the settings of
:class:`PreviewSettings`, held per thread, which the model's march and selection read (:meth:`ViewerPreview._preview`):
a coarser step, the field looked up in a bake (:mod:`poro_nerfstudio.viewer.bake`), the samples found from the
occupied cells (:mod:`poro_nerfstudio.viewer.projected_march`) and only the visible ones shaded
(:func:`~poro_nerfstudio.sampling.sample_selection.select_for_shading`). docs/design.md, "The viewer's moving frames", gives
the approximations and what each keeps exact.

Contract with the model: it is a nerfstudio ``Model`` with ``config`` (the ``viewer_*`` settings and
``skip_empty_space``), ``occupancy_grid``, ``field.logits_and_features`` and ``viewer_preview_step``, and it lists
:class:`ViewerPreview` before ``Model`` among its bases, so that ``super()`` here is nerfstudio's render.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Dict, Optional

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle

from poro_nerfstudio.viewer.bake import PreviewVolume, subdivision_for
from poro_nerfstudio.viewer.projected_march import PinholeImage, pinhole_rays
from poro_nerfstudio.viewer.render_thread import current_viewer_frame, interrupts_between_chunks, set_preview_frame_rate

REBAKE_AFTER = 10.0
"""A stale preview bake is retaken once this many times its own cost has passed since it was taken (so rebaking
takes at most ~1/10 of the viewer's time while training changes the grid)."""

PREVIEW_MIN_WEIGHT = 1e-2
"""A moving frame that looks up the bake runs the colour head only on samples of this weight or more (and each ray's
largest), the others' weight going to their ray's kept samples
(:func:`~poro_nerfstudio.sampling.sample_selection.select_for_shading`): on the bundled mic's 200x200 preview it halves the
colour head's samples (docs/after_training.md)."""

IMAGE_MARCH_PAIRS_PER_RAY = 16
"""A moving frame marches from the occupied cells (:func:`~poro_nerfstudio.viewer.projected_march.march_image`) while their
footprints hold at most this many (cell, pixel) pairs per ray, else ray by ray; ``march_rays`` tries ~75 candidate
steps per ray on the mic."""


@dataclass(frozen=True)
class PreviewSettings:
    """How a viewer's moving frame is rendered (``PoroNerfactoModel.get_outputs_for_camera``)."""

    step_scale: float
    """The march's step and cone angles are this many times the exact render's."""
    normals: bool
    """Whether to compute the "normals" output (it is shown)."""
    volume: Optional[PreviewVolume] = None
    """The baked field the samples look up instead of evaluating the field, or None (the field)."""
    image: Optional[PinholeImage] = None
    """The frame's pixel grid when its rays are marched as one image
    (:func:`~poro_nerfstudio.viewer.projected_march.march_image`), or None (in chunks)."""


_PREVIEW = threading.local()  # .settings: the PreviewSettings of the frame this thread renders, or None (exact)


class ViewerPreview:
    """The model's whole-image renders for nerfstudio's viewer (the module docstring); mixed into the model."""

    @torch.no_grad()
    def get_outputs_for_camera(self, camera: Cameras, obb_box=None) -> Dict[str, Tensor]:
        """nerfstudio's whole-image render. A viewer's moving frame (:mod:`poro_nerfstudio.viewer.render_thread`: the small
        preview it draws while the camera moves, replaced by the exact frame once it rests) is marched
        ``viewer_preview_step`` times coarser and computes "normals" only if the viewer shows them; when the field
        fits the bake (``viewer_bake_vertices``, :mod:`poro_nerfstudio.viewer.bake`), its samples look the bake up
        instead of evaluating the field, samples below :data:`PREVIEW_MIN_WEIGHT` skip the colour head, and a
        pinhole frame is marched from its occupied cells in one chunk (:mod:`poro_nerfstudio.viewer.projected_march`).
        Every other caller, and the resting frame, gets the exact render. Each viewer frame sets the render thread's
        preview frame rate (``viewer_preview_fps``). Viewer frames run on ``viewer_threads`` torch threads, without
        the viewer's per-line interrupt tracer: it is checked once per chunk instead
        (:func:`~poro_nerfstudio.viewer.render_thread.interrupts_between_chunks`)."""
        frame = current_viewer_frame()
        if frame is None:
            return super().get_outputs_for_camera(camera, obb_box=obb_box)
        threads = self.config.viewer_threads
        if threads and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)  # this thread's OpenMP team only (the option's docstring says why)
        if self.config.viewer_preview_fps:
            set_preview_frame_rate(self.config.viewer_preview_fps)  # the size of the viewer's next moving frames
        with interrupts_between_chunks():  # the viewer's line tracer off; get_outputs checks once per chunk
            if not frame.moving:
                return super().get_outputs_for_camera(camera, obb_box=obb_box)
            # With a bake the grid is sparse, and the frame is marched from its occupied cells (march_image).
            volume = self._preview_volume()
            image = PinholeImage.from_camera(camera) if volume is not None and obb_box is None else None
            _PREVIEW.settings = PreviewSettings(step_scale=self.viewer_preview_step, normals="normals" in frame.shown,
                                         volume=volume, image=image)
            try:
                if image is not None:  # one chunk of the image's own rays (pinhole_rays: nerfstudio's, faster)
                    origins, directions = pinhole_rays(image)
                    bundle = RayBundle(origins=origins.view(image.height, image.width, 3),
                                       directions=directions.view(image.height, image.width, 3),
                                       pixel_area=torch.ones(image.height, image.width, 1, device=origins.device),
                                       camera_indices=torch.zeros(image.height, image.width, 1, dtype=torch.long,
                                                                  device=origins.device))
                    return self.get_outputs_for_camera_ray_bundle(bundle)
                return super().get_outputs_for_camera(camera, obb_box=obb_box)
            finally:
                _PREVIEW.settings = None

    def get_outputs_for_camera_ray_bundle(self, camera_ray_bundle: RayBundle) -> Dict[str, Tensor]:
        """nerfstudio's chunked whole-image render, except a moving frame marched as one image: one chunk."""
        preview = self._preview()
        if preview is None or preview.image is None:
            return super().get_outputs_for_camera_ray_bundle(camera_ray_bundle)
        height, width = camera_ray_bundle.origins.shape[:2]
        outputs = self.forward(ray_bundle=camera_ray_bundle.flatten().to(self.device))
        return {k: v.view(height, width, -1) for k, v in outputs.items() if isinstance(v, Tensor)}

    @property
    def preview_volume(self) -> Optional[PreviewVolume]:
        """The bake the viewer's last moving frame used: None before one, when baking is off, or when the occupied
        cells did not fit ``viewer_bake_vertices``."""
        return getattr(self, "_volume", None)

    def _preview_volume(self) -> Optional[PreviewVolume]:
        """The bake moving frames look up (``viewer_bake_vertices``), taken or retaken here when due; None when off or
        too large for the budget."""
        budget = self.config.viewer_bake_vertices
        if budget <= 0 or not self.config.skip_empty_space:  # without the grid, samples fall in cells never baked
            return None
        volume, now = getattr(self, "_volume", None), time.monotonic()
        if volume is not None and (volume.is_current()
                                   or now - self._volume_taken < REBAKE_AFTER * volume.bake_seconds):
            return volume
        grid = self.occupancy_grid
        subdivisions = subdivision_for(int(grid.binaries.sum()), budget)
        volume = PreviewVolume.bake(self.field.logits_and_features, grid, subdivisions) if subdivisions else None
        self._volume, self._volume_taken = volume, now
        return volume

    @staticmethod
    def _preview() -> Optional[PreviewSettings]:
        """The preview settings of the frame this thread is rendering, or None for an exact render."""
        return getattr(_PREVIEW, "settings", None)
