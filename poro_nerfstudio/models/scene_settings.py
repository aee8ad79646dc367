"""poro-nerfacto's settings for one scene: each option the user left at ``None`` (or ``"auto"``) resolved from the data.

A scene is *bounded* when every training camera lies outside the scene box (object-centric captures such as
Blender's; the dataparser's metadata says so, :mod:`poro_nerfstudio.data.scene`), *unbounded* otherwise. An unbounded
scene's cameras go *around* their subject when their optical axes spread (``SCENE_SPREAD_KEY`` >=
:data:`~poro_nerfstudio.data.scene.SURROUND_SPREAD`), else they *face* it. :func:`resolve_scene_settings` applies the
table below; ``docs/defaults.md`` gives the measurement behind each value.

=========================  ==================  ==================================
setting                    bounded             unbounded
=========================  ==================  ==================================
field box                  the scene box       the focus cube x ``focus_margin``
                                               (2 around, 1 facing)
``near_plane``             0.05                the cameras' distance to the focus
                                               cube (at least 0.05)
``delta0``                 box diagonal / 512  the same, of the field box
``cone_angle``             0                   1/256 around, 1/32 facing
``shell_cone_angle``       0 (no shell)        max(1/32, ``cone_angle``); 0 when
                                               equal to ``cone_angle``
``background_color``       white               random
``min_weight``             0                   1e-3
``max_samples_per_ray``    0 (no budget)       48
``eval_normals``           on                  off
``viewer_preview_step``    2                   1
``max_res``                1024                512
``distortion_loss_mult``   0                   0.01
``grid_levels``            1                   4
``camera_optimizer_mode``  off                 off
``unseen_patches``         0                   4 around, 0 facing
=========================  ==================  ==================================

Pure: reads the config and the metadata, writes neither. Where it breaks: a config value the user set always wins,
so a surround capture with ``--pipeline.model.cone-angle 0.03`` keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional

import torch
from torch import Tensor

from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY, SCENE_NEAR_KEY, SCENE_REGION_KEY, SCENE_SPREAD_KEY, SURROUND_SPREAD

DEFAULT_NEAR_PLANE = 0.05  # world units: the floor of the near plane, nerfacto's value


@dataclass(frozen=True)
class SceneSettings:
    """The resolved per-scene settings (the module docstring's table), in world units."""

    bounded: bool
    surround: bool
    """The cameras go around the subject (unused for bounded scenes)."""
    axis_spread: float
    """The spread of the training cameras' optical axes (:func:`poro_nerfstudio.data.scene.axis_spread`)."""
    region: Tensor
    """The field's box, [2, 3]: the finely resolved cube (the occupancy grid's level 0)."""
    near_plane: float
    delta0: float
    cone_angle: float
    shell_cone_angle: float
    """0: no shell (the marcher's single phase)."""
    background_color: Any
    min_weight: float
    max_samples_per_ray: int
    eval_normals: bool
    viewer_preview_step: float
    max_res: int
    distortion_loss_mult: float
    grid_levels: int
    camera_optimizer_mode: str
    unseen_patches: int
    """Unseen-view patches per step (:mod:`poro_nerfstudio.models.unseen_view_prior`); 0: no prior."""

    def describe(self, field: str, iterations: int) -> str:
        """What the model chose for this scene, as one paragraph printed when training starts (each value is a
        ``--pipeline.model.*`` option: set it to override the data's choice). ``field``: the field's resolution in
        words (the model's :meth:`~poro_nerfstudio.models.poro_nerfacto.PoroNerfactoModel.field_description`).

        Example (horns): ``Scene: unbounded, cameras facing the subject (axis spread 0.02). Finely resolved box
        [-0.4, -0.3, -1.2] to [0.4, 0.3, -0.3] (focus region x 1), contracted outside it; near plane 1.54; hash grid
        16 to 512 over 16 levels; steps of 0.0027 growing as 1/32 of the distance; ...``."""
        lo, hi = (", ".join(f"{v:.3g}" for v in corner) for corner in self.region.tolist())
        if self.bounded:
            kind, box = "bounded (every camera outside the scene box)", f"Field box [{lo}] to [{hi}], no contraction"
        else:
            facing = "around the subject" if self.surround else "facing the subject"
            kind = f"unbounded, cameras {facing} (axis spread {self.axis_spread:.2f})"
            box = f"Finely resolved box [{lo}] to [{hi}], contracted outside it ({self.grid_levels} grid levels)"
        steps = (f"steps of {self.delta0:.3g}" if self.cone_angle == 0 else
                 f"steps of {self.delta0:.3g} growing as 1/{round(1 / self.cone_angle)} of the distance")
        if self.shell_cone_angle > 0:
            steps += f" (1/{round(1 / self.shell_cone_angle)} past the box when rendering)"
        budget = f"at most {self.max_samples_per_ray} samples per ray" if self.max_samples_per_ray else "no sample budget"
        prior = (f"depth smoothness on {self.unseen_patches} unseen-view patches per step" if self.unseen_patches
                 else "no unseen-view prior")
        return (f"Scene: {kind}. {box}; near plane {self.near_plane:.3g}; {field}; {steps}; {budget}; "
                f"background {self.background_color}; distortion loss "
                f"{self.distortion_loss_mult:g}; {prior}; {iterations} iterations. Each is a --pipeline.model option "
                "(docs/defaults.md).")


def _per_scene(value, bounded: bool, if_bounded, if_unbounded):
    """``value`` when the user set it (not None), else the scene's default."""
    if value is not None:
        return value
    return if_bounded if bounded else if_unbounded


def field_region(cfg, metadata: Mapping, scene_aabb: Tensor, bounded: bool, surround: bool) -> Tensor:
    """The field's box [2, 3]: the scene box, or for an unbounded scene with ``focus_region`` the cube the cameras
    look at (the data's ``SCENE_REGION_KEY``), scaled about its centre by ``focus_margin`` (2 around, 1 facing)."""
    aabb = scene_aabb.float()
    if not bounded and cfg.focus_region and SCENE_REGION_KEY in metadata:
        view = torch.as_tensor(metadata[SCENE_REGION_KEY]).float().reshape(2, 3)
        margin = cfg.focus_margin if cfg.focus_margin is not None else (2.0 if surround else 1.0)
        centre, half = view.mean(dim=0), (view[1] - view[0]) / 2 * margin
        aabb = torch.stack([centre - half, centre + half])
    return aabb


def resolve_scene_settings(cfg, metadata: Optional[Mapping], scene_aabb: Tensor) -> SceneSettings:
    """The settings of the module docstring's table for ``cfg`` (a ``PoroNerfactoModelConfig``) on the scene the
    dataparser described in ``metadata`` (:mod:`poro_nerfstudio.data.scene`'s keys), with the scene box
    ``scene_aabb`` [2, 3]. Raises ``ValueError`` when a user's ``shell_cone_angle`` is below this scene's
    ``cone_angle`` (only reachable with ``cone_angle`` left to the data; the config checks the rest)."""
    metadata = metadata or {}
    bounded = bool(metadata.get(SCENE_BOUNDED_KEY, False)) if cfg.bounded is None else cfg.bounded
    surround = float(metadata.get(SCENE_SPREAD_KEY, 0.0)) >= SURROUND_SPREAD  # else forward-facing
    region = field_region(cfg, metadata, scene_aabb, bounded, surround)
    near_plane = cfg.near_plane
    if near_plane is None:
        data_near = float(metadata.get(SCENE_NEAR_KEY, 0.0)) if not bounded and cfg.focus_region else 0.0
        near_plane = max(DEFAULT_NEAR_PLANE, data_near)
    diagonal = float((region[1] - region[0]).norm())
    cone_angle = _per_scene(cfg.cone_angle, bounded, 0.0, 1.0 / 256 if surround else 1.0 / 32)
    shell = _per_scene(cfg.shell_cone_angle, bounded, 0.0, max(1.0 / 32, cone_angle))
    if 0 < shell < cone_angle:
        raise ValueError(
            f"--pipeline.model.shell-cone-angle ({shell}) is below this scene's cone angle ({cone_angle}): the "
            "shell is never marched finer than the cube. Raise it, pass 0 for no shell, or leave it unset."
        )
    background = None if cfg.background_color == "auto" else cfg.background_color
    camera_mode = "off" if cfg.camera_optimizer_mode == "auto" else cfg.camera_optimizer_mode
    return SceneSettings(
        bounded=bounded,
        surround=surround,
        axis_spread=float(metadata.get(SCENE_SPREAD_KEY, 0.0)),
        region=region,
        near_plane=near_plane,
        delta0=cfg.delta0 if cfg.delta0 is not None else diagonal / 512,
        cone_angle=cone_angle,
        shell_cone_angle=shell if shell > cone_angle else 0.0,
        background_color=_per_scene(background, bounded, "white", "random"),
        min_weight=_per_scene(cfg.min_weight, bounded, 0.0, 1e-3),
        max_samples_per_ray=_per_scene(cfg.max_samples_per_ray, bounded, 0, 48),
        eval_normals=_per_scene(cfg.eval_normals, bounded, True, False),
        viewer_preview_step=_per_scene(cfg.viewer_preview_step, bounded, 2.0, 1.0),
        max_res=_per_scene(cfg.max_res, bounded, 1024, 512),
        distortion_loss_mult=_per_scene(cfg.distortion_loss_mult, bounded, 0.0, 0.01),
        grid_levels=_per_scene(cfg.grid_levels, bounded, 1, 4),
        camera_optimizer_mode=camera_mode,
        unseen_patches=_per_scene(cfg.unseen_patches, bounded, 0, 4 if surround else 0),
    )
