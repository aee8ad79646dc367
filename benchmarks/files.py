"""Result files: atomic writes, and the CSV of evaluated rows that every harness study writes and reads back.

A CSV written by :func:`write_csv` may start with a comment line naming the command that made it
(``# command: python -m benchmarks.scoreboard --quick``); :func:`read_csv` passes over such leading lines, as
``pandas.read_csv(path, comment="#")`` does.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import os
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

CSV_FIELDS = (
    "run_id", "scene", "resolution", "method", "point", "unit", "step", "train_time_s", "psnr", "ssim",
    "n_eval_views", "eval_views", "per_view_psnr", "render_s_per_view", "train_rays_per_s", "rays_per_batch",
    "samples_per_ray", "marched_samples_per_ray", "proposal_samples_per_ray", "silhouette_error", "floater_mass",
    "weight_entropy", "train_loss", "train_psnr", "device", "resumes", "commit", "notes", "useful_samples_per_ray",
    "train_loss_jitter", "fit_psnr", "n_fit_views",
)  # fmt: skip
"""The columns of a row: one run evaluated at one point (written by :func:`benchmarks.runs.run`)."""

TEXT_FIELDS = frozenset({"run_id", "scene", "resolution", "method", "unit", "eval_views", "per_view_psnr", "device",
                         "commit", "notes"})  # fmt: skip
"""CSV columns read back as text even when they look like numbers (a commit such as ``9960937``)."""

COMMAND_PREFIX = "# command: "


def write_atomically(path: Path, write: Callable[[io.BufferedWriter], None]) -> None:
    """Write ``path`` through a temporary file beside it and ``os.replace``: a crash leaves the old file or the new."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    write_atomically(path, lambda f: f.write(json.dumps(obj, indent=1, sort_keys=True).encode()))


def write_text(path: Path, text: str) -> None:
    write_atomically(path, lambda f: f.write(text.encode()))


def write_csv(path: Path, rows: Sequence[Dict[str, Any]], command: Optional[str] = None) -> None:
    """Write ``rows`` with the columns of :data:`CSV_FIELDS`, atomically; first a ``# command: ...`` line if a
    ``command`` is given."""
    buf = io.StringIO()
    if command is not None:
        buf.write(f"{COMMAND_PREFIX}{command}\n")
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _format_value(row.get(k)) for k in CSV_FIELDS})
    write_text(path, buf.getvalue())


def read_csv(path: Path) -> List[Dict[str, Any]]:
    """Read a CSV written by :func:`write_csv`: empty fields come back as None, :data:`TEXT_FIELDS` as text, the
    others as floats (text where they are not numbers). Leading ``#`` lines are passed over."""
    with open(path, newline="") as f:
        lines = itertools.dropwhile(lambda line: line.startswith("#"), f)
        return [{k: (v or None) if k in TEXT_FIELDS else _parse_value(v) for k, v in row.items()}
                for row in csv.DictReader(lines)]  # fmt: skip


def _format_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _parse_value(v: str) -> Any:
    if v == "":
        return None
    try:
        return float(v)
    except ValueError:
        return v
