r"""Multi-resolution hash-grid encoding (instant-ngp), in pure torch, fast on CPU: the fast path and its module.

The encoding, its table layout and conventions are defined in :mod:`poro_nerfstudio.fields.hash_layout`, with the
literal per-point reference that the fast path is tested against. This module evaluates the same encoding fast:
:class:`HashGridEncoding` (an ``nn.Module`` owning the table) and :func:`hash_encoding` (the same on a given table
and layout), differentiable with respect to the table.

Where it breaks:

- float32 positions are scaled in float32: ``s = x N_l`` is rounded to ``2^-12`` of a cell at ``N_l = 2048``
  (``1.2e-7`` in ``x``, the float32 spacing of ``x`` itself near 1), so the finest fraction keeps about 12 bits.
  float16/bfloat16 positions are upcast to float32 first (float16 keeps 11 bits: fewer than ``log2(2048)``, so
  the finest levels would lose their fraction altogether).
- Index arithmetic is int32 whenever every intermediate provably fits, otherwise int64. The fast path multiplies
  by the primes reduced modulo ``T`` (the same residues), so the largest product is ``N_l (p mod T) < N_l T``:
  int32 holds it up to ``max_res = 4095`` at ``T = 2^19`` (``2048 * 489905 = 1.0e9`` at nerfacto's defaults).
- The gradient with respect to the positions is not computed on the fast path (the model's positions carry no
  grad). Passing positions that require grad raises, unless the encoder was built with ``position_grad=True``,
  which takes a slower plain-autograd path that differentiates both the table and the positions (the position
  gradient is that of trilinear interpolation: discontinuous across cell faces, zero outside the clamped cube).

How the fast path is fast: one ``autograd.Function`` whose backward ``index_add_``s straight into one gradient
table, level by level; corner rows and weights laid out ``[levels, 8, n]`` (points innermost); dense levels
unhashed; the forward gather fused into ``embedding_bag``; on CPU, two float32 features scattered as one
complex64. Each function says why; the profiles behind these choices, and what was tried and dropped, are in
``docs/performance_notes.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from poro_nerfstudio.fields.hash_layout import PRIMES, HashGridLayout, hash_grid_layout, layout_tensors

_INT32_LIMIT = 2**31  # int32 index arithmetic is exact while every intermediate stays below this


# ----------------------------------------------------------------------------------------------------------------
# Fast path.
# ----------------------------------------------------------------------------------------------------------------


def _index_dtype(layout: HashGridLayout) -> torch.dtype:
    """int32 when every intermediate of the index arithmetic provably fits, else int64 (see the module notes)."""
    reduced = [p % layout.hashmap_size for p in PRIMES]
    worst = layout.total_rows
    for level, res in enumerate(layout.resolutions):
        if layout.hashed[level]:
            # (v + 1) * (p mod T) with v + 1 <= N_l, before masking; OR-ing the offset then stays below total_rows.
            worst = max(worst, res * max(reduced))
    return torch.int32 if worst < _INT32_LIMIT else torch.int64


def _corners(
    x: Float[Tensor, "n 3"],
    res: Tensor,
    res_m1: Tensor,
    mult: Tensor,
    offsets: Tensor,
    deltas: Tensor,
    hashed: bool,
    hashmap_size: int,
    index_dtype: torch.dtype,
) -> Tuple[Tensor, Tensor]:
    """Table rows and trilinear weights of the eight corners of each point's cell: two ``[levels, 8, n]`` tensors.

    ``x`` is already clamped to ``[0, 1]``. Corner ``c = 4 c_x + 2 c_y + c_z``. Points run along the last axis so
    that every elementwise op is a long contiguous loop (with the corners last, each op's inner loop would be 2
    long and the whole would be about 3x slower on CPU).
    """
    n = x.shape[0]
    levels = res.shape[0]
    s = x.t().contiguous().unsqueeze(0) * res  # [levels, 3, n]
    v = torch.floor(s)
    if not hashed:
        v.nan_to_num_(0.0)  # a NaN coordinate reads vertex 0 (hashed rows are masked into range whatever NaN gives)
    torch.minimum(v, res_m1, out=v)  # x = 1 falls in the last cell, with fraction 1; a NaN fraction stays NaN
    # Written in place into preallocated halves: a torch.stack would copy each [levels, 3, n] once more.
    w = x.new_empty(levels, 2, 3, n)  # [levels, c, axis, n]: 1 - f for corner bit 0, f for corner bit 1
    torch.sub(s, v, out=w[:, 1])
    torch.sub(1.0, w[:, 1], out=w[:, 0])
    vi = v.to(index_dtype)
    if hashed:
        terms = torch.empty(levels, 2, 3, n, dtype=index_dtype, device=x.device)  # v_d * p_d and (v_d + 1) * p_d
        torch.mul(vi, mult, out=terms[:, 0])
        torch.add(terms[:, 0], mult, out=terms[:, 1])
        terms.bitwise_and_(hashmap_size - 1)  # T is a power of two: mod T is a mask, applied before the XOR
        terms[:, :, 2].bitwise_or_(offsets)  # a hashed level's offset is a multiple of T: OR == add, commutes with XOR
        xy = terms[:, :, None, 0] ^ terms[:, None, :, 1]  # [levels, 2, 2, n]
        idx = xy.unsqueeze(3) ^ terms[:, None, None, :, 2]  # [levels, 2, 2, 2, n]
    else:
        terms = vi.mul_(mult)  # v_d * (N + 1)^d
        base = terms[:, 0] + terms[:, 1] + terms[:, 2] + offsets.view(levels, 1)  # row of vertex v: [levels, n]
        idx = base.unsqueeze(1) + deltas  # + (c_x + (N + 1) c_y + (N + 1)^2 c_z), per corner: [levels, 8, n]
    weights = (w[:, :, None, 0] * w[:, None, :, 1]).unsqueeze(3) * w[:, None, None, :, 2]
    return idx.reshape(levels, 8, n), weights.reshape(levels, 8, n)


def _on_cpu(tensor: Tensor) -> bool:
    """Whether the CPU-specific kernels apply (a function, so that tests can run the GPU branches on CPU)."""
    return tensor.device.type == "cpu"


def _gather(table: Tensor, idx: Tensor, weights: Tensor) -> Tensor:
    """``sum_c weights[g, c, i] * table[idx[g, c, i]]`` over the 8 corners: ``[g, n, F]``.

    ``embedding_bag`` fuses the gather and the weighted sum (no ``[g, 8, n, F]`` temporary) but wants each point's
    8 corners contiguous, hence the transposed copies (cheaper than any gather over the corner-major layout).
    It covers float32 and float64 on CPU and every float dtype on GPUs; other dtypes take the plain gather.
    """
    levels, _, n = idx.shape
    if not _on_cpu(table) or table.dtype in (torch.float32, torch.float64):
        bags = idx.transpose(1, 2).reshape(-1, 8)
        bag_weights = weights.transpose(1, 2).reshape(-1, 8)
        return F.embedding_bag(bags, table, per_sample_weights=bag_weights, mode="sum").view(levels, n, table.shape[1])
    return (table[idx] * weights.unsqueeze(-1)).sum(dim=1)


def _complex_view_dtype(table: Tensor) -> Optional[torch.dtype]:
    """The complex dtype whose one element is a row of two features, where the CPU backward uses it."""
    if not _on_cpu(table) or table.shape[1] != 2:
        return None
    return {torch.float32: torch.complex64, torch.float64: torch.complex128}.get(table.dtype)


def _scatter_add(table_grad: Tensor, idx: Tensor, src: Tensor) -> None:
    """``table_grad[idx[i]] += src[i]`` for rows ``src`` ``[m, F]``, duplicates accumulated.

    On CPU, ``index_add_`` on a 2-D tensor dispatches one small add per index, while a 1-D ``index_add_`` is a
    tight loop: single features go 1-D directly, wider rows as ``F`` scalar indices. (Two float32/float64 features
    take the complex path in the backward instead.) On a GPU the 2-D ``index_add_`` (atomics) is the fast one.
    """
    features = table_grad.shape[1]
    if not _on_cpu(table_grad):
        table_grad.index_add_(0, idx, src)
    elif features == 1:
        table_grad.view(-1).index_add_(0, idx, src.reshape(-1))
    else:
        flat_idx = (idx.to(torch.int64).unsqueeze(-1) * features + torch.arange(features, device=idx.device)).view(-1)
        table_grad.view(-1).index_add_(0, flat_idx, src.reshape(-1))


@dataclass(frozen=True)
class _PlannedGroup:
    """Consecutive levels sharing one index rule (the dense prefix, or the hashed rest), processed in one pass."""

    start: int
    """First level of the group."""
    stop: int
    """One past its last level."""
    hashed: bool
    constants: Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
    """``res``, ``res - 1`` (position dtype, ``[g, 1, 1]``), multipliers ``[g, 3, 1]``, offsets ``[g, 1, 1]``,
    and the dense corner deltas ``[g, 8, 1]`` (index dtype)."""


@dataclass(frozen=True)
class _Plan:
    groups: Tuple[_PlannedGroup, ...]
    num_levels: int
    hashmap_size: int
    index_dtype: torch.dtype


def _make_plan(
    layout: HashGridLayout,
    resolutions: Tensor,
    multipliers: Tensor,
    offsets: Tensor,
    deltas: Tensor,
    dtype: torch.dtype,
) -> _Plan:
    """Slice the per-level tensors into the dense prefix and the hashed suffix, in the compute dtypes."""
    index_dtype = _index_dtype(layout)
    res = resolutions.to(dtype)
    groups = []
    num_dense = sum(1 for h in layout.hashed if not h)
    for start, stop in ((0, num_dense), (num_dense, layout.num_levels)):
        if start == stop:
            continue
        assert len(set(layout.hashed[start:stop])) == 1, "dense levels must be the coarse prefix"
        constants = (
            res[start:stop].view(-1, 1, 1),
            (res[start:stop] - 1).view(-1, 1, 1),
            multipliers[start:stop].to(index_dtype).unsqueeze(-1),
            offsets[start:stop].to(index_dtype).view(-1, 1, 1),
            deltas[start:stop].to(index_dtype).unsqueeze(-1),
        )
        groups.append(_PlannedGroup(start, stop, layout.hashed[start], constants))
    return _Plan(tuple(groups), layout.num_levels, layout.hashmap_size, index_dtype)


class _HashGridFunction(torch.autograd.Function):
    """Forward: corners and weights per level group, one fused gather. Backward: ``index_add_`` into the table.

    No gradient for the positions (None; the public entry points refuse positions that require grad), and no
    double backward (``once_differentiable`` raises if one is asked for).
    """

    @staticmethod
    def forward(ctx, x: Tensor, table: Tensor, plan: _Plan) -> Tensor:  # type: ignore[override]
        n = x.shape[0]
        out = table.new_empty(n, plan.num_levels, table.shape[1])
        saved: List[Tensor] = []
        for group in plan.groups:
            idx, weights = _corners(x, *group.constants, group.hashed, plan.hashmap_size, plan.index_dtype)
            weights = weights.to(table.dtype)
            out[:, group.start : group.stop] = _gather(table, idx, weights).transpose(0, 1)
            saved += [idx, weights]
        if ctx.needs_input_grad[1]:
            ctx.save_for_backward(*saved)
        ctx.plan = plan
        ctx.table_shape = table.shape
        return out.view(n, plan.num_levels * table.shape[1])

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        if not ctx.needs_input_grad[1]:
            return None, None, None
        plan: _Plan = ctx.plan
        saved = ctx.saved_tensors
        n = grad_out.shape[0]
        features = ctx.table_shape[1]
        grad = grad_out.reshape(n, plan.num_levels, features).contiguous()
        table_grad = grad_out.new_zeros(ctx.table_shape)
        complex_dtype = _complex_view_dtype(table_grad)
        for g, group in enumerate(plan.groups):
            idx, weights = saved[2 * g], saved[2 * g + 1]  # [levels, 8, n]
            if complex_dtype is not None:
                # Two features as one complex number: one index per corner, and real [8, n] * complex [n]
                # is a plain broadcast (no length-2 inner loops).
                table_c = table_grad.view(complex_dtype).view(-1)
                grad_c = grad.view(complex_dtype)[:, group.start : group.stop, 0].t().contiguous()  # [levels, n]
                for j in range(group.stop - group.start):
                    table_c.index_add_(0, idx[j].view(-1), (weights[j] * grad_c[j]).view(-1))
            else:
                for j in range(group.stop - group.start):  # [8, n, F], one level at a time
                    src = weights[j].unsqueeze(-1) * grad[:, group.start + j].unsqueeze(0)
                    _scatter_add(table_grad, idx[j].reshape(-1), src.view(-1, features))
        return None, table_grad, None


def _position_dtype(in_tensor: Tensor, table: Tensor) -> torch.dtype:
    """Positions are scaled in at least float32 (see the module notes), and in float64 if either input is."""
    dtype = torch.promote_types(in_tensor.dtype, table.dtype)
    return dtype if dtype == torch.float64 else torch.float32


def hash_encoding(
    in_tensor: Float[Tensor, "*bs 3"], table: Float[Tensor, "total_rows features"], layout: HashGridLayout
) -> Float[Tensor, "*bs out_dim"]:
    """The hash-grid encoding of ``in_tensor`` (in ``[0, 1]^3``, clamped) with ``table`` laid out by ``layout``.

    Fast path; differentiable with respect to ``table`` only (positions must not require grad; see
    :class:`HashGridEncoding` for the optional position gradient). Output dtype: ``table.dtype``.
    """
    return _encode(in_tensor, table, layout, layout_tensors(layout, table.device), position_grad=False)


def _encode(
    in_tensor: Tensor,
    table: Tensor,
    layout: HashGridLayout,
    layout_tensors: Tuple[Tensor, ...],
    position_grad: bool,
) -> Tensor:
    if in_tensor.shape[-1] != 3:
        raise ValueError(f"in_tensor must have shape [..., 3] (positions in [0, 1]^3); got {tuple(in_tensor.shape)}")
    if not in_tensor.is_floating_point():
        raise TypeError(f"in_tensor must be a floating-point tensor; got {in_tensor.dtype}")
    batch_shape = in_tensor.shape[:-1]
    dtype = _position_dtype(in_tensor, table)
    x = in_tensor.reshape(-1, 3).to(dtype).clamp(0.0, 1.0)
    plan = _make_plan(layout, *layout_tensors, dtype)
    if torch.is_grad_enabled() and in_tensor.requires_grad:
        if not position_grad:
            raise ValueError(
                "HashGridEncoding does not differentiate with respect to the positions on its fast path, but "
                "in_tensor requires grad. Pass in_tensor.detach() if only the table needs a gradient, or build "
                "the encoder with position_grad=True for the slower autograd path that differentiates both."
            )
        out = _encode_autograd(x, table, plan)
    else:
        out = _HashGridFunction.apply(x, table, plan)
    return out.view(*batch_shape, layout.num_levels * table.shape[1])


def _encode_autograd(x: Tensor, table: Tensor, plan: _Plan) -> Tensor:
    """Same values through plain autograd (weights stay differentiable in ``x``); slower, for ``position_grad``."""
    parts = []
    for group in plan.groups:
        res, res_m1 = group.constants[:2]
        with torch.no_grad():
            idx, _ = _corners(x, *group.constants, group.hashed, plan.hashmap_size, plan.index_dtype)
            v = torch.minimum(torch.floor(x.t().unsqueeze(0) * res).nan_to_num_(0.0), res_m1)
        frac = (x.t().unsqueeze(0) * res - v).to(table.dtype)  # [levels, 3, n], differentiable in x
        w = torch.stack((1.0 - frac, frac), dim=1)
        weights = ((w[:, :, None, 0] * w[:, None, :, 1]).unsqueeze(3) * w[:, None, None, :, 2]).reshape(idx.shape)
        parts.append((table[idx] * weights.unsqueeze(-1)).sum(dim=1).transpose(0, 1))  # [n, levels, F]
    return torch.cat(parts, dim=1).reshape(x.shape[0], plan.num_levels * table.shape[1])


class HashGridEncoding(nn.Module):
    """Multi-resolution hash-grid encoding of positions in ``[0, 1]^3``; see the module docstring for the math.

    Args:
        num_levels: number of levels ``L`` (lattices of geometric resolutions).
        features_per_level: features ``F`` per level; the output has ``L * F``.
        log2_hashmap_size: ``T = 2^log2_hashmap_size``, the rows of a hashed level (and the most any level takes).
        min_res: resolution of the coarsest level.
        max_res: resolution of the finest level.
        init_scale: the table starts uniform in ``[-init_scale, init_scale]`` (nerfstudio's ``hash_init_scale``).
        dense_levels: index the coarse levels whose ``(N_l + 1)^3`` vertices fit in ``T`` rows densely, as
            tiny-cuda-nn does. False hashes every level, in nerfstudio's torch ``HashEncoding`` layout.
        position_grad: allow positions that require grad, through a slower autograd path (see the module notes).
    """

    def __init__(
        self,
        num_levels: int = 16,
        features_per_level: int = 2,
        log2_hashmap_size: int = 19,
        min_res: int = 16,
        max_res: int = 2048,
        init_scale: float = 0.001,
        dense_levels: bool = True,
        position_grad: bool = False,
    ) -> None:
        super().__init__()
        for name, value, low in (
            ("num_levels", num_levels, 1),
            ("features_per_level", features_per_level, 1),
            ("log2_hashmap_size", log2_hashmap_size, 1),
            ("min_res", min_res, 1),
        ):
            if not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}; got {value!r}")
        if log2_hashmap_size > 32:
            raise ValueError(f"log2_hashmap_size must be <= 32 (instant-ngp's hash is uint32); got {log2_hashmap_size}")
        if not isinstance(max_res, int) or max_res < min_res:
            raise ValueError(f"max_res must be an integer >= min_res = {min_res}; got {max_res!r}")
        if num_levels == 1 and max_res != min_res:
            raise ValueError(f"with num_levels = 1 there is one resolution: set max_res = min_res = {min_res}")
        self.num_levels = num_levels
        self.features_per_level = features_per_level
        self.log2_hashmap_size = log2_hashmap_size
        self.min_res = min_res
        self.max_res = max_res
        self.position_grad = position_grad
        self.layout = hash_grid_layout(num_levels, log2_hashmap_size, min_res, max_res, dense_levels)
        # In place: no second table-sized temporary at construction (as ``(rand * 2 - 1) * scale`` would make).
        table = torch.empty(self.layout.total_rows, features_per_level).uniform_(-init_scale, init_scale)
        self.table = nn.Parameter(table)
        # Layout buffers: device-resident copies of ``self.layout`` (not saved: the config rebuilds them).
        resolutions, multipliers, offsets, deltas = layout_tensors(self.layout)
        self.register_buffer("resolutions", resolutions, persistent=False)
        self.register_buffer("offsets", offsets, persistent=False)
        self.register_buffer("hashed", torch.tensor(self.layout.hashed), persistent=False)
        self.register_buffer("multipliers", multipliers, persistent=False)
        self.register_buffer("corner_deltas", deltas, persistent=False)

    def get_out_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def forward(
        self, in_tensor: Float[Tensor, "*bs 3"], position_grad: Optional[bool] = None
    ) -> Float[Tensor, "*bs out_dim"]:
        """Encode positions in ``[0, 1]^3`` (clamped); output in the table's dtype.

        ``position_grad`` overrides the module's setting for this call (True: positions that require grad take the
        autograd path; the field's normals use it outside training).
        """
        layout_tensors = (self.resolutions, self.multipliers, self.offsets, self.corner_deltas)
        allow = self.position_grad if position_grad is None else position_grad
        return _encode(in_tensor, self.table, self.layout, layout_tensors, allow)
