"""The command line the harness, the scoreboard and the ablation share: flags, defaults, and the RunSpecs they make.

Per-method and per-scene settings take ``[SCENE:]METHOD=VALUE`` (``nerfacto=600,1800 lego_400:nerfacto=300``); a
scene's own value beats the all-scenes one, which beats the script's default.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Set, Tuple

from benchmarks import provenance
from benchmarks.methods import METHODS
from benchmarks.provenance import REPO
from benchmarks.reports import print_summary
from benchmarks.runs import RunSpec
from benchmarks.scenes import PROTOCOL_VIEWS, resolve_scene
from benchmarks.sweep import Results, Rows, run_many

DEFAULT_DATA_ROOT = REPO.parent / "shared" / "data"  # the scenes' folder beside the repo; pass --data-root to change
DEFAULT_RUNS_DIR = REPO / "benchmarks" / "runs"  # git-ignored: checkpoints and per-run state
DEFAULT_RESULTS_DIR = REPO / "benchmarks" / "results"

BENCHMARK_POINTS_S = "60,120,300,600,1200,1800"  # the scoreboard's and the ablation's default points: shared runs
QUICK_POINTS_S = (20.0, 40.0)  # quick mode: two tiny budgets, enough to see every stage run once per method
QUICK_EVAL_VIEWS = {"poro-nerfacto-mse": 2, "poro-nerfacto-mle": 2, "nerfacto": 1, "nerfacto-tuned": 1,
                    "poro-plenoxels-mse": 2, "poro-plenoxels-mle": 2}  # fmt: skip
"""Quick-mode views per method: stock nerfacto renders a 100x100 view in about 20 s on a 2-core CPU (measured)."""


def quiet_warnings() -> None:
    """Silence the third-party deprecation chatter a run prints at every step (for the command-line scripts)."""
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)


def parse_method_map(items: Sequence[str], cast: Callable[[str], Any], flag: str) -> Dict[Tuple[str, str], Any]:
    """``["nerfacto=5", "lego_400:nerfacto=1"]`` -> ``{("", "nerfacto"): 5, ("lego_400", "nerfacto"): 1}``.

    A ``SCENE:`` prefix limits a value to one scene (by folder name); without it the value is for every scene.
    Method names are checked; scene names are checked against the scenes by :func:`specs_from_args`.
    """
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        scene, _, method = key.rpartition(":")
        if not sep or method not in METHODS:
            raise SystemExit(f"{flag} takes [SCENE:]METHOD=VALUE with METHOD in {METHODS}; got {item!r}.")
        out[(scene, method)] = cast(value)
    return out


def parse_skips(items: Sequence[str]) -> Set[Tuple[str, str]]:
    """``["lego_400:poro-nerfacto-mle"]`` -> ``{("lego_400", "poro-nerfacto-mle")}``; the scene is required."""
    skip = set()
    for item in items:
        scene, _, method = item.rpartition(":")
        if not scene or method not in METHODS:
            raise SystemExit(f"--skip takes SCENE:METHOD with METHOD in {METHODS}; got {item!r}.")
        skip.add((scene, method))
    return skip


def per_scene(values: Dict[Tuple[str, str], Any], scene: str, method: str, default: Any) -> Any:
    """The value for ``method`` on ``scene``: the scene's own, else the all-scenes one, else ``default``."""
    return values.get((scene, method), values.get(("", method), default))


def parse_points(text: str) -> Tuple[float, ...]:
    """``"60,120,300"`` -> ``(60.0, 120.0, 300.0)``."""
    return tuple(float(x) for x in text.split(",") if x.strip())


def add_common_arguments(parser: argparse.ArgumentParser, default_points: str, methods_help: Optional[str]) -> None:
    """The flags the harness, the scoreboard and the ablation share (``--methods`` only with a ``methods_help``)."""
    parser.add_argument("--quick", action="store_true", help="tiny budgets on the bundled scene (a smoke test)")
    parser.add_argument("--scenes", nargs="+", default=None, help="scene names under --data-root, or scene folders")
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT, help="folder holding the scenes")
    if methods_help is not None:
        parser.add_argument("--methods", nargs="+", default=None, choices=METHODS, help=methods_help)
    parser.add_argument("--time-points", default=default_points,
                        help="comma-separated training seconds, for every method without its own default or "
                             "--method-time-points (the scoreboard's nerfacto methods default to 300,900,1800)")
    parser.add_argument("--method-time-points", nargs="*", default=[], metavar="[SCENE:]METHOD=T1,T2",
                        help="per-method (and per-scene) time points, e.g. nerfacto=600,1800 lego_400:nerfacto=300")
    parser.add_argument("--eval-views", type=int, default=PROTOCOL_VIEWS, help="protocol views per evaluation")
    parser.add_argument("--method-eval-views", nargs="*", default=[], metavar="[SCENE:]METHOD=N",
                        help="per-method (and per-scene) views, e.g. nerfacto=5 lego_400:nerfacto=1")
    parser.add_argument("--skip", nargs="*", default=[], metavar="SCENE:METHOD",
                        help="method and scene pairs not to run, e.g. lego_400:poro-nerfacto-mle")
    parser.add_argument("--unit", choices=("s", "steps"), default="s", help="what the time points count")
    parser.add_argument("--rays-per-batch", type=int, default=None, help="override every method's rays per batch")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR)
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_RESULTS_DIR)  # fmt: skip


def specs_from_args(args: argparse.Namespace, methods: Sequence[str], default_scenes: Sequence[str],
                    default_method_points: Dict[str, str], default_method_views: Dict[str, int]) -> List[RunSpec]:
    """RunSpecs for every scene of the parsed arguments and every one of ``methods``.

    ``--quick`` overrides scenes, points and views: the bundled scene, :data:`QUICK_POINTS_S`, :data:`QUICK_EVAL_VIEWS`.
    """
    if args.quick:
        from poro_nerfstudio.data.dataparsers import BUNDLED_SCENE

        return [
            RunSpec(scene=BUNDLED_SCENE, method=m, points=QUICK_POINTS_S, unit="s", eval_views=QUICK_EVAL_VIEWS[m],
                    rays_per_batch=args.rays_per_batch, seed=args.seed, device=args.device)
            for m in methods
        ]  # fmt: skip
    scenes = [resolve_scene(n, args.data_root) for n in (args.scenes or list(default_scenes))]
    points = {("", m): p for m, p in default_method_points.items()}
    points.update(parse_method_map(args.method_time_points, str, "--method-time-points"))
    views = {("", m): v for m, v in default_method_views.items()}
    views.update(parse_method_map(args.method_eval_views, int, "--method-eval-views"))
    skip = parse_skips(args.skip)
    scene_names = {s.resolve().name for s in scenes}
    for scene, _ in [k for k in (*points, *views) if k[0]] + list(skip):
        if scene not in scene_names:
            raise SystemExit(f"scene {scene!r} in a per-scene setting is not one of the scenes {sorted(scene_names)}.")
    specs = []
    for s in scenes:
        name = s.resolve().name
        specs += [
            RunSpec(scene=s, method=m, points=parse_points(per_scene(points, name, m, args.time_points)),
                    unit=args.unit, eval_views=per_scene(views, name, m, args.eval_views),
                    rays_per_batch=args.rays_per_batch, seed=args.seed, device=args.device)
            for m in methods
            if (name, m) not in skip
        ]  # fmt: skip
    return specs


def run_study(specs: Sequence[RunSpec], args: argparse.Namespace, prefix: str,
              write_report: Callable[[Results, Sequence[RunSpec], Path, str, Dict[str, str]], List[Path]],
              baseline_rows: Optional[Dict[str, Rows]] = None) -> int:  # fmt: skip
    """A harness study from its specs to its files: the facts at the start, every run into ``<prefix>.csv`` (headed
    by the command), ``write_report(results, specs, out_dir, prefix, facts)``, then the summary; the exit status."""
    facts = provenance.facts()
    t0 = time.perf_counter()
    csv_path = args.out_dir / f"{prefix}.csv"
    results = run_many(specs, args.runs_dir, csv_path, baseline_rows=baseline_rows, command=facts["command"])
    written = write_report(results, specs, args.out_dir, prefix, provenance.finish(facts))
    return print_summary(results, [csv_path, *written], time.perf_counter() - t0)


def run_commands(commands: Sequence[Sequence[str]], dry_run: bool = False) -> int:
    """Run ``commands`` one after the other, each printed first as ``[i/n] command``; stop at the first that fails
    and return its exit status (0 when all succeed). The steps before a failure are done and kept, so the same
    call resumes where the studies' harness reuses finished runs. ``dry_run``: print them, run nothing."""
    for i, cmd in enumerate(commands, 1):
        print(f"[{i}/{len(commands)}] {' '.join(cmd)}", flush=True)
        if dry_run:
            continue
        rc = subprocess.call(list(cmd))
        if rc != 0:
            print(f"step {i} failed (exit {rc}); the steps before it are done and kept", file=sys.stderr)
            return rc
    return 0
