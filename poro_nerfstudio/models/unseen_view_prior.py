r"""A prior for views no training image sees: losses on small patches rendered from poses between the cameras.

With ``unseen_patches`` > 0, each training step also renders that many ``unseen_patch_size``-square patches from poses
drawn between neighbouring training cameras (:class:`poro_nerfstudio.sampling.unseen_views.UnseenViewSampler`), with
gradients (the march, selection and weights of a training step, without the colour head), and adds to the loss

.. math::

    \lambda_{DS}\, \mathcal{L}_{DS}(\bar s) + \lambda_{dist}\, \overline{\mathcal{L}_{dist}},
    \qquad \bar s_r = \sum_i w_i\, s(t_i) + \Big(1 - \sum_i w_i\Big)\, s(t_{far}),

RegNeRF's depth smoothness (:func:`~poro_nerfstudio.rendering.regularizers.depth_smoothness_loss`,
``depth_smoothness_mult``) of each patch's expected ray coordinate ``s`` (nerfacto's spacing, bounded in [0, 1];
a ray that escapes ends at the marcher's far bound ``t_far``), and the distortion loss of the patches' rays
(``unseen_distortion_mult``). The patches carry no colour target. The training cameras are read from the
datamanager when training callbacks are set up (:meth:`UnseenViewPrior.setup_unseen_views`), so ``ns-eval`` and
``ns-render`` never build the sampler.

What it costs: ``unseen_patches * unseen_patch_size^2`` more rays through the training forward and backward
(4 patches of 8 x 8: 256 rays, an eighth of a 2,048-ray batch); with less sharp surfaces, more samples per ray: on
dtu_scan65 17-28 % fewer steps in 600 s, for +1.4 to +2.2 dB (``docs/real_captures.md``). Where it breaks: nothing
here anneals RegNeRF's sample range; the prior assumes depth is smooth between neighbouring pixels of a view between
the cameras, which the edges of a forward-facing capture's subject against a far background violate (horns lost
1.7 dB, so it is off there).
"""

from __future__ import annotations

from typing import Dict, Optional

from torch import Tensor

from poro_nerfstudio.data.scene import pinhole_arrays
from poro_nerfstudio.rendering import compositing, regularizers
from poro_nerfstudio.rendering.transmittance import weights_from_logits_packed
from poro_nerfstudio.sampling.unseen_views import UnseenViewSampler


class UnseenViewPrior:
    """Mixin for :class:`~poro_nerfstudio.models.poro_nerfacto.PoroNerfactoModel`: the module docstring's losses.
    The model provides ``settings``, ``config``, ``march``, ``select_and_evaluate``, ``_far_ends``, ``delta0``,
    ``near_plane`` and ``device``."""

    unseen_sampler: Optional[UnseenViewSampler] = None

    def setup_unseen_views(self, attributes) -> None:
        """Build the pose sampler from the training set's ``Cameras`` (``attributes``: nerfstudio's
        ``TrainingCallbackAttributes``, whose pipeline's datamanager holds them), when the prior is on."""
        if self.settings.unseen_patches <= 0:
            return
        cameras = attributes.pipeline.datamanager.train_dataset.cameras
        self.unseen_sampler = UnseenViewSampler(*pinhole_arrays(cameras),
                                                extrapolation=self.config.unseen_extrapolation).to(self.device)

    def unseen_outputs(self) -> Dict[str, Dict[str, Tensor]]:
        """March this step's unseen patches and weight their samples (training only, with grad): ``{"unseen_samples":
        weights, intervals, ray indices and far ends}``, or ``{}`` when off. The losses read depth alone, so the
        colour head, the background and the per-ray diagnostics of :meth:`render_rays` are not run."""
        if not self.training or self.unseen_sampler is None:
            return {}
        origins, directions, _ = self.unseen_sampler.draw(self.settings.unseen_patches, self.config.unseen_patch_size)
        samples, logits, _, _ = self.select_and_evaluate(self.march(origins, directions))
        weights, _ = weights_from_logits_packed(logits, samples.ray_indices, samples.num_rays, deltas=samples.deltas,
                                                delta0=self.delta0, layout=samples.layout)
        return {"unseen_samples": {
            "weights": weights, "t_starts": samples.t_starts, "t_ends": samples.t_ends,
            "ray_indices": samples.ray_indices, "num_rays": samples.num_rays,
            "t_far": self._far_ends(origins, directions)[:, None],
        }}

    def unseen_losses(self, samples: Optional[Dict[str, Tensor]]) -> Dict[str, Tensor]:
        """The module docstring's losses of :meth:`unseen_outputs`' patches (an empty dict when there are none)."""
        if samples is None:
            return {}
        cfg, size = self.config, self.config.unseen_patch_size
        spacing = lambda t: regularizers.piecewise_spacing(t, self.near_plane, cfg.far_plane)  # noqa: E731
        s_starts, s_ends = spacing(samples["t_starts"]), spacing(samples["t_ends"])
        losses = {}
        if cfg.depth_smoothness_mult > 0:
            s_bar = compositing.expected_depth_with_background(
                samples["weights"], (s_starts + s_ends) / 2, spacing(samples["t_far"]), samples["ray_indices"],
                samples["num_rays"])
            patches = s_bar.reshape(-1, size, size)
            losses["depth_smoothness_loss"] = cfg.depth_smoothness_mult * regularizers.depth_smoothness_loss(patches)
        if cfg.unseen_distortion_mult > 0:
            per_ray = regularizers.distortion_loss_packed(samples["weights"], s_starts, s_ends, samples["ray_indices"],
                                                          samples["num_rays"])
            losses["unseen_distortion_loss"] = cfg.unseen_distortion_mult * per_ray.mean()
        return losses
