"""poro-nerfacto: nerfacto with the porosity model of ``docs/design.md`` and no proposal networks.

One training step, for a batch of rays:

1. intersect the rays with the scene box (bounded scenes) or the outer cascade of the occupancy grid (unbounded);
2. march each ray on the ``delta0`` lattice, jittered in training, keeping only samples whose midpoints fall in
   occupied cells of the occupancy grid (:mod:`poro_nerfstudio.sampling.occupancy_grid`); a ray with more samples than
   ``max_samples_per_ray`` keeps one per run of consecutive samples, with the run's length (``thin_samples``);
3. early termination: a no-grad pass of the rho head finds where each ray's transmittance falls below
   ``early_stop_eps``; the samples after that are dropped before anything is differentiated;
4. in training, the rho head (with grad) gives the logits ``a`` of the survivors (in rendering, the no-grad pass's own
   outputs are kept), and the colour head runs on the survivors only;
5. the porosity renderer (:mod:`poro_nerfstudio.rendering.transmittance`, :mod:`poro_nerfstudio.rendering.compositing`) composites them in log space;
6. the loss is MSE on the composite or the MLE loss over termination events (:mod:`poro_nerfstudio.rendering.losses`);
   around a subject, patches between the cameras add depth smoothness (:mod:`poro_nerfstudio.models.unseen_view_prior`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Dict, List, Optional, Tuple

import torch
from jaxtyping import Float
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.models.base_model import Model
from nerfstudio.utils import colormaps

from poro_nerfstudio.data.scene import pinhole_arrays
from poro_nerfstudio.engine import host_memory
from poro_nerfstudio.fields.activation import matched_density_scale
from poro_nerfstudio.fields.contraction import InfNormContraction
from poro_nerfstudio.fields.hash_field import PoroField, active_levels, initial_logit
from poro_nerfstudio.models import diagnostics
from poro_nerfstudio.models.scene_settings import SceneSettings, resolve_scene_settings
from poro_nerfstudio.rendering import compositing, losses, regularizers
from poro_nerfstudio.rendering.transmittance import weights_from_logits_packed
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.sampling.marching import march_rays
from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid
from poro_nerfstudio.sampling.packed_samples import PackedSamples
from poro_nerfstudio.sampling.sample_selection import select_kept, select_kept_and_evaluate, thin_samples
from poro_nerfstudio.models.training_resolution import TrainingResolutionRender
from poro_nerfstudio.models.unseen_view_prior import UnseenViewPrior
from poro_nerfstudio.viewer.preview import ViewerPreview

if TYPE_CHECKING:  # the config imports this module (its _target); the model only reads the config's fields
    from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

Marcher = Callable[..., Optional[Tuple[Tensor, Tensor, Tensor]]]
"""A replacement for :func:`~poro_nerfstudio.sampling.marching.march_rays` given to :meth:`PoroNerfactoModel.march`:
called as ``marcher(rays_o, rays_d, t_min, t_max, step, cone_angle=, shell_start=, shell_cone_angle=)``, it returns
``march_rays``' packed ``(t_starts, t_ends, ray_indices)``, or None to leave the rays to ``march_rays``."""

Selection = Tuple[PackedSamples, Tensor, Tensor, Optional[Tensor]]
"""The kept samples, their logits and geometry features, and their weights (None: computed from the logits)."""


class PoroNerfactoModel(ViewerPreview, TrainingResolutionRender, UnseenViewPrior, Model):
    """The poro-nerfacto model. See the module docstring for one step."""

    config: PoroNerfactoModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        cfg = self.config
        if cfg.retain_freed_memory and torch.device(self.kwargs.get("device", "cpu")).type == "cpu":
            host_memory.retain_freed_memory()  # process-wide, and only a CPU run's tensors live in host memory
        self.settings: SceneSettings = resolve_scene_settings(cfg, self.kwargs.get("metadata"), self.scene_box.aabb)
        s = self.settings
        self.bounded, self.near_plane, self.delta0 = s.bounded, s.near_plane, s.delta0
        self.cone_angle, self.shell_cone_angle = s.cone_angle, s.shell_cone_angle  # shell 0: march_rays' one phase
        self.background_color, self.min_weight, self.max_samples_per_ray = (
            s.background_color, s.min_weight, s.max_samples_per_ray)
        self.eval_normals, self.viewer_preview_step, self.max_res = s.eval_normals, s.viewer_preview_step, s.max_res
        self.distortion_loss_mult = s.distortion_loss_mult
        aabb = s.region
        self._setup_region = aabb.clone()
        self.register_load_state_dict_post_hook(PoroNerfactoModel._check_loaded_region)
        self.camera_optimizer = CameraOptimizerConfig(mode=s.camera_optimizer_mode).setup(
            num_cameras=self.num_train_data, device="cpu"
        )
        self.field = self._make_field(aabb, float((aabb[1] - aabb[0]).norm()))
        levels = s.grid_levels
        self.occupancy_grid = OccupancyGrid(aabb=aabb.flatten(), resolution=cfg.grid_resolution, levels=levels)
        # The marcher's outer bound: the scene box, or the grid's outermost cascade (2^(levels-1) times the box).
        centre, half = (aabb[0] + aabb[1]) / 2, (aabb[1] - aabb[0]) / 2 * 2 ** (levels - 1)
        self.register_buffer("march_aabb", torch.cat([centre - half, centre + half]), persistent=False)
        self.update_to_step(0)
        self._setup_metrics()

    def _make_field(self, aabb: Tensor, diagonal: float) -> PoroField:
        """The field over the box ``aabb`` [2, 3] (``diagonal``: its length): the hash-grid :class:`PoroField`."""
        cfg = self.config
        use_appearance = cfg.use_appearance_embedding
        bias = initial_logit(diagonal, self.delta0, cfg.init_accumulation)
        return PoroField(
            aabb=aabb,
            num_levels=cfg.num_levels,
            features_per_level=cfg.features_per_level,
            log2_hashmap_size=cfg.log2_hashmap_size,
            min_res=cfg.min_res,
            max_res=self.max_res,
            hidden_dim=cfg.hidden_dim,
            geo_feat_dim=cfg.geo_feat_dim,
            num_layers_color=cfg.num_layers_color,
            hidden_dim_color=cfg.hidden_dim_color,
            sh_degree=cfg.sh_degree,
            spatial_distortion=None if self.bounded else InfNormContraction(),
            num_images=self.num_train_data if use_appearance else 0,
            appearance_embedding_dim=cfg.appearance_embedding_dim,
            logit_bias=bias,
            activation=cfg.field_activation,
            delta0=self.delta0,
            average_init_density=(
                cfg.average_init_density if cfg.density_init == "nerfacto" else matched_density_scale(bias, self.delta0)
            ),
        )

    def field_description(self) -> str:
        """The field's resolution in words, for the line training prints (:meth:`SceneSettings.describe`)."""
        cfg = self.config
        return f"hash grid {cfg.min_res} to {self.max_res} over {cfg.num_levels} levels"

    def _setup_metrics(self) -> None:
        from torchmetrics.functional import structural_similarity_index_measure
        from torchmetrics.image import PeakSignalNoiseRatio

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = structural_similarity_index_measure
        # LPIPS only where its weights are already here: never download, never crash, never checkpoint it
        # (it lives in a plain dict, outside the module tree, so it is not in the state dict).
        self._lpips: dict = {}
        if diagnostics.lpips_weights_available():
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self._lpips["net"] = LearnedPerceptualImagePatchSimilarity(normalize=True)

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

    def update_to_step(self, step: int) -> None:
        """State that follows the training step alone: the hash levels' coarse-to-fine window and the loss's schedule
        (``mle_start_step``). nerfstudio calls this when it loads a checkpoint (``ns-eval``, ``ns-render``, resuming),
        and the training callback before each step."""
        cfg = self.config
        self.field.set_active_levels(
            active_levels(step, cfg.hash_anneal_start_levels, cfg.num_levels, cfg.hash_anneal_steps)
        )
        self.step = step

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

        self.setup_unseen_views(training_callback_attributes)  # the prior's poses, when it is on
        if self.config.skip_empty_space and not self.bounded and self.config.mark_invisible_cells:
            self.occupancy_grid.mark_invisible_cells(
                *pinhole_arrays(training_callback_attributes.pipeline.datamanager.train_dataset.cameras))
        return [
            TrainingCallback(
                where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                update_every_num_iters=1,
                func=self.update_to_step,
            ),
            TrainingCallback(
                where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                update_every_num_iters=1,
                func=update_occupancy_grid,
            ),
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

    def get_outputs(self, ray_bundle: RayBundle) -> Dict[str, Tensor | dict]:
        """Render a batch of rays (nerfstudio's forward): the steps of the module docstring."""
        if self.training:
            self.camera_optimizer.apply_to_raybundle(ray_bundle)
        return {**self.render_rays(ray_bundle), **self.unseen_outputs()}  # {} unless training with the prior

    def render_rays(self, ray_bundle: RayBundle, march: Optional[Callable[[Tensor, Tensor], PackedSamples]] = None,
                    select: Optional[Callable[[PackedSamples], Selection]] = None,
                    with_normals: bool = True) -> Dict[str, Tensor | dict]:
        """The steps of the module docstring for ``ray_bundle``, one method each: :meth:`march`,
        :meth:`select_and_evaluate`, the colour head, :meth:`composite`. ``march`` and ``select`` replace the first
        two (same signatures; the viewer's moving frames pass coarser ones, :mod:`poro_nerfstudio.viewer.preview`);
        ``with_normals`` False skips the "normals" output (NaN-filled) when ``eval_normals`` is on."""
        rays_o = ray_bundle.origins.reshape(-1, 3)
        rays_d = ray_bundle.directions.reshape(-1, 3)
        camera_indices = ray_bundle.camera_indices.reshape(-1) if ray_bundle.camera_indices is not None else None
        marched = (march or self.march)(rays_o, rays_d)
        samples, logits, geo_features, weights = (select or self.select_and_evaluate)(marched)
        colour_logits = self.field.colour_logits(
            geo_features, rays_d[samples.ray_indices],
            camera_indices[samples.ray_indices] if camera_indices is not None else None,
        )
        outputs = self.composite(samples, logits, colour_logits, weights)
        weights, accumulation = outputs["samples"]["weights"], outputs["accumulation"]
        outputs.update(diagnostics.sample_counts(marched, samples, weights, accumulation))
        if not self.training and self.eval_normals:
            t_far, step = self._far_ends(rays_o, rays_d), self.config.normals_step * self.delta0
            outputs.update(diagnostics.export_outputs(self.field, samples, weights, accumulation.detach(), t_far, step,
                                                      with_normals=with_normals))
        return outputs

    @torch.no_grad()
    def march(self, rays_o: Tensor, rays_d: Tensor, step_scale: float = 1.0,
              marcher: Optional[Marcher] = None) -> PackedSamples:
        """Steps 1-2: the marched samples in occupied cells (jittered in training; in rendering, and in training with
        ``shell_in_training``, with coarser steps past the field's cube), thinned to the per-ray budget.
        ``step_scale`` > 1 scales the step and the cone angles; the weights still normalise by ``delta0`` (``tau =
        (delta / delta0) softplus(a)``), so it is a coarser quadrature of the same field. ``marcher`` (a
        :data:`Marcher`) is tried before ``march_rays``."""
        num_rays = rays_o.shape[0]
        t_min, t_max, hit = ray_aabb_intersect(rays_o, rays_d, self.march_aabb)
        t_min = t_min.clamp(min=self.near_plane)
        t_max = torch.where(hit, t_max.clamp(max=self.config.far_plane), t_min)
        jitter = self.training  # march_rays draws torch.rand per ray (in [0, 1) by construction: nothing to check)
        shell_start, shell = None, self.shell_cone_angle if not self.training or self.config.shell_in_training else 0.0
        if shell > 0:  # coarser steps once a ray has left the field's cube (level 0 of the grid)
            _, t_exit, in_cube = ray_aabb_intersect(rays_o, rays_d, self.occupancy_grid.aabbs[0])
            shell_start = torch.where(in_cube, t_exit, t_min)
        steps = dict(cone_angle=self.cone_angle * step_scale, shell_start=shell_start,
                     shell_cone_angle=shell * step_scale)
        marched = None
        if marcher is not None:
            marched = marcher(rays_o, rays_d, t_min, t_max, self.delta0 * step_scale, **steps)
        if marched is None:
            marched = march_rays(rays_o, rays_d, t_min, t_max, self.delta0 * step_scale, jitter=jitter,
                                 grid=self.occupancy_grid if self.config.skip_empty_space else None, **steps)
        t_starts, t_ends, ray_indices = marched
        marched = PackedSamples(rays_o, rays_d, ray_indices, t_starts, t_ends, t_ends - t_starts)
        thinned = thin_samples(ray_indices, t_starts, t_ends, num_rays, self.max_samples_per_ray, jitter=self.training)
        if thinned is None:
            return marched
        rep, deltas, t_starts, t_ends = thinned
        # The representative keeps its own midpoint; its step length is the run's (thin_samples).
        return PackedSamples(rays_o, rays_d, ray_indices[rep], t_starts, t_ends, deltas, marched.t_mids[rep],
                             marched_ray_indices=ray_indices)

    def select_and_evaluate(self, samples: PackedSamples) -> Selection:
        """Steps 3-4: early termination by a no-grad pass in rounds, then the field at the survivors: evaluated again
        with autograd when it is on (training), the pass's own outputs when it is off (rendering). The weights
        returned are None (the composite computes them from the logits)."""
        criteria = dict(early_stop_eps=self.config.early_stop_eps, min_weight=self.min_weight)
        args = (samples.positions, samples.ray_indices, samples.num_rays, samples.deltas, self.delta0)
        if not torch.is_grad_enabled():
            kept, logits, geo_features = select_kept_and_evaluate(self.field.logits_and_features, *args, **criteria)
            return samples.subset(kept), logits, geo_features, None
        samples = samples.subset(select_kept(self.field.logits, *args, **criteria))
        logits, geo_features = self.field.logits_and_features(samples.positions)
        return samples, logits, geo_features, None

    def composite(self, samples: PackedSamples, logits: Tensor, colour_logits: Tensor,
                   weights: Optional[Tensor] = None) -> Dict[str, Tensor | dict]:
        """Step 5: weights (from the logits, unless given), colour over the background, accumulation and depth; and
        the packed tensors the losses read (``outputs["samples"]``: a dict, so that whole-image rendering does not
        try to reshape it)."""
        ray_indices, num_rays = samples.ray_indices, samples.num_rays
        if weights is None:
            weights, _ = weights_from_logits_packed(logits, ray_indices, num_rays, deltas=samples.deltas,
                                                    delta0=self.delta0, layout=samples.layout)
        colours = torch.sigmoid(colour_logits)
        background = self.background(num_rays, logits.device)
        if self.background_color == "last_sample":  # nerfacto's: the last surviving sample's colour, with gradient
            background = compositing.last_sample_per_ray(colours, ray_indices, num_rays, background)
        rgb = compositing.composite_rgb(
            weights, colours, background, ray_indices=ray_indices, num_rays=num_rays, training=self.training
        )  # in eval composite_rgb already clamps to [0, 1], as nerfstudio's renderer does
        return {
            "rgb": rgb,
            "accumulation": compositing.accumulate_along_rays(weights, None, ray_indices=ray_indices, num_rays=num_rays),
            # Clipped to the model's own [near, far], not to the batch's samples (nerfstudio's): an empty ray's depth
            # is then the near plane whichever chunk of an image renders it.
            "depth": compositing.expected_depth(weights, samples.t_mids, ray_indices=ray_indices, num_rays=num_rays,
                                                near=self.near_plane, far=self.config.far_plane),
            "samples": {
                "logits": logits,
                "colour_logits": colour_logits,
                "deltas": samples.deltas,
                "ray_indices": ray_indices,
                "num_rays": num_rays,
                "background": background,
                "num_marched": samples.num_marched,
                "weights": weights,
                "t_starts": samples.t_starts,
                "t_ends": samples.t_ends,
            },
        }

    @torch.no_grad()
    def _far_ends(self, rays_o: Tensor, rays_d: Tensor) -> Tensor:
        """Where each ray leaves the marcher's box, within ``[near_plane, far_plane]`` (``far_plane`` for a ray that
        misses it): the depth of an escaping ray in ``depth_with_background``."""
        _, t_exit, hit = ray_aabb_intersect(rays_o, rays_d, self.march_aabb)
        far = self.config.far_plane
        return torch.where(hit, t_exit.clamp(min=self.near_plane, max=far), far)

    def get_rgba_image(self, outputs: Dict[str, Tensor], output_name: str = "rgb") -> Tensor:
        """Straight colour and alpha = accumulation (:func:`poro_nerfstudio.rendering.compositing.rgba_from_composite`); the
        base model's reads a ``renderer_rgb`` this model does not have, and gives alpha 1 on a white background."""
        rgb = outputs[output_name]
        accumulation = outputs[output_name.replace("rgb", "accumulation")]
        known = self.background_color != "last_sample"  # the last sample's colour is not in the outputs
        background = self.background(1, rgb.device)[0] if known else None
        return compositing.rgba_from_composite(rgb, accumulation, background)

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        gt_rgb = compositing.blend_background(batch["image"].to(self.device), outputs["samples"]["background"])
        metrics = {"psnr": self.psnr(outputs["rgb"].detach(), gt_rgb), **diagnostics.sample_metrics(outputs)}
        metrics["occupancy_fraction"] = self.occupancy_grid.binaries.float().mean()  # on the device: no host sync
        self.camera_optimizer.get_metrics_dict(metrics)
        return metrics

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        image = batch["image"].to(self.device)
        samples = outputs["samples"]
        pred_rgb, gt_rgb = compositing.blend_background_for_loss_computation(
            outputs["rgb"], outputs["accumulation"], image, samples["background"], training=self.training
        )
        cfg = self.config
        if cfg.loss == "mse" or self.step < cfg.mle_start_step:
            loss_dict = {"rgb_loss": losses.mse_loss(pred_rgb, gt_rgb)}
        else:
            per_ray = losses.mle_loss(
                samples["logits"], samples["colour_logits"], gt_rgb, samples["background"], samples["ray_indices"],
                samples["num_rays"], deltas=samples["deltas"], delta0=self.delta0,
                temp=cfg.mle_temp, s=cfg.mle_s, eps=cfg.mle_eps,
            )
            loss_dict = {"mle_loss": per_ray.mean()}
            if cfg.mle_mse_mult > 0:
                loss_dict["rgb_loss"] = cfg.mle_mse_mult * losses.mse_loss(pred_rgb, gt_rgb)
        if self.training and self.distortion_loss_mult > 0:
            spacing = lambda t: regularizers.piecewise_spacing(t, self.near_plane, self.config.far_plane)  # noqa: E731
            per_ray = regularizers.distortion_loss_packed(
                samples["weights"], spacing(samples["t_starts"]), spacing(samples["t_ends"]), samples["ray_indices"],
                samples["num_rays"],
            )
            loss_dict["distortion_loss"] = self.distortion_loss_mult * per_ray.mean()
        if self.training:
            loss_dict.update(self.unseen_losses(outputs.get("unseen_samples")))
            self.camera_optimizer.get_loss_dict(loss_dict)
        return loss_dict

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        background = self.background(1, self.device)[0]
        gt_rgb = compositing.blend_background(batch["image"].to(self.device), background)
        lpips = self._lpips["net"].to(self.device) if "net" in self._lpips else None
        metrics = diagnostics.image_metrics(
            gt_rgb, outputs, self.psnr, self.ssim, lpips, self.occupancy_grid.occupancy_fraction()
        )
        images = {
            "img": torch.cat([gt_rgb, outputs["rgb"]], dim=1),
            "accumulation": colormaps.apply_colormap(outputs["accumulation"]),
            "depth": colormaps.apply_depth_colormap(outputs["depth"], accumulation=outputs["accumulation"]),
        }
        return metrics, images
