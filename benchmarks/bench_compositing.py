"""Benchmark: porosity compositing (log space) against the literal cumprod, nerfstudio and nerfacc, on CPU.

Forward plus backward (from the weights, with a random cotangent) of:

1. ours: :func:`poro_nerfstudio.rendering.transmittance.weights_from_logits` / ``_packed`` from logits (``delta = delta0``: the
   ``sigmoid`` path), and with explicit ``deltas`` (the step-aware ``expm1`` path);
2. the literal proposal eq. 4: ``w = rho * cumprod(1 - rho)`` from ``rho``;
3. nerfstudio ``RaySamples.get_weights(sigma)`` (exp / cumsum form), the baseline of every ratio;
4. nerfacc's batched pure-torch ``render_weight_from_alpha(rho)`` and ``render_weight_from_density(sigma)``.

Each method starts from its own field output (logits, rho or sigma; made from the same logits outside the timer).
Packed batches (1e5, 1e6 samples over 4096 rays of random length) run ours packed; the baselines have no packed
CPU form (nerfacc's packed scans are CUDA-only) and run on the equivalent zero-padded ``[4096, longest]`` batch.

Errors: max abs error of the weights and of the composite ``sum w c + (1 - acc) * white`` (random colours)
against float64 (ours in float64, which the tests show equals nerfstudio's float64 get_weights to 1e-14).

A second table times the packed exclusive scan (segmented / float64 global / float32 global) and measures the
float32 global scan's cancellation against the total number of samples.

Run from the repo root (timings must never overlap another benchmark); the report is
:mod:`benchmarks.compositing_report`'s:

    python -m benchmarks.bench_compositing [--quick]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import nerfacc
import torch
import torch.nn.functional as F
from nerfstudio.cameras.rays import Frustums, RaySamples

from benchmarks import compositing_report, provenance
from benchmarks.files import write_text
from poro_nerfstudio.rendering import compositing
from poro_nerfstudio.rendering import scan
from poro_nerfstudio.rendering import transmittance

NUM_RAYS = 4096
"""Rays per batch: nerfacto's default train_num_rays_per_batch."""
DELTA0 = 1.0
"""Reference step; deltas equal it, so every method sees the same opacities."""

# ----------------------------------------------------------------------------------------------------------------
# inputs


def make_logits(kind: str, shape, generator) -> torch.Tensor:
    """float64 logits. typical: N(0, 3^2), the proposal's "random examples"; extreme: saturated, every sample
    +-1e4 or +-30 (rho = 0 or 1 to float precision); long: N(-6, 1), a thin medium whose T decays slowly, so that
    thousands of samples matter."""
    if kind == "typical":
        return torch.randn(shape, generator=generator, dtype=torch.float64) * 3.0
    if kind == "extreme":
        values = torch.tensor([1e4, -1e4, 30.0, -30.0], dtype=torch.float64)
        return values[torch.randint(0, 4, shape, generator=generator)]
    if kind == "long":
        return torch.randn(shape, generator=generator, dtype=torch.float64) - 6.0
    raise ValueError(kind)


def packed_lengths(total: int, generator) -> torch.Tensor:
    """Ray lengths uniform in [0, 2 * mean]: what an occupancy marcher gives (some rays miss, some cross)."""
    mean = total / NUM_RAYS
    return torch.randint(0, int(2 * mean) + 1, (NUM_RAYS,), generator=generator)


# ----------------------------------------------------------------------------------------------------------------
# methods: each returns a closure computing float32 weights [num_rays, num_samples] (or packed) with autograd


def ray_samples(deltas: torch.Tensor) -> RaySamples:
    shape = deltas.shape
    ends = torch.cumsum(deltas, -1)[..., None]
    frustums = Frustums(
        origins=torch.zeros(*shape, 3), directions=torch.ones(*shape, 3), starts=ends - deltas[..., None], ends=ends,
        pixel_area=torch.ones(*shape, 1),
    )
    return RaySamples(frustums=frustums, deltas=deltas[..., None])


def literal_cumprod(rho: torch.Tensor) -> torch.Tensor:
    """Proposal eq. 4 as written: w_i = rho_i prod_{j<i} (1 - rho_j)."""
    transmittance = torch.cumprod(torch.cat([torch.ones_like(rho[..., :1]), 1.0 - rho[..., :-1]], -1), -1)
    return rho * transmittance


def batched_methods(logits32: torch.Tensor):
    """(name, leaf input, forward) for a float32 batch [num_rays, num_samples]."""
    deltas = torch.full_like(logits32, DELTA0)
    samples = ray_samples(deltas)
    t_ends = torch.cumsum(deltas, -1)
    t_starts = t_ends - deltas
    sigma = (F.softplus(logits32) / DELTA0).detach()
    rho = torch.sigmoid(logits32).detach()
    return [
        ("(1) ours, delta = delta0", logits32, lambda a: transmittance.weights_from_logits(a)[0]),
        ("(1) ours, with deltas", logits32, lambda a: transmittance.weights_from_logits(a, deltas, DELTA0)[0]),
        ("(2) literal cumprod(1 - rho)", rho, literal_cumprod),
        ("(3) nerfstudio get_weights", sigma, lambda s: samples.get_weights(s[..., None])[..., 0]),
        ("(4) nerfacc weight_from_alpha", rho, lambda r: nerfacc.render_weight_from_alpha(r)[0]),
        ("(4) nerfacc weight_from_density", sigma, lambda s: nerfacc.render_weight_from_density(t_starts, t_ends, s)[0]),
    ]


# ----------------------------------------------------------------------------------------------------------------
# timing


BASELINE = "(3) nerfstudio get_weights"


def time_methods(methods, cotangents, repeats: int, warmup: int):
    """Forward + backward in ms: ``(median, q1, q3, ratio)`` per method, methods interleaved in every repeat.

    ``ratio`` is the median over repeats of ``t_method / t_baseline`` *within the same repeat* (a paired estimate):
    the machine is shared, and load that slows one repeat slows both sides of its ratio.
    """
    leaves = {name: x.detach().clone().requires_grad_() for name, x, _ in methods}
    runs = {name: [] for name, _, _ in methods}
    for rep in range(warmup + repeats):
        for name, _, fn in methods:
            leaf = leaves[name]
            leaf.grad = None
            start = time.perf_counter()
            weights = fn(leaf)
            torch.autograd.backward([weights], [cotangents[name]])
            elapsed = time.perf_counter() - start
            if rep >= warmup:
                runs[name].append(elapsed * 1e3)
    base = next((v for name, v in runs.items() if name.startswith(BASELINE)), None)
    out = {}
    for name, v in runs.items():
        ratio = statistics.median(t / b for t, b in zip(v, base)) if base else float("nan")
        out[name] = (statistics.median(v), *statistics.quantiles(v, n=4)[::2], ratio)
    return out


REL_FLOOR = 1e-30
"""Relative weight errors are taken where the float64 weight exceeds this: far above float32's flush to 0 (1.2e-38)."""


def rel_err(weights: torch.Tensor, truth: torch.Tensor) -> float:
    mask = truth > REL_FLOOR
    return ((weights - truth).abs()[mask] / truth[mask]).max().item() if mask.any() else 0.0


def composite(weights: torch.Tensor, colours: torch.Tensor) -> torch.Tensor:
    """sum w c + (1 - acc) * white, in float64 from the given weights."""
    w = weights.double()
    return (w[..., None] * colours).sum(-2) + (1.0 - w.sum(-1, keepdim=True))


def batched_rows(kind: str, shape, repeats: int, warmup: int, generator):
    logits = make_logits(kind, shape, generator)
    truth, _ = transmittance.weights_from_logits(logits)
    colours = torch.rand(*shape, 3, generator=generator, dtype=torch.float64)
    truth_c = composite(truth, colours)
    methods = batched_methods(logits.float())
    cotangent = torch.randn(shape, generator=generator)
    timings = time_methods(methods, {name: cotangent for name, _, _ in methods}, repeats, warmup)
    rows = []
    for name, leaf, fn in methods:
        with torch.no_grad():
            weights = fn(leaf).double()
        rows.append(
            dict(method=name, ms=timings[name], err_w=(weights - truth).abs().max().item(),
                 err_c=(composite(weights, colours) - truth_c).abs().max().item(), rel_w=rel_err(weights, truth))
        )
    return rows


def packed_rows(kind: str, total: int, repeats: int, warmup: int, generator):
    lengths = packed_lengths(total, generator)
    ray_indices = torch.repeat_interleave(torch.arange(NUM_RAYS), lengths)
    n, longest = ray_indices.numel(), int(lengths.max())
    logits = make_logits(kind, (n,), generator)
    colours = torch.rand(n, 3, generator=generator, dtype=torch.float64)
    truth, _ = transmittance.weights_from_logits_packed(logits, ray_indices, NUM_RAYS)
    truth_c = compositing.composite_rgb(truth, colours, "white", ray_indices, NUM_RAYS, training=True)
    # The padded batch for baselines: padding is empty (logit -inf: rho = 0, sigma = 0).
    position = torch.arange(n) - torch.repeat_interleave(torch.cumsum(lengths, 0) - lengths, lengths)
    padded = torch.full((NUM_RAYS, longest), -math.inf, dtype=torch.float64)
    padded[ray_indices, position] = logits
    pad_colours = torch.zeros(NUM_RAYS, longest, 3, dtype=torch.float64)
    pad_colours[ray_indices, position] = colours
    logits32 = logits.float()
    deltas = torch.full_like(logits32, DELTA0)  # made outside the timer, as the baselines' inputs are
    methods = [
        ("(1) ours packed, delta = delta0", logits32,
         lambda a: transmittance.weights_from_logits_packed(a, ray_indices, NUM_RAYS)[0]),
        ("(1) ours packed, with deltas", logits32,
         lambda a: transmittance.weights_from_logits_packed(a, ray_indices, NUM_RAYS, deltas, DELTA0)[0]),
    ]
    padded_methods = [(name + " [padded]", leaf, fn) for name, leaf, fn in batched_methods(padded.float())[2:]]
    cotangent = torch.randn(n, generator=generator)
    cotangent_padded = torch.zeros(NUM_RAYS, longest)
    cotangent_padded[ray_indices, position] = cotangent
    cotangents = {name: cotangent for name, _, _ in methods}
    cotangents.update({name: cotangent_padded for name, _, _ in padded_methods})
    timings = time_methods(methods + padded_methods, cotangents, repeats, warmup)
    rows = []
    for name, leaf, fn in methods + padded_methods:
        with torch.no_grad():
            weights = fn(leaf).double()
        if weights.dim() == 2:
            weights = weights[ray_indices, position]
        c = compositing.composite_rgb(weights, colours, "white", ray_indices, NUM_RAYS, training=True)
        rows.append(
            dict(method=name, ms=timings[name], err_w=(weights - truth).abs().max().item(),
                 err_c=(c - truth_c).abs().max().item(), rel_w=rel_err(weights, truth))
        )
    return rows, n, longest


# ----------------------------------------------------------------------------------------------------------------
# the packed scan: speed and precision of the three methods


def scan_rows(totals, repeats: int, warmup: int, generator):
    rows = []
    for total in totals:
        lengths = packed_lengths(total, generator)
        ray_indices = torch.repeat_interleave(torch.arange(NUM_RAYS), lengths)
        n = ray_indices.numel()
        values = torch.rand(n, generator=generator) * 2  # tau ~ U(0, 2): sums ~ 1 per sample
        truth = scan.exclusive_cumsum_packed(values.double(), ray_indices, NUM_RAYS)
        scale = truth.abs() + 1.0
        cotangent = torch.randn(n, generator=generator)
        methods = [
            (m, values, (lambda m: lambda v: scan.exclusive_cumsum_packed(v, ray_indices, NUM_RAYS, method=m))(m))
            for m in ("segmented", "float64", "float32_global")
        ]
        timed = repeats > 0 and total <= 1_000_000
        timings = time_methods(methods, {m: cotangent for m, _, _ in methods}, repeats, warmup) if timed else {}
        for m, _, fn in methods:
            with torch.no_grad():
                err = ((fn(values).double() - truth).abs() / scale).max().item()
            rows.append(dict(total=n, method=m, ms=timings.get(m), err=err))
    return rows


# ----------------------------------------------------------------------------------------------------------------
# the run; the report is benchmarks.compositing_report's


def measure(quick: bool, repeats: int, warmup: int, generator):
    """(sections, scans, sizes): every batched and packed comparison, and the scan's rows (see the module doc)."""
    sizes = [48] if quick else [48, 128, 512]
    totals = [100_000] if quick else [100_000, 1_000_000]
    long_shape = (16, 16384) if quick else (64, 16384)
    sections = []  # (title, size label, rows)
    for kind in ("typical", "extreme"):
        for s in sizes:
            sections.append((kind, f"batched {NUM_RAYS} x {s}", batched_rows(kind, (NUM_RAYS, s), repeats, warmup,
                                                                            generator)))  # fmt: skip
            print(sections[-1][:2], flush=True)
    sections.append(("long", f"batched {long_shape[0]} x {long_shape[1]}",
                     batched_rows("long", long_shape, repeats, warmup, generator)))  # fmt: skip
    print(sections[-1][:2], flush=True)
    for kind in ("typical", "extreme"):
        for total in totals:
            rows, n, longest = packed_rows(kind, total, repeats, warmup, generator)
            sections.append((kind, f"packed {n} (padded {NUM_RAYS} x {longest})", rows))
            print(sections[-1][:2], flush=True)
    scan_totals = [10_000, 100_000] if quick else [10_000, 100_000, 1_000_000, 10_000_000]
    scans = scan_rows(scan_totals, repeats, warmup, generator)
    size_note = (f"sizes: batched {NUM_RAYS} x {sizes} rays x samples, long rays {long_shape[0]} x {long_shape[1]}, "
                 f"packed ~{totals} samples over {NUM_RAYS} rays")  # fmt: skip
    return sections, scans, size_note


def notes(size_note: str, repeats: int, warmup: int, elapsed: float):
    """The report's lines under the facts: versions, sizes, run time, and what is timed and compared."""
    return [
        f"nerfacc: {nerfacc.__version__}",
        "inputs: float32 inputs and math (errors against float64)",
        size_note,
        f"run time {elapsed:.0f} s",
        f"timing: forward + backward (cotangent on the weights), median of {repeats} repeats after {warmup} warm-up, "
        "methods interleaved per repeat; (q1-q3) in brackets. Ratio = median over repeats of time / time of (3) in the "
        "same repeat (paired, so shared-machine load cancels); < 1 is faster.",
        "each method starts from its own field output made outside the timer: (1) logits, (2) and (4-alpha) "
        "rho = sigmoid(a), (3) and (4-density) sigma = softplus(a) / delta0. So (1) pays for softplus, the others not.",
        "packed: ours runs packed; (2)-(4) have no packed CPU form and run on the zero-padded batch [padded] "
        "(their time includes the padding; errors are taken on the real samples).",
        "errors: max |w - w64| and max |C - C64|, C = sum w c + (1 - acc) white, random colours; max |w - w64| / w64 "
        f"over w64 > {REL_FLOOR:g}. float64 truth = ours in float64 (equal to nerfstudio's float64 get_weights to "
        "1e-14, see tests/test_transmittance.py). Absolute errors near 1e-7 are 1-2 float32 ulps of values near 1 for "
        "every method; on the extreme input the absolute errors of all methods are the float32 representation floor "
        "(e.g. the true T = 1 - 6.6e-13 before an opaque sample rounds to 1), so only the relative column separates "
        "them there.",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smallest sizes (a smoke run: ~20 s)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: least sensitive to other load)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for compositing.md / .png (default: benchmarks/results; --quick: benchmarks/runs)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    facts = provenance.facts()  # after the thread count: the facts name it
    repeats, warmup = (5, 1) if args.quick else (25, 3)
    started = time.time()
    sections, scans, size_note = measure(args.quick, repeats, warmup, torch.Generator().manual_seed(0))
    text = compositing_report.markdown(provenance.finish(facts), notes(size_note, repeats, warmup,
                                                                        time.time() - started), sections, scans)
    out = args.out or provenance.REPO / "benchmarks" / ("runs" if args.quick else "results")
    write_text(out / "compositing.md", text)
    compositing_report.plot(sections, scans, out / "compositing.png", facts["command"])
    print(text)


if __name__ == "__main__":
    main()
