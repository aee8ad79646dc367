"""Where a benchmark's numbers come from: commit, machine, load, software, date and command (DESIGN.md §6).

Every study calls :func:`facts` once, when it starts, and writes the result in the header of its report
(:func:`benchmarks.reports.markdown_header`); every row the harness evaluates records :func:`current_commit`.

.. code-block:: text

    commit: 795d1e6 (with uncommitted changes)
    machine: 2 cores (2 torch threads), Intel(R) Xeon(R) Processor
    load: 1-min load average 0.41 at start, 1.97 at end
    torch: 2.14.1+cu130 / nerfstudio: 1.1.5 / python: 3.11.7 / dtype: float32
    date: 2026-12-16 09:05 UTC
    command: python -m benchmarks.scoreboard --quick

Where it breaks: the commit is read from git (``unknown`` outside a checkout); the load is the kernel's 1-minute
average, so a load that started seconds before the run shows only in the end value.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Dict, List, Optional

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def current_commit() -> str:
    """The repo's short commit, plus " (with uncommitted changes)" when a file outside ``benchmarks/results/``
    differs from it or is new and not git-ignored (a new module runs too)."""
    commit = _git("rev-parse", "--short", "HEAD").strip() or "unknown"
    changed = [line[3:] for line in _git("status", "--porcelain").splitlines() if line.strip()]
    if any(not path.strip('"').startswith("benchmarks/results/") for path in changed):
        commit += " (with uncommitted changes)"
    return commit


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), else :func:`platform.processor`, else ``unknown``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_version(name: str) -> str:
    """The installed distribution's version, or ``not installed``."""
    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def command_line(argv: Optional[List[str]] = None) -> str:
    """The command that runs this process, as a shell line: ``python -m benchmarks.scoreboard --quick``.

    A module run with ``python -m`` has the module file's full path in ``sys.argv[0]``; the line names the module
    instead (``__main__.__spec__``), so that it can be pasted in the repo root.
    """
    argv = list(sys.argv if argv is None else argv)
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    python = Path(sys.executable).name
    if spec is not None and spec.name not in ("", "__main__"):
        words = [python, "-m", spec.name.removesuffix(".__main__"), *argv[1:]]
    else:
        words = [python, *argv]
    return shlex.join(words)


def load_average() -> float:
    """The 1-minute load average (nan where the system has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def facts() -> Dict[str, str]:
    """Commit, machine, load, software, dtype, date and command, for the header of every report.

    Call it when the study starts (after setting torch's thread count), and :func:`finish` when it ends.
    """
    import torch

    return {
        "commit": current_commit(),
        "machine": f"{os.cpu_count()} cores ({torch.get_num_threads()} torch threads), {cpu_model()}",
        "load": f"1-min load average {load_average():.2f} at start",
        "torch": torch.__version__,
        "nerfstudio": package_version("nerfstudio"),
        "python": platform.python_version(),
        "dtype": str(torch.get_default_dtype()).replace("torch.", ""),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": command_line(),
    }


def finish(start: Dict[str, str]) -> Dict[str, str]:
    """``start`` (from :func:`facts`) with the load average at the end added: other jobs on a shared machine show
    in it (``1-min load average 0.41 at start, 1.97 at end``)."""
    return {**start, "load": f"{start['load']}, {load_average():.2f} at end"}
