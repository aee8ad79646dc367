"""Benchmark: how close one poro-nerfacto training step is to this machine's limits, part by part (issue #37).

Two measurements in one process, so that they share the machine's state:

1. **Peaks** (:func:`peaks`), each the median of ``--repeats`` timings after a warm-up, with torch's own thread count:
   a float32 matmul of two 2048 x 2048 matrices (GFLOP/s, ``2 n^3`` per product), the same for the MLP's shape
   (``[65536, 64] @ [64, 64]``), a stream copy of 256 MiB (GB/s: bytes read plus written) and a random row gather
   (a 1-D ``index_select`` of 4 M random 8-byte elements from a 16 MiB table, the hash table's size at the defaults, and
   from a 512 MiB one; GB/s of gathered bytes).
2. **A training step's parts** (:func:`step_parts`): ``ns-train poro-nerfacto``'s trainer on a scene (the harness's
   config, :func:`benchmarks.runs.run_config`), trained ``--warmup`` steps from scratch (the grid carves and the
   samples per ray settle), then ``--steps`` more timed with wall-clock wrappers around the model's own methods (on a
   CPU every torch call is synchronous, so a wrapper's time is the part's). The backward is split by a second,
   profiled pass over the same number of steps (``torch.profiler``: the autograd engine's per-node events, grouped as
   the encoder's scatter, the MLPs' matmuls and the rest).

For each part the table gives milliseconds per step, its share, the points or samples it handled, and an *estimate*
of FLOPs and bytes from a per-point cost model (:func:`cost_model`: the MLPs' FLOPs are exact from their layer shapes;
the encoder's are 8 corners x levels of hashing and interpolation; bytes count each tensor the implementation
writes and reads once, and the table rows it gathers). The achieved rates over the matmul peak (FLOP/s), the copy
peak (streamed bytes/s) and the random-gather rate (gathered bytes/s) say how far the part is from the machine. Where
it breaks: the cost model counts the dominant terms, not every temporary, so a fraction well below 1 means "not
bound by this resource as counted"; a part near 1 of a peak has no 2x left in it. The random gather is a floor, not a
peak: the encoder's coarse levels gather corners that share cache lines, and beat it.

Usage::

    python -m benchmarks.limits --scenes lego_200 horns --data-root ../shared/data
"""

from __future__ import annotations

import argparse
import collections
import functools
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch

from benchmarks import provenance
from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR, DEFAULT_RUNS_DIR, quiet_warnings
from benchmarks.files import write_json, write_text
from benchmarks.reports import markdown_header, markdown_table

METHOD = "poro-nerfacto-mse"


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def peaks(repeats: int = 7) -> Dict[str, float]:
    """The machine's measured peaks: ``matmul_gflops``, ``mlp_matmul_gflops``, ``copy_gbs``, ``gather_gbs`` (16 MiB
    table), ``gather_dram_gbs`` (512 MiB table)."""
    g = torch.Generator().manual_seed(0)
    n = 2048
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out = {"matmul_gflops": 2 * n**3 / _median_time(lambda: torch.mm(a, b), repeats) / 1e9}
    x, w = torch.randn(65536, 64, generator=g), torch.randn(64, 64, generator=g)
    out["mlp_matmul_gflops"] = 2 * 65536 * 64 * 64 / _median_time(lambda: torch.mm(x, w), repeats) / 1e9
    src = torch.randn(64 * 2**20, generator=g)  # 256 MiB
    dst = torch.empty_like(src)
    out["copy_gbs"] = 2 * src.numel() * 4 / _median_time(lambda: dst.copy_(src), repeats) / 1e9
    for key, rows in (("gather_gbs", 2**21), ("gather_dram_gbs", 2**26)):
        table = torch.randn(rows, generator=g, dtype=torch.float64)  # 8-byte rows as one 1-D gather (a tight loop)
        idx = torch.randint(rows, (4 * 2**20,), generator=g)
        out[key] = idx.numel() * 8 / _median_time(lambda t=table, i=idx: t.index_select(0, i), repeats) / 1e9
    return out


def cost_model(model: Any) -> Dict[str, Tuple[float, float, float]]:
    """Per point (or sample, or parameter): ``(FLOPs, streamed bytes, gathered bytes)`` of each kind of work, from the
    model's sizes. See the module docstring for what is counted."""
    field = model.field
    enc = field.encoding
    levels, feats = enc.num_levels, enc.features_per_level

    def mlp(seq: torch.nn.Module) -> Tuple[float, float]:
        linears = [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]
        flops = sum(2 * m.in_features * m.out_features for m in linears)
        streamed = sum(4 * (m.in_features + m.out_features) for m in linears)  # each activation written, read
        return float(flops), float(streamed)

    base_f, base_b = mlp(field.mlp_base)
    head_f, head_b = mlp(field.mlp_head)
    corners = levels * 8
    # hashing (3 multiplies, 2 xors, a mask) and the trilinear weight (3 multiplies) per corner, the weighted sum
    enc_f = corners * (6 + 3 + 2 * feats)
    enc_stream = corners * (8 + 4) * 2 + 4 * levels * feats * 2  # int64 rows and float32 weights, the features
    enc_gather = corners * feats * 4
    sh = field.sh_degree**2
    return {
        "encoder": (enc_f, enc_stream, enc_gather),
        "rho_mlp": (base_f, base_b, 0.0),
        "colour_head": (head_f + 4.0 * sh, head_b + 4.0 * sh, 0.0),
        "encoder_backward": (corners * 2 * feats, enc_stream, 2 * enc_gather),  # scatter: read and write each row
        "sample": (40.0, 4.0 * 12, 0.0),  # compositing: ~10 float32 tensors per sample, a few dozen FLOPs
        "adam_param": (12.0, 4.0 * 8, 0.0),  # param, grad, two moments: read and written (the grad zeroed)
    }


class PartTimer:
    """Wall-clock time and call sizes per named part, from wrappers installed on objects' attributes."""

    def __init__(self) -> None:
        self.seconds: Dict[str, float] = collections.defaultdict(float)
        self.points: Dict[str, int] = collections.defaultdict(int)
        self.active = False
        self._undo: List[Tuple[Any, str, Any]] = []
        self._depth = 0

    def wrap(self, obj: Any, attr: str, part: str, size: Optional[Callable[..., int]] = None,
             inner: bool = False) -> None:
        """Time ``obj.attr`` as ``part`` (a call inside another part is that part's time), adding ``size(args)``
        to its points; ``inner``: count the points of calls inside other parts too, and time nothing."""
        original = getattr(obj, attr)

        @functools.wraps(original)
        def timed(*args, **kwargs):
            if inner and self.active and size is not None:
                self.points[part] += int(size(*args, **kwargs))
            if not self.active or self._depth or inner:  # a part inside another part is counted in the outer one
                return original(*args, **kwargs)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - t0
                self._depth -= 1
                if size is not None:
                    self.points[part] += int(size(*args, **kwargs))

        self._undo.append((obj, attr, original))
        setattr(obj, attr, timed)

    def unwrap(self) -> None:
        for obj, attr, original in reversed(self._undo):
            setattr(obj, attr, original)
        self._undo.clear()


def _count_rows(positions, *args, **kwargs) -> int:
    return positions.reshape(-1, 3).shape[0]


def install(timer: PartTimer, trainer: Any) -> None:
    """Wrap the parts of one step: the model's methods (nerfstudio calls them through the instance and the
    modules' globals) and the trainer's backward and optimiser."""
    from poro_nerfstudio.models import poro_nerfacto as module

    model = trainer.pipeline.model
    timer.wrap(model.occupancy_grid, "update", "grid update")
    timer.wrap(model.field, "rho", "grid update: field points", _count_rows, inner=True)  # only the grid calls rho
    timer.wrap(model, "march", "march", lambda rays_o, *a, **k: rays_o.shape[0])
    timer.wrap(module, "select_kept", "selection (no grad)", lambda fn, positions, *a, **k: positions.shape[0])
    timer.wrap(model.field, "logits_and_features", "field forward (grad)", _count_rows)
    timer.wrap(model.field, "colour_logits", "colour head forward", lambda geo, *a, **k: geo.shape[0])
    timer.wrap(model, "composite", "compositing", lambda samples, *a, **k: samples.ray_indices.shape[0])
    timer.wrap(model, "get_loss_dict", "loss")
    timer.wrap(model, "get_metrics_dict", "metrics")
    timer.wrap(trainer.pipeline.datamanager, "next_train", "ray batch")
    timer.wrap(torch.Tensor, "backward", "backward")
    timer.wrap(trainer.optimizers, "optimizer_scaler_step_some", "optimiser")
    timer.wrap(trainer.optimizers, "zero_grad_some", "zero grad")


def backward_split(trainer: Any, steps: int, first_step: int) -> Dict[str, float]:
    """The backward's CPU time per step by autograd node group (each node's total, its ops included), from
    ``torch.profiler`` over ``steps`` steps."""
    from benchmarks.runs import train_iteration

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for s in range(first_step, first_step + steps):
            train_iteration(trainer, s)
    groups: Dict[str, float] = collections.defaultdict(float)
    prefix = "autograd::engine::evaluate_function: "
    for event in prof.key_averages():
        if not event.key.startswith(prefix):
            continue
        node = event.key[len(prefix):]
        if "HashGrid" in node:
            group = "encoder"
        elif any(k in node for k in ("Addmm", "Mm", "Threshold", "Relu", "TBackward", "Linear")):
            group = "MLPs"
        else:
            group = "compositing and the rest"
        groups[group] += event.cpu_time_total / 1e6 / steps
    return dict(groups)


def field_split(model: Any, points: int = 2**18, repeats: int = 5) -> Dict[str, float]:
    """Seconds per million no-grad field evaluations at points drawn uniformly in the field's box: the encoder, the
    rho MLP, and the whole ``field.rho`` (contraction, encoder, MLP, sigmoid), as the grid update calls it."""
    field = model.field
    lo, hi = field.aabb[0], field.aabb[1]
    g = torch.Generator().manual_seed(0)
    positions = lo + torch.rand(points, 3, generator=g) * (hi - lo)
    with torch.no_grad():
        x = field.normalize_positions(positions)
        features = field._encode(x)
        scale = 1e6 / points
        return {"encoder": scale * _median_time(lambda: field._encode(x), repeats),
                "rho MLP": scale * _median_time(lambda: field.mlp_base(features), repeats),
                "field.rho": scale * _median_time(lambda: field.rho(positions), repeats)}


def step_parts(scene: Path, runs_dir: Path, warmup: int, steps: int, seed: int) -> Dict[str, Any]:
    """Train ``warmup`` steps of ``scene``, then time ``steps`` (see the module docstring)."""
    from benchmarks.runs import run_config, train_iteration

    torch.manual_seed(seed)
    run_dir = runs_dir / f"limits_{scene.name}"
    config = run_config(METHOD, scene, "cpu", None, seed, (), run_dir)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    for s in range(warmup):
        train_iteration(trainer, s)
    timer = PartTimer()
    install(timer, trainer)
    timer.active = True
    t0 = time.perf_counter()
    for s in range(warmup, warmup + steps):
        train_iteration(trainer, s)
    total = (time.perf_counter() - t0) / steps
    timer.active = False
    timer.unwrap()
    split = backward_split(trainer, steps, warmup + steps)
    model = trainer.pipeline.model
    evaluation = field_split(model)
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    rays = trainer.pipeline.datamanager.config.train_num_rays_per_batch
    return {"scene": scene.name, "total_s": total, "seconds": {k: v / steps for k, v in timer.seconds.items()},
            "points": {k: v / steps for k, v in timer.points.items()}, "backward_split": split,
            "params": params, "rays": rays, "costs": cost_model(model), "first_step": warmup, "steps": steps,
            "field_split": evaluation}


def part_rows(parts: Dict[str, Any], peak: Dict[str, float]) -> List[List[Any]]:
    """The table's rows: part, ms/step, share, points, GFLOP, MB streamed, MB gathered, and the achieved rates over
    the MLP-shaped matmul peak, the copy peak and the random-gather rate."""
    sec, pts, costs = parts["seconds"], parts["points"], parts["costs"]
    enc, rho, head = costs["encoder"], costs["rho_mlp"], costs["colour_head"]
    field = tuple(e + r for e, r in zip(enc, rho))
    n_grid, n_sel = pts.get("grid update: field points", 0), pts.get("selection (no grad)", 0)
    n_fwd, n_col = pts.get("field forward (grad)", 0), pts.get("colour head forward", 0)
    n_samples = pts.get("compositing", 0)
    split = parts["backward_split"]
    split_total = sum(split.values()) or 1.0
    bwd = sec.get("backward", 0.0)
    # backward FLOPs: twice the forward's for the MLPs (input and weight gradients); the encoder's scatter
    mlp_bwd = (2 * (rho[0] * n_fwd + (head[0]) * n_col), rho[1] * n_fwd * 2 + head[1] * n_col * 2, 0.0)
    enc_bwd = tuple(c * n_fwd for c in costs["encoder_backward"])
    adam = tuple(c * parts["params"] for c in costs["adam_param"])
    work = {
        "grid update": (tuple(c * n_grid for c in field), sec.get("grid update", 0.0), n_grid),
        "march": ((0.0, 0.0, 0.0), sec.get("march", 0.0), parts["rays"]),
        "selection (no grad)": (tuple(c * n_sel for c in field), sec.get("selection (no grad)", 0.0), n_sel),
        "field forward (grad)": (tuple(c * n_fwd for c in field), sec.get("field forward (grad)", 0.0), n_fwd),
        "colour head forward": (tuple(c * n_col for c in head), sec.get("colour head forward", 0.0), n_col),
        "compositing": (tuple(c * n_samples for c in costs["sample"]), sec.get("compositing", 0.0), n_samples),
        "backward: encoder": (enc_bwd, bwd * split.get("encoder", 0.0) / split_total, n_fwd),
        "backward: MLPs": (mlp_bwd, bwd * split.get("MLPs", 0.0) / split_total, n_fwd),
        "backward: compositing and the rest": ((0.0, 0.0, 0.0),
                                               bwd * split.get("compositing and the rest", 0.0) / split_total, n_samples),
        "optimiser (dense Adam)": (adam, sec.get("optimiser", 0.0) + sec.get("zero grad", 0.0), parts["params"]),
        "loss and metrics": ((0.0, 0.0, 0.0), sec.get("loss", 0.0) + sec.get("metrics", 0.0), parts["rays"]),
        "ray batch": ((0.0, 0.0, 0.0), sec.get("ray batch", 0.0), parts["rays"]),
    }
    accounted = sum(t for _, t, _ in work.values())
    work["rest of the iteration"] = ((0.0, 0.0, 0.0), max(0.0, parts["total_s"] - accounted), 0)
    rows = []
    for name, ((flops, streamed, gathered), seconds, count) in work.items():
        if seconds <= 0:
            rows.append([name, "0.0", "0 %", f"{count:,.0f}", "-", "-", "-", "-", "-", "-"])
            continue

        def fraction(amount: float, rate: float) -> str:
            return f"{amount / seconds / 1e9 / rate:.3f}" if amount else "-"

        rows.append([name, f"{1e3 * seconds:.1f}", f"{100 * seconds / parts['total_s']:.0f} %", f"{count:,.0f}",
                     f"{flops / 1e9:.3f}", f"{streamed / 1e6:.1f}", f"{gathered / 1e6:.1f}",
                     fraction(flops, peak["mlp_matmul_gflops"]), fraction(streamed, peak["copy_gbs"]),
                     fraction(gathered, peak["gather_gbs"])])
    return rows


def report(peak: Dict[str, float], all_parts: Sequence[Dict[str, Any]], facts: Dict[str, str]) -> str:
    lines = [markdown_header("Limits: one poro-nerfacto training step against this machine's peaks", facts)]
    lines += ["## The machine's peaks (medians, torch's thread count)"]
    lines += [markdown_table(["peak", "value"], [
        ["float32 matmul 2048 x 2048", f"{peak['matmul_gflops']:.1f} GFLOP/s"],
        ["float32 matmul [65536, 64] @ [64, 64] (the MLPs' shape)", f"{peak['mlp_matmul_gflops']:.1f} GFLOP/s"],
        ["stream copy, 256 MiB", f"{peak['copy_gbs']:.1f} GB/s"],
        ["random gather, 8-byte rows of a 16 MiB table", f"{peak['gather_gbs']:.2f} GB/s"],
        ["random gather, 8-byte rows of a 512 MiB table", f"{peak['gather_dram_gbs']:.2f} GB/s"],
    ])]
    for parts in all_parts:
        lines += [f"## {parts['scene']}: steps {parts['first_step']}-{parts['first_step'] + parts['steps'] - 1} "
                  f"({1e3 * parts['total_s']:.1f} ms per {parts['rays']}-ray step, {parts['rays'] / parts['total_s']:,.0f} "
                  "rays/s)"]
        lines += [markdown_table(
            ["part", "ms/step", "share", "points (per step)", "GFLOP", "MB streamed", "MB gathered",
             "/ matmul peak", "/ copy peak", "/ random gather"], part_rows(parts, peak))]
        fs = parts["field_split"]
        lines += [f"No-grad field evaluation on the trained field, 2^18 points in its box: `field.rho` "
                  f"{fs['field.rho']:.2f} s per million points, of which the encoder {fs['encoder']:.2f} s and the rho "
                  f"MLP {fs['rho MLP']:.2f} s."]
    lines += ["Points: field evaluations (grid update, selection, field forward), colour-head rows, composited "
              "samples, parameters (optimiser) or rays. FLOPs and bytes are the cost model's estimates "
              "(`benchmarks.limits.cost_model`); the last three columns are the achieved rates over the matmul peak "
              "of the MLPs' shape, the copy peak and the random gather of a 16 MiB table. A gather above 1 is not "
              "random: the coarse levels' corners share cache lines."]
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["lego_200", "horns"])
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--warmup", type=int, default=400, help="steps trained before the timed ones")
    parser.add_argument("--steps", type=int, default=40, help="timed steps (and as many profiled)")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "limits.md")
    args = parser.parse_args(argv)
    quiet_warnings()
    from benchmarks.scenes import resolve_scene

    facts = provenance.facts()
    peak = peaks()
    print(peak, flush=True)
    all_parts = []
    for name in args.scenes:
        all_parts.append(step_parts(resolve_scene(name, args.data_root), args.runs_dir, args.warmup, args.steps,
                                    args.seed))
        print(name, all_parts[-1]["seconds"], flush=True)
    facts = provenance.finish(facts)
    write_text(args.out, report(peak, all_parts, facts))
    write_json(args.out.with_suffix(".json"), {"command": facts["command"], "facts": facts, "peaks": peak,
                                               "scenes": all_parts})
    print(f"wrote {args.out} and its .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
