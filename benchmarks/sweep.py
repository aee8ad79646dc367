"""Many runs in order, one CSV of all their rows (:func:`run_many`), and baseline rows reused from an earlier CSV.

The CSV is rewritten (atomically) after every new row, with every requested run's rows so far, so an interrupted
study leaves a CSV of what it measured.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from benchmarks.files import CSV_FIELDS, read_csv, write_csv
from benchmarks.methods import NERFACTO_METHODS
from benchmarks.runs import RunSpec, log, read_state, run

Rows = List[Dict[str, Any]]


@dataclass
class Results:
    """What :func:`run_many` returns."""

    rows: Rows
    """One dict per run and evaluated point (the keys of :data:`CSV_FIELDS`), for the requested points only."""
    errors: Dict[str, str] = field(default_factory=dict)
    """Failed runs: run_id -> the exception."""
    unevaluated: Dict[str, List[float]] = field(default_factory=dict)
    """Requested points a run could not be evaluated at (it was already past them): run_id -> points."""


def baseline_rows_from_csv(path: Path) -> Dict[str, Rows]:
    """The nerfacto and nerfacto-tuned rows of a CSV written by :func:`write_csv`, by run id (for :func:`run_many`)."""
    if not Path(path).is_file():
        raise SystemExit(f"--baseline-rows {path}: no such file; pass a CSV the harness wrote (for instance the "
                         "committed benchmarks/results/scoreboard.csv), or leave the flag out to train the baselines.")
    out: Dict[str, Rows] = {}
    for row in read_csv(path):
        if row.get("method") in NERFACTO_METHODS:
            out.setdefault(str(row["run_id"]), []).append(row)
    return out


def run_many(
    specs: Sequence[RunSpec], runs_dir: Path, csv_path: Optional[Path] = None, keep_going: bool = True,
    baseline_rows: Optional[Dict[str, Rows]] = None, command: Optional[str] = None,
) -> Results:  # fmt: skip
    """Run ``specs`` in order; rewrite ``csv_path`` (atomically, headed by ``command`` if given) with every spec's
    rows after each new row.

    With ``keep_going`` a failing run is logged, recorded in ``errors``, and the others still run.

    ``baseline_rows`` (:func:`baseline_rows_from_csv`): rows of nerfacto and nerfacto-tuned runs measured earlier,
    perhaps on another checkout, by run id. A baseline spec with no folder under ``runs_dir`` whose run id has a row
    at every one of its points is reported from them instead of being trained (hours of CPU for stock nerfacto);
    each row keeps the commit it was measured at. The run id covers the scene's path, the method, views, rays per
    batch, seed, device and the tuned settings, and nerfacto's defaults are nerfstudio's (1.1.5, as installed), so
    this package's changes do not change what those rows measured; the harness's evaluation code could, and the
    commit column says which code evaluated each row. poro-nerfacto rows are never reused this way: its defaults are
    this package's and change with it.
    """
    states = _earlier_states(specs, Path(runs_dir))  # so that the CSV is whole from its first write
    reused = _reuse_baselines(specs, Path(runs_dir), states, baseline_rows or {})

    def write() -> None:
        if csv_path is not None:
            write_csv(csv_path, _collect(specs, states), command)

    def on_row(row: Dict[str, Any]) -> None:
        states.setdefault(row["run_id"], {"rows": []})
        if row not in states[row["run_id"]]["rows"]:
            states[row["run_id"]]["rows"].append(row)
        write()

    if reused:  # a crash in the first run must not leave a CSV without the baselines
        write()
    errors: Dict[str, str] = {}
    unevaluated: Dict[str, List[float]] = {}
    for spec in specs:
        if spec.run_id in reused:
            continue
        try:
            states[spec.run_id] = run(spec, runs_dir, on_row=on_row)
            if states[spec.run_id]["skipped_points"]:
                unevaluated[spec.run_id] = states[spec.run_id]["skipped_points"]
        except Exception as exc:  # noqa: BLE001 -- one broken method must not lose a night of the others' runs
            if not keep_going:
                raise
            errors[spec.run_id] = f"{type(exc).__name__}: {exc}"
            log(f"{spec.run_id}: FAILED: {errors[spec.run_id]}")
    write()
    return Results(rows=_collect(specs, states), errors=errors, unevaluated=unevaluated)


def _earlier_states(specs: Sequence[RunSpec], runs_dir: Path) -> Dict[str, Dict[str, Any]]:
    """The states of the runs done earlier, by run id. One of another layout is left to :func:`run`, which refuses
    it and so records the failure."""
    states = {}
    for spec in specs:
        try:
            state = read_state(runs_dir / spec.run_id)
        except RuntimeError:
            continue
        if state is not None:
            states[spec.run_id] = state
    return states


def _reuse_baselines(specs: Sequence[RunSpec], runs_dir: Path, states: Dict[str, Dict[str, Any]],
                     baseline_rows: Dict[str, Rows]) -> set:  # fmt: skip
    """Put the reusable baselines' rows in ``states`` (see :func:`run_many`); return their run ids."""
    reused = set()
    for spec in specs:
        reusable = baseline_rows.get(spec.run_id, [])
        has_folder = (runs_dir / spec.run_id / "state.json").is_file()
        if spec.method not in NERFACTO_METHODS or has_folder or not reusable:
            continue
        by_point = {float(r["point"]): r for r in reusable}
        if all(float(p) in by_point for p in spec.points):
            rows = [by_point[float(p)] for p in spec.points]
            states[spec.run_id] = {"rows": rows, "status": "reused", "skipped_points": []}
            reused.add(spec.run_id)
            log(f"{spec.run_id}: no run folder; {len(rows)} rows reused from --baseline-rows (commits "
                f"{sorted({str(r.get('commit')) for r in rows})}), not trained.")
        else:
            log(f"{spec.run_id}: --baseline-rows has points {sorted(by_point)}, not all of {list(spec.points)}; "
                "training it.")
    return reused


def _collect(specs: Sequence[RunSpec], states: Dict[str, Dict[str, Any]]) -> Rows:
    """Every spec's rows at its requested points, in spec order, with the CSV's columns."""
    rows = []
    for spec in specs:
        wanted = {float(p) for p in spec.points}
        rows += [{k: r.get(k) for k in CSV_FIELDS} for r in states.get(spec.run_id, {}).get("rows", [])
                 if float(r["point"]) in wanted]  # fmt: skip
    return rows
