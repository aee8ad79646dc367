"""poro-nerfacto's model config: every option, one or two lines each (tyro prints them as ``--help``).

Options left at ``None`` (or ``"auto"``) follow the data: :mod:`poro_nerfstudio.models.scene_settings` resolves them
per scene (bounded or not, cameras around the subject or facing it), and ``docs/defaults.md`` gives the value per
scene kind and the measurement that chose it. The values are checked when the config is built
(:mod:`poro_nerfstudio.models.config_checks`). The model is :class:`poro_nerfstudio.models.poro_nerfacto.PoroNerfactoModel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional, Type

from nerfstudio.models.base_model import ModelConfig

from poro_nerfstudio.models.config_checks import BACKGROUNDS, check_model_config
from poro_nerfstudio.models.poro_nerfacto import PoroNerfactoModel

__all__ = ["BACKGROUNDS", "PoroNerfactoModelConfig"]


@dataclass
class PoroNerfactoModelConfig(ModelConfig):
    """poro-nerfacto: a hash-grid porosity field, an occupancy grid and a log-space porosity renderer.

    Per-scene defaults (``None``/"auto") are resolved from the data (``docs/defaults.md``); the training length follows
    the data too (``PoroTrainerConfig.train_epochs``).
    """

    _target: Type = field(default_factory=lambda: PoroNerfactoModel)
    enable_collider: bool = False
    """Keep off: the model intersects rays with its own bounds (the scene box or the grid's outer cascade)."""
    eval_num_rays_per_chunk: int = 1 << 13
    """Rays per chunk when rendering a whole image (ns-eval, ns-render, the viewer). Bounds memory, not quality."""
    delta0: Optional[float] = None
    """Reference step (world units): rho is the occupied fraction of one step; rays march on its lattice. None: the
    field box's diagonal / 512. Smaller is sharper and slower."""
    near_plane: Optional[float] = None
    """No sample closer to a camera (world units). None: 0.05 bounded; unbounded, the cameras' distance to the focus
    cube (at least 0.05)."""
    far_plane: float = 1000.0
    """No sample farther (world units); unbounded scenes also end at the grid's outer cascade."""
    background_color: Literal["auto", "white", "black", "random", "last_sample"] = "auto"
    """Colour of an escaping ray, nerfstudio's semantics ("last_sample": the ray's last sample). auto: white bounded,
    random unbounded."""
    bounded: Optional[bool] = None
    """Bounded scene: no contraction, one grid level, uniform steps. None: bounded when every training camera lies
    outside the scene box."""
    use_appearance_embedding: bool = False
    """Per-image appearance codes (renders use the mean code). Off by default; on for captures whose exposure
    changes between images."""
    appearance_embedding_dim: int = 32
    """Size of the per-image appearance code, when it is on."""
    camera_optimizer_mode: Literal["auto", "off", "SO3xR3", "SE3"] = "auto"
    """Camera pose refinement. auto: off (it drifted the training poses on a 10-minute CPU run). SO3xR3 for poses you
    do not trust."""
    cone_angle: Optional[float] = None
    """Step growth with distance, ``delta = max(delta0, cone_angle * t)``. None: 0 bounded; unbounded 1/256 around
    the subject, 1/32 facing it."""
    shell_cone_angle: Optional[float] = None
    """Step growth past the finely resolved cube (rendering; training only with ``shell_in_training``); >=
    ``cone_angle``, 0 for no shell. None: 0 bounded, max(1/32, ``cone_angle``) unbounded."""
    shell_in_training: bool = False
    """Use ``shell_cone_angle`` in training too (off: training marches at ``cone_angle`` to the grid's end)."""
    # -- hash grid and MLPs
    num_levels: int = 16
    """Hash-grid levels."""
    features_per_level: int = 2
    """Features per hash-grid level."""
    log2_hashmap_size: int = 17
    """log2 of the hash table size per level (nerfacto: 19; the dense Adam step over the table costs on a CPU)."""
    min_res: int = 16
    """Coarsest hash-grid resolution."""
    max_res: Optional[int] = None
    """Finest hash-grid resolution. None: 1024 bounded, 512 unbounded."""
    hash_anneal_steps: int = 0
    """Fade the finer hash levels in over this many steps, from ``hash_anneal_start_levels`` (BARF's window). 0: off."""
    hash_anneal_start_levels: int = 4
    """Levels on at step 0 when ``hash_anneal_steps`` > 0 (1 to ``num_levels``)."""
    hidden_dim: int = 64
    """Width of the rho MLP's hidden layer."""
    geo_feat_dim: int = 15
    """Features passed from the rho MLP to the colour head."""
    num_layers_color: int = 2
    """Hidden layers of the colour MLP."""
    hidden_dim_color: int = 64
    """Width of the colour MLP."""
    sh_degree: int = 4
    """Spherical-harmonics bands of the view direction (4 bands: 16 numbers)."""
    init_accumulation: float = 0.5
    """Accumulation of a ray across the whole box at initialisation, in (0, 1); sets the rho head's bias."""
    field_activation: Literal["porosity", "density"] = "porosity"
    """The rho head: "porosity" (``rho = sigmoid(a)``) or nerfacto's "density" (``s trunc_exp(h)`` as the logit of
    the same ``tau``; MSE loss only). For the density-against-porosity study."""
    average_init_density: float = 0.01
    """nerfacto's density scale ``s`` (density activation with ``density_init`` "nerfacto")."""
    density_init: Literal["nerfacto", "porosity"] = "nerfacto"
    """The density activation's scale: nerfacto's ``average_init_density``, or "porosity": the porosity field's
    starting ``tau``."""
    # -- skipping
    skip_empty_space: bool = True
    """March only through occupied cells of the occupancy grid. False: every ``delta0`` step (for comparisons)."""
    grid_resolution: int = 64
    """Occupancy-grid cells per side and level."""
    focus_region: bool = True
    """Unbounded scenes: centre the finely resolved cube on what the training cameras look at. False: the parser's
    box."""
    focus_margin: Optional[float] = None
    """Unbounded scenes: the finely resolved cube is the focus cube scaled by this (> 0). None: 2 around the subject,
    1 facing it."""
    mark_invisible_cells: bool = False
    """Unbounded scenes: mark the grid cells no training camera sees as empty (off: it carved too early on horns)."""
    grid_levels: Optional[int] = None
    """Cascaded occupancy-grid levels. None: 1 bounded, 4 unbounded (the box x 8)."""
    occ_thre: float = 0.01
    """A cell is empty when its running max of rho at delta0 is below this (clamped to the mean, as nerfacc)."""
    occ_ema_decay: float = 0.95
    """Decay of each cell's running max per grid update."""
    occ_warmup_steps: int = 128
    """Steps during which every cell is re-evaluated at each update (nerfacc: 256)."""
    occ_update_every: int = 4
    """Update the occupancy grid every this many steps (nerfacc: 16)."""
    min_weight: Optional[float] = None
    """Drop samples whose weight in the no-grad pass is below this, in [0, 1). None: 0 bounded, 1e-3 unbounded."""
    max_samples_per_ray: Optional[int] = None
    """Samples per ray before termination; a ray with more keeps one per run of steps. 0: no budget. None: 0
    bounded, 48 unbounded."""
    early_stop_eps: float = 1e-4
    """Drop the samples after a ray's transmittance falls below this (nerfacc's value). 0: off."""
    distortion_loss_mult: Optional[float] = None
    """Weight of mip-NeRF 360's distortion loss. 0: off. None: 0 bounded, 0.01 unbounded (nerfacto: 0.002)."""
    # -- a prior for unseen views (models.unseen_view_prior)
    unseen_patches: Optional[int] = None
    """Patches rendered per step from poses between the training cameras, for the unseen-view losses below (RegNeRF's
    unobserved viewpoints). 0: off. None: 4 for cameras around the subject (dtu_scan65, 600 s: +1.5 dB), 0 facing it
    (horns: -1.7 dB) and bounded."""
    unseen_patch_size: int = 8
    """Side of each unseen-view patch in pixels (RegNeRF: 8)."""
    unseen_extrapolation: float = 0.5
    """How far past the two training cameras a patch's pose may reach, as a fraction of their distance (0: between
    them only)."""
    depth_smoothness_mult: float = 30.0
    """Weight of RegNeRF's depth smoothness on the unseen patches, on nerfacto's bounded ray coordinate (whose steps
    at the subject are ~0.1-0.2 of the world's, so RegNeRF's 0.1 on world depths is ~0.1-0.6 here). dtu_scan65, 300 s:
    1 / 10 / 30 gave +0.5 / +0.6 / +1.1 dB."""
    unseen_distortion_mult: float = 0.0
    """Weight of the distortion loss on the unseen patches' rays. 0 (off): 0.01 beside depth smoothness 1 lost 0.7 dB
    on dtu_scan65 at 300 s."""
    # -- outputs after training
    eval_normals: Optional[bool] = None
    """Outside training, also output "normals" and "depth_with_background" (ns-export reads them). None: on bounded,
    off unbounded (render cost)."""
    normals_step: float = 4.0
    """Central-difference step of the normals, in delta0; 0: the exact (autograd) gradient."""
    upsample_finer_cameras: bool = True
    """Render a camera >= 1.5x finer than the training cameras (ns-eval of full-size photos trained downscaled) at the
    training density, upsampled bilinearly (models/training_resolution.py). False: every pixel its own ray."""
    viewer_preview_step: Optional[float] = None
    """The viewer's moving frames march this many times the exact step (>= 1). None: 2 bounded, 1 unbounded."""
    viewer_bake_vertices: int = 2**21
    """The viewer's moving frames look the field up in a bake of at most this many vertices (16 float32 each);
    0: no bake."""
    viewer_preview_fps: float = 20.0
    """The frame rate nerfstudio's viewer sizes its moving preview for (nerfstudio fixes 30); 0: nerfstudio's."""
    viewer_threads: int = 1
    """torch threads on the viewer's render thread, on a CPU (a second OpenMP team beside training's); 0: torch's."""
    # -- host
    retain_freed_memory: bool = True
    """On a CPU, keep freed host memory in the process between steps (glibc only; process-wide). False: leave malloc
    alone. Not applied on other devices."""
    # -- loss
    loss: Literal["mse", "mle"] = "mse"
    """Photometric loss: "mse" on the composite, or "mle" over where each ray terminates (docs/design.md)."""
    mle_temp: float = 1.0
    """MLE temperature (> 0): 1 is the exact mixture likelihood, towards 0 the proposal's hard minimum."""
    mle_s: float = 1.0
    """MLE colour scale s (> 0) in logit units: the colour term is ||z - u||^2 / (2 s^2)."""
    mle_eps: float = 1e-3
    """MLE clamp (0 < eps < 0.5) that keeps logit(C_gt) finite on pure white or black pixels."""
    mle_start_step: int = 0
    """With "mle": train with MSE before this step (a warm start). 0: MLE from the first step."""
    mle_mse_mult: float = 0.0
    """With "mle": the loss is MLE + this x MSE from ``mle_start_step`` on (~100 makes the two terms alike)."""

    def __post_init__(self) -> None:
        check_model_config(self)
