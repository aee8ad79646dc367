r"""Per-ray composites of compositing weights: accumulation, colour over a background, and expected depth.

Each function takes weights (from :mod:`poro_nerfstudio.rendering.transmittance`) batched, ``[*bs, num_samples]``, or packed,
``[total_samples]`` with ``ray_indices`` and ``num_rays`` (nerfacc's layouts; pass both or neither), and returns one
value per ray:

.. math::

    \text{acc} = \sum_i w_i, \qquad
    C = \sum_i w_i c_i + (1 - \text{acc})\,c_{bg}, \qquad
    d = \frac{\sum_i w_i t_i}{\text{acc} + 10^{-10}}

Background colours follow nerfstudio's ``RGBRenderer`` (``combine_rgb``, ``get_background_color``,
``blend_background``, ``blend_background_for_loss_computation``); see :func:`composite_rgb`. Depth follows
nerfstudio's ``DepthRenderer(method="expected")``.

Dtypes: float16 and bfloat16 are summed in float32 and rounded back once, at the end (the depth's ``+ 1e-10`` is
added in float32: in float16 it rounds to 0); float32 and float64 run in their own precision. Everything is pure
torch and device-agnostic (no nerfacc CUDA), and nerfstudio is never imported (its viewer's background override is
read only if nerfstudio is already loaded).
"""

from __future__ import annotations

import sys
from typing import Optional, Tuple, Union

import torch
from jaxtyping import Float, Int
from torch import Tensor

from poro_nerfstudio.rendering.scan import check_packed, compute_dtype

BackgroundColor = Union[str, Float[Tensor, "3"], Float[Tensor, "*bs 3"]]

COLORS_DICT = {
    "white": (1.0, 1.0, 1.0),
    "black": (0.0, 0.0, 0.0),
    "red": (1.0, 0.0, 0.0),
    "green": (0.0, 1.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
}
"""The named colours of ``nerfstudio.utils.colors.COLORS_DICT`` (copied, so this module does not import nerfstudio)."""

DEPTH_EPS = 1e-10
"""nerfstudio ``DepthRenderer`` "expected": ``depth = sum(w t) / (sum(w) + 1e-10)``; keeps an empty ray at 0 / eps."""


# ----------------------------------------------------------------------------------------------------------------------
# per-ray composites
# ----------------------------------------------------------------------------------------------------------------------


def _is_packed(ray_indices: Optional[Tensor], num_rays: Optional[int]) -> bool:
    if (ray_indices is None) != (num_rays is None):
        raise ValueError(
            "pass both ray_indices and num_rays (packed samples) or neither (batched samples); "
            f"got ray_indices={'None' if ray_indices is None else 'a Tensor'} and num_rays={num_rays!r}"
        )
    return ray_indices is not None


def accumulate_along_rays(
    weights: Union[Float[Tensor, "*bs num_samples"], Float[Tensor, "total_samples"]],
    values: Optional[Union[Float[Tensor, "*bs num_samples C"], Float[Tensor, "total_samples C"]]] = None,
    ray_indices: Optional[Int[Tensor, "total_samples"]] = None,
    num_rays: Optional[int] = None,
) -> Union[Float[Tensor, "*bs C"], Float[Tensor, "num_rays C"]]:
    r"""Weighted sum of per-sample values along each ray (nerfacc's ``accumulate_along_rays``).

    .. math::

        \text{out}_r = \sum_{i \in r} w_i\, v_i \qquad (v_i = 1 \text{ when values is None: the accumulation})

    Batched: ``weights [*bs, num_samples]``, ``values [*bs, num_samples, C]`` -> ``[*bs, C]``. Packed (``ray_indices``
    and ``num_rays`` given): ``weights [total_samples]``, ``values [total_samples, C]`` -> ``[num_rays, C]``; a ray
    with no samples gets 0. ``values=None`` gives the accumulation ``[..., 1]``.

    Example: ``w = [0.5, 0.25]``, ``values = [[1], [3]]`` gives ``[1.25]``; ``values=None`` gives ``[0.75]``.

    Where it breaks: float16 / bfloat16 are summed in float32 and rounded back. ``ray_indices`` need not be sorted
    here, but must lie in ``[0, num_rays)`` (``index_add`` raises otherwise).
    """
    packed = _is_packed(ray_indices, num_rays)
    out_dtype = weights.dtype if values is None else torch.promote_types(weights.dtype, values.dtype)
    dtype = compute_dtype(weights.dtype, *(() if values is None else (values.dtype,)))
    if values is not None and (values.dim() != weights.dim() + 1 or values.shape[:-1] != weights.shape):
        raise ValueError(
            f"values must be weights' shape plus a channel dimension: weights {tuple(weights.shape)}, "
            f"values {tuple(values.shape)} (a single channel is values[..., None])"
        )
    src = weights.to(dtype)[..., None] if values is None else weights.to(dtype)[..., None] * values.to(dtype)
    if not packed:
        if weights.dim() < 1:
            raise ValueError("batched weights must be [*bs, num_samples], got a 0-d tensor")
        return src.sum(dim=-2).to(out_dtype)
    if weights.dim() != 1 or ray_indices.shape != weights.shape:
        raise ValueError(
            f"packed weights must be [total_samples] with ray_indices of the same shape; got weights "
            f"{tuple(weights.shape)}, ray_indices {tuple(ray_indices.shape)}"
        )
    out = src.new_zeros(num_rays, src.shape[-1])
    return out.index_add(0, ray_indices.long(), src).to(out_dtype)


# ----------------------------------------------------------------------------------------------------------------------
# background colours (nerfstudio RGBRenderer semantics)
# ----------------------------------------------------------------------------------------------------------------------


def _background_override() -> Optional[Tensor]:
    """nerfstudio's viewer override (``renderers.BACKGROUND_COLOR_OVERRIDE``), read only if nerfstudio is loaded."""
    module = sys.modules.get("nerfstudio.model_components.renderers")
    return None if module is None else getattr(module, "BACKGROUND_COLOR_OVERRIDE", None)


def get_background_color(
    background: BackgroundColor,
    shape: Tuple[int, ...],
    device: Union[torch.device, str, None],
    dtype: torch.dtype = torch.float32,
) -> Float[Tensor, "*shape"]:
    """The RGB background as a tensor expanded to ``shape`` (nerfstudio ``RGBRenderer.get_background_color``).

    ``background`` is a colour name of :data:`COLORS_DICT` (``"white"``, ``"black"``, ...) or a tensor ``[3]`` or
    ``[*bs, 3]`` that broadcasts to ``shape``. ``"random"`` and ``"last_sample"`` are not colours (nerfstudio asserts):
    they raise, resolve them first (:func:`composite_rgb`, :func:`blend_background_for_loss_computation`). As in
    nerfstudio, a viewer override (``background_color_override_context``) replaces ``background``.

    Example: ``get_background_color("white", (2, 3), "cpu")`` is ``ones(2, 3)`` (an expanded view: copy before
    writing to it).
    """
    if len(shape) == 0 or shape[-1] != 3:
        raise ValueError(f"background shape must end in 3 (RGB), got {tuple(shape)}")
    override = _background_override()
    if override is not None:
        background = override
    if isinstance(background, str):
        if background in ("random", "last_sample"):
            raise ValueError(
                f"background {background!r} is not a colour: composite_rgb and blend_background_for_loss_computation "
                "resolve it; pass 'white', 'black' or an RGB tensor here"
            )
        if background not in COLORS_DICT:
            raise ValueError(f"unknown background colour {background!r}; expected one of {sorted(COLORS_DICT)} or a tensor")
        return torch.tensor(COLORS_DICT[background], device=device, dtype=dtype).expand(shape)
    if not isinstance(background, Tensor):
        raise TypeError(f"background must be a colour name or an RGB Tensor, got {type(background).__name__}")
    if background.shape[-1:] != (3,):
        raise ValueError(f"background tensor must be [3] or [*bs, 3], got {tuple(background.shape)}")
    try:
        return background.to(device=device, dtype=dtype).expand(shape)
    except RuntimeError as error:
        raise ValueError(f"background of shape {tuple(background.shape)} does not broadcast to {tuple(shape)}") from error


def composite_rgb(
    weights: Union[Float[Tensor, "*bs num_samples"], Float[Tensor, "total_samples"]],
    rgb: Union[Float[Tensor, "*bs num_samples 3"], Float[Tensor, "total_samples 3"]],
    background: BackgroundColor,
    ray_indices: Optional[Int[Tensor, "total_samples"]] = None,
    num_rays: Optional[int] = None,
    training: bool = False,
) -> Union[Float[Tensor, "*bs 3"], Float[Tensor, "num_rays 3"]]:
    r"""Composited colour of each ray over a background (nerfstudio ``RGBRenderer.forward`` / ``combine_rgb``).

    .. math::

        C = \sum_i w_i c_i + \Big(1 - \sum_i w_i\Big)\,c_{bg}

    ``background``: a colour name, a tensor ``[3]`` or ``[num_rays, 3]`` (``[*bs, 3]`` batched), or

    - ``"random"``: returned *without* blending, as if the background were black, in training and in eval alike
      (nerfstudio). Training blends a fresh random colour into prediction and target in
      :func:`blend_background_for_loss_computation`; eval compares with targets blended on black.
    - ``"last_sample"``: the colour of the last sample of each ray (batched only, as nerfstudio).

    Eval (``training=False``) also does what nerfstudio's renderer does outside training: ``nan_to_num`` on ``rgb``
    and the result clamped to ``[0, 1]``. Training does neither.

    Example: ``w = [0.5, 0.25]``, ``rgb = [[1, 0, 0], [0, 1, 0]]``, ``"white"`` gives ``[0.75, 0.5, 0.25]``.

    Where it breaks: the background term uses ``1 - acc`` like nerfstudio, not ``T_N``; they agree to float rounding
    (``|1 - acc - T_N| < 1e-6`` in float32 for 16384 samples).
    """
    packed = _is_packed(ray_indices, num_rays)
    if rgb.shape[-1] != 3 or rgb.shape[:-1] != weights.shape:
        raise ValueError(f"rgb must be weights' shape plus 3: weights {tuple(weights.shape)}, rgb {tuple(rgb.shape)}")
    out_dtype = torch.promote_types(weights.dtype, rgb.dtype)
    dtype = compute_dtype(weights.dtype, rgb.dtype)  # one rounding to out_dtype, at the end
    weights, rgb = weights.to(dtype), rgb.to(dtype)
    if not training:
        rgb = torch.nan_to_num(rgb)
    comp_rgb = accumulate_along_rays(weights, rgb, ray_indices, num_rays)
    override = _background_override()
    if override is not None:
        background = override
    if isinstance(background, str) and background == "random":
        return (comp_rgb if training else comp_rgb.clamp(0.0, 1.0)).to(out_dtype)
    if isinstance(background, str) and background == "last_sample":
        if packed:
            raise ValueError("background 'last_sample' is not defined for packed samples (nerfstudio neither)")
        background = rgb[..., -1, :]
    accumulation = accumulate_along_rays(weights, None, ray_indices, num_rays)
    bg = get_background_color(background, tuple(comp_rgb.shape), comp_rgb.device, comp_rgb.dtype)
    comp_rgb = comp_rgb + bg * (1.0 - accumulation)
    return (comp_rgb if training else comp_rgb.clamp(0.0, 1.0)).to(out_dtype)


def last_sample_per_ray(
    values: Float[Tensor, "total_samples c"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    empty: Float[Tensor, "num_rays c"],
) -> Float[Tensor, "num_rays c"]:
    """Each ray's last packed sample's value, ``empty[r]`` for rays with none (nerfstudio's ``"last_sample"``
    background, ``rgb[..., -1, :]``, in the packed layout). Differentiable in ``values``.

    Example: ``ray_indices = [0, 0, 2]``, ``values = [[1], [2], [3]]``, 3 rays -> ``[[2], empty[1], [3]]``.
    """
    check_packed(values[..., 0], ray_indices, num_rays)
    counts = torch.bincount(ray_indices, minlength=num_rays)
    last = (torch.cumsum(counts, 0) - 1).clamp(min=0)
    if values.shape[0] == 0:
        return empty.to(values.dtype).expand(num_rays, values.shape[-1])
    picked = values.index_select(0, last.clamp(max=values.shape[0] - 1))
    return torch.where((counts > 0)[:, None], picked, empty.to(values.dtype))


def blend_background(
    image: Union[Float[Tensor, "*bs 3"], Float[Tensor, "*bs 4"]], background: BackgroundColor
) -> Float[Tensor, "*bs 3"]:
    r"""RGBA over a background colour; RGB is returned unchanged (nerfstudio ``RGBRenderer.blend_background``).

    .. math::

        \text{out} = \text{rgb}\cdot\alpha + c_{bg}\,(1 - \alpha)

    ``"random"`` and ``"last_sample"`` mean black here (nerfstudio's default for them: targets for eval metrics).

    Example: ``[1, 0, 0, 0.5]`` over ``"white"`` gives ``[1, 0.5, 0.5]``.
    """
    if image.shape[-1] < 4:
        return image
    rgb, opacity = image[..., :3], image[..., 3:]
    if isinstance(background, str) and background in ("random", "last_sample"):
        background = "black"
    bg = get_background_color(background, tuple(rgb.shape), rgb.device, rgb.dtype)
    return rgb * opacity + bg * (1.0 - opacity)


def blend_background_for_loss_computation(
    pred_image: Float[Tensor, "*bs 3"],
    pred_accumulation: Float[Tensor, "*bs 1"],
    gt_image: Union[Float[Tensor, "*bs 3"], Float[Tensor, "*bs 4"]],
    background: BackgroundColor,
    training: bool,
) -> Tuple[Float[Tensor, "*bs 3"], Float[Tensor, "*bs 3"]]:
    r"""Prediction and target on the same background, for the loss (nerfstudio
    ``RGBRenderer.blend_background_for_loss_computation``).

    ``pred_image`` is :func:`composite_rgb`'s output. For ``"random"`` in training, a fresh uniform colour per ray
    ``c ~ U[0, 1]^3`` is drawn and both sides are blended on it:

    .. math::

        \hat C \leftarrow \hat C + c\,(1 - \text{acc}), \qquad C_{gt} \leftarrow \text{rgb}_{gt}\,\alpha + c\,(1 - \alpha)

    which teaches the model that empty space is transparent rather than a colour. Otherwise the prediction is
    already blended and only the target is (:func:`blend_background`; ``"last_sample"``: black).

    One difference from nerfstudio, on purpose: with ``"random"`` outside training (``training=False``) the
    background is black, as in nerfstudio's eval images and metrics, so eval losses are deterministic; nerfstudio's
    ``get_loss_dict`` would draw random colours there too.
    """
    override = _background_override()
    if override is not None:
        background = override
    if isinstance(background, str) and background == "last_sample":
        background = "black"
    elif isinstance(background, str) and background == "random":
        if training:
            background = torch.rand_like(pred_image)
            pred_image = pred_image + background * (1.0 - pred_accumulation)
        else:
            background = "black"
    return pred_image, blend_background(gt_image, background)


# ----------------------------------------------------------------------------------------------------------------------
# depth (nerfstudio DepthRenderer semantics)
# ----------------------------------------------------------------------------------------------------------------------


def expected_depth(
    weights: Union[Float[Tensor, "*bs num_samples"], Float[Tensor, "total_samples"]],
    t_mids: Union[Float[Tensor, "*bs num_samples"], Float[Tensor, "total_samples"]],
    ray_indices: Optional[Int[Tensor, "total_samples"]] = None,
    num_rays: Optional[int] = None,
    near: Optional[Union[float, Tensor]] = None,
    far: Optional[Union[float, Tensor]] = None,
) -> Union[Float[Tensor, "*bs 1"], Float[Tensor, "num_rays 1"]]:
    r"""Expected termination depth of each ray (nerfstudio ``DepthRenderer(method="expected")``).

    .. math::

        d = \operatorname{clip}\Big(\frac{\sum_i w_i t_i}{\sum_i w_i + 10^{-10}},\ \text{near},\ \text{far}\Big)

    ``t_mids`` are the sample midpoints ``(t_start + t_end) / 2``. Without ``near`` / ``far`` the clip is to the
    smallest and largest ``t_mids`` of the whole batch, as nerfstudio does; ``near`` / ``far`` (floats, or tensors
    that broadcast to the output) replace them. A ray with no weight gets 0, then clipped (nerfstudio's value).

    Example: ``w = [0.5, 0.25]``, ``t = [1, 2]`` gives ``(0.5 + 0.5) / 0.75 = 1.3333``.
    """
    if t_mids.shape != weights.shape:
        raise ValueError(f"t_mids must have weights' shape {tuple(weights.shape)}, got {tuple(t_mids.shape)}")
    out_dtype = torch.promote_types(weights.dtype, t_mids.dtype)
    dtype = compute_dtype(weights.dtype, t_mids.dtype)  # DEPTH_EPS is 0 in float16: an empty ray was 0 / 0
    weights, t_mids = weights.to(dtype), t_mids.to(dtype)
    numerator = accumulate_along_rays(weights, t_mids[..., None], ray_indices, num_rays)
    accumulation = accumulate_along_rays(weights, None, ray_indices, num_rays)
    depth = numerator / (accumulation + DEPTH_EPS)
    if near is None and far is None:
        if t_mids.numel() == 0:
            return depth.to(out_dtype)
        near, far = t_mids.min(), t_mids.max()
    if isinstance(near, Tensor) or isinstance(far, Tensor):
        depth = torch.clamp(
            depth,
            min=None if near is None else torch.as_tensor(near, dtype=depth.dtype, device=depth.device),
            max=None if far is None else torch.as_tensor(far, dtype=depth.dtype, device=depth.device),
        )
    else:
        depth = torch.clamp(depth, min=near, max=far)
    return depth.to(out_dtype)


def expected_depth_with_background(
    weights: Float[Tensor, "total_samples"],
    t_mids: Float[Tensor, "total_samples"],
    t_far: Float[Tensor, "num_rays 1"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
) -> Float[Tensor, "num_rays 1"]:
    r"""Expected termination distance when a ray that escapes terminates on a background at ``t_far``.

    .. math::

        d_{bg} = \sum_i w_i t_i + \Big(1 - \sum_i w_i\Big)\, t_{far}

    The depth analogue of :func:`composite_rgb` over a background: :func:`expected_depth` divides by the
    accumulation instead, so an empty ray there gets 0 (clipped to the batch's nearest sample), which tells a
    TSDF nothing about the empty space it crossed. Here an empty ray reaches ``t_far`` (the far end of its marched
    interval), so ``ns-export tsdf`` carves it free. Packed samples only; not clipped.

    Example: ``w = [0.5, 0.25]``, ``t = [1, 2]``, ``t_far = 4``: ``0.5 + 0.5 + 0.25 * 4 = 2``.
    """
    numerator = accumulate_along_rays(weights, t_mids[..., None], ray_indices, num_rays)
    accumulation = accumulate_along_rays(weights, None, ray_indices, num_rays)
    return numerator + (1.0 - accumulation) * t_far.to(numerator.dtype)


def rgba_from_composite(
    rgb: Float[Tensor, "*bs 3"],
    accumulation: Float[Tensor, "*bs 1"],
    background: Optional[Float[Tensor, "*bs 3"]],
) -> Float[Tensor, "*bs 4"]:
    r"""Straight (un-premultiplied) colour and alpha from a colour composited over a known background.

    .. math::

        c = \operatorname{clip}\Big(\frac{C - (1 - \text{acc})\, c_{bg}}{\max(\text{acc}, 10^{-10})},\ 0,\ 1\Big),
        \qquad \alpha = \text{acc}

    The inverse of :func:`composite_rgb`; with a black background it is nerfstudio's ``get_rgba_image`` for
    ``"random"`` (``rgb / acc``). ``background=None`` (not known, e.g. ``"last_sample"``) keeps ``C`` as the colour.
    The alpha is the accumulation whatever the background: nerfstudio's base model returns alpha 1 for non-random
    backgrounds, which would make ``ns-export pointcloud`` keep every escaping ray as a point.

    Where it breaks: as ``acc -> 0`` the colour is float rounding divided by ``acc`` (clipped to [0, 1]); such
    pixels have alpha ~0 anyway. Example: ``C = [1, 0.5, 0.5]`` over white at ``acc = 0.5``: ``[1, 0, 0]``, alpha 0.5.
    """
    alpha = accumulation.to(rgb.dtype)
    if background is None:
        colour = rgb
    else:
        colour = ((rgb - (1.0 - alpha) * background.to(rgb.dtype)) / alpha.clamp(min=1e-10)).clamp(0.0, 1.0)
    return torch.cat([colour, alpha], dim=-1)
