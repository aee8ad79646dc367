"""Checks of poro-nerfacto's options, run when its config is built (``PoroNerfactoModelConfig.__post_init__``).

Each check names the flag, what was expected, what came and the fix, and raises ``ValueError`` before any setup, so a
bad value never costs a training step. Checks that need the data (a scene's ``cone_angle`` against a user's
``shell_cone_angle``) are in :func:`poro_nerfstudio.models.scene_settings.resolve_scene_settings`.
"""

from __future__ import annotations

import math

BACKGROUNDS = ("auto", "white", "black", "random", "last_sample")

FLOAT32_TINY = 1.1754943508222875e-38
"""``torch.finfo(torch.float32).tiny``: the MLE loss refuses a smaller temperature (``losses._check_temp``)."""


def check_model_config(cfg) -> None:
    """Raise ``ValueError`` naming the flag and the fix when a value of ``cfg`` (a ``PoroNerfactoModelConfig``) is
    out of its range, or two values contradict each other."""
    if cfg.delta0 is not None and not cfg.delta0 > 0:
        raise ValueError(
            f"--pipeline.model.delta0 must be a positive step length in world units, got {cfg.delta0}. "
            "Pass e.g. 0.01, or leave it unset to use the scene box diagonal / 512."
        )
    if isinstance(cfg.background_color, str) and cfg.background_color not in BACKGROUNDS:
        raise ValueError(
            f"--pipeline.model.background-color must be one of {BACKGROUNDS}, got {cfg.background_color!r}."
        )
    if cfg.loss not in ("mse", "mle"):
        raise ValueError(f"--pipeline.model.loss must be 'mse' or 'mle', got {cfg.loss!r}.")
    if not cfg.mle_temp >= FLOAT32_TINY:
        raise ValueError(
            f"--pipeline.model.mle-temp must be >= {FLOAT32_TINY:.3g} (the smallest normal float32, which the loss "
            f"divides by), got {cfg.mle_temp}; 1 is the exact likelihood, 0.01 already close to the hard minimum."
        )
    if not cfg.mle_s > 0:
        raise ValueError(f"--pipeline.model.mle-s must be > 0, got {cfg.mle_s}.")
    if not 0 < cfg.mle_eps < 0.5:
        raise ValueError(f"--pipeline.model.mle-eps must be in (0, 0.5), got {cfg.mle_eps}; try 1e-3.")
    if not (isinstance(cfg.mle_start_step, int) and cfg.mle_start_step >= 0):
        raise ValueError(f"--pipeline.model.mle-start-step must be an integer >= 0, got {cfg.mle_start_step!r}.")
    if not cfg.mle_mse_mult >= 0:
        raise ValueError(f"--pipeline.model.mle-mse-mult must be >= 0, got {cfg.mle_mse_mult}.")
    if cfg.loss == "mse" and (cfg.mle_start_step > 0 or cfg.mle_mse_mult > 0):
        raise ValueError(
            "--pipeline.model.mle-start-step and --pipeline.model.mle-mse-mult shape the MLE loss's schedule, but "
            "--pipeline.model.loss is 'mse'. Add --pipeline.model.loss mle, or drop them."
        )
    if cfg.field_activation not in ("porosity", "density"):
        raise ValueError(
            f"--pipeline.model.field-activation must be 'porosity' or 'density', got {cfg.field_activation!r}."
        )
    if cfg.field_activation == "density" and cfg.loss == "mle":
        raise ValueError(
            "--pipeline.model.field-activation density trains with --pipeline.model.loss mse only: the MLE loss's "
            "-log rho term differentiates trunc_exp's saturated gradient into e^(-15 - h) for h < -15, unbounded. "
            "Use --pipeline.model.loss mse, or the porosity activation with MLE."
        )
    if cfg.density_init not in ("nerfacto", "porosity"):
        raise ValueError(
            f"--pipeline.model.density-init must be 'nerfacto' or 'porosity', got {cfg.density_init!r}."
        )
    if not cfg.average_init_density > 0:
        raise ValueError(f"--pipeline.model.average-init-density must be > 0, got {cfg.average_init_density}.")
    if not 0 < cfg.init_accumulation < 1:
        raise ValueError(f"--pipeline.model.init-accumulation must be in (0, 1), got {cfg.init_accumulation}.")
    if cfg.min_weight is not None and not 0 <= cfg.min_weight < 1:
        raise ValueError(f"--pipeline.model.min-weight must be in [0, 1), got {cfg.min_weight}; try 1e-3.")
    if cfg.distortion_loss_mult is not None and not cfg.distortion_loss_mult >= 0:
        raise ValueError(f"--pipeline.model.distortion-loss-mult must be >= 0, got {cfg.distortion_loss_mult}.")
    if cfg.unseen_patches is not None and not (isinstance(cfg.unseen_patches, int) and cfg.unseen_patches >= 0):
        raise ValueError(f"--pipeline.model.unseen-patches must be an integer >= 0 (0: no unseen-view prior), got "
                         f"{cfg.unseen_patches}.")
    if not (isinstance(cfg.unseen_patch_size, int) and cfg.unseen_patch_size >= 2):
        raise ValueError(f"--pipeline.model.unseen-patch-size must be an integer >= 2 (a patch needs neighbouring "
                         f"pixels), got {cfg.unseen_patch_size}.")
    for name in ("unseen_extrapolation", "depth_smoothness_mult", "unseen_distortion_mult"):
        if not getattr(cfg, name) >= 0:
            raise ValueError(f"--pipeline.model.{name.replace('_', '-')} must be >= 0, got {getattr(cfg, name)}.")
    if not 0 <= cfg.early_stop_eps < 1:
        raise ValueError(f"--pipeline.model.early-stop-eps must be in [0, 1), got {cfg.early_stop_eps}.")
    if cfg.max_samples_per_ray is not None and cfg.max_samples_per_ray < 0:
        raise ValueError(f"--pipeline.model.max-samples-per-ray must be >= 0 (0: no budget), got {cfg.max_samples_per_ray}.")
    if cfg.near_plane is not None and not cfg.near_plane < cfg.far_plane:
        raise ValueError(
            f"--pipeline.model.near-plane ({cfg.near_plane}) must be below --pipeline.model.far-plane "
            f"({cfg.far_plane}): no ray would have a sample. Leave near-plane unset to follow the data."
        )
    if cfg.focus_margin is not None and not cfg.focus_margin > 0:
        raise ValueError(f"--pipeline.model.focus-margin must be > 0 (1: the focus cube itself), got {cfg.focus_margin}.")
    if not (isinstance(cfg.hash_anneal_steps, int) and cfg.hash_anneal_steps >= 0):
        raise ValueError(
            f"--pipeline.model.hash-anneal-steps must be an integer >= 0 (0: every hash level from the first "
            f"step), got {cfg.hash_anneal_steps!r}."
        )
    if cfg.hash_anneal_steps > 0 and not 1 <= cfg.hash_anneal_start_levels <= cfg.num_levels:
        raise ValueError(
            f"--pipeline.model.hash-anneal-start-levels must be between 1 and --pipeline.model.num-levels "
            f"({cfg.num_levels}), got {cfg.hash_anneal_start_levels}."
        )
    if isinstance(cfg.viewer_bake_vertices, bool) or not (
            isinstance(cfg.viewer_bake_vertices, int) and cfg.viewer_bake_vertices >= 0):
        raise ValueError("--pipeline.model.viewer-bake-vertices must be an int >= 0 (0: no bake), got "
                         f"{cfg.viewer_bake_vertices!r}.")
    if not (isinstance(cfg.viewer_preview_fps, (int, float)) and not isinstance(cfg.viewer_preview_fps, bool)
            and 0 <= cfg.viewer_preview_fps < math.inf):
        raise ValueError("--pipeline.model.viewer-preview-fps must be a number >= 0 (0: nerfstudio's 30), got "
                         f"{cfg.viewer_preview_fps!r}.")
    if not (isinstance(cfg.viewer_threads, int) and cfg.viewer_threads >= 0):
        raise ValueError(f"--pipeline.model.viewer-threads must be an integer >= 0 (0: torch's setting), got "
                         f"{cfg.viewer_threads!r}.")
    if cfg.viewer_preview_step is not None and not 1 <= cfg.viewer_preview_step < math.inf:
        raise ValueError(f"--pipeline.model.viewer-preview-step must be >= 1 (1: the exact march), got "
                         f"{cfg.viewer_preview_step}.")
    if not cfg.normals_step >= 0:
        raise ValueError(f"--pipeline.model.normals-step must be >= 0 (0: the exact gradient), got {cfg.normals_step}.")
    shell, cone = cfg.shell_cone_angle, cfg.cone_angle
    if shell is not None and not (shell == 0 or (0 < shell < math.inf and (cone is None or shell >= cone))):
        raise ValueError(
            f"--pipeline.model.shell-cone-angle ({cfg.shell_cone_angle}) must be 0 (no shell) or >= "
            f"--pipeline.model.cone-angle ({cfg.cone_angle}): the shell is never marched finer than the cube."
        )
    if cfg.occ_update_every < 1 or cfg.grid_resolution < 1:
        raise ValueError("--pipeline.model.occ-update-every and --pipeline.model.grid-resolution must be >= 1.")
