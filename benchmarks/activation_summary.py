"""The density-against-porosity study (issue #15) over seeds: one table and one plot from the per-seed reports.

``python -m benchmarks.variants activation --scenes S --seed K --prefix activation_S_sK`` (and ``activation_bf16``,
prefix ``activation_bf16_S_sK``) each write one seed's CSV and Markdown report. This reads every such pair in
``--results-dir`` and writes ``activation_summary.md`` and ``activation_summary.png``: per scene, precision, activation
and learning rate, over the seeds,

- test PSNR at each point: the median, and the lowest and highest seed;
- runs stopped: by the trainer's non-finite guard (a ``NonFiniteError`` in the report's failed runs), or failed
  otherwise; runs at or below the floor: test PSNR at the last point no better than the scene's constant-colour
  floor (:func:`benchmarks.evaluation.constant_colour_psnr` on the runs' own test views: the score of the scene's
  mean colour; such a run collapsed, or has not yet learned more than a flat image); and runs that got worse: test
  PSNR at the last point more than 1 dB below the first point's;
- the loss curve's spread (``train_loss_jitter``: the standard deviation of step-to-step log loss ratios, median over
  the seeds, for the last interval), the silhouette error and the steps reached (medians, last point);
- the level-set meshes' silhouette IoU, for the runs ``benchmarks.mesh_iou --run-dir`` scored (its ``.json``
  files in ``--results-dir``, matched by run id).

A run that failed before its first point has no CSV row; its variant is found by rebuilding the study's run ids
(:func:`benchmarks.variants.specs_for`) for the seed and scene the file name gives, so ``--data-root`` must be the one
the runs used.

Usage::

    .venv/bin/python -m benchmarks.activation_summary --data-root ../shared/data
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from benchmarks import provenance
from benchmarks.cli import DEFAULT_DATA_ROOT, DEFAULT_RESULTS_DIR
from benchmarks.evaluation import constant_colour_psnr
from benchmarks.files import read_csv, write_text
from benchmarks.plots import plot_panels
from benchmarks.reports import fmt, markdown_header, markdown_table
from benchmarks.scenes import eval_view_files, resolve_scene

FILE = re.compile(r"^activation(?P<bf16>_bf16)?_(?P<scene>.+)_s(?P<seed>\d+)\.csv$")
FAILED = re.compile(r"^- (?P<run_id>\S+): (?P<message>.*)$")
WORSE_DB = 1.0
"""A run "got worse" when its last point's test PSNR is this far below its first point's."""


def failed_runs(md: Path) -> Dict[str, str]:
    """The ``**Failed runs:**`` list of a variants report (:func:`benchmarks.reports.problems_markdown`): run id ->
    the exception's text."""
    if not md.is_file():
        return {}
    out: Dict[str, str] = {}
    inside = False
    for line in md.read_text().splitlines():
        if line.startswith("**Failed runs:**"):
            inside = True
        elif inside and (m := FAILED.match(line)):
            out[m["run_id"]] = m["message"]
        elif inside and line.strip() and not line.startswith("- "):
            inside = False
    return out


def collect(results_dir: Path, data_root: Path) -> List[Dict[str, Any]]:
    """One record per run found: scene, precision, seed, variant label (without the " , bf16" suffix), activation,
    lr, its rows by point, and the failure message if it failed."""
    from benchmarks.variants import STUDIES, default_specs

    meshes = {}
    for path in results_dir.glob("mesh_iou_*.json"):
        summary = json.loads(path.read_text())
        meshes[Path(summary["config"]).name] = summary  # harness runs: the config is the run folder, its id
    floors: Dict[Tuple[str, str], float] = {}

    def floor(scene: str, views: Any) -> Optional[float]:
        """The constant-colour PSNR of ``scene`` on the ``;``-joined view names ``views`` (cached), None if unnamed."""
        if not views or not isinstance(views, str):
            return None
        if (scene, views) not in floors:
            files = eval_view_files(resolve_scene(scene, data_root), views.split(";"))
            floors[scene, views] = constant_colour_psnr(files)
        return floors[scene, views]

    records = []
    for csv_path in sorted(results_dir.glob("activation*_s*.csv")):
        m = FILE.match(csv_path.name)
        if m is None:
            continue
        study = STUDIES["activation_bf16" if m["bf16"] else "activation"]
        label_of = {spec.run_id: label for label, spec in default_specs(study, m["scene"], int(m["seed"]), data_root)}
        rows = read_csv(csv_path)
        failures = failed_runs(csv_path.with_suffix(".md"))
        by_run: Dict[str, List[Dict[str, Any]]] = {}
        for r in rows:
            by_run.setdefault(str(r["run_id"]), []).append(r)
        for run_id in list(dict.fromkeys([*by_run, *failures])):
            label = label_of.get(run_id)
            if label is None:  # a row from another study definition (other points or variants)
                continue
            base = label.removesuffix(", bf16")
            activation, lr = base.rsplit(", lr ", 1)
            records.append({
                "scene": m["scene"], "precision": "bfloat16" if m["bf16"] else "float32", "seed": int(m["seed"]),
                "activation": activation, "lr": float(lr),
                "rows": {float(r["point"]): r for r in by_run.get(run_id, [])},
                "floor": floor(m["scene"], max(by_run[run_id], key=lambda r: float(r["point"])).get("eval_views"))
                if run_id in by_run else None,
                "failure": failures.get(run_id),
                "mesh": meshes.get(run_id),
            })  # fmt: skip
    return records


def _present(values: Sequence[Optional[float]]) -> List[float]:
    """``values`` without the missing ones (None, or nan: an empty CSV cell or a metric a scene has none of)."""
    return [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]


def _median(values: Sequence[Optional[float]]) -> Optional[float]:
    values = _present(values)
    return statistics.median(values) if values else None


def _range(values: Sequence[Optional[float]]) -> str:
    values = _present(values)
    if not values:
        return "-"
    med = statistics.median(values)
    return f"{med:.2f} [{min(values):.2f}, {max(values):.2f}]" if len(values) > 1 else f"{med:.2f}"


def summary_rows(records: Sequence[Dict[str, Any]], points: Sequence[float]) -> List[List[str]]:
    """The table's rows, one per (scene, precision, activation, lr), in the study's order."""
    groups: Dict[Tuple[str, str, str, float], List[Dict[str, Any]]] = {}
    for rec in records:
        groups.setdefault((rec["scene"], rec["precision"], rec["activation"], rec["lr"]), []).append(rec)
    out = []
    for (scene, precision, activation, lr), recs in groups.items():
        last = points[-1]
        guard = sum(1 for r in recs if r["failure"] and "NonFiniteError" in r["failure"])
        other = sum(1 for r in recs if r["failure"] and "NonFiniteError" not in r["failure"])
        collapsed = sum(
            1 for r in recs
            if last in r["rows"] and r["floor"] is not None and r["rows"][last]["psnr"] <= r["floor"]
        )  # fmt: skip
        worse = sum(
            1 for r in recs
            if points[0] in r["rows"] and last in r["rows"]
            and r["rows"][last]["psnr"] < r["rows"][points[0]]["psnr"] - WORSE_DB
        )  # fmt: skip
        at_last = [r["rows"][last] for r in recs if last in r["rows"]]
        scored = [r["mesh"] for r in recs if r["mesh"]]
        mesh = " / ".join(fmt(_median([m["meshes"][k]["mesh_iou"] for m in scored]), 2)
                          for k in range(len(scored[0]["meshes"]))) + f" ({len(scored)})" if scored else "-"
        out.append([
            scene, precision, activation, f"{lr:g}", str(len(recs)),
            *(_range([r["rows"][p]["psnr"] for r in recs if p in r["rows"]]) for p in points),
            f"{guard} / {other} / {collapsed} / {worse}",
            fmt(_median([r.get("train_loss_jitter") for r in at_last]), 3),
            fmt(_median([r.get("silhouette_error") for r in at_last]), 3),
            fmt(_median([r.get("step") for r in at_last]), 0),
            mesh,
        ])  # fmt: skip
    return out


def _floors(records: Sequence[Dict[str, Any]]) -> List[Tuple[str, float]]:
    """(scene, floor) for each distinct constant-colour floor among ``records`` (one per scene's views), sorted."""
    return sorted({(r["scene"], r["floor"]) for r in records if r["floor"] is not None})


def _time_series(records: Sequence[Dict[str, Any]], scene: str, precision: str, points: Sequence[float]
                 ) -> Dict[str, List[Tuple[float, Optional[float]]]]:  # fmt: skip
    """Per "activation, lr" of ``scene`` and ``precision``: (median training time, median test PSNR) over the seeds at
    each point, the seconds each point's rows record (a step ends past its budget)."""
    groups: Dict[str, List[Dict[str, Any]]] = {}
    for r in records:
        if (r["scene"], r["precision"]) == (scene, precision):
            groups.setdefault(f"{r['activation']}, lr {r['lr']:g}", []).append(r)
    series = {}
    for label, recs in groups.items():
        rows = [[r["rows"][p] for r in recs if p in r["rows"]] for p in points]
        medians = [(_median([row.get("train_time_s") for row in at]), _median([row["psnr"] for row in at]))
                   for at in rows if at]  # fmt: skip
        series[label] = [(t, psnr) for t, psnr in medians if t is not None]
    return series


def write_summary(records: Sequence[Dict[str, Any]], points: Sequence[float], out_dir: Path,
                  facts: Dict[str, str]) -> List[Path]:  # fmt: skip
    """``activation_summary.md`` (the table) and ``activation_summary.png``: per scene and precision, PSNR at the last
    point against the learning rate (one line per activation) and PSNR against training time (one line per
    activation and learning rate); medians over the seeds."""
    header = ["scene", "precision", "activation", "lr", "seeds",
              *(f"PSNR at {p:g} s: median [min, max]" for p in points),
              f"stopped by guard / failed / at or below floor / worse by {WORSE_DB:g} dB", "loss jitter",
              "silhouette err", "steps", "mesh IoU at rho 0.5 / 0.2 / 0.1 (runs scored)"]
    notes = [
        "rows: the per-seed reports activation[_bf16]_<scene>_s<seed>.md beside this file, each with its command and "
        "commit; PSNR on the study's 8 protocol views (lego_200) or test images (horns)",
        "at or below floor: test PSNR at the last point no better than the scene's constant-colour floor (its test "
        "views predicted by their mean colour: "
        + (", ".join(f"{scene} {value:.2f} dB" for scene, value in _floors(records)) or "none")
        + "): collapsed, or not yet trained past a flat image",
        "loss jitter: standard deviation of log(L_t / L_(t-1)) over the last interval's steps (median over seeds)",
        "mesh IoU: benchmarks.mesh_iou --run-dir on a run's last checkpoint (mesh_iou_activation_*.md beside this "
        "file; the 25 protocol views), median over the runs scored",
    ]
    md = [markdown_header("Density against porosity, over seeds (issue #15)", facts, notes),
          markdown_table(header, summary_rows(records, points))]
    panels = []
    for scene, precision in dict.fromkeys((r["scene"], r["precision"]) for r in records):
        series: Dict[str, List[Tuple[float, Optional[float]]]] = {}
        for activation in dict.fromkeys(r["activation"] for r in records):
            recs = [r for r in records if (r["scene"], r["precision"], r["activation"]) == (scene, precision,
                                                                                         activation)]
            lrs = sorted({r["lr"] for r in recs})
            series[activation] = [
                (math.log10(lr), _median([r["rows"][points[-1]]["psnr"] for r in recs
                                          if r["lr"] == lr and points[-1] in r["rows"]]))
                for lr in lrs
            ]  # fmt: skip
        panels.append({"title": f"{scene}, {precision}: PSNR at {points[-1]:g} s (median of seeds)",
                       "ylabel": "PSNR (dB)", "xlabel": "log10 learning rate", "series": series})
        panels.append({"title": f"{scene}, {precision}: PSNR against training time (median of seeds)",
                       "ylabel": "PSNR (dB)", "series": _time_series(records, scene, precision, points)})
    png = out_dir / "activation_summary.png"
    if panels:
        plot_panels(png, f"density against porosity\n{facts['machine']}; torch {facts['torch']}", panels,
                    command=facts["command"])
    path = out_dir / "activation_summary.md"
    write_text(path, "".join(md))
    return [path, png] if panels else [path]


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results-dir", type=Path, default=DEFAULT_RESULTS_DIR)
    parser.add_argument("--data-root", type=Path, default=DEFAULT_DATA_ROOT)
    parser.add_argument("--out-dir", type=Path, default=None, help="default: --results-dir")
    args = parser.parse_args(argv)
    from benchmarks.cli import parse_points
    from benchmarks.variants import STUDIES

    records = collect(args.results_dir, args.data_root)
    if not records:
        raise SystemExit(f"No activation study reports (activation[_bf16]_<scene>_s<seed>.csv) in {args.results_dir}.")
    points = parse_points(STUDIES["activation"].points)
    for path in write_summary(records, points, args.out_dir or args.results_dir, provenance.finish(provenance.facts())):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
