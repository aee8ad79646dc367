"""poro-nerfacto: nerfacto with the porosity model of ``docs/design.md`` and no proposal networks.

One training step, for a batch of rays:

1. intersect the rays with the scene box (bounded scenes) or the outer cascade of the occupancy grid (unbounded);
2. march each ray on the ``delta0`` lattice, jittered in training, keeping only samples whose midpoints fall in
   occupied cells of the occupancy grid (:mod:`poro_nerfstudio.occupancy`); a ray with more samples than
   ``max_samples_per_ray`` keeps one per run of consecutive samples, with the run's length (``thin_samples``);
3. early termination: a no-grad pass of the rho head finds where each ray's transmittance falls below
   ``early_stop_eps``; the samples after that are dropped before anything is differentiated;
4. the rho head (with grad) gives the logits ``a`` of the survivors, and the colour head runs on the survivors only;
5. the porosity renderer (:mod:`poro_nerfstudio.transmittance`, :mod:`poro_nerfstudio.compositing`) composites them in log space;
6. the loss is MSE on the composite or the MLE loss over termination events (:mod:`poro_nerfstudio.losses`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type

import torch
from jaxtyping import Float
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.models.base_model import Model, ModelConfig
from nerfstudio.utils import colormaps

from poro_nerfstudio import compositing, host_memory, losses, regularizers
from poro_nerfstudio.scene import SCENE_BOUNDED_KEY, SCENE_NEAR_KEY, SCENE_REGION_KEY, SCENE_SPREAD_KEY, SURROUND_SPREAD
from poro_nerfstudio.field import PoroField, initial_logit
from poro_nerfstudio.geometry import ray_aabb_intersect
from poro_nerfstudio.marching import march_rays
from poro_nerfstudio.occupancy import OccupancyGrid
from poro_nerfstudio.sample_selection import select_samples, thin_samples
from poro_nerfstudio.transmittance import weights_from_logits_packed

BACKGROUNDS = ("auto", "white", "black", "random", "last_sample")
DEFAULT_NEAR_PLANE = 0.05  # world units: the floor of the near plane, nerfacto's value
USEFUL_WEIGHT = 1e-4  # a sample "counts" when its weight is above this: the same as nerfacc's early-stop transmittance


@dataclass
class PoroNerfactoModelConfig(ModelConfig):
    """poro-nerfacto: a hash-grid porosity field, an occupancy grid and a log-space porosity renderer.

    Per-scene defaults. Fields left at ``None`` (or ``"auto"``) follow the data: a scene is *bounded* when every
    training camera lies outside the scene box (object-centric synthetic captures such as Blender's), *unbounded*
    otherwise (real captures, which nerfstudio's parsers scale so that the cameras fill the box):

    ================================  ===================  ====================  ==========================================
    field                             bounded              unbounded             chosen by
    ================================  ===================  ====================  ==========================================
    contraction (``bounded``)         off                  nerfacto's (inf norm) the data's extent
    finely resolved cube              the scene box        ``focus_region``      what the cameras look at
    ``focus_margin``                  (unused)             2 around, 1 facing    dtu_scan65 and horns at 300 s
    ``near_plane``                    0.05                 distance to the cube  dtu_scan65: no wall before the cameras
    ``grid_levels``                   1                    4 (box x 8)           nerfacc's cascade for unbounded scenes
    ``cone_angle``                    0                    1/256                 instant-ngp
    ``background_color``              white                random                horns, 300 s: +1.4 dB over white
    ``min_weight``                    0                    1e-3                  nerfacc's ``alpha_thre``'s role
    ``max_samples_per_ray``           0 (no budget)        48                    horns: 10 s per step without it
    ================================  ===================  ====================  ==========================================

    The training length follows the data too (``PoroTrainerConfig.train_epochs``).
    """

    _target: Type = field(default_factory=lambda: PoroNerfactoModel)
    enable_collider: bool = False
    """The model intersects rays with its own bounds (the scene box or the grid's outer cascade); keep this off."""
    eval_num_rays_per_chunk: int = 1 << 13
    """Rays per chunk when rendering a whole image (ns-eval, ns-render). Bounds memory, not quality."""
    delta0: Optional[float] = None
    """Reference step length: rho is the occupied fraction of one such step, and rays are marched on its lattice.
    None: the scene box diagonal / 512 (0.0101 for the Blender box). Must be > 0. Smaller is sharper and slower."""
    near_plane: Optional[float] = None
    """No sample closer to the camera than this (world units). None: 0.05 for bounded scenes; for unbounded ones
    with a focus region, the smallest distance from a camera to that cube
    (:func:`poro_nerfstudio.scene.focus_near_plane`: 0.59 on dtu_scan65, 1.54 on horns), at least 0.05."""
    far_plane: float = 1000.0
    """No sample farther than this (world units); unbounded scenes are also limited by the grid's outer cascade."""
    background_color: Literal["auto", "white", "black", "random", "last_sample"] = "auto"
    """Colour a ray shows when it escapes, with nerfstudio's semantics ("random": a random colour per ray in
    training, black in evaluation; "last_sample": the colour of the ray's last sample, as nerfacto on real data).
    auto: "white" for bounded scenes (Blender data composites its RGBA images on white), "random" for unbounded ones
    (a real image has no background: a random colour can only be matched by an opaque ray, and opaque rays
    terminate early; on horns at 300 s it gave 19.4 dB against 18.0 with white, docs/real_captures.md)."""
    bounded: Optional[bool] = None
    """Bounded scene (no contraction, one grid level, uniform steps). None: follow the data, i.e. bounded when every
    training camera lies outside the scene box (object-centric captures such as Blender's)."""
    use_appearance_embedding: bool = False
    """Per-image appearance codes (nerfacto's real-capture default; renders use the mean code). Off: in 300 s on
    horns 23.4 dB without them against 23.0 with (4 test views), on dtu_scan65 18.6 against 17.1 at 600 s (7 views),
    where a training view rendered with the mean code fell from 28 dB (its batches, own code) to 21.4
    (docs/real_captures.md). Turn it on for captures whose exposure changes between images."""
    appearance_embedding_dim: int = 32
    """Size of the per-image appearance code, when it is on."""
    camera_optimizer_mode: Literal["auto", "off", "SO3xR3", "SE3"] = "auto"
    """Camera pose refinement. auto: off (nerfacto's default is SO3xR3). In a 10-minute CPU run on dtu_scan65 it
    turned the training poses by up to 3.3 degrees in 150 s, and a training view rendered from its own pose fell from
    21.1 to 16.2 dB: test views, which keep their poses, pay for the drift. Turn it on for poses you do not trust."""
    cone_angle: Optional[float] = None
    """Step growth with distance, ``delta = max(delta0, cone_angle * t)``. None: 0 for bounded scenes (uniform
    steps), 1/256 for unbounded ones (as instant-ngp). The compositing is step-aware, so results stay consistent."""
    # -- hash grid and MLPs
    num_levels: int = 16
    """Hash-grid levels."""
    features_per_level: int = 2
    """Features per hash-grid level."""
    log2_hashmap_size: int = 17
    """log2 of the hash table size per level. 2^17 (not nerfacto's 2^19): on a CPU the dense Adam step over the
    table is a fixed cost per iteration, and 2^17 rows per level suffice for 200-400 px bounded scenes."""
    min_res: int = 16
    """Coarsest grid resolution."""
    max_res: int = 1024
    """Finest grid resolution. Bounded 200-400 px scenes need no more than about 2x the image size."""
    hidden_dim: int = 64
    """Width of the rho MLP's hidden layer. 64 and ``hidden_dim_color`` 64, measured against 32 and 32 at equal training
    time (``benchmarks/variants.py widths``): 32 is ahead at 2-5 minutes on lego_200, behind by 0.3-0.6 dB at 5-10
    minutes on mic_200, level at 10 minutes on lego_200."""
    geo_feat_dim: int = 15
    """Features passed from the rho MLP to the colour head."""
    num_layers_color: int = 2
    """Hidden layers of the colour MLP."""
    hidden_dim_color: int = 64
    """Width of the colour MLP."""
    sh_degree: int = 4
    """Spherical-harmonics bands for the view direction (4 bands: 16 numbers)."""
    init_accumulation: float = 0.5
    """Accumulation of a ray crossing the whole box at initialisation; sets the rho head's bias. In (0, 1)."""
    # -- skipping
    skip_empty_space: bool = True
    """March only through occupied cells of the occupancy grid. False: uniform sampling, every ``delta0`` step between
    the ray's bounds (the grid is neither read nor updated); for comparisons: on lego_200 it evaluates 19x more
    samples per ray and renders 13x slower (benchmarks/results/skipping.md)."""
    grid_resolution: int = 64
    """Occupancy grid cells per side and level. 64 (not nerfacc's 128): a warm-up update evaluates every cell, which
    costs 8x more at 128^3 on a CPU; at 64 a cell is about 4.6 delta0 wide on the Blender box."""
    focus_region: bool = True
    """Unbounded scenes: centre the finely resolved cube (the field's contraction and the occupancy grid's inner
    cascade) on what the training cameras look at, sized to their view there (:func:`poro_nerfstudio.scene.
    focus_region`), instead of the parser's box, which nerfstudio fits to the cameras. False: the parser's box."""
    focus_margin: Optional[float] = None
    """Unbounded scenes with a focus region: the finely resolved cube is the focus cube (a median view's width at
    the focus distance, :func:`poro_nerfstudio.scene.focus_region`) scaled by this about its centre; the near plane
    still follows the focus cube. Must be > 0. None: 2 for captures that go around their subject
    (:func:`poro_nerfstudio.scene.axis_spread` >= :data:`poro_nerfstudio.scene.SURROUND_SPREAD`), 1 for
    forward-facing ones. Chosen at 300 s on 7 test views of dtu_scan65 (spread 0.31: 18.6 / 21.6 / 20.4 dB with 1 / 2
    / 3) and 4 of horns (spread 0.017: 23.4 / 22.2 / 20.6 dB with 1 / 2 / 4); two scenes, so the threshold between
    them is a guess (docs/real_captures.md)."""
    mark_invisible_cells: bool = False
    """Unbounded scenes: mark the occupancy-grid cells no training camera sees as empty, never evaluated
    (:meth:`OccupancyGrid.mark_invisible_cells`). Off: on horns at 600 s it gave 10.37 dB on 2 test views against
    15.04 dB without (1,489 vs 552 rays/s, 71 vs 231 samples per ray; docs/real_captures.md); the grid's threshold,
    clamped to the mean occupancy of the visible cells only, then carves too early."""
    grid_levels: Optional[int] = None
    """Cascaded occupancy-grid levels. None: 1 for bounded scenes, 4 for unbounded ones."""
    occ_thre: float = 0.01
    """A cell is empty when its running max of rho at delta0 is below this (clamped to the mean, as nerfacc)."""
    occ_ema_decay: float = 0.95
    """Decay of each cell's running max per grid update."""
    occ_warmup_steps: int = 128
    """Steps during which every cell is re-evaluated at each update (nerfacc: 256; CPU runs are short)."""
    occ_update_every: int = 4
    """Update the occupancy grid every this many steps. 4, not nerfacc's 16: the grid's running max decays once per
    update, so updating 4x as often carves out empty space sooner, which matters on a CPU, where the first steps
    with a dense grid are slow (lego_200, equal time: +1.9 dB at 30 s, +0.4 dB at 600 s;
    benchmarks/results/warmup.md)."""
    min_weight: Optional[float] = None
    """Drop samples whose compositing weight, from the no-grad pass, is below this, in training and rendering alike
    (:mod:`poro_nerfstudio.sample_selection`); 0 keeps them. None: 0 for bounded scenes, 1e-3 for unbounded ones,
    where it drops the faint tail of each ray that matters little to its pixel (nerfacc's ``alpha_thre`` plays the
    same part)."""
    max_samples_per_ray: Optional[int] = None
    """Sample budget per ray, before termination (:func:`poro_nerfstudio.sample_selection.thin_samples`): a ray
    that marches through more occupied steps keeps one in every ``ceil(N / budget)``, standing for its run, a
    coarser quadrature of the same ray. It binds while the occupancy grid is dense (an unbounded scene's first
    minutes: 360-665 steps per ray on horns, 10 s per step without it). 0 disables it. None: 48 for unbounded
    scenes (nerfacto's number of NeRF samples), 0 for bounded ones (their grid carves within seconds)."""
    early_stop_eps: float = 1e-4
    """Drop the samples after a ray's transmittance falls below this (nerfacc's early-stop value). 0 disables it."""
    distortion_loss_mult: float = 0.0
    """Weight of mip-NeRF 360's distortion loss on the composited samples (:mod:`poro_nerfstudio.regularizers`),
    which gathers each ray's weight into a short interval. 0: off. nerfacto uses 0.002; on dtu_scan65 it lowered
    the evaluated samples per ray by ~5% at 100-150 steps, at the same training PSNR (docs/real_captures.md)."""
    # -- host
    retain_freed_memory: bool = True
    """Keep freed host memory in the process for the next step instead of returning it to the OS (glibc only; see
    :mod:`poro_nerfstudio.host_memory`): on a CPU each step otherwise faults in its tensors' pages afresh. Measured
    on lego_200 (benchmarks/results/host_memory.md). Process-wide, applied when the model is built; no effect
    without glibc. False: leave malloc as it is."""
    # -- loss
    loss: Literal["mse", "mle"] = "mse"
    """Photometric loss: "mse" on the composited colour, or "mle", the maximum-likelihood loss over where each ray
    terminates (docs/design.md §2)."""
    mle_temp: float = 1.0
    """MLE temperature (> 0): 1 is the exact mixture likelihood, towards 0 the proposal's hard minimum."""
    mle_s: float = 1.0
    """MLE colour scale s (> 0) in logit units: the colour term is ||z - u||^2 / (2 s^2)."""
    mle_eps: float = 1e-3
    """MLE clamp (0 < eps < 0.5) that keeps logit(C_gt) finite on pure white or black pixels."""

    def __post_init__(self) -> None:
        if self.delta0 is not None and not self.delta0 > 0:
            raise ValueError(
                f"--pipeline.model.delta0 must be a positive step length in world units, got {self.delta0}. "
                "Pass e.g. 0.01, or leave it unset to use the scene box diagonal / 512."
            )
        if isinstance(self.background_color, str) and self.background_color not in BACKGROUNDS:
            raise ValueError(
                f"--pipeline.model.background-color must be one of {BACKGROUNDS}, got {self.background_color!r}."
            )
        if self.loss not in ("mse", "mle"):
            raise ValueError(f"--pipeline.model.loss must be 'mse' or 'mle', got {self.loss!r}.")
        if not self.mle_temp > 0:
            raise ValueError(f"--pipeline.model.mle-temp must be > 0, got {self.mle_temp}; 1 is the exact likelihood.")
        if not self.mle_s > 0:
            raise ValueError(f"--pipeline.model.mle-s must be > 0, got {self.mle_s}.")
        if not 0 < self.mle_eps < 0.5:
            raise ValueError(f"--pipeline.model.mle-eps must be in (0, 0.5), got {self.mle_eps}; try 1e-3.")
        if not 0 < self.init_accumulation < 1:
            raise ValueError(f"--pipeline.model.init-accumulation must be in (0, 1), got {self.init_accumulation}.")
        if self.min_weight is not None and not 0 <= self.min_weight < 1:
            raise ValueError(f"--pipeline.model.min-weight must be in [0, 1), got {self.min_weight}; try 1e-3.")
        if not self.distortion_loss_mult >= 0:
            raise ValueError(f"--pipeline.model.distortion-loss-mult must be >= 0, got {self.distortion_loss_mult}.")
        if not 0 <= self.early_stop_eps < 1:
            raise ValueError(f"--pipeline.model.early-stop-eps must be in [0, 1), got {self.early_stop_eps}.")
        if self.max_samples_per_ray is not None and self.max_samples_per_ray < 0:
            raise ValueError(f"--pipeline.model.max-samples-per-ray must be >= 0 (0: no budget), got {self.max_samples_per_ray}.")
        if self.near_plane is not None and not self.near_plane < self.far_plane:
            raise ValueError(
                f"--pipeline.model.near-plane ({self.near_plane}) must be below --pipeline.model.far-plane "
                f"({self.far_plane}): no ray would have a sample. Leave near-plane unset to follow the data."
            )
        if self.focus_margin is not None and not self.focus_margin > 0:
            raise ValueError(f"--pipeline.model.focus-margin must be > 0 (1: the focus cube itself), got {self.focus_margin}.")
        if self.occ_update_every < 1 or self.grid_resolution < 1:
            raise ValueError("--pipeline.model.occ-update-every and --pipeline.model.grid-resolution must be >= 1.")


def lpips_weights_available() -> bool:
    """Whether torchvision's AlexNet weights, which torchmetrics' LPIPS needs, are already on this machine."""
    checkpoints = Path(torch.hub.get_dir()) / "checkpoints"
    return any(checkpoints.glob("alexnet-owt-*.pth"))


class PoroNerfactoModel(Model):
    """The poro-nerfacto model. See the module docstring for one step."""

    config: PoroNerfactoModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        cfg = self.config
        if cfg.retain_freed_memory:
            host_memory.retain_freed_memory()
        metadata = self.kwargs.get("metadata") or {}
        self.bounded = bool(metadata.get(SCENE_BOUNDED_KEY, False)) if cfg.bounded is None else cfg.bounded
        aabb = self.scene_box.aabb.float()
        if not self.bounded and cfg.focus_region and SCENE_REGION_KEY in metadata:
            view = torch.as_tensor(metadata[SCENE_REGION_KEY]).float().reshape(2, 3)
            surround = float(metadata.get(SCENE_SPREAD_KEY, 0.0)) >= SURROUND_SPREAD
            margin = cfg.focus_margin if cfg.focus_margin is not None else (2.0 if surround else 1.0)
            centre, half = view.mean(dim=0), (view[1] - view[0]) / 2 * margin
            aabb = torch.stack([centre - half, centre + half])
        self._setup_region = aabb.clone()
        self.register_load_state_dict_post_hook(PoroNerfactoModel._check_loaded_region)
        self.near_plane = cfg.near_plane
        if self.near_plane is None:
            data_near = float(metadata.get(SCENE_NEAR_KEY, 0.0)) if not self.bounded and cfg.focus_region else 0.0
            self.near_plane = max(DEFAULT_NEAR_PLANE, data_near)
        diagonal = float((aabb[1] - aabb[0]).norm())
        self.delta0 = cfg.delta0 if cfg.delta0 is not None else diagonal / 512
        self.cone_angle = self._per_scene(cfg.cone_angle, 0.0, 1.0 / 256)
        background = None if cfg.background_color == "auto" else cfg.background_color
        self.background_color = self._per_scene(background, "white", "random")
        self.min_weight = self._per_scene(cfg.min_weight, 0.0, 1e-3)
        self.max_samples_per_ray = self._per_scene(cfg.max_samples_per_ray, 0, 48)
        use_appearance = cfg.use_appearance_embedding
        camera_mode = cfg.camera_optimizer_mode
        if camera_mode == "auto":
            camera_mode = "off"
        self.camera_optimizer = CameraOptimizerConfig(mode=camera_mode).setup(
            num_cameras=self.num_train_data, device="cpu"
        )
        self.field = PoroField(
            aabb=aabb,
            num_levels=cfg.num_levels,
            features_per_level=cfg.features_per_level,
            log2_hashmap_size=cfg.log2_hashmap_size,
            min_res=cfg.min_res,
            max_res=cfg.max_res,
            hidden_dim=cfg.hidden_dim,
            geo_feat_dim=cfg.geo_feat_dim,
            num_layers_color=cfg.num_layers_color,
            hidden_dim_color=cfg.hidden_dim_color,
            sh_degree=cfg.sh_degree,
            spatial_distortion=None if self.bounded else SceneContraction(order=float("inf")),
            num_images=self.num_train_data if use_appearance else 0,
            appearance_embedding_dim=cfg.appearance_embedding_dim,
            logit_bias=initial_logit(diagonal, self.delta0, cfg.init_accumulation),
        )
        levels = self._per_scene(cfg.grid_levels, 1, 4)
        self.occupancy_grid = OccupancyGrid(aabb=aabb.flatten(), resolution=cfg.grid_resolution, levels=levels)
        # The marcher's outer bound: the scene box, or the grid's outermost cascade (2^(levels-1) times the box).
        centre, half = (aabb[0] + aabb[1]) / 2, (aabb[1] - aabb[0]) / 2 * 2 ** (levels - 1)
        self.register_buffer("march_aabb", torch.cat([centre - half, centre + half]), persistent=False)

        from torchmetrics.functional import structural_similarity_index_measure
        from torchmetrics.image import PeakSignalNoiseRatio

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = structural_similarity_index_measure
        # LPIPS only where its weights are already here: never download, never crash, never checkpoint it
        # (it lives in a plain dict, outside the module tree, so it is not in the state dict).
        self._lpips: dict = {}
        if lpips_weights_available():
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self._lpips["net"] = LearnedPerceptualImagePatchSimilarity(normalize=True)

    def _per_scene(self, value, bounded, unbounded):
        """``value`` when the user set it (not None), else the default of the class docstring's table for this scene."""
        if value is not None:
            return value
        return bounded if self.bounded else unbounded

    @staticmethod
    def _check_loaded_region(module: "PoroNerfactoModel", incompatible_keys) -> None:
        """A checkpoint's field box must be the one this setup derived from the data (``delta0``, the marcher's
        bounds and the near plane follow from it and are not saved)."""
        loaded = module.field.aabb
        if not torch.allclose(loaded.cpu(), module._setup_region.cpu(), atol=1e-5):
            raise ValueError(
                f"This checkpoint's scene region {loaded.flatten().tolist()} differs from the one derived from the "
                f"data now {module._setup_region.flatten().tolist()}: it was trained with other data or an older "
                "poro-nerfacto. Load it with the data and the region options it was trained with: checkpoints of "
                "unbounded scenes trained before the focus margin existed need --pipeline.model.focus-margin "
                "1, from before the focus region --pipeline.model.focus-region False."
            )

    # -- nerfstudio hooks -------------------------------------------------------------------------------------------
    def get_param_groups(self) -> Dict[str, List[Parameter]]:
        param_groups = {"fields": list(self.field.parameters())}
        self.camera_optimizer.get_param_groups(param_groups=param_groups)
        return param_groups

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        def update_occupancy_grid(step: int) -> None:
            if not self.config.skip_empty_space:
                return
            self.occupancy_grid.update_every_n_steps(
                step=step,
                rho_fn=self.field.rho,
                occ_thre=self.config.occ_thre,
                ema_decay=self.config.occ_ema_decay,
                warmup_steps=self.config.occ_warmup_steps,
                n=self.config.occ_update_every,
            )

        if self.config.skip_empty_space and not self.bounded and self.config.mark_invisible_cells:
            cameras = training_callback_attributes.pipeline.datamanager.train_dataset.cameras
            self.occupancy_grid.mark_invisible_cells(
                cameras.camera_to_worlds,
                torch.cat([cameras.fx, cameras.fy, cameras.cx, cameras.cy], dim=-1),
                torch.cat([cameras.width, cameras.height], dim=-1),
            )
        return [
            TrainingCallback(
                where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                update_every_num_iters=1,
                func=update_occupancy_grid,
            )
        ]

    def background(self, num_rays: int, device: torch.device) -> Float[Tensor, "num_rays 3"]:
        """The background each ray shows when it escapes (nerfstudio's semantics for "random")."""
        bg = self.background_color
        if bg == "random" and self.training:
            # One colour per ray, used for the prediction and the target alike: nerfstudio's "random" semantics
            # (blend_background_for_loss_computation) written as an ordinary per-ray background tensor.
            return torch.rand(num_rays, 3, device=device)
        if bg in ("last_sample", "random"):
            bg = "black"  # last_sample: replaced by the samples' colours in get_outputs; black for rays with none
        return compositing.get_background_color(bg, (num_rays, 3), device).expand(num_rays, 3)

    @staticmethod
    def _select(keep: Optional[Tensor], *tensors: Tensor) -> Tuple[Tensor, ...]:
        return tensors if keep is None else tuple(t[keep] for t in tensors)

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor | dict]:
        if self.training:
            self.camera_optimizer.apply_to_raybundle(ray_bundle)
        rays_o = ray_bundle.origins.reshape(-1, 3)
        rays_d = ray_bundle.directions.reshape(-1, 3)
        num_rays = rays_o.shape[0]
        device = rays_o.device
        camera_indices = ray_bundle.camera_indices.reshape(-1) if ray_bundle.camera_indices is not None else None

        with torch.no_grad():
            t_min, t_max, hit = ray_aabb_intersect(rays_o, rays_d, self.march_aabb)
            t_min = t_min.clamp(min=self.near_plane)
            t_max = torch.where(hit, t_max.clamp(max=self.config.far_plane), t_min)
            jitter = torch.rand(num_rays, device=device) if self.training else False
            t_starts, t_ends, ray_indices = march_rays(
                rays_o, rays_d, t_min, t_max, self.delta0,
                grid=self.occupancy_grid if self.config.skip_empty_space else None, jitter=jitter,
                cone_angle=self.cone_angle,
            )
            num_marched = ray_indices.shape[0]
            marched_indices = ray_indices
            deltas = t_ends - t_starts
            t_mids = (t_starts + t_ends) / 2
            thinned = thin_samples(
                ray_indices, t_starts, t_ends, num_rays, self.max_samples_per_ray, jitter=self.training
            )
            if thinned is not None:
                rep, deltas, t_starts, t_ends = thinned
                ray_indices, t_mids = ray_indices[rep], t_mids[rep]
            positions = rays_o[ray_indices] + rays_d[ray_indices] * t_mids[:, None]
        # A no-grad pass of the rho head, in rounds, finds where each ray terminates (sample_selection); only the
        # survivors are evaluated again, with autograd in training (the backward pass is the expensive part).
        keep = select_samples(
            self.field.logits, positions, ray_indices, num_rays, deltas, self.delta0,
            early_stop_eps=self.config.early_stop_eps, min_weight=self.min_weight,
        )
        ray_indices, deltas, t_mids, positions, t_starts, t_ends = self._select(
            keep, ray_indices, deltas, t_mids, positions, t_starts, t_ends
        )
        logits, geo_features = self.field.logits_and_features(positions)
        weights, transmittance = weights_from_logits_packed(
            logits, ray_indices, num_rays, deltas=deltas, delta0=self.delta0
        )
        colour_logits = self.field.colour_logits(
            geo_features, rays_d[ray_indices], camera_indices[ray_indices] if camera_indices is not None else None
        )
        background = self.background(num_rays, device)
        if self.background_color == "last_sample":  # nerfacto's: the last surviving sample's colour, with gradient
            background = compositing.last_sample_per_ray(torch.sigmoid(colour_logits), ray_indices, num_rays, background)
        rgb = compositing.composite_rgb(
            weights, torch.sigmoid(colour_logits), background, ray_indices=ray_indices, num_rays=num_rays,
            training=self.training,
        )  # in eval composite_rgb already clamps to [0, 1], as nerfstudio's renderer does
        accumulation = compositing.accumulate_along_rays(weights, None, ray_indices=ray_indices, num_rays=num_rays)
        depth = compositing.expected_depth(weights, t_mids, ray_indices=ray_indices, num_rays=num_rays)
        per_ray = lambda values: compositing.accumulate_along_rays(  # noqa: E731
            values, None, ray_indices=ray_indices, num_rays=num_rays
        )
        with torch.no_grad():
            counted = lambda indices: torch.bincount(indices, minlength=num_rays).to(rays_o.dtype)[:, None]  # noqa: E731
            useful = ray_indices[weights.detach() > USEFUL_WEIGHT]
            # Entropy of the termination distribution p = w / acc along each ray (sharper surfaces: lower).
            wlogw = per_ray(torch.special.xlogy(weights.detach(), weights.detach()))
            acc = accumulation.detach()
            entropy = torch.where(acc > 0, torch.log(acc.clamp(min=1e-30)) - wlogw / acc.clamp(min=1e-30), 0.0)
        outputs: Dict[str, Tensor | dict] = {
            "rgb": rgb,
            "accumulation": accumulation,
            "depth": depth,
            "marched_samples_per_ray": counted(marched_indices),
            "samples_per_ray": counted(ray_indices),
            "useful_samples_per_ray": counted(useful),
            "weight_entropy": entropy,
            # Packed per-sample tensors for the MLE loss; a dict, so whole-image rendering skips it.
            "samples": {
                "logits": logits,
                "colour_logits": colour_logits,
                "deltas": deltas,
                "ray_indices": ray_indices,
                "num_rays": num_rays,
                "background": background,
                "num_marched": num_marched,
                "weights": weights,
                "t_starts": t_starts,
                "t_ends": t_ends,
            },
        }
        return outputs

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        gt_rgb = compositing.blend_background(batch["image"].to(self.device), outputs["samples"]["background"])
        metrics = {
            "psnr": self.psnr(outputs["rgb"].detach(), gt_rgb),
            "samples_per_ray_marched": outputs["marched_samples_per_ray"].mean(),
            "samples_per_ray": outputs["samples_per_ray"].mean(),
            "useful_sample_fraction": outputs["useful_samples_per_ray"].sum()
            / outputs["marched_samples_per_ray"].sum().clamp(min=1),
            "occupancy_fraction": torch.tensor(self.occupancy_grid.occupancy_fraction()),
        }
        self.camera_optimizer.get_metrics_dict(metrics)
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        image = batch["image"].to(self.device)
        samples = outputs["samples"]
        pred_rgb, gt_rgb = compositing.blend_background_for_loss_computation(
            outputs["rgb"], outputs["accumulation"], image, samples["background"], training=self.training
        )
        if self.config.loss == "mse":
            loss_dict = {"rgb_loss": losses.mse_loss(pred_rgb, gt_rgb)}
        else:
            per_ray = losses.mle_loss(
                samples["logits"],
                samples["colour_logits"],
                gt_rgb,
                samples["background"],
                samples["ray_indices"],
                samples["num_rays"],
                deltas=samples["deltas"],
                delta0=self.delta0,
                temp=self.config.mle_temp,
                s=self.config.mle_s,
                eps=self.config.mle_eps,
            )
            loss_dict = {"mle_loss": per_ray.mean()}
        if self.training and self.config.distortion_loss_mult > 0:
            spacing = lambda t: regularizers.piecewise_spacing(t, self.near_plane, self.config.far_plane)  # noqa: E731
            per_ray = regularizers.distortion_loss_packed(
                samples["weights"], spacing(samples["t_starts"]), spacing(samples["t_ends"]), samples["ray_indices"],
                samples["num_rays"],
            )
            loss_dict["distortion_loss"] = self.config.distortion_loss_mult * per_ray.mean()
        if self.training:
            self.camera_optimizer.get_loss_dict(loss_dict)
        return loss_dict

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        background = self.background(1, self.device)[0]
        gt_rgb = compositing.blend_background(batch["image"].to(self.device), background)
        predicted_rgb = outputs["rgb"]
        acc = colormaps.apply_colormap(outputs["accumulation"])
        depth = colormaps.apply_depth_colormap(outputs["depth"], accumulation=outputs["accumulation"])
        gt = torch.moveaxis(gt_rgb, -1, 0)[None, ...]
        pred = torch.moveaxis(predicted_rgb, -1, 0)[None, ...]
        metrics = {
            "psnr": float(self.psnr(gt, pred).item()),
            "ssim": float(self.ssim(gt, pred)),
            "samples_per_ray_marched": float(outputs["marched_samples_per_ray"].mean()),
            "samples_per_ray": float(outputs["samples_per_ray"].mean()),
            "useful_sample_fraction": float(
                outputs["useful_samples_per_ray"].sum() / outputs["marched_samples_per_ray"].sum().clamp(min=1)
            ),
            "occupancy_fraction": self.occupancy_grid.occupancy_fraction(),
        }
        if "net" in self._lpips:
            lpips = self._lpips["net"].to(self.device)
            metrics["lpips"] = float(lpips(gt.clamp(0, 1), pred.clamp(0, 1)))
        images = {
            "img": torch.cat([gt_rgb, predicted_rgb], dim=1),
            "accumulation": acc,
            "depth": depth,
        }
        return metrics, images
