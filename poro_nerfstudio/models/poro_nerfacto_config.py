"""poro-nerfacto's model config: every option, its per-scene default and what chose it, checked when built.

The model itself is :class:`poro_nerfstudio.models.poro_nerfacto.PoroNerfactoModel`; this module holds only its configuration, so
the option table can be read (and validated) without the model's code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Optional, Type

from nerfstudio.models.base_model import ModelConfig

BACKGROUNDS = ("auto", "white", "black", "random", "last_sample")

FLOAT32_TINY = 1.1754943508222875e-38
"""``torch.finfo(torch.float32).tiny``: the MLE loss refuses a smaller temperature (``losses._check_temp``)."""


def _model_class() -> Type:
    from poro_nerfstudio.models.poro_nerfacto import PoroNerfactoModel  # the model imports this module

    return PoroNerfactoModel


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
    ``cone_angle``                    0                    1/256 around, 1/32    horns +0.5 dB, dtu_scan65 -5.3 dB at 1/32
                                                           facing
    ``shell_cone_angle`` (rendering)  0 (no shell)         1/32                  dtu_scan65's renders
    ``background_color``              white                random                horns, 300 s: +1.4 dB over white
    ``min_weight``                    0                    1e-3                  nerfacc's ``alpha_thre``'s role
    ``max_samples_per_ray``           0 (no budget)        48                    horns: 10 s per step without it
    ``eval_normals`` (exports)        on                   off                   render cost (docs/after_training.md)
    ``viewer_preview_step``           2                    1 (exact)             docs/after_training.md, Viewer
    ``max_res`` (hash grid)           1024                 512                   dtu_scan65 +2.3 dB, horns +0.1 at 300 s
    ``distortion_loss_mult``          0                    0.01 (nerfacto 0.002) same PSNR, fewer samples, faster renders
    ================================  ===================  ====================  ==========================================

    The training length follows the data too (``PoroTrainerConfig.train_epochs``).
    """

    _target: Type = field(default_factory=_model_class)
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
    (:func:`poro_nerfstudio.data.scene.focus_near_plane`: 0.59 on dtu_scan65, 1.54 on horns), at least 0.05."""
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
    steps); for unbounded ones 1/256 (instant-ngp's) when the cameras go around the subject, 1/32 when they face it
    (``scene.axis_spread`` below ``SURROUND_SPREAD``, as for ``focus_margin``). A forward-facing capture resolves
    depth in disparity, ~1/t (why NeRF marches LLFF scenes in NDC space), so steps that grow with t lose nothing
    its cameras can see: on horns at 300 s, 1/32 gave +0.5 dB with 64% more steps and half the render time; on
    dtu_scan65, a surround capture, it cost 5.3 dB (``benchmarks/results/real_cone_*.md``). The compositing is
    step-aware, so results stay consistent."""
    shell_cone_angle: Optional[float] = None
    """Step growth past the finely resolved cube (the contracted shell of an unbounded scene), where a ray's step is
    ``max(delta0, shell_cone_angle * t)`` instead of ``cone_angle``'s (:class:`poro_nerfstudio.sampling.lattice.Lattice`): the
    field there is coarse in world space (a contracted cell at inf-norm radius r spans ~r^2 times a cube cell), so
    fine steps buy little. Applies when rendering, and in training only with ``shell_in_training``. Must be >=
    ``cone_angle`` when set; equal to it, or 0: no shell. None: 0 for bounded scenes (their march box is the field's
    box: no shell), 1/32 for unbounded ones, never below ``cone_angle`` (so horns, marched at 1/32 throughout, has
    no shell). On dtu_scan65 (cube 1/256) 57% of the marched samples lay in the shell, almost all behind the
    surface, and took half of each ray's ``max_samples_per_ray`` budget: rendering a 600 s checkpoint with the
    shell at 1/32 halved the marched samples (231 -> 117 per ray), gave the budget to the cube and raised test PSNR
    by 0.54 dB (docs/real_captures.md)."""
    shell_in_training: bool = False
    """Use ``shell_cone_angle`` in training too. Off: training marches at ``cone_angle`` to the grid's end, so the
    budget thins the cube's samples more and each step evaluates fewer: on dtu_scan65 at 300 s, 21.73 dB at 752
    steps without, 20.93 dB at 669 steps with it (19.7 against 27.2 evaluated samples per ray;
    ``benchmarks/results/real_shell_dtu_scan65.md``)."""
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
    max_res: Optional[int] = None
    """Finest grid resolution; None: per scene (the table above). Bounded 200-400 px scenes need no more than about
    2x the image size (1024). Unbounded: 512, which generalised better to the test views of both real captures at
    equal training time (``python -m benchmarks.variants real``, docs/real_captures.md)."""
    hash_anneal_steps: int = 0
    """Coarse-to-fine hash levels: the encoder's finer levels are faded in over this many training steps, from
    ``hash_anneal_start_levels`` at step 0 to all of them (:func:`poro_nerfstudio.fields.hash_field.level_window`, BARF's
    window), so that the field settles on coarse geometry that every view agrees on before it gets the capacity to
    paint single views. 0 (the default, every scene): off. Measured with 400 (docs/real_captures.md, tenth
    session): dtu_scan65 at 300 s +0.73 and +0.28 dB on two seeds, at 600 s 23.48 against 23.20 dB but 14.0 against
    10.1 samples per ray, SSIM 0.752 against 0.778 and 6.17 against 4.53 s per view (over the 5 s target); horns at
    300 s -0.35 dB. Gains within a seed's noise, costs outside it: not a default. Follows the training step, also
    when a checkpoint is loaded (the model's ``update_to_step``)."""
    hash_anneal_start_levels: int = 4
    """Levels switched on at step 0 when ``hash_anneal_steps`` > 0 (4 of 16: resolutions 16 to 32 at ``max_res``
    512). 1 <= this <= ``num_levels`` then; unused (and unchecked) when the window is off."""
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
    """Accumulation of a ray crossing the whole box at initialisation; sets the rho head's bias. In (0, 1). Porosity
    activation only."""
    field_activation: Literal["porosity", "density"] = "porosity"
    """The rho head's activation (:mod:`poro_nerfstudio.fields.activation`): "porosity" (``rho = sigmoid(a)``, this model)
    or "density" (nerfacto's ``sigma = average_init_density * trunc_exp(h)``, with nerfacto's initialisation: no
    bias), handed to the same renderer, sampler and grid as the porosity logit of the same ``tau``. For the
    density-against-porosity study (issue #15); "density" trains with the "mse" loss only."""
    average_init_density: float = 0.01
    """nerfacto's ``average_init_density`` (its default): the density activation's scale ``s``, with
    ``density_init="nerfacto"``. Unused otherwise."""
    density_init: Literal["nerfacto", "porosity"] = "nerfacto"
    """The density activation's scale ``s``: "nerfacto" (``average_init_density``), or "porosity" (``s =
    softplus(b) / delta0`` with ``b`` the porosity activation's bias, set by ``init_accumulation``), so that a fresh
    field's raw output ``h`` gives the same logit, and the same ``tau``, under either activation
    (:func:`poro_nerfstudio.fields.activation.matched_density_scale`). Density activation only."""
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
    cascade) on what the training cameras look at, sized to their view there (:func:`poro_nerfstudio.data.scene.
    focus_region`), instead of the parser's box, which nerfstudio fits to the cameras. False: the parser's box."""
    focus_margin: Optional[float] = None
    """Unbounded scenes with a focus region: the finely resolved cube is the focus cube (a median view's width at
    the focus distance, :func:`poro_nerfstudio.data.scene.focus_region`) scaled by this about its centre; the near plane
    still follows the focus cube. Must be > 0. None: 2 for captures that go around their subject
    (:func:`poro_nerfstudio.data.scene.axis_spread` >= :data:`poro_nerfstudio.data.scene.SURROUND_SPREAD`), 1 for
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
    (:mod:`poro_nerfstudio.sampling.sample_selection`); 0 keeps them. None: 0 for bounded scenes, 1e-3 for unbounded ones,
    where it drops the faint tail of each ray that matters little to its pixel (nerfacc's ``alpha_thre`` plays the
    same part)."""
    max_samples_per_ray: Optional[int] = None
    """Sample budget per ray, before termination (:func:`poro_nerfstudio.sampling.sample_selection.thin_samples`): a ray
    that marches through more occupied steps keeps one in every ``ceil(N / budget)``, standing for its run, a
    coarser quadrature of the same ray. It binds while the occupancy grid is dense (an unbounded scene's first
    minutes: 360-665 steps per ray on horns, 10 s per step without it). 0 disables it. None: 48 for unbounded
    scenes (nerfacto's number of NeRF samples), 0 for bounded ones (their grid carves within seconds). On dtu_scan65
    at 300 s (seed 42) 96 lost 1.7 dB, 32 and 24 were within a seed's noise of 48
    (benchmarks/results/real_budget_*.md)."""
    early_stop_eps: float = 1e-4
    """Drop the samples after a ray's transmittance falls below this (nerfacc's early-stop value). 0 disables it."""
    distortion_loss_mult: Optional[float] = None
    """Weight of mip-NeRF 360's distortion loss on the composited samples (:mod:`poro_nerfstudio.rendering.regularizers`),
    which gathers each ray's weight into a short interval. 0: off. None: 0 for bounded scenes, 0.01 (5x nerfacto's
    0.002) for unbounded ones. Against off, 0.002 raised test PSNR at 300 s in every paired run (dtu_scan65 +1.67 dB
    with seed 44, +0.7 dB with seed 42 and ``max_res`` 1024; horns +0.14 dB with seed 44); against 0.002, 0.01 gave
    the same PSNR (dtu_scan65 22.48 vs 22.54 dB, horns 24.23 vs 24.22, seed 42), a higher SSIM, and fewer samples
    per ray (13.3 vs 25.8; 7.8 vs 10.4), so more steps and faster renders (4.77 vs 6.91 s; 4.41 vs 4.92 s per
    view) (benchmarks/results/real_reg_*.md, real_s44_*.md, real.md; docs/real_captures.md). Bounded scenes: not
    measured."""
    # -- outputs after training
    eval_normals: Optional[bool] = None
    """Outside training, also output "normals" (the porosity logit's gradient at each ray's expected termination
    point, in [0, 1]; :mod:`poro_nerfstudio.rendering.normals`) and "depth_with_background" (escaping rays end at their far
    bound), which ns-export's pointcloud/poisson and tsdf read. Never computed in training. None: on for bounded
    scenes, off for unbounded ones, whose whole-image renders (ns-eval, ns-render, the viewer) are the slow part
    (six extra rho evaluations per opaque ray; docs/after_training.md has the cost). ``True`` at training time (or
    ``eval_normals: true`` in a run's config.yml) turns them on for a real capture."""
    normals_step: float = 4.0
    """Step of the central differences the normals take of the logit, in units of delta0; 0: the exact (autograd)
    gradient of the hash grid, which jumps across its cells. On the bundled mic run, the median angle to the
    rendered depth map's normals was 46 degrees exact, 37 / 31 / 21 / 16 at 0.5 / 1 / 2 / 4 delta0."""
    viewer_preview_step: Optional[float] = None
    """In the viewer's moving frames only (the small previews nerfstudio's viewer draws while the camera moves,
    replaced by the exact frame once it rests; :mod:`poro_nerfstudio.viewer.render_thread`), march this many times the
    exact step and cone angles, and skip "normals" unless they are shown (NaN-filled: a frame drawn just as "Output
    type" switches to normals shows black until the rerender the switch triggers). 1: the exact march (normals still
    skipped unless shown). None: 2 for bounded
    scenes, 1 for unbounded ones. Measured on 200x200 frames (docs/after_training.md, Viewer): at 2, the bundled
    mic and lego_200 render ~2x faster at ~40 dB against the exact frame; horns ~1.3x at 27 dB."""
    viewer_bake_vertices: int = 2**21
    """In the viewer's moving frames, look the field up in a bake of it instead of evaluating it at every sample
    (:mod:`poro_nerfstudio.viewer.bake`: the field at the vertices of a sub-lattice of each occupied cell of the
    occupancy grid, trilinear in between), with at most this many vertices (16 float32 each: 128 MiB at the
    default). The bake is taken at the first moving frame and retaken once the occupancy grid has changed (training)
    and ten times the last bake's cost has passed. 0, ``skip_empty_space`` off, or a grid too occupied to fit
    ``s = 2``: moving frames evaluate the field. Measured on 2 cores (docs/after_training.md, Viewer): the bundled
    mic ``s = 4``, 620,250 vertices in ~1 s; lego_200 1,723,500 in ~2.1 s; horns' 211,357 cells do not fit."""
    viewer_preview_fps: float = 20.0
    """The frame rate nerfstudio's viewer sizes its moving preview for: it renders ``sqrt(rays_per_s / fps / aspect)``
    pixels high (``RenderStateMachine._calculate_image_res``, the rays/s it measured), with 30 fixed in nerfstudio
    and no option of its own; the model sets it on the render thread at each frame
    (:func:`~poro_nerfstudio.viewer.render_thread.set_preview_frame_rate`). At 20, on 2 cores with the browser beside it,
    the bundled scene's drag preview was mostly 203x140 or 275x190 (two runs) at ~15 frames/s; at 30, 101x70 to
    159x110 at ~21; at 15, 275x190 at ~11 (docs/after_training.md, Viewer). 0: nerfstudio's 30."""
    viewer_threads: int = 1
    """torch intra-op threads on the viewer's render thread (checked at each frame and set there with
    ``torch.set_num_threads``, which changes that thread's OpenMP team and the default of threads started later; the
    main thread, which trains, keeps its own). 0: leave torch's setting. Why 1: the main thread already holds an OpenMP team of one thread per core,
    so a second team on the render thread puts more OpenMP threads than cores, and libgomp then puts its workers to
    sleep between parallel regions instead of spinning. Measured on 2 cores (``tools/after_training/thread_penalty.py``,
    the bundled mic at 200x200): 1.41 s per frame on a second thread with 2 torch threads, 0.85 s with 1, 0.67-0.86 s
    on the main thread. Not measured on more cores, where one thread may lose to a throttled team: try 0 there."""
    # -- host
    retain_freed_memory: bool = True
    """Keep freed host memory in the process for the next step instead of returning it to the OS (glibc only; see
    :mod:`poro_nerfstudio.engine.host_memory`): on a CPU each step otherwise faults in its tensors' pages afresh. Measured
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
    mle_start_step: int = 0
    """With ``loss`` "mle": train with the MSE loss before this step and with MLE from it on (a warm start; 0: MLE
    from the first step). MLE from scratch starts slowly (lego_200: 13.9 dB at 60 s against MSE's 21.2,
    benchmarks/results/ablation_mle.md); see docs/mle_schedule.md for the measured schedules."""
    mle_mse_mult: float = 0.0
    """With ``loss`` "mle": from ``mle_start_step`` on, the loss is ``MLE + mle_mse_mult * MSE`` (the MSE on the
    composited colour as an anchor; 0: MLE alone). MSE is ~1e-3 where MLE is ~0.2 per ray on lego_200, so a
    multiple of ~100 makes the two terms of the same size."""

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
        if not self.mle_temp >= FLOAT32_TINY:
            raise ValueError(
                f"--pipeline.model.mle-temp must be >= {FLOAT32_TINY:.3g} (the smallest normal float32, which the loss "
                f"divides by), got {self.mle_temp}; 1 is the exact likelihood, 0.01 already close to the hard minimum."
            )
        if not self.mle_s > 0:
            raise ValueError(f"--pipeline.model.mle-s must be > 0, got {self.mle_s}.")
        if not 0 < self.mle_eps < 0.5:
            raise ValueError(f"--pipeline.model.mle-eps must be in (0, 0.5), got {self.mle_eps}; try 1e-3.")
        if not (isinstance(self.mle_start_step, int) and self.mle_start_step >= 0):
            raise ValueError(f"--pipeline.model.mle-start-step must be an integer >= 0, got {self.mle_start_step!r}.")
        if not self.mle_mse_mult >= 0:
            raise ValueError(f"--pipeline.model.mle-mse-mult must be >= 0, got {self.mle_mse_mult}.")
        if self.loss == "mse" and (self.mle_start_step > 0 or self.mle_mse_mult > 0):
            raise ValueError(
                "--pipeline.model.mle-start-step and --pipeline.model.mle-mse-mult shape the MLE loss's schedule, but "
                "--pipeline.model.loss is 'mse'. Add --pipeline.model.loss mle, or drop them."
            )
        if self.field_activation not in ("porosity", "density"):
            raise ValueError(
                f"--pipeline.model.field-activation must be 'porosity' or 'density', got {self.field_activation!r}."
            )
        if self.field_activation == "density" and self.loss == "mle":
            raise ValueError(
                "--pipeline.model.field-activation density trains with --pipeline.model.loss mse only: the MLE loss's "
                "-log rho term differentiates trunc_exp's saturated gradient into e^(-15 - h) for h < -15, unbounded. "
                "Use --pipeline.model.loss mse, or the porosity activation with MLE."
            )
        if self.density_init not in ("nerfacto", "porosity"):
            raise ValueError(
                f"--pipeline.model.density-init must be 'nerfacto' or 'porosity', got {self.density_init!r}."
            )
        if not self.average_init_density > 0:
            raise ValueError(f"--pipeline.model.average-init-density must be > 0, got {self.average_init_density}.")
        if not 0 < self.init_accumulation < 1:
            raise ValueError(f"--pipeline.model.init-accumulation must be in (0, 1), got {self.init_accumulation}.")
        if self.min_weight is not None and not 0 <= self.min_weight < 1:
            raise ValueError(f"--pipeline.model.min-weight must be in [0, 1), got {self.min_weight}; try 1e-3.")
        if self.distortion_loss_mult is not None and not self.distortion_loss_mult >= 0:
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
        if not (isinstance(self.hash_anneal_steps, int) and self.hash_anneal_steps >= 0):
            raise ValueError(
                f"--pipeline.model.hash-anneal-steps must be an integer >= 0 (0: every hash level from the first "
                f"step), got {self.hash_anneal_steps!r}."
            )
        if self.hash_anneal_steps > 0 and not 1 <= self.hash_anneal_start_levels <= self.num_levels:
            raise ValueError(
                f"--pipeline.model.hash-anneal-start-levels must be between 1 and --pipeline.model.num-levels "
                f"({self.num_levels}), got {self.hash_anneal_start_levels}."
            )
        if isinstance(self.viewer_bake_vertices, bool) or not (
                isinstance(self.viewer_bake_vertices, int) and self.viewer_bake_vertices >= 0):
            raise ValueError("--pipeline.model.viewer-bake-vertices must be an int >= 0 (0: no bake), got "
                             f"{self.viewer_bake_vertices!r}.")
        if not (isinstance(self.viewer_preview_fps, (int, float)) and not isinstance(self.viewer_preview_fps, bool)
                and 0 <= self.viewer_preview_fps < math.inf):
            raise ValueError("--pipeline.model.viewer-preview-fps must be a number >= 0 (0: nerfstudio's 30), got "
                             f"{self.viewer_preview_fps!r}.")
        if not (isinstance(self.viewer_threads, int) and self.viewer_threads >= 0):
            raise ValueError(f"--pipeline.model.viewer-threads must be an integer >= 0 (0: torch's setting), got "
                             f"{self.viewer_threads!r}.")
        if self.viewer_preview_step is not None and not 1 <= self.viewer_preview_step < math.inf:
            raise ValueError(f"--pipeline.model.viewer-preview-step must be >= 1 (1: the exact march), got "
                             f"{self.viewer_preview_step}.")
        if not self.normals_step >= 0:
            raise ValueError(f"--pipeline.model.normals-step must be >= 0 (0: the exact gradient), got {self.normals_step}.")
        shell, cone = self.shell_cone_angle, self.cone_angle
        if shell is not None and not (shell == 0 or (0 < shell < math.inf and (cone is None or shell >= cone))):
            raise ValueError(
                f"--pipeline.model.shell-cone-angle ({self.shell_cone_angle}) must be 0 (no shell) or >= "
                f"--pipeline.model.cone-angle ({self.cone_angle}): the shell is never marched finer than the cube."
            )
        if self.occ_update_every < 1 or self.grid_resolution < 1:
            raise ValueError("--pipeline.model.occ-update-every and --pipeline.model.grid-resolution must be >= 1.")
