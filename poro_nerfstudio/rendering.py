r"""Porosity compositing: logits -> opacity, transmittance, weights and per-ray composites (batched and packed).

A sample ``i`` of a ray covers ``[t_i, t_i + delta_i)`` and carries a logit ``a_i``. With the reference step
``delta0`` (DESIGN.md §1-2, proposal eq. 4):

.. math::

    \tau_i = \frac{\delta_i}{\delta_0}\,\operatorname{softplus}(a_i) = -\log(1 - \rho_i), \qquad
    \rho_i = 1 - e^{-\tau_i} \;(= \sigma(a_i) \text{ when } \delta_i = \delta_0),

    T_i = \prod_{j<i} (1 - \rho_j) = \exp\Big(-\sum_{j<i} \tau_j\Big), \qquad w_i = T_i\,\rho_i,

    C = \sum_i w_i c_i + (1 - \textstyle\sum_i w_i)\,c_{bg}, \qquad \sum_i w_i + T_N = 1.

The fast path works in log space: ``log T`` is an exclusive scan of ``tau``, ``rho = -expm1(-tau)`` (or
``sigmoid(a)`` at ``delta == delta0``), so there is no ``log(0)``, no ``1 - rho`` cancellation and no ``+1e-7`` in a
product; gradients are finite at ``rho = 0`` and ``rho = 1``. The literal ``cumprod`` of ``1 - rho`` is kept as
:func:`reference_weights_from_logits`.

Layouts (nerfacc's): *batched* tensors are ``[*bs, num_samples]``; *packed* tensors are ``[total_samples]`` with
``ray_indices`` non-decreasing in ``[0, num_rays)``. Packed scans are segmented: each ray is summed on its own, so
their precision depends on the ray, never on the size of the batch (a global ``cumsum`` minus per-ray offsets
loses ``eps * total``: in float32 it is off by 7e-3 at 1e5 samples and 5e-2 at 1e6; see
:func:`exclusive_cumsum_packed`).

An *empty* sample (one that changes nothing) is written ``logits = -inf`` or ``deltas = 0``: both give ``tau = 0``
and ``rho = 0`` exactly, with zero gradient. ``logits = +inf`` is an opaque sample and is fine, except together with
``deltas = 0`` (``0 * inf = nan``).

Dtypes: float16 and bfloat16 are accepted, the math runs in float32 inside and results come back in the input dtype;
float32 and float64 run in their own precision. Everything is pure torch and device-agnostic (no nerfacc CUDA).

Background colours follow nerfstudio's ``RGBRenderer`` (``combine_rgb``, ``get_background_color``,
``blend_background``, ``blend_background_for_loss_computation``); see :func:`composite_rgb`.
"""

from __future__ import annotations

import math
import sys
from typing import Literal, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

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

MEDIAN_SPLIT = 0.5
"""Median depth: the first sample whose inclusive accumulated weight reaches 0.5 (nerfstudio ``DepthRenderer``)."""

ScanMethod = Literal["segmented", "float64", "float32_global"]


# ----------------------------------------------------------------------------------------------------------------------
# dtype helpers
# ----------------------------------------------------------------------------------------------------------------------


def _compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """float32 for float16 / bfloat16 / float32 inputs, float64 if any input is float64."""
    out = torch.float32
    for dtype in dtypes:
        if not dtype.is_floating_point:
            raise TypeError(f"expected a floating-point tensor, got dtype {dtype}; cast it with .float()")
        out = torch.promote_types(out, dtype)
    return out


def _log_cutoff(dtype: torch.dtype) -> float:
    """``floor(-log(finfo.tiny))``: 87 in float32, 708 in float64 (``exp(-87) = 1.65e-38`` is still a normal float).

    ``exp(-S)`` for larger ``S`` is subnormal or zero, and on x86 CPUs ``exp`` then takes a slow path (measured 75
    ms instead of 0.6 ms on 2M float32 values, at ``S = 88``), as does every product that yields a subnormal. A long
    opaque ray would hit it on almost every sample. So ``T`` with ``S >= 87`` is flushed to exactly 0: absolute
    error below 1.65e-38, and the gradient it drops is as small. The floor (not ``-log(tiny) = 87.34`` itself)
    keeps the float32-rounded cutoff on the normal side.
    """
    return float(math.floor(-math.log(torch.finfo(dtype).tiny)))


def _flushed_exp_neg_(log_transmittance: Tensor) -> Tensor:
    """``exp(-S)`` in place for ``S >= 0``, flushed to 0 where it would be subnormal (see :func:`_log_cutoff`)."""
    cutoff = _log_cutoff(log_transmittance.dtype)
    floor = math.exp(-cutoff)  # exp of the clamped value; threshold_ zeroes every T <= floor.
    return F.threshold_(log_transmittance.clamp_(max=cutoff).neg_().exp_(), floor, 0.0)


def _check_deltas(logits: Tensor, deltas: Optional[Tensor], delta0: float) -> None:
    if not (isinstance(delta0, (int, float)) and math.isfinite(delta0) and delta0 > 0):
        raise ValueError(f"delta0 must be a finite number > 0 (the reference step), got {delta0!r}")
    if deltas is None:
        return
    if not isinstance(deltas, Tensor):
        raise TypeError(f"deltas must be a Tensor or None, got {type(deltas).__name__}")
    try:
        shape = torch.broadcast_shapes(deltas.shape, logits.shape)
    except RuntimeError:
        shape = None
    if shape != logits.shape:
        raise ValueError(
            f"deltas of shape {tuple(deltas.shape)} must broadcast to logits of shape {tuple(logits.shape)} "
            "without enlarging it (nerfstudio's [..., num_samples, 1] deltas: pass deltas[..., 0])"
        )


# ----------------------------------------------------------------------------------------------------------------------
# optical thickness
# ----------------------------------------------------------------------------------------------------------------------


def tau_from_logits(
    logits: Float[Tensor, "*shape"], deltas: Optional[Float[Tensor, "*shape"]] = None, delta0: float = 1.0
) -> Float[Tensor, "*shape"]:
    r"""Optical thickness of each sample, step-aware.

    .. math::

        \tau_i = \frac{\delta_i}{\delta_0}\,\operatorname{softplus}(a_i) = -\log(1 - \rho_i)

    ``deltas=None`` means every step equals ``delta0`` (then ``tau = softplus(logits)``). ``deltas`` must broadcast
    to ``logits``; the result has the shape of ``logits`` and its dtype.

    Example: ``a = 0`` gives ``tau = log 2 = 0.6931`` (``rho = 0.5``); half a step (``delta = delta0 / 2``) gives
    ``tau = 0.3466`` (``rho = 0.2929``), and two such halves compose to ``rho = 0.5`` again.

    Where it breaks: ``softplus`` is linear beyond ``a = 20`` (torch's threshold), exact to float rounding;
    ``a = -inf`` gives ``tau = 0`` with zero gradient; ``a = +inf`` gives ``inf`` (times ``deltas = 0``: ``nan``).
    float16 / bfloat16 are computed in float32 and rounded back (``tau`` of ``a = -20`` is ``2.1e-9``, which float16
    flushes to 0).
    """
    _check_deltas(logits, deltas, delta0)
    dtype = _compute_dtype(logits.dtype, *(() if deltas is None else (deltas.dtype,)))
    tau = F.softplus(logits.to(dtype))
    if deltas is not None:
        tau = tau * (deltas.to(dtype) / delta0)
    return tau.to(logits.dtype)


# ----------------------------------------------------------------------------------------------------------------------
# segmented (packed) scans
# ----------------------------------------------------------------------------------------------------------------------

_MIN_PIECE = 16
"""Smallest piece width of the segmented scan: below it the two zero columns of each piece cost more than they save."""


def _check_packed(values: Tensor, ray_indices: Tensor, num_rays: int, name: str = "values") -> Tensor:
    """Checks types and shapes of a packed layout (no device sync) and returns ``ray_indices`` as int64."""
    if not isinstance(num_rays, int) or isinstance(num_rays, bool) or num_rays < 0:
        raise TypeError(f"num_rays must be an int >= 0, got {num_rays!r}")
    if not isinstance(ray_indices, Tensor) or ray_indices.dtype not in (torch.int32, torch.int64):
        got = ray_indices.dtype if isinstance(ray_indices, Tensor) else type(ray_indices).__name__
        raise TypeError(f"ray_indices must be an int32 or int64 Tensor, got {got}")
    if values.dim() != 1 or ray_indices.shape != values.shape:
        raise ValueError(
            f"packed {name} must be 1-D [total_samples] with ray_indices of the same shape; got {name} "
            f"{tuple(values.shape)} and ray_indices {tuple(ray_indices.shape)} (batched input: use the batched function)"
        )
    return ray_indices.long()


def _packed_stats(ray_indices: Tensor, num_rays: int) -> Tuple[Tensor, Tensor, int, int]:
    """``(starts, counts, longest, nonempty)`` of sorted int64 ``ray_indices``; checks sort and range (one sync)."""
    counts = torch.zeros(num_rays, dtype=torch.int64, device=ray_indices.device)
    if ray_indices.numel() == 0:
        return counts, counts, 0, 0
    rays, ray_counts = torch.unique_consecutive(ray_indices, return_counts=True)
    # Sorted if and only if the runs' values strictly increase: a check over rays, not samples.
    unsorted = (rays[1:] <= rays[:-1]).any() if rays.numel() > 1 else rays.new_zeros(())
    stats = torch.stack([unsorted.long(), ray_indices[0], ray_indices[-1], ray_counts.max()])
    unsorted_, first, last, longest = stats.tolist()
    if unsorted_ or first < 0 or last >= num_rays:
        raise ValueError(
            "ray_indices must be sorted (non-decreasing, as nerfacc packs them) and lie in "
            f"[0, num_rays={num_rays}); got first {first}, last {last}, sorted: {not unsorted_}; sort the samples by ray"
        )
    counts.scatter_(0, rays, ray_counts)
    return torch.cumsum(counts, 0) - counts, counts, longest, rays.numel()


def _packed_layout(ray_indices: Tensor, num_rays: int) -> "_PackedLayout":
    """The segmented-scan layout of sorted int64 ``ray_indices`` (checked, see :func:`_packed_stats`)."""
    return _PackedLayout(ray_indices, num_rays, *_packed_stats(ray_indices, num_rays))


class _PackedLayout:
    r"""Where each packed sample sits in a zero-padded ``[num_pieces, width + 2]`` buffer, for segmented scans.

    Each ray is cut into pieces of at most ``width`` samples; a piece is one row ``[0, v_0, ..., v_{width-1}, 0]``.
    A row-wise ``cumsum`` read one column to the left gives the exclusive scan within the piece; the same with the
    row mirrored (``[0, v_{width-1}, ..., v_0, 0]``, :attr:`write_reverse`) gives the reverse exclusive scan, with
    no flip. Pieces of one ray are then joined by the same scan one level up (over piece totals, :attr:`child`), so
    a sum only ever mixes samples of one ray.

    ``width`` is the longest ray when that is at most twice the mean ray length (rounded up to a power of two, at
    least :data:`_MIN_PIECE`); otherwise that cap, so padding stays within about ``2 * total + 2 * num_pieces`` zeros
    however skewed the ray lengths are.

    The index of sample ``k`` (ray ``r``, position ``p`` in the ray, piece ``q = p // width``) is
    ``write[k] = row * (width + 2) + (p - q * width) + 1`` with ``row = first_piece[r] + q``, i.e.
    ``k + (first_piece[r] * (width + 2) - first_sample[r] + 1) + 2 q``: one gather per sample.
    """

    def __init__(
        self, ray_indices: Tensor, num_rays: int, starts: Tensor, counts: Tensor, longest: int, nonempty: int
    ):
        self.num_rays, self.starts, self.counts, self.ray_indices = num_rays, starts, counts, ray_indices
        self.total = ray_indices.numel()
        self._write_reverse: Optional[Tensor] = None
        device = ray_indices.device
        if self.total == 0:
            self.width, self.num_pieces, self.child, self.shift = 1, 0, None, None
            self.write = ray_indices
            return
        cap = max(_MIN_PIECE, 1 << math.ceil(math.log2(2.0 * self.total / nonempty)))
        arange = torch.arange(self.total, device=device, dtype=torch.int64)
        if longest <= cap:
            # One piece per non-empty ray: write[k] = k + offset[ray].
            self.width, self.num_pieces, self.child, self.shift = longest, nonempty, None, None
            pieces = (counts > 0).to(torch.int64)
            self.first_piece = torch.cumsum(pieces, 0) - pieces
            offset = self.first_piece * (self.width + 2) - starts + 1
            self.write = offset.index_select(0, ray_indices).add_(arange)
        else:
            self.width = cap
            self.shift = cap.bit_length() - 1
            pieces = (counts + (cap - 1)) >> self.shift
            self.first_piece = torch.cumsum(pieces, 0) - pieces
            self.num_pieces = int(pieces.sum())
            piece = (arange - starts.index_select(0, ray_indices)).bitwise_right_shift_(self.shift)
            offset = self.first_piece * (self.width + 2) - starts + 1
            self.write = offset.index_select(0, ray_indices).add_(arange).add_(piece.mul_(2))
            piece_rays = torch.repeat_interleave(
                torch.arange(num_rays, device=device), pieces, output_size=self.num_pieces
            )
            self.child = _PackedLayout(piece_rays, num_rays, self.first_piece, pieces, -(-longest // cap), nonempty)

    @property
    def write_reverse(self) -> Tensor:
        """Mirrored write index (built on first use, by a backward): column ``width - c`` for position ``c`` in its
        piece, so a forward ``cumsum`` accumulates from the end of the piece. Sample ``k`` lands at
        ``row * (width + 2) + width - c = first_piece[r] * (width + 2) + width + first_sample[r] - k + q (2 width + 2)``.
        """
        if self._write_reverse is None:
            row_width = self.width + 2
            arange = torch.arange(self.total, device=self.write.device, dtype=torch.int64)
            offset = self.first_piece * row_width + self.width + self.starts
            write = offset.index_select(0, self.ray_indices).sub_(arange)
            if self.shift is not None:
                piece = arange.sub_(self.starts.index_select(0, self.ray_indices)).bitwise_right_shift_(self.shift)
                write.add_(piece.mul_(2 * self.width + 2))
            self._write_reverse = write
        return self._write_reverse

    def _scan(self, values: Tensor, write: Tensor, reverse: bool) -> Tensor:
        row_width = self.width + 2
        # One spare leading element: storage[write[k]] is the row-wise cumsum one column before sample k, i.e. the
        # sum of the values before it in its piece (after it, for the mirrored reverse index).
        storage = values.new_zeros(self.num_pieces * row_width + 1)
        padded = storage[1:]
        padded.scatter_(0, write, values)
        scanned = padded.view(self.num_pieces, row_width).cumsum_(1)
        if self.child is not None:
            totals = scanned[:, -1].contiguous()
            offsets = self.child.reverse_exclusive(totals) if reverse else self.child.exclusive(totals)
            scanned += offsets[:, None]
        return storage.index_select(0, write)

    def exclusive(self, values: Float[Tensor, "total_samples"]) -> Float[Tensor, "total_samples"]:
        """``out[k] = sum of values[j]`` for ``j < k`` in the ray of ``k``."""
        if self.total == 0:
            return values.new_zeros(0)
        return self._scan(values, self.write, reverse=False)

    def reverse_exclusive(self, values: Float[Tensor, "total_samples"]) -> Float[Tensor, "total_samples"]:
        """``out[k] = sum of values[j]`` for ``j > k`` in the ray of ``k``."""
        if self.total == 0:
            return values.new_zeros(0)
        return self._scan(values, self.write_reverse, reverse=True)


class _ExclusiveCumsumPacked(torch.autograd.Function):
    """Segmented exclusive scan; its gradient is the reverse exclusive scan with the same layout (twice-differentiable)."""

    @staticmethod
    def forward(ctx, values: Tensor, layout: _PackedLayout, reverse: bool) -> Tensor:  # type: ignore[override]
        ctx.layout, ctx.reverse = layout, reverse
        return layout.reverse_exclusive(values) if reverse else layout.exclusive(values)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        return _ExclusiveCumsumPacked.apply(grad.contiguous(), ctx.layout, not ctx.reverse), None, None


def _exclusive_cumsum_global(values: Tensor, ray_indices: Tensor, num_rays: int, dtype: torch.dtype) -> Tensor:
    """One global ``cumsum`` in ``dtype`` minus each ray's offset. Loses ``eps(dtype) * |prefix|`` per sample."""
    starts = _packed_stats(ray_indices, num_rays)[0]
    scanned = torch.cumsum(values.to(dtype), 0)
    before = torch.cat([scanned.new_zeros(1), scanned[:-1]])
    return (before - before.index_select(0, starts.clamp(max=max(values.numel() - 1, 0))).index_select(0, ray_indices)).to(
        values.dtype
    )


def exclusive_cumsum_packed(
    values: Float[Tensor, "total_samples"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    method: ScanMethod = "segmented",
) -> Float[Tensor, "total_samples"]:
    r"""Per-ray exclusive prefix sum of packed values.

    .. math::

        \text{out}_k = \sum_{j < k,\ r_j = r_k} v_j

    ``method``:

    - ``"segmented"`` (default): each ray is scanned on its own in a padded buffer (:class:`_PackedLayout`); the
      error is that of a ``cumsum`` over the ray alone, whatever the total. Differentiable to any order.
    - ``"float64"``: one global float64 ``cumsum`` minus per-ray offsets. Error ``1.1e-16 * |global prefix|``,
      below float32 rounding until the prefix passes about 1e8 (e.g. 1e6 saturated samples with ``tau`` near 100),
      but it grows with the batch, and one ``inf`` (an opaque ``a = +inf``) turns every later ray into ``nan``.
      On the project's CPU it is about as fast as "segmented" (forward + backward within 10%, at 1e5 and 1e6
      samples; benchmarks/results/compositing.md), so the default is the one whose error does not depend on the
      total.
    - ``"float32_global"``: the same in the input dtype. Kept only to measure the failure it causes: with
      ``tau ~ U(0, 2)`` it is off by 7e-3 (relative) at 1e5 samples, 5e-2 at 1e6 and 0.9 at 1e7.

    Example: ``values = [1, 2, 3, 4, 5]``, ``ray_indices = [0, 0, 1, 1, 1]`` gives ``[0, 1, 0, 3, 7]``.

    Where it breaks: ``ray_indices`` must be sorted (checked; one device sync). float16 / bfloat16 are summed in
    float32. Rays with no samples and an empty batch are fine. On CUDA the row-wise ``cumsum`` accumulates in
    float32 (CPU accumulates in float64), so per-ray errors there grow like ``log2(samples per ray) * eps``.
    """
    if not isinstance(values, Tensor):
        raise TypeError(f"values must be a Tensor, got {type(values).__name__}")
    ray_indices = _check_packed(values, ray_indices, num_rays)
    dtype = _compute_dtype(values.dtype)
    if method == "segmented":
        layout = _packed_layout(ray_indices, num_rays)
        return _ExclusiveCumsumPacked.apply(values.to(dtype).contiguous(), layout, False).to(values.dtype)
    if method == "float64":
        return _exclusive_cumsum_global(values.to(dtype), ray_indices, num_rays, torch.float64).to(values.dtype)
    if method == "float32_global":
        return _exclusive_cumsum_global(values.to(dtype), ray_indices, num_rays, dtype).to(values.dtype)
    raise ValueError(f"method must be 'segmented', 'float64' or 'float32_global', got {method!r}")


def reference_exclusive_cumsum_packed(
    values: Float[Tensor, "total_samples"], ray_indices: Int[Tensor, "total_samples"], num_rays: int
) -> Float[Tensor, "total_samples"]:
    """Slow twin of :func:`exclusive_cumsum_packed`: a Python loop over rays, one ``cumsum`` each."""
    out = torch.zeros_like(values)
    for ray in range(num_rays):
        mask = ray_indices == ray
        ray_values = values[mask]
        if ray_values.numel():
            out[mask] = torch.cat([ray_values.new_zeros(1), torch.cumsum(ray_values, 0)[:-1]])
    return out


# ----------------------------------------------------------------------------------------------------------------------
# weights and transmittance
# ----------------------------------------------------------------------------------------------------------------------


class _LogSpaceWeights(torch.autograd.Function):
    r"""Fused forward and hand-written backward of the log-space compositing, batched or packed (``layout``).

    Forward, with ``r = delta / delta0`` (``ratio=None``: 1):

    .. math::

        \tau = r\,\operatorname{softplus}(a), \quad S_i = \sum_{j<i}\tau_j, \quad T_i = e^{-S_i}, \quad
        \rho_i = -\operatorname{expm1}(-\tau_i) \;(\sigma(a_i) \text{ when } r = 1), \quad w_i = T_i \rho_i

    Backward, with ``T_{i+1} = T_i (1 - rho_i)`` and cotangents ``gw, gT``:

    .. math::

        \bar\tau_k = \bar w_k T_{k+1} - \sum_{i>k} (\bar w_i w_i + \bar T_i T_i), \qquad
        \bar a_k = \bar\tau_k\, r_k\, \sigma(a_k), \qquad \bar r_k = \bar\tau_k \operatorname{softplus}(a_k)

    (``dT_i / dtau_k = -T_i`` for ``i > k``; ``dw_k / dtau_k = T_k e^{-tau_k} = T_{k+1}``). Every term is a product
    of bounded factors, so it is finite at ``rho = 0`` and ``rho = 1``; the sum over ``i > k`` is a flipped scan,
    never a total minus a prefix. Buffers are reused in place: about half the memory passes of the same equations
    through autograd (measured 1.4x faster at 4096 x 128 and 1.7x at 4096 x 512 on the project's 2-core CPU). Not
    twice differentiable (the MLE and MSE losses need only first derivatives).
    """

    @staticmethod
    def forward(ctx, logits: Tensor, ratio: Optional[Tensor], layout: Optional[_PackedLayout]):  # type: ignore[override]
        needs_grad = any(ctx.needs_input_grad)
        tau = F.softplus(logits)
        if ratio is not None:
            tau.mul_(ratio)
        if layout is None:
            after = torch.cumsum(tau, dim=-1)
            before = torch.cat([torch.zeros_like(after[..., :1]), after[..., :-1]], dim=-1)
            # T_{i+1} is T shifted by one, except the last, T_N: only that is kept.
            transmittance_next = _flushed_exp_neg_(after[..., -1:].clone())
            spare = after
        else:
            before = layout.exclusive(tau)
            # T_{i+1} of every sample (a ray's last one is its T_N); only a backward needs it.
            transmittance_next = _flushed_exp_neg_(before + tau) if needs_grad else None
            spare = tau
        transmittance = _flushed_exp_neg_(before)
        if ratio is None:
            rho = torch.sigmoid(logits, out=spare)
        else:
            rho = tau.neg_().expm1_().neg_()
        weights = rho.mul_(transmittance)
        ctx.layout = layout
        ctx.save_for_backward(logits, ratio, weights, transmittance, transmittance_next)
        return weights, transmittance

    @staticmethod
    def backward(ctx, grad_weights: Optional[Tensor], grad_transmittance: Optional[Tensor]):  # type: ignore[override]
        logits, ratio, weights, transmittance, transmittance_next = ctx.saved_tensors
        layout: Optional[_PackedLayout] = ctx.layout
        if weights.numel() == 0:
            return torch.zeros_like(logits), None if ratio is None else torch.zeros_like(ratio), None
        if grad_weights is None:
            grad_weights = torch.zeros_like(weights)
        flow = grad_weights * weights
        if grad_transmittance is not None:
            flow.addcmul_(grad_transmittance, transmittance)
        if layout is None:
            scanned = flow.flip(-1).cumsum_(-1)
            grad_tau = flow
            grad_tau[..., :-1] = scanned[..., :-1].flip(-1)
            grad_tau[..., -1] = 0.0
            grad_tau.neg_()
            grad_tau[..., :-1].addcmul_(grad_weights[..., :-1], transmittance[..., 1:])
            grad_tau[..., -1:].addcmul_(grad_weights[..., -1:], transmittance_next)
            spare = scanned
        else:
            grad_tau = layout.reverse_exclusive(flow).neg_().addcmul_(grad_weights, transmittance_next)
            spare = flow
        grad_logits = grad_ratio = None
        if ctx.needs_input_grad[1]:
            grad_ratio = grad_tau * F.softplus(logits)
        if ctx.needs_input_grad[0]:
            grad_logits = grad_tau.mul_(torch.sigmoid(logits, out=spare))
            if ratio is not None:
                grad_logits.mul_(ratio)
        return grad_logits, grad_ratio, None


def _prepare(logits: Tensor, deltas: Optional[Tensor], delta0: float) -> Tuple[Tensor, Optional[Tensor]]:
    """Logits and ``deltas / delta0`` (broadcast to the logits) in the compute dtype."""
    _check_deltas(logits, deltas, delta0)
    dtype = _compute_dtype(logits.dtype, *(() if deltas is None else (deltas.dtype,)))
    if deltas is None:
        ratio = None
    else:
        ratio = deltas.to(dtype) if delta0 == 1.0 else deltas.to(dtype) / delta0  # no copy at delta0 = 1
        ratio = ratio.expand(logits.shape).contiguous()
    return logits.to(dtype).contiguous(), ratio


def weights_from_logits(
    logits: Float[Tensor, "*bs num_samples"],
    deltas: Optional[Float[Tensor, "*bs num_samples"]] = None,
    delta0: float = 1.0,
) -> Tuple[Float[Tensor, "*bs num_samples"], Float[Tensor, "*bs num_samples"]]:
    r"""Compositing weights and (exclusive) transmittance along batched rays, in log space.

    .. math::

        T_i = \exp\Big(-\sum_{j<i}\tau_j\Big), \qquad w_i = T_i\,\rho_i, \qquad
        \rho_i = -\operatorname{expm1}(-\tau_i), \qquad \tau_i = \frac{\delta_i}{\delta_0}\operatorname{softplus}(a_i)

    Returns ``(weights, transmittance)``, both ``[*bs, num_samples]`` in the dtype of ``logits``. The final
    transmittance is ``T_N = 1 - weights.sum(-1)`` (equal to rounding) or ``T[..., -1] * (1 - rho[..., -1])``.

    Example (``delta = delta0``): ``a = [0, 0]`` gives ``rho = [0.5, 0.5]``, ``T = [1, 0.5]``, ``w = [0.5, 0.25]``,
    ``T_N = 0.25``; ``a = [-inf, 0, 0]`` (an empty sample first) gives ``w = [0, 0.5, 0.25]``.

    Where it breaks:

    - ``T`` with ``sum tau >= 87`` (float32; 708 in float64) is flushed to exactly 0 (:func:`_log_cutoff`).
    - Gradients are finite and exact at ``rho = 0`` and ``rho = 1`` for finite logits (``+-1e4`` included);
      ``logits = -inf`` gets a zero gradient; ``+inf`` works, but gives a ``nan`` gradient for ``deltas``.
      First derivatives only (a fused backward).
    - Precision: float32 ``sigmoid`` (the ``deltas=None`` path) is within 1.5 ulp (9e-8 absolute near 1), the
      step-aware ``-expm1(-tau)`` within 1 ulp; relative precision holds for tiny weights (1e-7 at ``rho = 1e-13``,
      where ``1 - exp(-x)`` forms give 0).
    - Speed: logits in ``(-104, -87)`` make ``softplus`` subnormal, which x86 computes about 10x slower (only
      those elements; ``-1e4`` is fine).
    """
    if not isinstance(logits, Tensor):
        raise TypeError(f"logits must be a Tensor, got {type(logits).__name__}")
    if logits.dim() < 1:
        raise ValueError("logits must be [*bs, num_samples] with at least one dimension, got a 0-d tensor")
    a, ratio = _prepare(logits, deltas, delta0)
    weights, transmittance = _LogSpaceWeights.apply(a, ratio, None)
    return weights.to(logits.dtype), transmittance.to(logits.dtype)


def weights_from_logits_packed(
    logits: Float[Tensor, "total_samples"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    deltas: Optional[Float[Tensor, "total_samples"]] = None,
    delta0: float = 1.0,
) -> Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"]]:
    r"""Compositing weights and (exclusive) transmittance of packed samples, in log space.

    Same equations as :func:`weights_from_logits`; the exclusive scan of ``tau`` is segmented per ray
    (:func:`exclusive_cumsum_packed`), so its precision does not depend on ``total_samples``.

    Example: ``logits = [0, 0, 0]``, ``ray_indices = [0, 0, 2]``, ``num_rays = 3`` gives ``w = [0.5, 0.25, 0.5]``,
    ``T = [1, 0.5, 1]``; ray 1 has no samples (accumulation 0).

    Where it breaks: as :func:`weights_from_logits`; ``ray_indices`` must be sorted (checked, one device sync).
    """
    if not isinstance(logits, Tensor):
        raise TypeError(f"logits must be a Tensor, got {type(logits).__name__}")
    ray_indices = _check_packed(logits, ray_indices, num_rays, "logits")
    a, ratio = _prepare(logits, deltas, delta0)
    layout = _packed_layout(ray_indices, num_rays)
    weights, transmittance = _LogSpaceWeights.apply(a, ratio, layout)
    return weights.to(logits.dtype), transmittance.to(logits.dtype)


def reference_weights_from_logits(
    logits: Float[Tensor, "*bs num_samples"],
    deltas: Optional[Float[Tensor, "*bs num_samples"]] = None,
    delta0: float = 1.0,
) -> Tuple[Float[Tensor, "*bs num_samples"], Float[Tensor, "*bs num_samples"]]:
    r"""Slow, literal twin of :func:`weights_from_logits`: the ``cumprod`` of ``1 - rho`` (proposal eq. 4).

    .. math::

        \rho_i = 1 - e^{-\tau_i}, \qquad T_i = \prod_{j<i}(1 - \rho_j), \qquad w_i = \rho_i\,T_i

    Where it breaks (why it is not the fast path): ``1 - rho`` cancels for ``rho`` near 1 (in float32 it is 0 for
    ``a > 17``) and rounds to 1 for ``rho < 6e-8``; products of many such factors drift (relative error up to
    ``num_samples * 6e-8``). ``cumprod``'s gradient divides by its input (slow path at 0).
    """
    _check_deltas(logits, deltas, delta0)
    tau = tau_from_logits(logits, deltas, delta0)
    rho = 1.0 - torch.exp(-tau)
    ones = torch.ones_like(rho[..., :1])
    transmittance = torch.cumprod(torch.cat([ones, 1.0 - rho[..., :-1]], dim=-1), dim=-1)
    return rho * transmittance, transmittance


def reference_weights_from_logits_packed(
    logits: Float[Tensor, "total_samples"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    deltas: Optional[Float[Tensor, "total_samples"]] = None,
    delta0: float = 1.0,
) -> Tuple[Float[Tensor, "total_samples"], Float[Tensor, "total_samples"]]:
    """Slow twin of :func:`weights_from_logits_packed`: :func:`reference_weights_from_logits` ray by ray."""
    weights, transmittance = torch.zeros_like(logits), torch.zeros_like(logits)
    for ray in range(num_rays):
        mask = ray_indices == ray
        if mask.any():
            w, t = reference_weights_from_logits(logits[mask], None if deltas is None else deltas[mask], delta0)
            weights[mask], transmittance[mask] = w, t
    return weights, transmittance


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
    dtype = _compute_dtype(weights.dtype, *(() if values is None else (values.dtype,)))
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
    if not training:
        rgb = torch.nan_to_num(rgb)
    comp_rgb = accumulate_along_rays(weights, rgb, ray_indices, num_rays)
    override = _background_override()
    if override is not None:
        background = override
    if isinstance(background, str) and background == "random":
        return comp_rgb if training else comp_rgb.clamp(0.0, 1.0)
    if isinstance(background, str) and background == "last_sample":
        if packed:
            raise ValueError("background 'last_sample' is not defined for packed samples (nerfstudio neither)")
        background = rgb[..., -1, :]
    accumulation = accumulate_along_rays(weights, None, ray_indices, num_rays)
    bg = get_background_color(background, tuple(comp_rgb.shape), comp_rgb.device, comp_rgb.dtype)
    comp_rgb = comp_rgb + bg * (1.0 - accumulation)
    return comp_rgb if training else comp_rgb.clamp(0.0, 1.0)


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
    _check_packed(values[..., 0], ray_indices, num_rays)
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
    numerator = accumulate_along_rays(weights, t_mids[..., None], ray_indices, num_rays)
    accumulation = accumulate_along_rays(weights, None, ray_indices, num_rays)
    depth = numerator / (accumulation + DEPTH_EPS)
    if near is None and far is None:
        if t_mids.numel() == 0:
            return depth
        near, far = t_mids.min().to(depth.dtype), t_mids.max().to(depth.dtype)
    if isinstance(near, Tensor) or isinstance(far, Tensor):
        return torch.clamp(
            depth,
            min=None if near is None else torch.as_tensor(near, dtype=depth.dtype, device=depth.device),
            max=None if far is None else torch.as_tensor(far, dtype=depth.dtype, device=depth.device),
        )
    return torch.clamp(depth, min=near, max=far)


def median_depth(
    weights: Union[Float[Tensor, "*bs num_samples"], Float[Tensor, "total_samples"]],
    t_mids: Union[Float[Tensor, "*bs num_samples"], Float[Tensor, "total_samples"]],
    ray_indices: Optional[Int[Tensor, "total_samples"]] = None,
    num_rays: Optional[int] = None,
) -> Union[Float[Tensor, "*bs 1"], Float[Tensor, "num_rays 1"]]:
    r"""Median termination depth: ``t`` of the first sample whose accumulated weight reaches 0.5 (nerfstudio
    ``DepthRenderer(method="median")``).

    .. math::

        i^* = \min\Big\{ i : \sum_{j \le i} w_j \ge 0.5 \Big\}, \qquad d = t_{i^*}

    If the ray never reaches 0.5 the last sample is used (nerfstudio clamps the index). Packed samples, which
    nerfstudio does not support, use the same rule per ray; a ray with no samples gets the largest ``t_mids`` of
    the batch (it escapes, like a batched ray that never reaches 0.5), or 0 if the batch has no samples.

    Example: ``w = [0.25, 0.5, 0.25]``, ``t = [1, 2, 3]``: accumulated ``[0.25, 0.75, 1]``, median ``2``.

    Where it breaks: piecewise constant in ``t`` (its gradient reaches ``t_mids``, never ``weights``); an
    accumulated weight within rounding of 0.5 can pick either neighbour.
    """
    if t_mids.shape != weights.shape:
        raise ValueError(f"t_mids must have weights' shape {tuple(weights.shape)}, got {tuple(t_mids.shape)}")
    if not _is_packed(ray_indices, num_rays):
        if weights.dim() < 1 or weights.shape[-1] == 0:
            raise ValueError(f"batched median depth needs at least one sample per ray, got weights {tuple(weights.shape)}")
        cumulative = torch.cumsum(weights.detach().to(_compute_dtype(weights.dtype)), dim=-1)
        split = torch.full((*weights.shape[:-1], 1), MEDIAN_SPLIT, dtype=cumulative.dtype, device=weights.device)
        index = torch.searchsorted(cumulative.contiguous(), split, side="left").clamp(0, weights.shape[-1] - 1)
        return torch.gather(t_mids, dim=-1, index=index)
    ray_indices = _check_packed(weights, ray_indices, num_rays, "weights")
    layout = _packed_layout(ray_indices, num_rays)
    if weights.numel() == 0:
        return t_mids.new_zeros(num_rays, 1)
    with torch.no_grad():
        w = weights.detach().to(_compute_dtype(weights.dtype)).contiguous()
        cumulative = layout.exclusive(w).add_(w)
        below = torch.zeros(num_rays, dtype=torch.int64, device=w.device).index_add_(
            0, ray_indices, (cumulative < MEDIAN_SPLIT).to(torch.int64)
        )
        index = layout.starts + torch.minimum(below, (layout.counts - 1).clamp(min=0))
        index = index.clamp(max=weights.numel() - 1)
    depth = t_mids.index_select(0, index)
    return torch.where(layout.counts > 0, depth, t_mids.max().detach())[:, None]
