"""Which marched samples the field evaluates: a per-ray budget, then a no-grad pass that stops at termination.

Budget (:func:`thin_samples`). While the occupancy grid is still dense (the first minutes on an unbounded scene),
a ray can march through 600 occupied lattice steps. A ray with ``N > B`` samples keeps one sample in each run of
``m = ceil(N / B)`` consecutive ones, which stands for the whole run: its step length becomes the run's summed
length, so the porosity renderer (which is step-aware, ``docs/design.md`` §1) integrates the same ray with a coarser
quadrature. Once the grid has carved empty space, rays have fewer than ``B`` samples and keep all of them.

Termination (:func:`select_samples`).

The marcher emits every sample in an occupied cell, including those behind the first surface, which the grid cannot
carve (no training ray reaches them, so their rho never falls). Of those samples only a prefix of each ray matters:

.. math::

    \\text{keep}_i \\iff T_i \\ge \\varepsilon_{stop} \\ \\wedge\\ w_i \\ge w_{min}, \\qquad
    T_i = \\exp\\Big(-\\sum_{j<i} \\tau_j\\Big), \\quad w_i = T_i (1 - e^{-\\tau_i})

(``tau`` from the porosity logits, :func:`poro_nerfstudio.rendering.transmittance.tau_from_logits`). :func:`select_samples`
computes this mask without evaluating the logits of samples after a ray's termination: round ``r`` evaluates the
next ``first_round * 2^r`` samples of each ray still alive (``sum tau < -log eps`` so far, samples left), so a
ray that terminates after ``m`` samples costs fewer than ``2 m + first_round`` evaluations instead of all of its
samples. The termination level is ``eps = max(eps_stop, w_min)``: a sample with ``T_i < w_min`` has
``w_i = T_i (1 - e^{-tau_i}) < w_min`` and is dropped by the weight rule whatever its logit, so with ``w_min >
eps_stop`` the rays may stop where ``T`` falls below ``w_min`` (two horns test views at ``w_min = 1e-3``: 9.1 ->
8.2 s per render, ``docs/real_captures.md``). A sample after termination is dropped whatever its logit, so the mask equals the one computed
from every logit (:func:`reference_select_samples`), up to float rounding of the partial sums.

Example: ``eps_stop = 1e-4, w_min = 1e-3``: a ray stops once its transmittance is below 1e-3 (``sum tau > 6.9``),
not 1e-4 (9.2); the samples between would all have had weights below 1e-3.

Where it breaks: with ``early_stop_eps = min_weight = 0`` no ray terminates and every sample is evaluated (in
rounds, at a little more cost than one pass). ``w_min > 0`` drops samples that matter little to their pixel (at most
``w_min`` times the number dropped, per ray): that bias is the price of the speed, as nerfacc's ``alpha_thre``.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from poro_nerfstudio.rendering.scan import PackedLayout, indices_where, layout_from_counts, layout_stats
from poro_nerfstudio.rendering.transmittance import tau_from_logits, weights_from_logits_packed

FIRST_ROUND = 8
"""Samples per ray in the first round of :func:`select_samples`, doubling each round. Rays keep 10-20 samples, so one
that keeps 12 evaluates 24 (rounds of 8 and 16) instead of 32. Chosen on horns' renders (``docs/real_captures.md``)."""

LogitsFn = Callable[[Float[Tensor, "n 3"]], Float[Tensor, "n"]]
FieldFn = Callable[[Float[Tensor, "n 3"]], tuple[Float[Tensor, "n"], Float[Tensor, "n f"]]]
Thinned = tuple[Int[Tensor, "m"], Float[Tensor, "m"], Float[Tensor, "m"], Float[Tensor, "m"]]


class Kept(NamedTuple):
    """The kept samples: their sorted indices into the ``total`` marched ones, and the scan layout of their ray
    indices (built from the numbers the selection reads anyway, so the renderer's weights need no sync of their own)."""

    indices: Int[Tensor, "kept"]
    layout: PackedLayout
    total: int

    @property
    def mask(self) -> Bool[Tensor, "total_samples"]:
        """The kept samples as a mask over the marched ones (built on each call; training needs only the indices)."""
        mask = torch.zeros(self.total, dtype=torch.bool, device=self.indices.device)
        mask[self.indices] = True
        return mask


@torch.no_grad()
def thin_samples(
    ray_indices: Int[Tensor, "total_samples"],
    t_starts: Float[Tensor, "total_samples"],
    t_ends: Float[Tensor, "total_samples"],
    num_rays: int,
    budget: int,
    jitter: bool = False,
) -> Optional[Thinned]:
    """At most ``budget`` samples per ray (see the module docstring), or None when no ray has more.

    Ray ``r`` with ``N_r`` samples is cut into runs of ``m_r = ceil(N_r / budget)`` consecutive samples (the last run
    may be shorter). Each run keeps one representative: the sample at offset ``min(phase_r, run length - 1)``, where
    ``phase_r`` is uniform in ``[0, m_r)`` with ``jitter`` (training: every sample of a run can stand for it) and
    ``m_r // 2`` without (rendering: deterministic).

    Returns ``(representatives, deltas, t_starts, t_ends)``: the representatives' indices into the packed samples
    (sorted, so the result is still sorted by ray), each run's summed step length (the gaps of skipped empty cells
    between its samples excluded) and the run's first start and last end.

    Example: a ray of 10 samples with budget 4 has m = 3: runs {0,1,2}, {3,4,5}, {6,7,8}, {9}; without jitter the
    representatives are samples 1, 4, 7 and 9.
    """
    total = ray_indices.shape[0]
    if total == 0 or budget <= 0:
        return None
    counts = torch.bincount(ray_indices, minlength=num_rays)
    if int(counts.max()) <= budget:
        return None
    device = ray_indices.device
    run = torch.div(counts + budget - 1, budget, rounding_mode="floor").clamp(min=1)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(total, device=device) - starts.index_select(0, ray_indices)
    m = run.index_select(0, ray_indices)
    offset = rank % m
    first = offset == 0
    group = torch.cumsum(first.to(torch.int64), 0) - 1
    num_groups = int(group[-1]) + 1
    size = torch.bincount(group, minlength=num_groups)
    first_index = torch.nonzero(first)[:, 0]
    if jitter:
        phase = torch.floor(torch.rand(num_rays, device=device) * run).to(torch.int64).clamp(max=run - 1)
    else:
        phase = torch.div(run, 2, rounding_mode="floor")
    group_ray = ray_indices.index_select(0, first_index)
    rep = first_index + torch.minimum(phase.index_select(0, group_ray), size - 1)
    deltas = torch.zeros(num_groups, dtype=t_starts.dtype, device=device).index_add_(0, group, t_ends - t_starts)
    last_index = first_index + size - 1
    return rep, deltas, t_starts.index_select(0, first_index), t_ends.index_select(0, last_index)


def reference_thin_samples(ray_indices, t_starts, t_ends, num_rays: int, budget: int) -> Optional[Thinned]:
    """Twin of :func:`thin_samples` without jitter: a loop over rays and runs, in float64."""
    if ray_indices.shape[0] == 0 or budget <= 0:
        return None
    counts = torch.bincount(ray_indices, minlength=num_rays).tolist()
    if max(counts) <= budget:
        return None
    reps, deltas, starts, ends = [], [], [], []
    base = 0
    for n in counts:
        m = max(1, -(-n // budget))
        for lo in range(0, n, m):
            hi = min(lo + m, n)
            reps.append(base + lo + min(m // 2, hi - lo - 1))
            deltas.append(sum(float(t_ends[base + i]) - float(t_starts[base + i]) for i in range(lo, hi)))
            starts.append(float(t_starts[base + lo]))
            ends.append(float(t_ends[base + hi - 1]))
        base += n
    f64 = lambda values: torch.tensor(values, dtype=torch.float64)  # noqa: E731
    return torch.tensor(reps, dtype=torch.int64), f64(deltas), f64(starts), f64(ends)


def _final_mask(logits, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight, layout=None) -> Tensor:
    weights, transmittance = weights_from_logits_packed(logits, ray_indices, num_rays, deltas=deltas, delta0=delta0,
                                                        layout=layout)
    keep = transmittance >= early_stop_eps
    if min_weight > 0:
        keep &= weights >= min_weight
    return keep


@torch.no_grad()
def select_samples(
    logits_fn: LogitsFn,
    positions: Float[Tensor, "total_samples 3"],
    ray_indices: Int[Tensor, "total_samples"],
    num_rays: int,
    deltas: Float[Tensor, "total_samples"],
    delta0: float,
    early_stop_eps: float = 1e-4,
    min_weight: float = 0.0,
    first_round: int = FIRST_ROUND,
) -> Optional[Bool[Tensor, "total_samples"]]:
    """The samples to keep (see the module docstring), or None to keep all (no criterion, or no samples).

    Args:
        logits_fn: positions [m, 3] -> porosity logits [m] (the field's rho head), called under no_grad.
        positions, ray_indices, deltas: the packed samples, sorted by ray (the marcher's output).
        num_rays, delta0: as for :func:`poro_nerfstudio.rendering.transmittance.weights_from_logits_packed`.
        early_stop_eps: drop samples whose transmittance is below this (0: no termination).
        min_weight: drop samples whose weight is below this (0: keep them).
        first_round: samples per ray in the first round; each round doubles it.

    Example: a ray of 1,000 samples whose first 10 are opaque terminates in round 0 (32 evaluations, not 1,000).
    """
    kept = select_kept(logits_fn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight,
                       first_round)
    return None if kept is None else kept.mask


@torch.no_grad()
def select_kept(logits_fn: LogitsFn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps=1e-4,
                min_weight=0.0, first_round=FIRST_ROUND) -> Optional[Kept]:
    """:func:`select_samples` (same arguments), returning the kept samples as a :class:`Kept` (what training uses:
    ``PackedSamples.subset`` takes it with no sync), or None to keep all."""
    if positions.shape[0] == 0 or (early_stop_eps <= 0 and min_weight <= 0):
        return None
    fn = lambda x: (logits_fn(x), None)  # noqa: E731
    kept, _, _ = _select_in_rounds(
        fn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight, first_round
    )
    return kept


@torch.no_grad()
def select_and_evaluate(
    field_fn: FieldFn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps=1e-4, min_weight=0.0,
    first_round=FIRST_ROUND,
) -> tuple[Bool[Tensor, "total_samples"], Float[Tensor, "kept"], Float[Tensor, "kept features"]]:
    """:func:`select_samples` for rendering: also returns the kept samples' logits and features from the same pass.

    Without gradients (rendering) the field's output at a kept sample is the one the selection pass already
    computed, so evaluating the kept samples again (as training must, with autograd) only repeats work: on horns'
    test views the selection pass evaluates ~37 samples per ray and keeps ~19, so reusing its outputs removes a third
    of the field evaluations of a render.

    Args:
        field_fn: positions [m, 3] -> (logits [m], features [m, F]) (the field's ``logits_and_features``).
        the rest: as for :func:`select_samples` (their shapes and defaults too).

    Returns:
        ``(keep, logits, features)``: the mask over all samples (every sample kept when there is no criterion) and the
        outputs of the kept ones, in packed order (``logits[i]`` belongs to ``positions[keep][i]``).
    """
    kept, logits, features = select_kept_and_evaluate(
        field_fn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight, first_round
    )
    if kept is None:
        return torch.ones(positions.shape[0], dtype=torch.bool, device=positions.device), logits, features
    return kept.mask, logits, features


@torch.no_grad()
def select_kept_and_evaluate(field_fn: FieldFn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps=1e-4,
                             min_weight=0.0, first_round=FIRST_ROUND):
    """:func:`select_and_evaluate` (same arguments and outputs) with the kept samples as a :class:`Kept`, or None
    when every sample is kept (no criterion, or no samples)."""
    if positions.shape[0] == 0 or (early_stop_eps <= 0 and min_weight <= 0):
        logits, features = field_fn(positions)
        return None, logits.reshape(-1), features
    kept, logits, features = _select_in_rounds(
        field_fn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight, first_round
    )
    return kept, logits.index_select(0, kept.indices), features.index_select(0, kept.indices)


@torch.no_grad()
def select_for_shading(
    field_fn: FieldFn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps=1e-4, min_weight=0.0,
) -> tuple[Bool[Tensor, "total_samples"], Float[Tensor, "kept"], Float[Tensor, "kept features"], Float[Tensor, "kept"]]:
    r"""For a preview: every sample evaluated in one pass (``field_fn`` cheap, a lookup:
    :class:`~poro_nerfstudio.viewer.bake.PreviewVolume`), then the samples worth a colour-head evaluation, with
    weights that keep each ray's accumulation.

    .. math::

        \text{keep}_i \iff T_i \ge \varepsilon \wedge (w_i \ge w_{min} \vee w_i = \max_{j \in r} w_j), \qquad
        w'_i = w_i \, \frac{\sum_{j \in r,\ T_j \ge \varepsilon} w_j}{\sum_{j \in r,\ \text{keep}_j} w_j}

    (``T``, ``w`` from every sample's logit, as :func:`select_samples`'s mask with ``w_min = 0``). Unlike that mask,
    dropping a small weight does not drop its share of the pixel: the kept samples of its ray take it in proportion
    (so the dropped samples get their ray's weighted-mean kept colour), and every ray with a sample keeps its
    largest. The accumulation is exactly that of the transmittance cut alone; the colour is off by at most the
    dropped weight times the colour difference along the ray. (Dropping the small weights outright, as the model's
    ``min_weight`` does, loses their share of the accumulation: on a soft silhouette, where many samples each hold
    little weight, up to ~0.13 of a pixel at ``w_min = 1e-2``, measured once on a ball.)

    Returns ``(keep, logits, features, weights)``: the mask over all samples, and the kept samples' outputs and
    weights ``w'`` in packed order.
    """
    logits, features = field_fn(positions)
    logits = logits.reshape(-1)
    weights, transmittance = weights_from_logits_packed(logits, ray_indices, num_rays, deltas=deltas, delta0=delta0)
    alive = transmittance >= early_stop_eps
    weights = torch.where(alive, weights, 0.0)
    largest = torch.zeros(num_rays, dtype=weights.dtype, device=weights.device)
    largest.scatter_reduce_(0, ray_indices, weights, reduce="amax")
    keep = alive & ((weights >= min_weight) | (weights == largest.index_select(0, ray_indices)))
    kept = torch.nonzero(keep)[:, 0]
    kept_rays, kept_weights = ray_indices.index_select(0, kept), weights.index_select(0, kept)
    total = torch.zeros(num_rays, dtype=weights.dtype, device=weights.device).index_add_(0, ray_indices, weights)
    shaded = torch.zeros_like(total).index_add_(0, kept_rays, kept_weights)
    scale = torch.where(shaded > 0, total / torch.where(shaded > 0, shaded, 1.0), 1.0)
    return keep, logits.index_select(0, kept), features.index_select(0, kept), kept_weights * scale.index_select(0, kept_rays)


def _select_in_rounds(fn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight, first_round):
    """The rounds of the module docstring. ``fn`` maps positions to ``(logits, features or None)``; returns the
    :class:`Kept`, every sample's logit (meaningful where evaluated) and, when ``fn`` gives features, every sample's
    features (likewise).

    Host syncs (each stops a GPU): one read per round (how many samples it evaluates, with the first round the
    longest ray, and the layout numbers of the evaluated prefix so far), none for a round that the longest ray shows
    would be empty, and one for the kept samples (their count and layout). Every other size is then known."""
    total = positions.shape[0]
    device = positions.device
    ray_indices = ray_indices.long()
    # index_add_, not bincount: bincount sizes its output from the input's max (a sync on CUDA).
    counts = torch.zeros(num_rays, dtype=torch.int64, device=device).index_add_(0, ray_indices, torch.ones_like(ray_indices))
    rank = torch.arange(total, device=device) - (torch.cumsum(counts, 0) - counts).index_select(0, ray_indices)
    eps = max(early_stop_eps, min_weight)  # below T = min_weight, w < min_weight too (module docstring)
    stop_tau = -math.log(eps) if eps > 0 else math.inf
    logits = torch.empty(total, dtype=positions.dtype, device=device)
    features: Optional[Tensor] = None
    evaluated = torch.zeros(total, dtype=torch.bool, device=device)
    # tau_from_logits returns float32 for half inputs: sum in that (or a wider) type.
    tau_sum = torch.zeros(num_rays, dtype=torch.promote_types(positions.dtype, torch.float32), device=device)
    alive = counts > 0
    done = torch.zeros_like(counts)  # each ray's evaluated prefix
    lo, size, longest, num_evaluated = 0, first_round, None, 0
    while longest is None or lo < longest:
        window = (rank >= lo) & (rank < lo + size) & alive.index_select(0, ray_indices)
        done_next = done + torch.where(alive, (counts - lo).clamp(0, size), 0)
        head = [window.sum()] + ([counts.max()] if longest is None else [])
        values = torch.cat([torch.stack(head), layout_stats(done_next, total)]).tolist()
        num_chosen, stats = values[0], values[len(head):]
        if longest is None:
            longest = values[1]
        if num_chosen == 0:
            break
        chosen = indices_where(window, num_chosen)
        a, f = fn(positions.index_select(0, chosen))
        a = a.reshape(-1).to(logits.dtype)
        logits[chosen] = a
        if f is not None:
            if features is None:
                features = f.new_empty((total, f.shape[-1]))
            features[chosen] = f
        evaluated[chosen] = True
        tau_sum.index_add_(0, ray_indices.index_select(0, chosen), tau_from_logits(a, deltas.index_select(0, chosen), delta0))
        done, num_evaluated = done_next, num_evaluated + num_chosen
        lo += size
        size *= 2
        alive &= (tau_sum < stop_tau) & (counts > lo)
    # The evaluated samples are a prefix of each ray, so their transmittance is exact on the subset; `stats` are
    # those of `done` (the last read's, or an empty round's, which evaluated nothing).
    idx = indices_where(evaluated, num_evaluated)
    idx_rays = ray_indices.index_select(0, idx)
    layout = layout_from_counts(idx_rays, num_rays, done, stats, total)
    final = _final_mask(logits.index_select(0, idx), idx_rays, num_rays, deltas.index_select(0, idx), delta0,
                        early_stop_eps, min_weight, layout)
    kept_counts = torch.zeros_like(counts).index_add_(0, idx_rays, final.long())
    values = torch.cat([final.sum()[None], layout_stats(kept_counts, total)]).tolist()
    kept = idx.index_select(0, indices_where(final, values[0]))
    kept_layout = layout_from_counts(ray_indices.index_select(0, kept), num_rays, kept_counts, values[1:], total)
    return Kept(kept, kept_layout, total), logits, features


@torch.no_grad()
def reference_select_samples(
    logits_fn: LogitsFn, positions, ray_indices, num_rays, deltas, delta0, early_stop_eps=1e-4, min_weight=0.0
) -> Optional[Bool[Tensor, "total_samples"]]:
    """Twin of :func:`select_samples` (its arguments, less ``first_round``) that evaluates every sample's logit in one
    pass."""
    if positions.shape[0] == 0 or (early_stop_eps <= 0 and min_weight <= 0):
        return None
    logits = logits_fn(positions).reshape(-1)
    return _final_mask(logits, ray_indices, num_rays, deltas, delta0, early_stop_eps, min_weight)
