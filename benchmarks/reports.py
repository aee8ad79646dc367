"""Markdown reports of the harness studies: the header of facts, tables, the protocol's notes, rows by run.

A report opens with :func:`markdown_header` (the facts of :func:`benchmarks.provenance.facts`, the command among them),
:func:`protocol_notes` and :func:`rows_note`, then :func:`problems_markdown`, then the study's own tables.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

from benchmarks.evaluation import parse_per_view
from benchmarks.methods import DATAMANAGER_NOTE, LPIPS_NOTE, NERFACTO_METHODS, NERFACTO_TUNED
from benchmarks.runs import RunSpec
from benchmarks.scenes import PROTOCOL_VIEWS, is_real_capture
from benchmarks.sweep import Results

Row = Dict[str, Any]


def markdown_header(title: str, facts: Dict[str, str], extra: Iterable[str] = ()) -> str:
    """``# title``, then one ``- key: value`` line per fact (the command in backticks) and per ``extra`` line."""
    lines = [f"# {title}", ""]
    lines += [f"- {k}: `{v}`" if k == "command" else f"- {k}: {v}" for k, v in facts.items()]
    lines += [f"- {e}" for e in extra]
    return "\n".join(lines) + "\n"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    out = ["", "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]  # "": a blank line
    for r in rows:
        out.append("| " + " | ".join("" if v is None else str(v) for v in r) + " |")
    return "\n".join(out) + "\n"


def fmt(v: Any, digits: int = 2) -> str:
    """A table cell: ``-`` for None or nan, floats with ``digits`` decimals."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def group_rows(rows: Iterable[Row]) -> Dict[Tuple[str, str], List[Row]]:
    """Rows by (scene, method), each list in training-time order."""
    out: Dict[Tuple[str, str], List[Row]] = {}
    for r in rows:
        out.setdefault((r["scene"], r["method"]), []).append(r)
    return {k: sorted(v, key=lambda r: float(r["train_time_s"])) for k, v in out.items()}


def psnr_on_views(row: Row, views: Optional[Sequence[str]] = None) -> Optional[float]:
    """The row's mean PSNR over ``views`` (view names), from its per-view PSNRs; None if it lacks one of them."""
    if views is None:
        return row["psnr"]
    per_view = parse_per_view(row.get("per_view_psnr"))
    if not all(v in per_view for v in views):
        return None
    return float(statistics.fmean(per_view[v] for v in views))


def eval_view_names(row: Row) -> List[str]:
    return str(row["eval_views"]).split(";") if row.get("eval_views") else []


def protocol_notes(specs: Sequence[RunSpec]) -> List[str]:
    """The lines every report states: the protocol, the views and points of each method, and what was changed."""
    real = [spec for spec in specs if is_real_capture(spec.scene)]
    notes = []
    if len(real) < len(specs):
        notes.append(
            "protocol (Blender scenes): white background, every 8th test view (25 views, r_0, r_8, ..., r_192), the "
            "same views for every method; a method evaluated on fewer views uses an evenly spaced subset of them"
        )
    if real:
        notes.append(
            "protocol (real captures): the json's test images, nerfstudio-data's own scale and orientation, no "
            "background colour; a method evaluated on fewer views uses an evenly spaced subset of them"
        )
    notes.append("timing: training only (one iteration: pipeline.train, callbacks, train_iteration), single process; "
                 "evaluation, checkpoints and setup are off the clock")  # fmt: skip
    seen = set()
    for spec in specs:
        if spec.method in seen:
            continue
        seen.add(spec.method)
        rays = spec.rays_per_batch or "the method's own"
        notes.append(f"{spec.method}: points {', '.join(f'{p:g}' for p in spec.points)} {spec.unit}, "
                     f"{spec.eval_views} of {'the test' if is_real_capture(spec.scene) else PROTOCOL_VIEWS} views, "
                     f"rays per batch {rays}, device {spec.device}")
    if any(m in seen for m in NERFACTO_METHODS):
        notes += [LPIPS_NOTE, DATAMANAGER_NOTE + "; pipeline.model.implementation = torch; mixed_precision off"]
    if "nerfacto-tuned" in seen:
        tuned = ", ".join(f"{k.removeprefix('pipeline.')}={v}" for k, v in NERFACTO_TUNED.items())
        notes.append(f"nerfacto-tuned = nerfacto + {tuned}")
    return notes


def rows_note(rows: Sequence[Row]) -> List[str]:
    """The commits the rows were evaluated at (a resumed or skipped run keeps its earlier rows): a report's header
    line, since the header's own commit is the one that wrote the report."""
    commits = sorted({str(r["commit"]) for r in rows if r.get("commit")})
    return [f"rows evaluated at commit(s): {'; '.join(commits)} (each CSV row names its own)"] if commits else []


def problems_markdown(results: Results) -> str:
    """The failed runs and the points not evaluated, as Markdown (empty when there are none)."""
    text = ""
    if results.errors:
        text += "\n**Failed runs:**\n\n" + "".join(f"- {k}: {v}\n" for k, v in results.errors.items())
    if results.unevaluated:
        text += ("\n**Points not evaluated** (one training iteration went past them, or the run was already past "
                 "them):\n\n" + "".join(f"- {k}: {', '.join(f'{p:g}' for p in v)}\n"
                                         for k, v in results.unevaluated.items()))  # fmt: skip
    return text


def results_table(rows: Sequence[Row]) -> str:
    """Every row, quality and speed columns, as Markdown."""
    header = ["scene", "method", "point", "step", "train s", "PSNR", "SSIM", "views", "sil. err", "floaters",
              "entropy", "rays/s", "render s/view", "samples/ray"]  # fmt: skip
    body = [
        [r["scene"], r["method"], fmt(r["point"], 0), int(r["step"]), fmt(r["train_time_s"], 1), fmt(r["psnr"]),
         fmt(r["ssim"], 3), int(r["n_eval_views"]), fmt(r["silhouette_error"], 3), fmt(r["floater_mass"], 3),
         fmt(r["weight_entropy"], 2), fmt(r["train_rays_per_s"], 0), fmt(r["render_s_per_view"], 2),
         fmt(r["samples_per_ray"], 1)]
        for r in rows
    ]  # fmt: skip
    return markdown_table(header, body)


def print_summary(results: Results, written: Sequence[Path], seconds: float) -> int:
    """Print the results table, the files written and the failures; return the exit status (1 if any failed)."""
    print(results_table(results.rows))
    print("\n".join(f"wrote {p}" for p in written))
    print(f"wall time {seconds:.0f} s (training, evaluation, setup and reports)")
    for run_id, points in results.unevaluated.items():
        print(f"not evaluated {run_id}: points {', '.join(f'{p:g}' for p in points)}")
    for run_id, err in results.errors.items():
        print(f"FAILED {run_id}: {err}")
    return 1 if results.errors else 0
