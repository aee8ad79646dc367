"""Benchmark: training steps with and without :func:`poro_nerfstudio.engine.host_memory.retain_freed_memory`.

The setting is process-wide and cannot be undone, so every measurement is a fresh child process (this script with
``--child``) that builds the method on lego_200 through :func:`benchmarks.methods.build_config` and times its first
``steps`` training iterations with the harness's own :func:`benchmarks.runs.train_iteration`. The child
reports, over those iterations: the step times, minor page faults (``getrusage``), user and system CPU seconds and
peak RSS. Children run one after the other, off and on alternated, each method ``--repeats`` times.

- **poro-nerfacto** (MSE, its defaults, 4096 rays): ``--pipeline.model.retain-freed-memory`` False against True.
  Its first ~100 steps are the dense phase (the occupancy grid has not carved out empty space yet: ~140 marched
  samples per ray), the rest the steady phase; the table gives both phases' medians and the total.
- **nerfacto** (stock, torch implementation), for comparison: the same glibc setting applied by calling
  ``retain_freed_memory()`` before its pipeline is built. nerfstudio never calls it itself, and the scoreboard's
  nerfacto rows were measured without it.

Usage::

    python -m benchmarks.bench_host_memory     # writes results/host_memory.md
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

from benchmarks import provenance
from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR, DEFAULT_RUNS_DIR, quiet_warnings
from benchmarks.files import write_json, write_text
from benchmarks.methods import NERFACTO_METHODS, PORO_METHODS, build_config, lpips_stubbed
from benchmarks.provenance import REPO
from benchmarks.reports import markdown_header, markdown_table
from benchmarks.runs import train_iteration
from benchmarks.scenes import protocol_scene

DENSE_STEPS = 100  # poro-nerfacto on lego_200: the grid has carved out empty space by about this step (warmup.md)


def child(method: str, retain: bool, steps: int, runs_dir: Path) -> Dict[str, Any]:
    """Build ``method`` on lego_200 and time ``steps`` iterations in this process (see the module doc)."""
    quiet_warnings()
    if retain and method in NERFACTO_METHODS:
        from poro_nerfstudio.engine.host_memory import retain_freed_memory

        retain_freed_memory()
    scene = protocol_scene(DEFAULT_DATA_ROOT / "lego_200", runs_dir / "scenes")
    config = build_config(method, scene, runs_dir / f"host_memory_{method}_{retain}")
    if method in PORO_METHODS:
        config.pipeline.model.retain_freed_memory = retain
    with lpips_stubbed():
        trainer = config.setup(local_rank=0, world_size=1)
        trainer.setup(test_mode="test")
    times = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    for step in range(steps):
        t0 = time.perf_counter()
        train_iteration(trainer, step)
        times.append(time.perf_counter() - t0)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return {"method": method, "retain": retain, "steps": steps, "times": times,
            "minflt": r1.ru_minflt - r0.ru_minflt, "utime": r1.ru_utime - r0.ru_utime,
            "stime": r1.ru_stime - r0.ru_stime, "maxrss_mib": r1.ru_maxrss / 1024}  # fmt: skip


def summarise(r: Dict[str, Any]) -> Dict[str, float]:
    t = r["times"]
    dense, steady = t[1:DENSE_STEPS], t[DENSE_STEPS:]  # the first step carries one-off setup costs
    return {
        "total_s": sum(t),
        "dense_ms": statistics.median(dense) * 1e3 if r["method"] in PORO_METHODS else math.nan,
        "steady_ms": statistics.median(steady) * 1e3 if steady else statistics.median(t[1:]) * 1e3,
        "faults_per_step": r["minflt"] / r["steps"],
        "sys_fraction": r["stime"] / max(r["utime"] + r["stime"], 1e-9),
        "maxrss_mib": r["maxrss_mib"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--child", nargs=3, metavar=("METHOD", "RETAIN", "STEPS"), help=argparse.SUPPRESS)
    parser.add_argument("--poro-steps", type=int, default=160, help="poro-nerfacto iterations per child")
    parser.add_argument("--nerfacto-steps", type=int, default=8, help="stock nerfacto iterations per child (~6 s each)")
    parser.add_argument("--repeats", type=int, default=2, help="children per method and setting")
    parser.add_argument("--methods", nargs="+", default=["poro-nerfacto-mse", "nerfacto"],
                        choices=["poro-nerfacto-mse", "nerfacto"])
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--out", type=Path, default=DEFAULT_RESULTS_DIR / "host_memory.md")
    args = parser.parse_args()
    if args.child:
        method, retain, steps = args.child
        print("RESULT " + json.dumps(child(method, retain == "on", int(steps), args.runs_dir)), flush=True)
        return 0
    facts = provenance.facts()
    results = measure(args)
    md = markdown_header(
        "Training steps with and without retain_freed_memory (glibc malloc keeps freed memory)",
        provenance.finish(facts),
        [f"scene lego_200, each method's harness config (4096 rays); every child a fresh process; {args.repeats} "
         "children per method and setting, off and on alternated; each cell the median across them; every "
         "child's step times in host_memory.json",
         f"poro-nerfacto: steps 1-{DENSE_STEPS - 1} are the dense phase, steps {DENSE_STEPS}- the steady phase "
         "(medians of step times); step 0 is in the total only",
         "nerfacto: median of steps 1-; the setting applied by calling retain_freed_memory() before setup",
         "speed-up = off / on; faults: minor page faults per step; sys: kernel share of the process's CPU time"],
    )  # fmt: skip
    md += markdown_table(["method", "retain", "steps", "total s", "speed-up", "dense median ms", "speed-up",
                          "steady median ms", "speed-up", "faults/step", "sys", "peak RSS MiB"], table(results))
    write_text(args.out, md)
    # every child's step times, faults and CPU seconds, under the command that measured them
    write_json(args.out.with_suffix(".json"), {"command": facts["command"], "children": results})
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


def measure(args: argparse.Namespace) -> List[Dict[str, Any]]:
    """Every child's result (:func:`child`): per method, ``--repeats`` rounds of off then on."""
    results: List[Dict[str, Any]] = []
    steps_of = {"poro-nerfacto-mse": args.poro_steps, "nerfacto": args.nerfacto_steps}
    for method, steps in ((m, steps_of[m]) for m in args.methods):
        for _ in range(args.repeats):
            for retain in ("off", "on"):
                out = subprocess.run([sys.executable, "-m", "benchmarks.bench_host_memory", "--child", method, retain,
                                      str(steps), "--runs-dir", str(Path(args.runs_dir).resolve())],
                                     capture_output=True, text=True, cwd=REPO)  # fmt: skip
                lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
                if out.returncode != 0 or not lines:
                    raise RuntimeError(f"child {method} {retain} failed:\n{out.stderr[-3000:]}")
                results.append(json.loads(lines[-1][len("RESULT "):]))
                s = summarise(results[-1])
                print(f"{method} retain={retain}: {s['total_s']:.1f} s for {steps} steps, "
                      f"{s['faults_per_step']:.0f} faults/step, sys {s['sys_fraction']:.0%}", flush=True)
    return results


def table(results: List[Dict[str, Any]]) -> List[List[Any]]:
    """The report's rows: per method, off and on, the medians across children and the speed-ups off / on."""
    body = []
    for method in dict.fromkeys(r["method"] for r in results):
        rows = {retain: [summarise(r) for r in results if r["method"] == method and r["retain"] == retain]
                for retain in (False, True)}  # fmt: skip
        med = {k: {f: statistics.median(s[f] for s in v) for f in v[0]} for k, v in rows.items()}
        steps = next(r["steps"] for r in results if r["method"] == method)
        for retain in (False, True):
            m = med[retain]
            ratio = lambda f: f"{med[False][f] / m[f]:.2f}x" if retain else "1"  # noqa: E731
            no_dense = math.isnan(m["dense_ms"])  # nerfacto has no dense phase
            body.append([method, "on" if retain else "off", steps, f"{m['total_s']:.1f}", ratio("total_s"),
                         "" if no_dense else f"{m['dense_ms']:.0f}",
                         "" if no_dense else ratio("dense_ms"), f"{m['steady_ms']:.0f}",
                         ratio("steady_ms"), f"{m['faults_per_step']:,.0f}", f"{m['sys_fraction']:.0%}",
                         f"{m['maxrss_mib']:,.0f}"])  # fmt: skip
    return body


if __name__ == "__main__":
    sys.exit(main())
