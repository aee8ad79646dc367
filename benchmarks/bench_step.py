"""Benchmark: one poro-nerfacto training step on the bundled scene, its time and its host syncs, across checkouts.

Each measurement is a fresh child process (this script with ``--child``) that imports ``poro_nerfstudio`` from one
checkout (``PYTHONPATH=<checkout>``: the current one, or another worktree such as the code before a change), builds
``ns-train poro-nerfacto``'s config on the bundled scene (2048 rays per batch), trains ``--warmup`` steps (the
occupancy grid carves the empty space in the first ~100), times the next ``--steps`` one by one, then counts the
host syncs (:mod:`benchmarks.host_syncs`) of ``occ_update_every`` more steps, one of which updates the grid. The
checkouts run alternately, ``--rounds`` times each, so a change is compared side by side on one machine.

Usage::

    python -m benchmarks.bench_step                                   # this checkout alone
    git worktree add ../before <commit>
    python -m benchmarks.bench_step --code ../before . --labels before after   # side by side
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

from benchmarks import provenance
from benchmarks.cli import DEFAULT_RESULTS_DIR, DEFAULT_RUNS_DIR
from benchmarks.files import write_json, write_text
from benchmarks.reports import markdown_header, markdown_table

REPO = Path(__file__).resolve().parents[1]
RAYS = 2048


def method_config(code: Path):
    """The checkout's own ``poro-nerfacto`` method config, read from its ``method_configs/`` by path (the installed
    entry point names this checkout's files, which another checkout's package may not match)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_method_config", code / "method_configs" / "poro_nerfacto.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.poro_nerfacto.config


def bundled_trainer(method_config, out_dir: Path, rays_per_batch: Optional[int] = None):
    """``ns-train poro-nerfacto``'s trainer on the bundled scene, set up on the CPU, writing nothing but its folder
    under ``out_dir`` (no checkpoints, evaluations or local log); ``rays_per_batch`` None keeps the config's."""
    config = copy.deepcopy(method_config)
    config.output_dir, config.timestamp, config.vis = out_dir, "run", "tensorboard"
    config.machine.device_type = "cpu"
    config.max_num_iterations, config.steps_per_save = 10**6, 10**9
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**9
    config.logging.local_writer.enable = False
    if rays_per_batch is not None:
        config.pipeline.datamanager.train_num_rays_per_batch = rays_per_batch
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def child(code: Path, steps: int, warmup: int, runs_dir: Path) -> Dict[str, Any]:
    """Train the bundled scene in this process and return the step times (s) and the host syncs per step."""
    assert "poro_nerfstudio" not in sys.modules, "imported before the checkout was put first on the path"
    sys.path.insert(0, str(code))  # this checkout's package; benchmarks (already imported) stay this script's
    import torch

    from benchmarks.host_syncs import HostSyncCounter
    from benchmarks.runs import train_iteration

    import poro_nerfstudio

    assert Path(poro_nerfstudio.__file__).resolve().is_relative_to(code.resolve()), poro_nerfstudio.__file__
    torch.manual_seed(42)
    trainer = bundled_trainer(method_config(code), runs_dir / "bench_step", RAYS)
    step = functools.partial(train_iteration, trainer)

    for s in range(warmup):
        step(s)
    times = []
    for s in range(warmup, warmup + steps):
        t0 = time.perf_counter()
        step(s)
        times.append(time.perf_counter() - t0)
    syncs = []
    start = warmup + steps
    update_every = trainer.config.pipeline.model.occ_update_every
    for s in range(start, start + update_every):
        with HostSyncCounter() as counter:
            step(s)
        syncs.append({"step": s, "count": counter.count, "sites": dict(counter.sites)})
    return {"times": times, "syncs": syncs, "rays": RAYS, "update_every": update_every}


def measure(args: argparse.Namespace) -> List[Dict[str, Any]]:
    results = []
    for round_ in range(args.rounds):
        for code, label in zip(args.code, args.labels):
            env = {**os.environ, "PYTHONPATH": str(REPO)}
            out = subprocess.run([sys.executable, "-m", "benchmarks.bench_step", "--child", str(Path(code).resolve()),
                                  "--steps", str(args.steps),
                                  "--warmup", str(args.warmup), "--runs-dir", str(Path(args.runs_dir).resolve())],
                                 capture_output=True, text=True, cwd=REPO, env=env)  # fmt: skip
            lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
            if out.returncode != 0 or not lines:
                raise RuntimeError(f"child {label} failed:\n{out.stderr[-3000:]}")
            shown = provenance.shown_path(Path(code).resolve(), "--code")
            result = {"label": label, "code": shown, "round": round_, **json.loads(lines[-1][len("RESULT "):])}
            results.append(result)
            print(f"{label} round {round_}: median {1e3 * statistics.median(result['times']):.1f} ms/step, syncs "
                  f"{[s['count'] for s in result['syncs']]}", flush=True)
    return results


def table(results: List[Dict[str, Any]]) -> List[List[Any]]:
    rows = []
    for r in results:
        median = statistics.median(r["times"])
        counts = [s["count"] for s in r["syncs"]]
        rows.append([r["label"], r["round"], len(r["times"]), f"{1e3 * median:.1f}", f"{r['rays'] / median:,.0f}",
                     min(counts), max(counts)])
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--code", nargs="+", default=["."], help="checkouts to compare (each on PYTHONPATH in turn)")
    parser.add_argument("--labels", nargs="+", default=None, help="one name per checkout (default: the paths)")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per child")
    parser.add_argument("--warmup", type=int, default=200, help="untimed steps before them")
    parser.add_argument("--rounds", type=int, default=2, help="children per checkout, alternated")
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "train_step.md")
    args = parser.parse_args()
    if args.child:
        print("RESULT " + json.dumps(child(args.child, args.steps, args.warmup, args.runs_dir)), flush=True)
        return 0
    args.labels = args.labels or args.code
    facts = provenance.facts()
    results = measure(args)
    md = markdown_header(
        "One training step on the bundled scene: time and host syncs, checkouts side by side",
        provenance.finish(facts),
        [f"ns-train poro-nerfacto's config on the bundled scene, {RAYS} rays per batch, float32, CPU; every child a "
         f"fresh process; {args.warmup} untimed steps, then {args.steps} timed; checkouts alternated, {args.rounds} "
         "rounds", "syncs: host syncs counted from poro_nerfstudio's code (benchmarks.host_syncs) over "
         "occ_update_every steps after the timed ones: min (no grid update) and max (with one)",
         "checkouts: " + ", ".join(f"{label} = {provenance.shown_path(Path(code).resolve(), '--code')}"
                                   for code, label in zip(args.code, args.labels))],
    )
    md += markdown_table(["code", "round", "steps", "median ms/step", "rays/s", "syncs/step", "with update"],
                         table(results))
    write_text(args.out, md)
    write_json(args.out.with_suffix(".json"), {"command": facts["command"], "children": results})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
