"""Scoreboard: poro-nerfacto (MSE and MLE losses) against stock nerfacto at equal wall-clock training budgets.

Every method trains on every scene through the harness (:mod:`benchmarks.runs`) and is evaluated at fixed training
times. Outputs, under ``--out-dir`` (``benchmarks/results``), with the prefix ``scoreboard`` (``scoreboard_quick``
with ``--quick``), each naming the command that made it:

- ``scoreboard.csv``: one row per run and time point (the harness's columns);
- ``scoreboard_<scene>.png``: test PSNR against training time, every method;
- ``scoreboard.md``: the facts of :func:`benchmarks.provenance.facts` (commit, machine, load, software, date,
  command); per scene a quality table (PSNR at each time point, and every metric at the last one), a speed table,
  and the speed-up ratio below.

Speed-up ratio, per scene, baseline (nerfacto, nerfacto-tuned) and poro-nerfacto variant:

.. math::

    r = \\frac{t_\\text{base}(P^*)}{t_\\text{poro}(P^*)}, \\qquad P^* = \\max_k \\mathrm{PSNR}_\\text{base}(t_k)

``t_base(P*)`` is the training time of the baseline's best evaluated point within the budget; ``t_poro(P*)`` is when
poro-nerfacto's PSNR curve first reaches ``P*``, linearly interpolated between its two evaluated points around the
crossing. Both PSNRs are on the baseline's views (poro-nerfacto's per-view PSNRs restricted to them). ``r > 1``:
poro-nerfacto reaches nerfacto's best quality sooner. Where it breaks: if poro-nerfacto is above ``P*`` already at
its first point, the ratio is a lower bound (``>=``, using that point's time); if it never reaches ``P*`` within its
budget, an upper bound (``<``, using its last point's time). One seed, no error bars; the curves are not monotone in
general (the first crossing is used).

Cost: nerfacto (torch implementation) trains at a few hundred rays/s on a 2-core CPU and renders a 200x200 view in
about 80 s, so by default it is evaluated on 5 views at 300, 900 and 1800 s. The full default scoreboard is about
3 scenes x 3 methods x 1800 s of training plus evaluation: several hours. Runs resume and skip (see
:mod:`benchmarks.runs`): with every requested point already evaluated in ``--runs-dir``, the script trains nothing and
only rewrites the report.

Usage::

    python -m benchmarks.scoreboard --quick     # a few minutes, smoke test
    python -m benchmarks.scoreboard             # the full scoreboard
    ... -m benchmarks.scoreboard --scenes mic_200 --methods poro-nerfacto-mse nerfacto nerfacto-tuned \\
        --time-points 60,300,900 --method-time-points nerfacto=300,900 --method-eval-views nerfacto=3

Per-scene settings take a ``SCENE:`` prefix, and ``--skip SCENE:METHOD`` leaves a pair out (the committed run)::

    ... -m benchmarks.scoreboard --scenes lego_200 mic_200 lego_400 --time-points 60,120,300,600 \\
        --method-time-points nerfacto=600,1800 mic_200:nerfacto=600 lego_400:nerfacto=300 \\
        lego_400:poro-nerfacto-mse=120,300 --method-eval-views nerfacto=3 lego_400:nerfacto=1 \\
        --skip lego_400:poro-nerfacto-mle

``--baseline-rows benchmarks/results/scoreboard.csv`` re-runs poro-nerfacto (after a change of its defaults, or on a
fresh checkout with no ``benchmarks/runs``) against committed nerfacto rows instead of retraining nerfacto for hours,
where their run ids match (see :func:`benchmarks.sweep.run_many`). The rows committed before the harness retained freed
memory for every method do not match: their run ids lack ``host_memory``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from benchmarks.cli import BENCHMARK_POINTS_S, add_common_arguments, quiet_warnings, run_study, specs_from_args
from benchmarks.files import write_text
from benchmarks.methods import METHODS, NERFACTO_METHODS, PORO_METHODS
from benchmarks.plots import plot_panels
from benchmarks.reports import (
    eval_view_names, fmt, group_rows, markdown_header, markdown_table, problems_markdown,
    protocol_notes, psnr_on_views, rows_note,
)  # fmt: skip
from benchmarks.runs import RunSpec
from benchmarks.sweep import Results, baseline_rows_from_csv

DEFAULT_SCENES = ("lego_200", "mic_200", "lego_400")
DEFAULT_METHODS = ("poro-nerfacto-mse", "poro-nerfacto-mle", "nerfacto")
DEFAULT_POINTS = BENCHMARK_POINTS_S  # the ablation uses the same: its runs are these poro-nerfacto runs
DEFAULT_METHOD_POINTS = {"nerfacto": "300,900,1800", "nerfacto-tuned": "300,900,1800"}
DEFAULT_METHOD_VIEWS = {"nerfacto": 5, "nerfacto-tuned": 5}  # about 80 s per 200x200 view for stock nerfacto


def time_to_reach(curve: Sequence[Tuple[float, Optional[float]]], target: float) -> Tuple[str, Optional[float]]:
    """When a PSNR curve ``[(seconds, psnr), ...]`` first reaches ``target``: (kind, seconds).

    kind is "at" (linearly interpolated between the two points around the first crossing), "before" (already at the
    first point: the time is an upper bound), or "never" (the last point's time: a lower bound).

    Example: ``[(60, 20.0), (120, 26.0)]`` reaches 24 dB at ``60 + (24 - 20) / (26 - 20) * 60 = 100`` s.
    """
    curve = [(t, p) for t, p in curve if p is not None]
    if not curve:
        return "never", None
    if curve[0][1] >= target:
        return "before", curve[0][0]
    for (t0, p0), (t1, p1) in zip(curve, curve[1:]):
        if p1 >= target:
            return "at", t0 + (target - p0) / (p1 - p0) * (t1 - t0)
    return "never", curve[-1][0]


def speedup_rows(rows: Sequence[Dict[str, Any]]) -> List[List[str]]:
    """The ratio table: one line per scene, baseline and poro-nerfacto variant (see the module doc)."""
    groups = group_rows(rows)
    out = []
    for (scene, base), base_rows in groups.items():
        if base not in NERFACTO_METHODS:
            continue
        best = max(base_rows, key=lambda r: r["psnr"])
        views = eval_view_names(best)
        target, t_base = best["psnr"], float(best["train_time_s"])
        for poro in PORO_METHODS:
            if (scene, poro) not in groups:
                continue
            poro_rows = groups[(scene, poro)]
            curve = [(float(r["train_time_s"]), psnr_on_views(r, views)) for r in poro_rows]
            note = f"on {base}'s {len(views)} views"
            if all(p is None for _, p in curve):  # poro-nerfacto was evaluated on other views: compare the means
                curve = [(float(r["train_time_s"]), r["psnr"]) for r in poro_rows]
                note = f"views differ: {base} on {len(views)}, {poro} on its own {int(poro_rows[0]['n_eval_views'])}"
            kind, t_poro = time_to_reach(curve, target)
            if t_poro is None:
                ratio, reach = "-", "no rows"
            elif kind == "at":
                ratio, reach = f"{t_base / t_poro:.2f}", f"{t_poro:.0f}"
            elif kind == "before":
                ratio, reach = f">= {t_base / t_poro:.2f}", f"<= {t_poro:.0f} (first point)"
            else:
                ratio, reach = f"< {t_base / t_poro:.2f}", f"> {t_poro:.0f} (never within budget)"
            out.append([scene, base, poro, fmt(target), f"{t_base:.0f}", reach, ratio, note])
    return out


def scene_sections(rows: Sequence[Dict[str, Any]]) -> str:
    """Per scene: PSNR at every time point, every metric at each method's last point, and a speed table."""
    groups = group_rows(rows)
    text = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        methods = [m for (s, m) in groups if s == scene]
        resolution = groups[(scene, methods[0])][0]["resolution"]
        points = sorted({float(r["point"]) for m in methods for r in groups[(scene, m)]})
        text.append(f"\n## {scene} ({resolution})\n\nTest PSNR (dB) at each training-time point (s); "
                    "the number of views is in the last table.\n")  # fmt: skip
        by_point = {m: {float(r["point"]): r for r in groups[(scene, m)]} for m in methods}
        text.append(markdown_table(
            ["method"] + [f"{p:g}" for p in points],
            [[m] + [fmt(by_point[m][p]["psnr"]) if p in by_point[m] else "" for p in points] for m in methods],
        ))  # fmt: skip
        text.append("\nQuality at each method's last point:\n")
        last = {m: groups[(scene, m)][-1] for m in methods}
        text.append(markdown_table(
            ["method", "train s", "step", "PSNR", "SSIM", "train-view PSNR", "silhouette err", "floater mass",
             "weight entropy", "views"],
            [[m, fmt(r["train_time_s"], 0), int(r["step"]), fmt(r["psnr"]), fmt(r["ssim"], 3), fmt(r.get("fit_psnr")),
              fmt(r["silhouette_error"], 4), fmt(r["floater_mass"], 4), fmt(r["weight_entropy"], 2),
              f"{int(r['n_eval_views'])}: {r['eval_views']}"] for m, r in last.items()],
        ))  # fmt: skip
        text.append("\nSpeed (training rays/s: all training rays over all training time; render: median s per view "
                    "at the last point; samples per ray: after skipping, and marched before early termination for "
                    "poro-nerfacto, fixed by the config for nerfacto, whose proposal samples are listed apart):\n")
        speed = []
        for m, r in last.items():
            overall = float(r["rays_per_batch"]) * float(r["step"]) / max(float(r["train_time_s"]), 1e-9)
            speed.append([m, f"{overall:.0f}", fmt(r["render_s_per_view"], 3), fmt(r["samples_per_ray"], 1),
                          fmt(r["marched_samples_per_ray"], 1), fmt(r["proposal_samples_per_ray"], 0),
                          int(r["rays_per_batch"])])  # fmt: skip
        text.append(markdown_table(
            ["method", "train rays/s", "render s/view", "samples/ray", "marched/ray", "proposal samples/ray",
             "rays/batch"], speed))  # fmt: skip
    return "".join(text)


def write_report(results: Results, specs: Sequence[RunSpec], out_dir: Path, prefix: str,
                 facts: Dict[str, str]) -> List[Path]:  # fmt: skip
    """Write ``<prefix>.md`` and ``<prefix>_<scene>.png``; return the paths written."""
    rows = results.rows
    written = []
    groups = group_rows(rows)
    for scene in dict.fromkeys(r["scene"] for r in rows):
        series = {m: [(float(r["train_time_s"]), r["psnr"]) for r in rs] for (s, m), rs in groups.items() if s == scene}
        path = out_dir / f"{prefix}_{scene}.png"
        resolution = next(r["resolution"] for r in rows if r["scene"] == scene)
        plot_panels(path, f"{scene} ({resolution}): test PSNR against training time\n"
                          f"{facts['machine']}; torch {facts['torch']}; commit {facts['commit']}",
                    [{"title": "test PSNR (each method's views)", "ylabel": "PSNR (dB)", "series": series}],
                    command=facts["command"])
        written.append(path)
    md = [markdown_header("Scoreboard: poro-nerfacto vs nerfacto at equal training time", facts,
                          protocol_notes(specs) + rows_note(rows))]  # fmt: skip
    md.append(problems_markdown(results))
    md.append("\n## Speed-up: nerfacto's wall-clock to its best PSNR / poro-nerfacto's wall-clock to that PSNR\n\n")
    ratios = speedup_rows(rows)
    md.append(markdown_table(
        ["scene", "baseline", "poro variant", "baseline best PSNR", "baseline s", "poro s to reach it", "ratio",
         "views"], ratios) if ratios else "No baseline and poro-nerfacto pair ran on the same scene.\n")  # fmt: skip
    md.append(scene_sections(rows) if rows else "\nNo rows.\n")
    path = out_dir / f"{prefix}.md"
    write_text(path, "".join(md))
    written.append(path)
    return written


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_arguments(parser, default_points=DEFAULT_POINTS,
                         methods_help=f"default: {DEFAULT_METHODS}; with --quick, all of {METHODS}")
    parser.add_argument("--baseline-rows", type=Path, default=None, metavar="CSV",
                        help="reuse nerfacto and nerfacto-tuned rows from this CSV (e.g. the committed "
                             "benchmarks/results/scoreboard.csv) for runs with no folder in --runs-dir, when it has "
                             "every requested point: re-runs poro-nerfacto without the baselines' hours of training")
    parser.add_argument("--prefix", default=None,
                        help="output file prefix (default: scoreboard, or scoreboard_quick with --quick)")
    args = parser.parse_args(argv)
    quiet_warnings()
    baselines = baseline_rows_from_csv(args.baseline_rows) if args.baseline_rows else None
    prefix = args.prefix or ("scoreboard_quick" if args.quick else "scoreboard")
    methods = args.methods or (METHODS if args.quick else DEFAULT_METHODS)
    specs = specs_from_args(args, methods, DEFAULT_SCENES, DEFAULT_METHOD_POINTS, DEFAULT_METHOD_VIEWS)
    return run_study(specs, args, prefix, write_report, baseline_rows=baselines)


if __name__ == "__main__":
    sys.exit(main())
