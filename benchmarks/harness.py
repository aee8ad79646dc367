"""Harness: train nerfstudio methods in-process for fixed training-time budgets and evaluate them; write a CSV.

The study scripts (``scoreboard``, ``ablation_mle``, ``variants``) run the same harness and write reports; this one
writes only the rows (default ``RUNS_DIR/harness.csv``) and prints them. What a run is, how it resumes and where its
clock runs: :mod:`benchmarks.runs`; the methods: :mod:`benchmarks.methods`; the views and metrics:
:mod:`benchmarks.scenes`, :mod:`benchmarks.evaluation`.

Usage (the quick mode trains every method on the bundled 100x100 mic scene for 20 s and 40 s)::

    python -m benchmarks.harness --quick
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from benchmarks import provenance
from benchmarks.cli import add_common_arguments, quiet_warnings, specs_from_args
from benchmarks.methods import METHODS
from benchmarks.reports import print_summary
from benchmarks.sweep import run_many


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_arguments(parser, default_points="60,120,300", methods_help=f"default: all of {METHODS}")
    parser.add_argument("--csv", type=Path, default=None, help="CSV to write (default: RUNS_DIR/harness.csv)")
    args = parser.parse_args(argv)
    quiet_warnings()
    specs = specs_from_args(args, args.methods or METHODS, ["mic_200"], {}, {})
    facts = provenance.facts()
    t0 = time.perf_counter()
    csv_path = args.csv or args.runs_dir / "harness.csv"
    results = run_many(specs, args.runs_dir, csv_path, command=facts["command"])
    return print_summary(results, [csv_path], time.perf_counter() - t0)


if __name__ == "__main__":
    sys.exit(main())
