"""The porosity field: a hash grid and two small MLPs mapping a point to a logit ``a`` and a view-dependent colour.

.. math::

    h = \\mathrm{MLP}_\\rho(\\mathrm{enc}(x)), \\qquad a(x) = h_0 + b, \\qquad \\rho(x) = \\sigma(a(x)) \\in [0, 1]

    u(x, d) = \\mathrm{MLP}_c([h_{1:}, \\mathrm{SH}(d), e_{\\text{image}}]), \\qquad c = \\sigma(u)

``enc(x)`` is the hash grid's features, each level's multiplied by a coarse-to-fine window while it is on
(:func:`level_window`; ``set_active_levels``): the finer levels come in one by one over the first training steps.

``a`` is the porosity logit of ``docs/design.md`` §1 (``rho`` is the fraction of a reference step ``delta0`` that is
occupied); it is not a density. With ``activation="density"`` the head is nerfacto's density instead, handed to the
renderer as the porosity logit of the same ``tau`` (:mod:`poro_nerfstudio.fields.activation`). ``u`` is the colour head's
pre-sigmoid output, which the MLE loss compares in logit space. The two heads are separate methods so that the
model can run the colour head only on the samples that survive empty-space skipping and early termination.

Where it breaks:
- positions are normalised to ``[0, 1]^3`` by the scene box (bounded scenes) or, in unbounded scenes, mapped by the
  box onto ``[-1, 1]^3``, contracted into ``[-2, 2]^3`` by nerfstudio's ``SceneContraction`` in the inf norm
  (:class:`~poro_nerfstudio.fields.contraction.InfNormContraction`) and then mapped to ``[0, 1]^3``. Points outside the
  box are clamped onto it, so the field is constant outside; the marcher never samples there for bounded scenes.
- The field runs in float32. Logits are unbounded: the renderer, not the field, keeps them finite downstream.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from poro_nerfstudio.fields.activation import ACTIVATIONS, density_logit
from poro_nerfstudio.fields.hash_encoding import HashGridEncoding
from poro_nerfstudio.fields.spherical_harmonics import spherical_harmonics


def active_levels(step: int, start_levels: int, num_levels: int, anneal_steps: int) -> float:
    """How many hash levels a coarse-to-fine schedule has switched on at training step ``step``: linear from
    ``start_levels`` at step 0 to ``num_levels`` at ``anneal_steps`` (and after). ``anneal_steps`` 0: all of them."""
    if anneal_steps <= 0:
        return float(num_levels)
    return start_levels + (num_levels - start_levels) * min(max(step, 0) / anneal_steps, 1.0)


def level_window(active: float, num_levels: int, features_per_level: int,
                 device: Optional[torch.device] = None) -> Optional[Float[Tensor, "features"]]:
    r"""The coarse-to-fine window over the encoder's features (BARF's, linear; Lin et al. 2021):

    .. math::

        w_l = \operatorname{clip}(\alpha - l,\ 0,\ 1), \qquad l = 0, \dots, L - 1

    for ``active`` = :math:`\alpha`, repeated over each level's ``features_per_level`` features (the encoder's
    output is level-major). Levels below ``floor(alpha)`` pass, the next one is faded in, finer ones are zero, so the
    MLP first fits the coarse levels and sees each finer one as a small perturbation. ``None`` when every weight is 1
    (no multiply; decided on the host, ``alpha >= L``, so no device is read). On ``device`` (default: torch's).
    Example: ``alpha = 2.5``, 4 levels, 1 feature: ``[1, 1, 0.5, 0]``.
    """
    if active >= num_levels:
        return None
    weights = (active - torch.arange(num_levels, dtype=torch.float32, device=device)).clamp(0.0, 1.0)
    return weights.repeat_interleave(features_per_level)


def make_mlp(in_dim: int, hidden_dim: int, num_hidden_layers: int, out_dim: int) -> nn.Sequential:
    """A ReLU MLP with ``num_hidden_layers`` hidden layers of width ``hidden_dim`` and a linear output layer."""
    layers: list[nn.Module] = []
    dim = in_dim
    for _ in range(num_hidden_layers):
        layers += [nn.Linear(dim, hidden_dim), nn.ReLU(inplace=True)]
        dim = hidden_dim
    layers.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*layers)


def initial_logit(ray_length: float, delta0: float, accumulation: float = 0.5) -> float:
    """The logit that makes a ray of ``ray_length`` reach ``accumulation`` when every sample has it.

    .. math:: \\tau = -\\log(1 - \\text{acc}) \\, \\delta_0 / L, \\qquad a = \\log(\\operatorname{expm1}(\\tau))

    Example: a 5.2-unit ray (the Blender box diagonal) at ``delta0 = 0.01`` has 520 steps; for 50% accumulation each
    step has ``tau = ln 2 / 520 = 1.33e-3`` and ``a = log(expm1(1.33e-3)) = -6.62``.
    """
    if not 0.0 < accumulation < 1.0:
        raise ValueError(f"accumulation must be in (0, 1), got {accumulation}")
    tau = -math.log1p(-accumulation) * delta0 / ray_length
    return math.log(math.expm1(tau))


class PoroField(nn.Module):
    """Hash-grid porosity field: logits ``a`` (rho = sigmoid(a)) and colour logits ``u``.

    Args:
        aabb: box ``[[x0, y0, z0], [x1, y1, z1]]``; positions are normalised by it (bounded scenes), or it is the
            region contraction leaves as it is (unbounded scenes).
        num_levels, features_per_level, log2_hashmap_size, min_res, max_res: the hash grid
            (see :class:`poro_nerfstudio.fields.hash_encoding.HashGridEncoding`).
        hidden_dim: width of the rho MLP's hidden layer.
        geo_feat_dim: features passed from the rho MLP to the colour head.
        num_layers_color, hidden_dim_color: the colour MLP's hidden layers and width.
        sh_degree: spherical-harmonics bands for the view direction (4 bands = 16 numbers).
        spatial_distortion: e.g. ``InfNormContraction()`` for unbounded scenes; ``None`` for bounded ones.
        num_images, appearance_embedding_dim: per-image appearance codes (0 disables them).
        logit_bias: added to the rho head, so that a fresh field is mostly transparent (see :func:`initial_logit`).
            Porosity activation only.
        activation: "porosity" (``a = h_0 + b``) or "density" (nerfacto's ``sigma = s trunc_exp(h_0)``, as the logit
            :func:`poro_nerfstudio.fields.activation.density_logit`).
        delta0, average_init_density: the reference step and nerfacto's ``s``, for the density activation.
    """

    def __init__(
        self,
        aabb: Float[Tensor, "2 3"],
        num_levels: int = 16,
        features_per_level: int = 2,
        log2_hashmap_size: int = 19,
        min_res: int = 16,
        max_res: int = 2048,
        hidden_dim: int = 64,
        geo_feat_dim: int = 15,
        num_layers_color: int = 2,
        hidden_dim_color: int = 64,
        sh_degree: int = 4,
        spatial_distortion: Optional[nn.Module] = None,
        num_images: int = 0,
        appearance_embedding_dim: int = 0,
        logit_bias: float = 0.0,
        activation: str = "porosity",
        delta0: float = 1.0,
        average_init_density: float = 0.01,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}.")
        self.activation = activation
        self.delta0 = delta0
        self.average_init_density = average_init_density
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.spatial_distortion = spatial_distortion
        self.geo_feat_dim = geo_feat_dim
        self.sh_degree = sh_degree
        self.logit_bias = logit_bias
        self.encoding = HashGridEncoding(
            num_levels=num_levels,
            features_per_level=features_per_level,
            log2_hashmap_size=log2_hashmap_size,
            min_res=min_res,
            max_res=max_res,
        )
        self.mlp_base = make_mlp(self.encoding.get_out_dim(), hidden_dim, 1, 1 + geo_feat_dim)
        self.level_weights: Optional[Tensor] = None  # the coarse-to-fine window; None: every level at weight 1
        self.appearance_embedding_dim = appearance_embedding_dim if num_images > 0 else 0
        self.embedding_appearance = (
            nn.Embedding(num_images, self.appearance_embedding_dim) if self.appearance_embedding_dim > 0 else None
        )
        self.mlp_head = make_mlp(
            geo_feat_dim + sh_degree**2 + self.appearance_embedding_dim, hidden_dim_color, num_layers_color, 3
        )

    def set_active_levels(self, active: float) -> None:
        """Weight the encoder's levels by :func:`level_window` (``active`` >= the number of levels: no window). Not
        saved with the model: the model sets it from the training step (``update_to_step``), also when loading."""
        self.level_weights = level_window(active, self.encoding.num_levels, self.encoding.features_per_level,
                                          device=self.encoding.table.device)

    def _encode(self, x: Tensor, position_grad: Optional[bool] = None) -> Tensor:
        """The hash grid's features of normalised positions, times the coarse-to-fine window if one is set."""
        features = self.encoding(x, position_grad=position_grad)
        return features if self.level_weights is None else features * self.level_weights.to(features.dtype)

    def normalize_positions(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs 3"]:
        """World positions to the encoder's domain ``[0, 1]^3`` (clamped)."""
        if self.spatial_distortion is not None:
            centre, half = (self.aabb[0] + self.aabb[1]) / 2, (self.aabb[1] - self.aabb[0]) / 2
            x = (self.spatial_distortion((positions - centre) / half) + 2.0) / 4.0  # contraction maps onto [-2, 2]^3
        else:
            x = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        return x.clamp(0.0, 1.0)

    def logits_and_features(
        self, positions: Float[Tensor, "*bs 3"]
    ) -> tuple[Float[Tensor, "*bs"], Float[Tensor, "*bs geo_feat_dim"]]:
        """The porosity logit ``a`` and the geometry features for the colour head."""
        h = self.mlp_base(self._encode(self.normalize_positions(positions)))
        return self._activate(h[..., 0]), h[..., 1:]

    def _activate(self, h0: Tensor) -> Tensor:
        """The rho head's raw output to the logit ``a`` (module docstring)."""
        if self.activation == "density":
            return density_logit(h0, self.delta0, self.average_init_density)
        return h0 + self.logit_bias

    def logits(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs"]:
        """The porosity logit ``a`` alone."""
        return self.logits_and_features(positions)[0]

    def logit_gradients(self, positions: Float[Tensor, "n 3"]) -> Float[Tensor, "n 3"]:
        r"""The exact gradient of the porosity logit in world positions, :math:`\nabla_x a(x)`, by autograd.

        Runs autograd whatever the caller's mode (ns-export calls the model under ``no_grad``), through the
        encoder's autograd path for positions (``HashGridEncoding``'s ``position_grad``); the table and the MLP get
        no gradient and no graph is left behind. The chain rule runs through the box normalisation and, in unbounded
        scenes, the contraction. The model's normals use central differences instead by default
        (:func:`poro_nerfstudio.rendering.normals.central_difference_gradients`; ``normals_step = 0`` selects this one).

        Where it breaks: the encoding interpolates trilinearly, so this gradient is piecewise smooth, jumps across
        the cell faces of every level, and is zero outside the box (positions are clamped onto it). With the density
        activation the gradient is ``trunc_exp``'s, so it saturates where ``|h_0| > 15`` (its direction is kept).
        """
        with torch.enable_grad():
            x = positions.detach().requires_grad_(True)
            h = self.mlp_base(self._encode(self.normalize_positions(x), position_grad=True))
            (grad,) = torch.autograd.grad(self._activate(h[..., 0]).sum(), x)
        return grad.detach()

    def rho(self, positions: Float[Tensor, "*bs 3"]) -> Float[Tensor, "*bs"]:
        """``rho = sigmoid(a)``: the occupied fraction of a reference step, in [0, 1]. The occupancy grid reads it."""
        return torch.sigmoid(self.logits(positions))

    def colour_logits(
        self,
        geo_features: Float[Tensor, "n geo_feat_dim"],
        directions: Float[Tensor, "n 3"],
        camera_indices: Optional[Int[Tensor, "n"]] = None,
    ) -> Float[Tensor, "n 3"]:
        """The colour head's pre-sigmoid output ``u``; the colour is ``sigmoid(u)``.

        ``directions`` must be unit vectors (nerfstudio's ray bundles are). Without camera indices (novel views) the
        appearance code is the mean of the learnt codes, so that renders do not favour one training image.
        """
        parts = [geo_features, spherical_harmonics(directions, self.sh_degree)]
        if self.embedding_appearance is not None:
            if camera_indices is None or not self.training:
                code = self.embedding_appearance.weight.mean(dim=0)
                parts.append(code.expand(geo_features.shape[0], -1))
            else:
                parts.append(self.embedding_appearance(camera_indices))
        return self.mlp_head(torch.cat(parts, dim=-1))
