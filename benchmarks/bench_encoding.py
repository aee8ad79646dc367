"""Benchmark: poro_nerfstudio's HashGridEncoding against nerfstudio's torch HashEncoding, side by side, on CPU.

Measures, per configuration and point count, one training iteration on random points in [0, 1]^3:
``zero_grad -> forward -> backward`` ("fwd+bwd") and then ``Adam.step`` ("+Adam", the whole iteration). Both
encoders run in the same process, interleaved repeat by repeat (ours, theirs, ours, ...), after warm-up; the table
reports medians. Peak memory is the growth of the resident set over one iteration, measured in fresh subprocesses
per (encoder, configuration, points): the high-water mark ``VmHWM`` (reset just before the iteration through
/proc/self/clear_refs) minus ``VmRSS`` at that moment, so it counts the gradient, Adam's two moments and
everything the step allocates; the least of two processes is reported (one at 1e6 points).

Run it under the shared lock (the machine is shared; timings of two benchmarks at once mean nothing):

    python -m benchmarks.bench_encoding            # writes results/encoding.md
    python -m benchmarks.bench_encoding --quick    # prints only
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import torch

from benchmarks import provenance
from benchmarks.cli import DEFAULT_RESULTS_DIR
from benchmarks.files import write_text
from benchmarks.reports import markdown_header

NERFACTO_LR = 1e-2  # nerfacto's field optimiser: Adam, lr 1e-2, eps 1e-15
NERFACTO_EPS = 1e-15


@dataclass(frozen=True)
class Config:
    num_levels: int
    log2_hashmap_size: int
    max_res: int
    min_res: int = 16
    features_per_level: int = 2

    @property
    def name(self) -> str:
        return f"L={self.num_levels} T=2^{self.log2_hashmap_size} max_res={self.max_res}"


NERFACTO = Config(16, 19, 2048)
SWEEP = [Config(levels, log2, res) for levels in (12, 16) for log2 in (15, 17) for res in (512, 1024)]


def build(impl: str, cfg: Config) -> Tuple[torch.nn.Module, torch.nn.Parameter]:
    if impl == "ours":
        from poro_nerfstudio.fields.hash_encoding import HashGridEncoding

        enc = HashGridEncoding(cfg.num_levels, cfg.features_per_level, cfg.log2_hashmap_size, cfg.min_res, cfg.max_res)
        return enc, enc.table
    from nerfstudio.field_components.encodings import HashEncoding

    enc = HashEncoding(
        num_levels=cfg.num_levels,
        min_res=cfg.min_res,
        max_res=cfg.max_res,
        log2_hashmap_size=cfg.log2_hashmap_size,
        features_per_level=cfg.features_per_level,
        implementation="torch",
    )
    return enc, enc.hash_table


class Runner:
    """One encoder, its Adam, fixed points and a fixed cotangent; ``iteration()`` times one training step."""

    def __init__(self, impl: str, cfg: Config, n: int, seed: int = 0) -> None:
        torch.manual_seed(seed)
        self.enc, self.param = build(impl, cfg)
        self.opt = torch.optim.Adam([self.param], lr=NERFACTO_LR, eps=NERFACTO_EPS)
        self.x = torch.rand(n, 3)
        self.cotangent = torch.randn(n, cfg.num_levels * cfg.features_per_level)

    def iteration(self) -> Tuple[float, float]:
        t0 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        self.enc(self.x).backward(self.cotangent)
        t1 = time.perf_counter()
        self.opt.step()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t0


def side_by_side(cfg: Config, n: int, repeats: int, warmup: int = 1) -> Dict[str, Dict[str, float]]:
    runners = {impl: Runner(impl, cfg, n) for impl in ("ours", "nerfstudio")}
    times: Dict[str, List[Tuple[float, float]]] = {impl: [] for impl in runners}
    for _ in range(warmup):
        for runner in runners.values():
            runner.iteration()
    for _ in range(repeats):
        for impl, runner in runners.items():  # interleaved: load drift hits both alike
            times[impl].append(runner.iteration())
    out = {}
    for impl, samples in times.items():
        fb = statistics.median(s[0] for s in samples)
        full = statistics.median(s[1] for s in samples)
        out[impl] = {"fb_ms": fb * 1e3, "full_ms": full * 1e3, "fb_pts": n / fb, "full_pts": n / full}
    out["rows"] = {"ours": runners["ours"].param.shape[0], "nerfstudio": runners["nerfstudio"].param.shape[0]}
    del runners
    return out


def vm_kb(field: str) -> int:
    """``VmRSS`` (resident now) or ``VmHWM`` (resident high-water mark) of this process, KiB, from /proc."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def child_memory(impl: str, cfg: Config, n: int) -> None:
    runner = Runner(impl, cfg, n)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current resident set (Linux >= 4.0): setup transients do not count
    before = vm_kb("VmRSS")
    runner.iteration()
    print(json.dumps({"before_kb": before, "peak_kb": vm_kb("VmHWM")}))


def memory(impl: str, cfg: Config, n: int, tries: int = 2) -> float:
    """Peak resident-set growth over one training iteration, MiB: the least over ``tries`` fresh processes.

    ``VmHWM``, not ``getrusage``'s ``ru_maxrss``: a forked child inherits the parent's high-water mark in
    ``ru_maxrss`` across ``exec``, so the children of a large parent would all report the parent's size. The least
    of several, because the system can only inflate a resident set (huge-page collapsing), not shrink what the
    iteration touched.
    """
    growth = []
    for _ in range(tries):
        args = [sys.executable, "-m", "benchmarks.bench_encoding", "--child", impl, json.dumps(cfg.__dict__), str(n)]
        out = subprocess.run(args, capture_output=True, text=True, check=True, cwd=provenance.REPO)
        data = json.loads(out.stdout.strip().splitlines()[-1])
        growth.append((data["peak_kb"] - data["before_kb"]) / 1024)
    return min(growth)


def header(facts: Dict[str, str], repeats: int) -> str:
    """The report's title, facts and the timing protocol."""
    return markdown_header("Hash-grid encoding: ours vs nerfstudio's torch HashEncoding (CPU)", facts, [
        "inputs: float32 table and positions; points uniform in [0, 1]^3; cotangent standard normal",
        f"timing: wall clock, median over {repeats} timed iterations after 1 warm-up (1e6 points: 1 timed; sweep:"
        f" {max(2, repeats - 2)}); ours and nerfstudio's interleaved in one process. fwd+bwd = zero_grad + forward +"
        " backward; +Adam = the same plus `Adam.step` (lr 1e-2, eps 1e-15, as nerfacto's fields). Speed-up ="
        " nerfstudio's median / ours.",
    ])  # fmt: skip


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def fmt_rate(pts: float) -> str:
    return f"{pts / 1e3:,.0f}k" if pts < 1e6 else f"{pts / 1e6:.2f}M"


def nerfacto_section(counts: Sequence[int], repeats: int) -> List[str]:
    """Ours against nerfstudio's at nerfacto's own settings, per point count."""
    lines = [f"## nerfacto's settings ({NERFACTO.name}, min_res 16, 2 features/level)", ""]
    lines += [
        "| points | encoder | table rows | fwd+bwd ms | fwd+bwd points/s | +Adam ms | +Adam points/s |"
        " speed-up fwd+bwd | speed-up +Adam |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in counts:
        log(f"nerfacto config, {n} points")
        r = side_by_side(NERFACTO, n, repeats if n < 1_000_000 else 1)  # 1e6: one timed iteration (minutes)
        sp_fb = r["nerfstudio"]["fb_ms"] / r["ours"]["fb_ms"]
        sp_full = r["nerfstudio"]["full_ms"] / r["ours"]["full_ms"]
        for impl in ("ours", "nerfstudio"):
            m = r[impl]
            ratio = (f"**{sp_fb:.1f}x**", f"**{sp_full:.1f}x**") if impl == "ours" else ("1", "1")
            lines.append(
                f"| {n:,} | {impl} | {r['rows'][impl]:,} | {m['fb_ms']:.0f} | {fmt_rate(m['fb_pts'])} |"
                f" {m['full_ms']:.0f} | {fmt_rate(m['full_pts'])} | {ratio[0]} | {ratio[1]} |"
            )
    return lines + [""]


def sweep_section(sweep: Sequence[Config], repeats: int) -> List[str]:
    """Ours against nerfstudio's on the smaller CPU configurations, 1e5 points."""
    lines = ["## Smaller CPU configurations, 100,000 points (min_res 16, 2 features/level)", ""]
    lines += [
        "| config | table rows ours / nerfstudio | table MiB ours | ours fwd+bwd ms | nerfstudio fwd+bwd ms |"
        " speed-up fwd+bwd | ours +Adam ms | nerfstudio +Adam ms | speed-up +Adam | ours +Adam points/s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for cfg in sweep:
        log(f"sweep {cfg.name}")
        r = side_by_side(cfg, 100_000, max(2, repeats - 2))
        o, t = r["ours"], r["nerfstudio"]
        mib = r["rows"]["ours"] * cfg.features_per_level * 4 / 2**20
        lines.append(
            f"| {cfg.name} | {r['rows']['ours']:,} / {r['rows']['nerfstudio']:,} | {mib:.1f} | {o['fb_ms']:.0f} |"
            f" {t['fb_ms']:.0f} | {t['fb_ms'] / o['fb_ms']:.1f}x | {o['full_ms']:.0f} | {t['full_ms']:.0f} |"
            f" {t['full_ms'] / o['full_ms']:.1f}x | {fmt_rate(o['full_pts'])} |"
        )
    return lines + [""]


def memory_section(counts: Sequence[int], quick: bool) -> List[str]:
    """Peak resident-set growth of one iteration, ours and nerfstudio's, in fresh processes."""
    lines = [
        "## Peak memory of one training iteration (resident-set growth, MiB; fresh subprocess each)",
        "",
        "High-water resident set (`VmHWM`, reset just before) minus the resident set before one fwd+bwd+Adam",
        "iteration, least of two fresh processes (one at 1e6 points): the table gradient, Adam's two moments (both",
        "allocated in this first step) and the autograd activations. The tables themselves exist before and are",
        "not counted (float32: rows x 8 bytes, see above).",
        "",
        "| config | points | ours MiB | nerfstudio MiB |",
        "|---|---:|---:|---:|",
    ]
    mem_cases = [(NERFACTO, n) for n in counts] + ([] if quick else [(Config(16, 17, 1024), 100_000)])
    for cfg, n in mem_cases:
        log(f"memory {cfg.name} {n}")
        tries = 2 if n < 1_000_000 else 1
        ours, theirs = memory("ours", cfg, n, tries), memory("nerfstudio", cfg, n, tries)
        lines.append(f"| {cfg.name} | {n:,} | {ours:.0f} | {theirs:.0f} |")
    return lines + [""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="nerfacto's config at 1e5 points, one sweep entry")
    parser.add_argument("--repeats", type=int, default=5, help="timed iterations per encoder (1e6 points: 1)")
    parser.add_argument("--no-memory", action="store_true", help="skip the subprocess memory measurements")
    parser.add_argument("--out", type=Path, default=None, help="Markdown file (full run: results/encoding.md)")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        impl, cfg_json, n = args.child
        child_memory(impl, Config(**json.loads(cfg_json)), int(n))
        return
    facts = provenance.facts()
    started = time.perf_counter()
    repeats = 3 if args.quick else args.repeats
    counts = [100_000] if args.quick else [10_000, 100_000, 1_000_000]
    lines = nerfacto_section(counts, repeats) + sweep_section(SWEEP[:1] if args.quick else SWEEP, repeats)
    if not args.no_memory:
        lines += memory_section(counts, args.quick)
    lines.append(f"(run time {time.perf_counter() - started:.0f} s)")
    text = header(provenance.finish(facts), repeats) + "\n" + "\n".join(lines)
    print(text)
    out = args.out if args.out is not None else (None if args.quick else DEFAULT_RESULTS_DIR / "encoding.md")
    if out is not None:
        write_text(out, text)
        log(f"wrote {out}")


if __name__ == "__main__":
    main()
