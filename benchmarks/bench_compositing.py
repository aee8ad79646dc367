"""Benchmark: porosity compositing (log space) against the literal cumprod, nerfstudio and nerfacc, on CPU.

Forward plus backward (from the weights, with a random cotangent) of:

1. ours: :func:`poro_nerfstudio.transmittance.weights_from_logits` / ``_packed`` from logits (``delta = delta0``: the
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

Run (timings must never overlap another benchmark):

    flock /tmp/poro_bench.lock .venv/bin/python benchmarks/bench_compositing.py [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import nerfacc  # noqa: E402
from nerfstudio.cameras.rays import Frustums, RaySamples  # noqa: E402

from poro_nerfstudio import compositing, scan, transmittance  # noqa: E402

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
# report


def git_commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
    except subprocess.CalledProcessError:
        return "uncommitted (no commit yet)"
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "poro_nerfstudio/scan.py", "poro_nerfstudio/transmittance.py",
         "poro_nerfstudio/compositing.py", "benchmarks/bench_compositing.py"],
        cwd=ROOT, capture_output=True, text=True,
    ).stdout.strip()
    return sha.stdout.strip() + (" + uncommitted changes" if dirty else "")


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def fmt_ms(ms) -> str:
    median, q1, q3 = ms[:3]
    return f"{median:.2f} ({q1:.2f}-{q3:.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smallest sizes (a smoke run: ~20 s)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: least sensitive to other load)")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="folder for compositing.md / .png (default: benchmarks/results; --quick: benchmarks/runs)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats, warmup = (5, 1) if args.quick else (25, 3)
    sizes = [48] if args.quick else [48, 128, 512]
    totals = [100_000] if args.quick else [100_000, 1_000_000]
    long_shape = (16, 16384) if args.quick else (64, 16384)
    generator = torch.Generator().manual_seed(0)
    started = time.time()
    load_before = os.getloadavg()

    sections = []  # (title, size label, rows)
    for kind in ("typical", "extreme"):
        for s in sizes:
            sections.append((kind, f"batched {NUM_RAYS} x {s}", batched_rows(kind, (NUM_RAYS, s), repeats, warmup, generator)))
            print(sections[-1][:2], flush=True)
    sections.append(("long", f"batched {long_shape[0]} x {long_shape[1]}", batched_rows("long", long_shape, repeats, warmup, generator)))
    print(sections[-1][:2], flush=True)
    for kind in ("typical", "extreme"):
        for total in totals:
            rows, n, longest = packed_rows(kind, total, repeats, warmup, generator)
            sections.append((kind, f"packed {n} (padded {NUM_RAYS} x {longest})", rows))
            print(sections[-1][:2], flush=True)
    scan_totals = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000, 10_000_000]
    scans = scan_rows(scan_totals, repeats, warmup, generator)
    elapsed = time.time() - started
    load_after = os.getloadavg()

    command = "flock /tmp/poro_bench.lock .venv/bin/python benchmarks/bench_compositing.py" + (" --quick" if args.quick else "")
    lines = [
        "# Compositing benchmark: log-space porosity vs cumprod, nerfstudio, nerfacc (CPU)",
        "",
        f"- commit: {git_commit()}",
        f"- machine: {cpu_name()}, {os.cpu_count()} cores (shared with other jobs), torch threads = {args.threads}",
        f"- load average (1 min) before / after: {load_before[0]:.2f} / {load_after[0]:.2f}",
        f"- torch {torch.__version__}, nerfacc {nerfacc.__version__}, Python {platform.python_version()}",
        "- dtype: float32 inputs and math (errors against float64)",
        f"- sizes: batched {NUM_RAYS} x {sizes} rays x samples, long rays {long_shape[0]} x {long_shape[1]}, "
        f"packed ~{totals} samples over {NUM_RAYS} rays",
        f"- command: `{command}`",
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}, run time {elapsed:.0f} s",
        f"- timing: forward + backward (cotangent on the weights), median of {repeats} repeats after {warmup} warm-up, "
        "methods interleaved per repeat; (q1-q3) in brackets. Ratio = median over repeats of time / time of (3) in the "
        "same repeat (paired, so shared-machine load cancels); < 1 is faster.",
        "- each method starts from its own field output made outside the timer: (1) logits, (2) and (4-alpha) "
        "rho = sigmoid(a), (3) and (4-density) sigma = softplus(a) / delta0. So (1) pays for softplus, the others not.",
        "- packed: ours runs packed; (2)-(4) have no packed CPU form and run on the zero-padded batch [padded] "
        "(their time includes the padding; errors are taken on the real samples).",
        "- errors: max |w - w64| and max |C - C64|, C = sum w c + (1 - acc) white, random colours; max |w - w64| / w64 "
        f"over w64 > {REL_FLOOR:g}. float64 truth = ours in float64 (equal to nerfstudio's float64 get_weights to 1e-14, "
        "see tests/test_transmittance.py). Absolute errors near 1e-7 are 1-2 float32 ulps of values near 1 for every method; "
        "on the extreme input the absolute errors of all methods are the float32 representation floor (e.g. the true "
        "T = 1 - 6.6e-13 before an opaque sample rounds to 1), so only the relative column separates them there.",
        "",
        "## Speed and accuracy",
        "",
        "| input | size | method | ms fwd+bwd, median (q1-q3) | ratio vs (3) | max abs err w | max abs err C "
        "| max rel err w |",
        "|---|---|---|---|---|---|---|---|",
    ]
    plot_data = []
    for kind, size, rows in sections:
        for r in rows:
            ratio = r["ms"][3]
            lines.append(
                f"| {kind} | {size} | {r['method']} | {fmt_ms(r['ms'])} | {ratio:.2f} | {r['err_w']:.1e} | {r['err_c']:.1e} "
                f"| {r['rel_w']:.1e} |"
            )
            plot_data.append((f"{kind}\n{size.split(' (')[0]}", r["method"], ratio))
    lines += [
        "",
        "## Packed exclusive scan (`exclusive_cumsum_packed`): speed and precision against the total",
        "",
        "tau ~ U(0, 2) per sample, 4096 rays of random length; error = max |scan - scan64| / (|scan64| + 1), scan64 = "
        "segmented scan of the same values in float64. Timed (fwd+bwd) up to 1e6 samples.",
        "",
        "| samples | method | ms fwd+bwd, median (q1-q3) | max rel err |",
        "|---|---|---|---|",
    ]
    for r in scans:
        ms = fmt_ms(r["ms"]) if r["ms"] else "not timed"
        lines.append(f"| {r['total']} | {r['method']} | {ms} | {r['err']:.1e} |")
    lines += ["", "## Verdict", ""] + verdict(sections, scans) + [""]
    out = args.out or ROOT / "benchmarks" / ("runs" if args.quick else "results")
    out.mkdir(parents=True, exist_ok=True)
    (out / "compositing.md").write_text("\n".join(lines))
    plot(sections, scans, out / "compositing.png")
    print("\n".join(lines))


def verdict(sections, scans):
    """Plain statements computed from the numbers above (no hand-written claims)."""
    out = []
    cumprod_vs_ns, ours_vs_ns, ours_d_vs_ns, extreme_abs_c, extreme_rel = [], [], [], [], []
    for kind, size, rows in sections:
        speed = {r["method"].split(" [")[0]: 1.0 / r["ms"][3] for r in rows}  # x the speed of (3), paired
        errs = {r["method"].split(" [")[0]: (r["err_w"], r["err_c"], r["rel_w"]) for r in rows}
        ours = next(k for k in speed if k.startswith("(1) ours") and "delta0" in k)
        ours_d = next(k for k in speed if k.startswith("(1) ours") and "with deltas" in k)
        cumprod_vs_ns.append((kind, size, speed["(2) literal cumprod(1 - rho)"]))
        ours_vs_ns.append((kind, size, speed[ours]))
        ours_d_vs_ns.append((kind, size, speed[ours_d]))
        if kind == "extreme":
            extreme_abs_c.append((kind, size, (errs[ours][1], min(e[1] for e in errs.values()))))
            others = [e[2] for k, e in errs.items() if not k.startswith("(1)")]
            extreme_rel.append((errs[ours][2], errs[ours_d][2], min(others)))
        best = [min(e[i] for e in errs.values()) for i in range(3)]
        ours_e = errs[ours]
        out.append(
            f"- {kind}, {size}: ours {speed[ours]:.2f}x the speed of nerfstudio get_weights "
            f"({speed[ours_d]:.2f}x with deltas). Errors ours / best of all: abs w {ours_e[0]:.1e} / {best[0]:.1e}, "
            f"abs C {ours_e[1]:.1e} / {best[1]:.1e}, rel w {ours_e[2]:.1e} / {best[2]:.1e}"
        )
    ours_fast = [f"{k} {s.split(' (')[0]}" for k, s, x in ours_vs_ns if 2.0 <= x]
    out.append(
        "- Ours (log space, delta = delta0) against (3): "
        + ", ".join(f"{k} {s.split(' (')[0]}: {x:.2f}x" for k, s, x in ours_vs_ns)
        + (f"; at least 2x at: {'; '.join(ours_fast)}." if ours_fast else "; below 2x everywhere.")
        + " Slower than (3) anywhere: "
        + (", ".join(f"{k} {s.split(' (')[0]} ({x:.2f}x)" for k, s, x in ours_vs_ns if x < 1.0) or "no")
        + "; with deltas (the step-aware path the model uses): "
        + (", ".join(f"{k} {s.split(' (')[0]} ({x:.2f}x)" for k, s, x in ours_d_vs_ns if x < 1.0) or "no")
        + "."
    )
    holds = [f"{k}, {s}" for k, s, x in cumprod_vs_ns if 2.0 <= x]
    out.append(
        "- The proposal's \"2-3x faster\" (the cumprod of eq. 4 against the exp/cumsum of nerfstudio), here: "
        + ", ".join(f"{k} {s.split(' (')[0]}: {x:.2f}x" for k, s, x in cumprod_vs_ns)
        + (f". It holds (>= 2x) only at: {'; '.join(holds)}." if holds else ". It does not hold at any size measured here.")
    )
    extreme_c = [(k, s, e) for k, s, e in extreme_abs_c if e[0] > e[1]]
    if extreme_c:
        out.append(
            "- Extreme inputs, absolute errors: every method sits on float32's representation floor (e.g. a ray with "
            "seven a = -30 samples before an opaque one has T = 1 - 6.6e-13 there, stored as 1; the max abs weight error "
            "is that, for all). Ours is not the smallest absolute composite error ("
            + ", ".join(f"{s.split(' (')[0]}: {e[0]:.1e} vs {e[1]:.1e}" for k, s, e in extreme_c)
            + "): its small weights are right (rho = 9.4e-14 at a = -30), so the rounded-up large weight leaves "
            "acc = 1 + 6.6e-13, while 1 - exp(-sigma delta) methods flush those small weights to 0, which happens to "
            "offset the same rounding. The relative weight error is where the methods differ: at most "
            f"{max(r[0] for r in extreme_rel):.1e} for ours (sigmoid path) and {max(r[1] for r in extreme_rel):.1e} "
            f"(expm1 path), at least {min(r[2] for r in extreme_rel):.1e} for every other method."
        )
    big = [r for r in scans if r["method"] == "float32_global"]
    seg = [r for r in scans if r["method"] == "segmented"]
    out.append(
        "- Packed scan precision: float32 global scan error "
        + ", ".join(f"{r['err']:.0e} at {r['total']:.0e}" for r in big)
        + "; segmented "
        + ", ".join(f"{r['err']:.0e}" for r in seg)
        + " (independent of the total)."
    )
    return out


def plot(sections, scans, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(15, 5.5), gridspec_kw=dict(width_ratios=[2.2, 1]))
    groups = [k + "\n" + s.split(" (")[0].replace("batched ", "").replace("packed ", "packed\n") for k, s, _ in sections]
    def key(method: str) -> str:  # packed and batched rows of one method share a bar colour and slot
        return method.split(" [")[0].replace("ours packed", "ours")

    methods = []
    for _, _, rows in sections:
        for r in rows:
            if key(r["method"]) not in methods:
                methods.append(key(r["method"]))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        ratios = []
        for _, _, rows in sections:
            value = next((r["ms"][3] for r in rows if key(r["method"]) == m), float("nan"))
            ratios.append(value)
        ax.bar([g + (i - len(methods) / 2 + 0.5) * width for g in range(len(groups))], ratios, width, label=m)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, fontsize=7)
    ax.set_ylabel("time fwd+bwd / time of (3) nerfstudio get_weights")
    ax.set_title("fwd+bwd time / nerfstudio get_weights, paired median (lower is faster; packed: baselines padded)")
    ax.set_ylim(0, 1.35)
    ax.legend(fontsize=7, ncol=3, loc="upper center")
    for m, style in (("segmented", "o-"), ("float64", "s--"), ("float32_global", "x-")):
        pts = [(r["total"], max(r["err"], 1e-17)) for r in scans if r["method"] == m]
        ax2.loglog(*zip(*pts), style, label=m)
    ax2.set_xlabel("packed samples in the batch")
    ax2.set_ylabel("max relative error of the exclusive scan")
    ax2.set_title("Packed exclusive scan, float32: error vs batch size\n(segmented and float64 coincide)", fontsize=10)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
