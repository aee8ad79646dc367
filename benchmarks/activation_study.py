"""The density-against-porosity study (issue #15, part 1) in one command: every run, the meshes, then the summary.

The study is a list of ``benchmarks.variants`` invocations (one seed of one scene each, so that a long study can be
resumed or extended an invocation at a time), three ``benchmarks.mesh_iou --run-dir`` scorings and one
``benchmarks.activation_summary``. This module runs them in order, each as its own process (so each result file
names the command that made it), and stops at the first that fails. Runs already trained in ``--runs-dir`` are
reported, not retrained (:mod:`benchmarks.runs`), so running it again after an interruption continues where it
stopped, and on a complete ``--runs-dir`` it only rewrites the reports.

:data:`PLAN` is the committed study (``docs/activation_study.md``):

- float32, all nine variants (three activations by three learning rates): lego_200 and horns, seeds 42, 43, 44;
- bfloat16 autocast: the same, all nine variants on lego_200 and horns, seeds 42, 43, 44;
- level-set meshes of the three lr-1e-2 runs of lego_200 seed 42 (:data:`MESHES`).

At 120 s per run and the evaluations, a run takes ~2.7 min on lego_200 and ~3.7 min on horns on a 2-core CPU in
float32, ~3.5 and ~6.3 min in bfloat16 (its evaluations render under autocast too): about 7 hours from an empty
``--runs-dir``. ``--dry-run`` prints the commands without running them.

Usage::

    python -m benchmarks.activation_study --runs-dir benchmarks/runs/activation \\
        --data-root ../shared/data
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR, DEFAULT_RUNS_DIR, run_commands

SEEDS = (42, 43, 44)
LR_1E2 = (1, 4, 7)
"""The variants at the default learning rate, 1e-2, one per activation (``benchmarks.variants.ACTIVATION_VARIANTS``
is activation-major, three learning rates each)."""

PLAN: Tuple[Tuple[str, str, int, Optional[Tuple[int, ...]]], ...] = (
    *(("activation", scene, seed, None) for scene in ("lego_200", "horns") for seed in SEEDS),
    *(("activation_bf16", scene, seed, None) for scene in ("lego_200", "horns") for seed in SEEDS),
)
"""(study, scene, seed, variants to train or None for all nine), one ``benchmarks.variants`` invocation each."""

MESHES: Tuple[str, int, Tuple[int, ...]] = ("lego_200", 42, LR_1E2)
"""(scene, seed, variants) whose 120 s checkpoints are scored by ``benchmarks.mesh_iou``."""

MESH_NAMES = ("porosity", "density_nerfacto_init", "density_porosity_init")
"""File-name slugs of the three activations, in ``ACTIVATIONS`` order."""


def prefix(study: str, scene: str, seed: int) -> str:
    """The report's file prefix; ``benchmarks.activation_summary`` finds reports by this pattern."""
    return f"{study}_{scene}_s{seed}"


def variants_args(study: str, scene: str, seed: int, only: Optional[Sequence[int]], runs_dir: Path, data_root: Path,
                  out_dir: Path) -> List[str]:  # fmt: skip
    args = [study, "--scenes", scene, "--seed", str(seed), "--prefix", prefix(study, scene, seed),
            "--runs-dir", str(runs_dir), "--data-root", str(data_root), "--out-dir", str(out_dir)]  # fmt: skip
    return args + (["--only", *map(str, only)] if only is not None else [])


def mesh_runs(runs_dir: Path, data_root: Path) -> List[Tuple[str, Path]]:
    """(result name, harness run folder) for each run of :data:`MESHES`, from the study's own run ids."""
    from benchmarks.variants import ACTIVATION_VARIANTS, STUDIES, default_specs

    scene, seed, indexes = MESHES
    specs = dict(default_specs(STUDIES["activation"], scene, seed, data_root))
    out = []
    for i in indexes:
        label, overrides = ACTIVATION_VARIANTS[i]
        lr = dict(overrides)["optimizers.fields.optimizer.lr"]
        name = f"activation_{scene}_s{seed}_lr{lr:g}_{MESH_NAMES[i // 3]}"
        out.append((name, Path(runs_dir) / specs[label].run_id))
    return out


def commands(runs_dir: Path, data_root: Path, out_dir: Path) -> List[List[str]]:
    """Every step of the study as a command line, in the order they run."""
    py = [sys.executable, "-m"]
    steps = [py + ["benchmarks.variants", *variants_args(*step, runs_dir, data_root, out_dir)] for step in PLAN]
    steps += [py + ["benchmarks.mesh_iou", "--run-dir", str(run), "--name", name, "--data-root", str(data_root),
                    "--out-dir", str(out_dir)] for name, run in mesh_runs(runs_dir, data_root)]  # fmt: skip
    steps.append(py + ["benchmarks.activation_summary", "--data-root", str(data_root), "--results-dir", str(out_dir)])
    return steps


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_RESULTS_DIR)
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = parser.parse_args(argv)
    return run_commands(commands(args.runs_dir, args.data_root, args.out_dir), dry_run=args.dry_run)


if __name__ == "__main__":
    sys.exit(main())
