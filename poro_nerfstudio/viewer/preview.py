"""The viewer's frames: how poro-nerfacto renders a frame for nerfstudio's viewer (a mixin of the model).

nerfstudio's viewer renders whole images through ``Model.get_outputs_for_camera`` on its render thread
(:mod:`poro_nerfstudio.viewer.render_thread` tells which frame it is asking for). Every other caller (``ns-render``,
``ns-eval``, ``ns-export``) gets nerfstudio's render. The resting frame is exact, rendered in chunks with an
interrupt check before each. A moving frame, the small preview drawn while the camera moves and replaced by the
resting frame once it stops, is rendered by the model's own steps (``render_rays``) with coarser ones in their place:
a coarser step (``march(step_scale=)``), the samples found from the occupied cells (:mod:`~poro_nerfstudio.viewer.
projected_march`), the field looked up in a bake (:mod:`poro_nerfstudio.viewer.bake`) and only the visible samples
shaded (:meth:`ViewerPreview.preview_select`). The settings are arguments of that one render: the training forward
reads no viewer state. docs/design.md, "The viewer's moving frames", gives the approximations and what each keeps
exact.

Contract with the model: it is a nerfstudio ``Model`` with ``config`` (the ``viewer_*`` settings,
``skip_empty_space``, ``early_stop_eps``, ``eval_num_rays_per_chunk``), ``occupancy_grid``, ``field``,
``delta0``, ``min_weight``, ``viewer_preview_step`` and the steps ``render_rays`` and ``march``, and it lists
:class:`ViewerPreview` first among its bases, so that ``super()`` here is the render every other caller gets
(nerfstudio's, through :class:`~poro_nerfstudio.models.training_resolution.TrainingResolutionRender`).
"""

from __future__ import annotations

import time
from functools import partial
from typing import Callable, Dict, Optional

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle

from poro_nerfstudio.sampling.packed_samples import PackedSamples
from poro_nerfstudio.sampling.sample_selection import select_for_shading
from poro_nerfstudio.viewer.bake import PreviewVolume, subdivision_for
from poro_nerfstudio.viewer.projected_march import PinholeImage, march_image, pinhole_rays
from poro_nerfstudio.viewer.render_thread import (check_interrupt, current_viewer_frame, interrupts_between_chunks,
                                                  set_preview_frame_rate)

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


class ViewerPreview:
    """The model's whole-image renders for nerfstudio's viewer (the module docstring); mixed into the model."""

    @torch.no_grad()
    def get_outputs_for_camera(self, camera: Cameras, obb_box=None) -> Dict[str, Tensor]:
        """nerfstudio's whole-image render. A viewer's moving frame (:mod:`poro_nerfstudio.viewer.render_thread`: the
        small preview it draws while the camera moves, replaced by the exact frame once it rests) is marched
        ``viewer_preview_step`` times coarser and computes "normals" only if the viewer shows them; when the field
        fits the bake (``viewer_bake_vertices``, :mod:`poro_nerfstudio.viewer.bake`), its samples look the bake up
        instead of evaluating the field, samples below :data:`PREVIEW_MIN_WEIGHT` skip the colour head, and a
        pinhole frame is marched from its occupied cells in one chunk (:mod:`poro_nerfstudio.viewer.projected_march`).
        Every other caller gets nerfstudio's render, and the resting frame the same exact one. Each viewer frame sets
        the render thread's preview frame rate (``viewer_preview_fps``). Viewer frames run on ``viewer_threads`` torch
        threads, without the viewer's per-line interrupt tracer: it is checked once per chunk instead
        (:func:`~poro_nerfstudio.viewer.render_thread.interrupts_between_chunks`)."""
        frame = current_viewer_frame()
        if frame is None:
            return super().get_outputs_for_camera(camera, obb_box=obb_box)
        threads = self.config.viewer_threads if self.device.type == "cpu" else 0  # CPU threads; a GPU frame needs none
        if threads and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)  # this thread's OpenMP team only (the option's docstring says why)
        if self.config.viewer_preview_fps:
            set_preview_frame_rate(self.config.viewer_preview_fps)  # the size of the viewer's next moving frames
        with interrupts_between_chunks():  # the viewer's line tracer off; checked once per chunk instead
            if not frame.moving:
                return self._render_in_chunks(camera.generate_rays(camera_indices=0, keep_shape=True, obb_box=obb_box),
                                              self.render_rays)
            # With a bake the grid is sparse, and the frame is marched from its occupied cells (march_image).
            volume = self._preview_volume()
            image = PinholeImage.from_camera(camera) if volume is not None and obb_box is None else None
            marcher = None if image is None else partial(_march_image, grid=self.occupancy_grid, image=image)
            render = partial(self.render_rays, march=partial(self.march, step_scale=self.viewer_preview_step,
                                                              marcher=marcher),
                             select=None if volume is None else partial(self.preview_select, volume=volume),
                             with_normals="normals" in frame.shown)
            if image is None:
                return self._render_in_chunks(camera.generate_rays(camera_indices=0, keep_shape=True, obb_box=obb_box),
                                              render)
            check_interrupt()  # the frame's one chunk
            origins, directions = pinhole_rays(image)  # one chunk of the image's own rays (nerfstudio's, faster)
            bundle = RayBundle(origins=origins, directions=directions,
                               pixel_area=torch.ones(origins.shape[0], 1, device=origins.device),
                               camera_indices=torch.zeros(origins.shape[0], 1, dtype=torch.long, device=origins.device))
            bundle = bundle.to(self.device)
            outputs = render(self.collider(bundle) if self.collider is not None else bundle)
            return {k: v.view(image.height, image.width, -1) for k, v in outputs.items() if isinstance(v, Tensor)}

    def _render_in_chunks(self, bundle: RayBundle, render: Callable[[RayBundle], Dict]) -> Dict[str, Tensor]:
        """nerfstudio's chunked whole-image render (``Model.get_outputs_for_camera_ray_bundle``, the same chunks and
        outputs), with ``render`` for each chunk and the viewer's interrupt checked before each."""
        height, width = bundle.origins.shape[:2]
        chunk, device = self.config.eval_num_rays_per_chunk, bundle.directions.device
        pieces: Dict[str, list] = {}
        for start in range(0, len(bundle), chunk):
            check_interrupt()  # abandon the frame if the camera moved (render_thread)
            ray_bundle = bundle.get_row_major_sliced_ray_bundle(start, start + chunk).to(self.device)
            if self.collider is not None:
                ray_bundle = self.collider(ray_bundle)
            for name, output in render(ray_bundle).items():
                if isinstance(output, Tensor):
                    pieces.setdefault(name, []).append(output.to(device))
        return {name: torch.cat(parts).view(height, width, -1) for name, parts in pieces.items()}

    def preview_select(self, samples: PackedSamples, volume: PreviewVolume):
        """The moving frame's steps 3-4 (``select_and_evaluate``'s place): each sample looked up in the bake, kept
        while ``T >= early_stop_eps``, shaded only where its weight is at least :data:`PREVIEW_MIN_WEIGHT` (and each
        ray's largest), with the weights that keep each ray's accumulation (:func:`select_for_shading`)."""
        min_weight = max(self.min_weight, PREVIEW_MIN_WEIGHT)
        keep, logits, geo_features, weights = select_for_shading(
            volume.lookup, samples.positions, samples.ray_indices, samples.num_rays, samples.deltas, self.delta0,
            early_stop_eps=self.config.early_stop_eps, min_weight=min_weight)
        return samples.subset(keep), logits, geo_features, weights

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


def _march_image(rays_o, rays_d, t_min, t_max, step, grid, image, **steps):
    """:func:`march_image` as the model's ``marcher`` (``PoroNerfactoModel.march``), with its pair budget."""
    return march_image(rays_o, rays_d, t_min, t_max, step, grid, image,
                       max_pairs=IMAGE_MARCH_PAIRS_PER_RAY * rays_o.shape[0], **steps)
