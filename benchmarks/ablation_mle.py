"""Ablation: poro-nerfacto's (or poro-plenoxels', ``--field voxel``) MSE loss against its maximum-likelihood (MLE)
loss, at equal training time.

Both losses train poro-nerfacto on each scene (default lego_200 and mic_200) through :mod:`benchmarks.runs`, with the same
time points, views and settings as the scoreboard's poro-nerfacto runs, so the two scripts share runs (a run done by
one is skipped by the other). At the last time point both runs reached (equal training time) it compares, on the
same 25 protocol views:

=================  =============================================================  ===========
metric             definition                                                     better
=================  =============================================================  ===========
test PSNR          mean over views, white background                              higher
test SSIM          mean over views                                                higher
silhouette error   ``mean |accumulation - alpha|`` (ground-truth alpha)           lower
floater mass       ``mean(accumulation where alpha == 0)``                        lower
weight entropy     mean entropy of ``w / acc`` along a ray, object pixels         lower
=================  =============================================================  ===========

Lower weight entropy means each ray terminates in fewer samples (a sharper surface); it is a property of the
geometry, not a quality score by itself. The winner of each metric is the loss with the better value; one seed, no
error bars, so small differences are not significant.

Outputs under ``--out-dir`` (``benchmarks/results``), prefix ``ablation_mle`` (``ablation_mle_quick`` with
``--quick``): ``.csv`` (the harness's rows), ``_<scene>.png`` (test PSNR, training-batch PSNR and each run's training
loss against training time) and ``.md`` (the header facts, the comparison and the curves' numbers), each naming the
command that made it.

Usage::

    python -m benchmarks.ablation_mle --quick
    python -m benchmarks.ablation_mle
    python -m benchmarks.ablation_mle --field voxel --scenes lego_200 \
        --time-points 60,120,300,600 --meshes      # poro-plenoxels: ablation_mle_plenoxels.md, mesh_iou_*.md

``--meshes`` then scores each run's level-set meshes (:mod:`benchmarks.mesh_iou`) at its last point.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from benchmarks.cli import (
    BENCHMARK_POINTS_S, add_common_arguments, quiet_warnings, run_commands, run_study, specs_from_args,
)  # fmt: skip
from benchmarks.files import write_text
from benchmarks.methods import PLENOXELS_METHODS, PORO_METHODS
from benchmarks.plots import plot_panels
from benchmarks.reports import (
    eval_view_names, fmt, group_rows, markdown_header, markdown_table, problems_markdown,
    protocol_notes, rows_note,
)  # fmt: skip
from benchmarks.runs import RunSpec
from benchmarks.sweep import Results

DEFAULT_SCENES = ("lego_200", "mic_200")
FIELDS = {"hash": ("poro-nerfacto", PORO_METHODS), "voxel": ("poro-plenoxels", PLENOXELS_METHODS)}
"""``--field``: the method (its name in reports) and its (MSE, MLE) harness methods."""
METRICS: Tuple[Tuple[str, str, str, int], ...] = (
    ("psnr", "test PSNR (dB)", "higher", 2),
    ("ssim", "test SSIM", "higher", 4),
    ("silhouette_error", "silhouette error", "lower", 4),
    ("floater_mass", "floater mass", "lower", 4),
    ("weight_entropy", "weight entropy (nats)", "lower", 3),
)  # (column, label, which is better, digits)


def winner(mse: Optional[float], mle: Optional[float], better: str, digits: int = 12) -> str:
    """"MSE", "MLE", "tie" (equal when rounded to ``digits``, the precision the table shows) or "-" (missing)."""
    if mse is None or mle is None:
        return "-"
    if round(mse, digits) == round(mle, digits):
        return "tie"
    mle_wins = (mle > mse) if better == "higher" else (mle < mse)
    return "MLE" if mle_wins else "MSE"


def compare_scene(
    rows: Sequence[Dict[str, Any]], scene: str, methods: Tuple[str, str] = PORO_METHODS
) -> Tuple[Optional[Tuple[Dict[str, Any], Dict[str, Any]]], List[List[str]], Dict[str, str]]:
    """(the two runs' rows at their last common point, the metric table's lines, winner by metric) for one scene;
    ``methods``: the (MSE, MLE) harness methods."""
    mse, mle = methods
    groups = group_rows(rows)
    if (scene, mse) not in groups or (scene, mle) not in groups:
        return None, [], {}
    by_point = {m: {float(r["point"]): r for r in groups[(scene, m)]} for m in methods}
    common = sorted(set(by_point[mse]) & set(by_point[mle]))
    if not common:
        return None, [], {}
    point = common[-1]
    a, b = by_point[mse][point], by_point[mle][point]
    lines, wins = [], {}
    for key, label, better, digits in METRICS:
        w = winner(a[key], b[key], better, digits)
        wins[key] = w
        diff = round(b[key] - a[key], digits) + 0.0 if a[key] is not None and b[key] is not None else None  # no "-0"
        lines.append([label, fmt(a[key], digits), fmt(b[key], digits), fmt(diff, digits), better, w])
    return (a, b), lines, wins


def curves_table(rows: Sequence[Dict[str, Any]], scene: str, methods: Tuple[str, str] = PORO_METHODS) -> str:
    """Test PSNR, training-batch PSNR and training loss of both runs at every point."""
    groups = group_rows(rows)
    body = []
    for m in methods:
        for r in groups.get((scene, m), []):
            body.append([m, f"{float(r['point']):g}", fmt(r["train_time_s"], 1), int(r["step"]), fmt(r["psnr"]),
                         fmt(r["train_psnr"]), f"{float(r['train_loss']):.4g}"])  # fmt: skip
    return markdown_table(
        ["loss", "point (s)", "train s", "step", "test PSNR", "train-batch PSNR", "train loss (its own)"], body
    )


def write_report(results: Results, specs: Sequence[RunSpec], out_dir: Path, prefix: str,
                 facts: Dict[str, str], field: str = "hash") -> List[Path]:  # fmt: skip
    """Write ``<prefix>.md`` and ``<prefix>_<scene>.png``; return the paths written."""
    name, methods = FIELDS[field]
    mse, mle = methods
    rows = results.rows
    written, groups = [], group_rows(rows)
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    md = [markdown_header(f"Ablation: MSE vs MLE loss for {name}, equal training time", facts,
                          protocol_notes(specs) + rows_note(rows))]  # fmt: skip
    md.append(problems_markdown(results))
    tally: Dict[str, Dict[str, int]] = {key: {} for key, *_ in METRICS}
    for scene in scenes:
        pair, lines, wins = compare_scene(rows, scene, methods)
        resolution = next(r["resolution"] for r in rows if r["scene"] == scene)
        md.append(f"\n## {scene} ({resolution})\n\n")
        if pair is None:
            md.append("Both losses have no common time point on this scene.\n")
        else:
            a, b = pair
            views = eval_view_names(a)
            md.append(f"At the {float(a['point']):g} s point (training time: MSE {float(a['train_time_s']):.1f} s, "
                      f"step {int(a['step'])}; MLE {float(b['train_time_s']):.1f} s, step {int(b['step'])}), on "
                      f"{len(views)} views ({';'.join(views)}). Ties: equal at the precision shown.\n")  # fmt: skip
            md.append(markdown_table(["metric", "MSE", "MLE", "MLE - MSE", "better", "winner"], lines))
            for key, w in wins.items():
                tally[key][w] = tally[key].get(w, 0) + 1
        md.append("\nCurves:\n\n" + curves_table(rows, scene, methods))
        series = lambda key: {m: [(float(r["train_time_s"]), r[key]) for r in groups.get((scene, m), [])]  # noqa: E731
                              for m in methods}  # fmt: skip
        panels = [
            {"title": "test PSNR", "ylabel": "PSNR (dB)", "series": series("psnr")},
            {"title": "training-batch PSNR", "ylabel": "PSNR (dB)", "series": series("train_psnr")},
        ] + [
            {"title": f"training loss, {m}", "ylabel": "mean loss since the previous point", "logy": m == mse,
             "series": {m: series("train_loss")[m]}}
            for m in methods
        ]  # fmt: skip
        path = out_dir / f"{prefix}_{scene}.png"
        plot_panels(path, f"{scene} ({resolution}): MSE vs MLE loss, {name}\n"
                          f"{facts['machine']}; torch {facts['torch']}; commit {facts['commit']}", panels,
                    command=facts["command"])
        written.append(path)
    summary = [[label, better, ", ".join(f"{w}: {n}" for w, n in sorted(tally[key].items())) or "-"]
               for key, label, better, _ in METRICS]  # fmt: skip
    md.insert(1, "\n## Which loss wins (scenes won, at equal training time)\n\n"
              + markdown_table(["metric", "better", "wins"], summary))  # fmt: skip
    path = out_dir / f"{prefix}.md"
    write_text(path, "".join(md))
    return written + [path]


def mesh_commands(specs: Sequence[Any], prefix: str, runs_dir: Path, data_root: Path, out_dir: Path
                  ) -> List[List[str]]:  # fmt: skip
    """``--meshes``: one ``benchmarks.mesh_iou --run-dir`` command per run (its last checkpoint), named
    ``<prefix>_<scene>_<loss>`` (the result ``mesh_iou_<prefix>_<scene>_<loss>.md``)."""
    return [
        [sys.executable, "-m", "benchmarks.mesh_iou", "--run-dir", str(Path(runs_dir) / spec.run_id),
         "--name", f"{prefix}_{spec.scene_name}_{spec.method.rsplit('-', 1)[1]}",
         "--data-root", str(data_root), "--out-dir", str(out_dir)]
        for spec in specs
    ]  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_arguments(parser, default_points=BENCHMARK_POINTS_S, methods_help=None)
    parser.add_argument("--field", choices=sorted(FIELDS), default="hash",
                        help="hash: poro-nerfacto (the default); voxel: poro-plenoxels (prefix ablation_mle_plenoxels)")
    parser.add_argument("--meshes", action="store_true",
                        help="then score each run's level-set meshes at its last point (benchmarks.mesh_iou --run-dir, "
                             "one process per run): mesh_iou_<prefix>_<scene>_<mse|mle>.md")  # fmt: skip
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_warnings()
    prefix = "ablation_mle" + ("_plenoxels" if args.field == "voxel" else "") + ("_quick" if args.quick else "")
    specs = specs_from_args(args, FIELDS[args.field][1], DEFAULT_SCENES, {}, {})
    rc = run_study(specs, args, prefix, functools.partial(write_report, field=args.field))
    if rc == 0 and args.meshes:
        rc = run_commands(mesh_commands(specs, prefix, args.runs_dir, args.data_root, args.out_dir))
    return rc


if __name__ == "__main__":
    sys.exit(main())
