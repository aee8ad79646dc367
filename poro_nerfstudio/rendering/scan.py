r"""Segmented scans over packed samples: the packed layout, its checks, and per-ray exclusive prefix sums.

Layouts (nerfacc's): *batched* tensors are ``[*bs, num_samples]``; *packed* tensors are ``[total_samples]`` with
``ray_indices`` non-decreasing in ``[0, num_rays)``. Packed scans are segmented: each ray is summed on its own, so
their precision depends on the ray, never on the size of the batch (a global ``cumsum`` minus per-ray offsets
loses ``eps * total``: in float32 it is off by 7e-3 at 1e5 samples and 5e-2 at 1e6; see
:func:`exclusive_cumsum_packed`).

Contract: :func:`check_packed` validates a packed layout (types and shapes, no device sync); :func:`packed_layout`
checks that ``ray_indices`` are sorted and in range (one device sync) and returns a :class:`PackedLayout`
(:func:`layout_from_counts` builds one with no sync of its own, from :func:`layout_stats` that the caller read
with its own numbers), whose
:meth:`PackedLayout.exclusive` and :meth:`PackedLayout.reverse_exclusive` scan any ``[total_samples]`` tensor of
that layout, ray by ray. :func:`compute_dtype` is the dtype rule that the scan, :mod:`poro_nerfstudio.rendering.transmittance`
and :mod:`poro_nerfstudio.rendering.compositing` share.

Dtypes: float16 and bfloat16 are accepted, the math runs in float32 inside and results come back in the input dtype;
float32 and float64 run in their own precision. Everything is pure torch and device-agnostic (no nerfacc CUDA).
"""

from __future__ import annotations

import math
from typing import Literal, Optional, Tuple

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

ScanMethod = Literal["segmented", "float64", "float32_global"]


def compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """float32 for float16 / bfloat16 / float32 inputs, float64 if any input is float64."""
    out = torch.float32
    for dtype in dtypes:
        if not dtype.is_floating_point:
            raise TypeError(f"expected a floating-point tensor, got dtype {dtype}; cast it with .float()")
        out = torch.promote_types(out, dtype)
    return out


_MIN_PIECE = 16
"""Smallest piece width of the segmented scan: below it the two zero columns of each piece cost more than they save."""


def check_packed(values: Tensor, ray_indices: Tensor, num_rays: int, name: str = "values") -> Tensor:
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


def indices_where(mask: Bool[Tensor, "n"], count: int) -> Int[Tensor, "count"]:
    """``torch.nonzero(mask)[:, 0]`` when the host already knows ``count = mask.sum()`` (read together with other
    numbers): no host sync. Each True entry scatters its index to its rank among the True entries; the False ones
    go to a spare slot past the end, which is dropped. Where it breaks: a wrong ``count`` gives wrong indices
    (garbage past the true count, or missing ones), unchecked."""
    slot = torch.where(mask, torch.cumsum(mask, 0) - 1, count)
    out = torch.empty(count + 1, dtype=torch.int64, device=mask.device)
    out.scatter_(0, slot, torch.arange(mask.numel(), device=mask.device))
    return out[:count]


def _candidate_shifts(max_total: int) -> range:
    """The log2 of every piece width :class:`PackedLayout` may pick for at most ``max_total`` samples: its ``cap``
    is a power of two from ``_MIN_PIECE`` to ``2 total`` (set by ``total / nonempty``, which is at least 1)."""
    high = max(_MIN_PIECE, 1 << math.ceil(math.log2(max(2.0 * max_total, 1.0))))
    return range(_MIN_PIECE.bit_length() - 1, high.bit_length())


def layout_stats(counts: Int[Tensor, "num_rays"], max_total: int) -> Int[Tensor, "k"]:
    """What the host needs to build the :class:`PackedLayout` of per-ray ``counts`` summing to at most ``max_total``,
    as one int64 device vector: ``[longest, nonempty, pieces at each candidate width]``. A caller that reads it
    with its own numbers (one ``tolist``) builds the layout with :func:`layout_from_counts` and no further sync."""
    if counts.numel() == 0:
        return counts.new_zeros(2)
    shifts = _candidate_shifts(max_total)
    shift = torch.arange(shifts.start, shifts.stop, device=counts.device, dtype=torch.int64)[:, None]
    pieces = ((counts[None, :] + ((1 << shift) - 1)) >> shift).sum(1)
    return torch.cat([torch.stack([counts.max(), (counts > 0).sum()]), pieces])


def _decode_stats(values, max_total: int) -> Tuple[int, int, dict]:
    longest, nonempty = int(values[0]), int(values[1])
    return longest, nonempty, dict(zip(_candidate_shifts(max_total), (int(v) for v in values[2:])))


def layout_from_counts(ray_indices: Tensor, num_rays: int, counts: Tensor, values, max_total: int) -> "PackedLayout":
    """The layout of sorted int64 ``ray_indices`` whose per-ray ``counts`` the caller has, with ``values`` the host
    copy of ``layout_stats(counts, max_total)``. Unchecked (no sync): for samples the caller itself kept, in order,
    from a checked layout (``counts`` must be those of ``ray_indices``)."""
    return PackedLayout(ray_indices, num_rays, torch.cumsum(counts, 0) - counts, counts,
                        *_decode_stats(values, max_total))


def _packed_stats(ray_indices: Tensor, num_rays: int) -> Tuple[Tensor, Tensor, int, int, dict]:
    """``(starts, counts, longest, nonempty, pieces)`` of sorted int64 ``ray_indices``; checks sort and range (one
    host sync: the counts are scattered on the device, and the numbers the host needs come back together)."""
    counts = torch.zeros(num_rays, dtype=torch.int64, device=ray_indices.device)
    if ray_indices.numel() == 0:
        return counts, counts, 0, 0, {}
    first, last = ray_indices[0], ray_indices[-1]
    if ray_indices.numel() > 1:
        unsorted = (ray_indices[1:] < ray_indices[:-1]).any()
    else:
        unsorted = ray_indices.new_zeros((), dtype=torch.bool)
    # Out-of-range indices would make index_add_ fail before the check could name them: count clamped ones.
    counts.index_add_(0, ray_indices.clamp(0, num_rays - 1), torch.ones_like(ray_indices))
    total = ray_indices.numel()
    values = torch.cat([torch.stack([unsorted.long(), first, last]), layout_stats(counts, total)]).tolist()
    unsorted_, first_, last_ = values[:3]
    if unsorted_ or first_ < 0 or last_ >= num_rays:
        raise ValueError(
            "ray_indices must be sorted (non-decreasing, as nerfacc packs them) and lie in "
            f"[0, num_rays={num_rays}); got first {first_}, last {last_}, sorted: {not unsorted_}; sort the samples by ray"
        )
    return (torch.cumsum(counts, 0) - counts, counts, *_decode_stats(values[3:], total))


def packed_layout(ray_indices: Tensor, num_rays: int) -> "PackedLayout":
    """The segmented-scan layout of sorted int64 ``ray_indices`` (checked, see :func:`_packed_stats`)."""
    return PackedLayout(ray_indices, num_rays, *_packed_stats(ray_indices, num_rays))


class PackedLayout:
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
        self, ray_indices: Tensor, num_rays: int, starts: Tensor, counts: Tensor, longest: int, nonempty: int,
        pieces_at: Optional[dict] = None,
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
            # The pieces' count came back with the caller's read (pieces_at: log2 width -> count); else one sync.
            known = (pieces_at or {}).get(self.shift)
            self.num_pieces = int(pieces.sum()) if known is None else known
            piece = (arange - starts.index_select(0, ray_indices)).bitwise_right_shift_(self.shift)
            offset = self.first_piece * (self.width + 2) - starts + 1
            self.write = offset.index_select(0, ray_indices).add_(arange).add_(piece.mul_(2))
            piece_rays = torch.repeat_interleave(
                torch.arange(num_rays, device=device), pieces, output_size=self.num_pieces
            )
            self.child = PackedLayout(piece_rays, num_rays, self.first_piece, pieces, -(-longest // cap), nonempty)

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
    def forward(ctx, values: Tensor, layout: PackedLayout, reverse: bool) -> Tensor:  # type: ignore[override]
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

    - ``"segmented"`` (default): each ray is scanned on its own in a padded buffer (:class:`PackedLayout`); the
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
    ray_indices = check_packed(values, ray_indices, num_rays)
    dtype = compute_dtype(values.dtype)
    if method == "segmented":
        layout = packed_layout(ray_indices, num_rays)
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
