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

A path in the command is shown as a committed file can name it (:func:`shown_path`): relative to the repo root inside
the repo, ``../shared/...`` in the shared folder beside it, and elsewhere (a folder that exists only on the machine
that ran it, such as ``/tmp/...``) as a placeholder named by its flag: ``--runs-dir /tmp/x/runs`` is shown as
``--runs-dir RUNS``, ``--run-dir /tmp/x/runs/<run id>`` as ``--run-dir RUNS/<run id>``. A ``paths`` line after the
command then says what each placeholder stands for:

.. code-block:: text

    command: python -m benchmarks.variants warmup --runs-dir RUNS
    paths: folders on the machine that ran the command, not committed: RUNS = the runs folder (--runs-dir; a
        --run-dir is one run in it, named by its run id): the runs were written there

Where it breaks: the commit is read from git (``unknown`` outside a checkout); the load is the kernel's 1-minute
average, so a load that started seconds before the run shows only in the end value. A path is recognised as one only
when it is absolute (a relative path is shown as typed: the scripts run from the repo root).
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
from typing import Dict, List, Optional, Tuple, Union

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


LOCAL_PATHS: Dict[str, Tuple[str, int]] = {
    "--runs-dir": ("RUNS", 0), "--run-dir": ("RUNS", 1), "--work-dir": ("WORK", 0), "--out-dir": ("OUT", 0),
    "--out": ("OUT", 0), "--results-dir": ("RESULTS", 0), "--data-root": ("DATA", 0), "--scenes": ("SCENES", 1),
    "--load-config": ("OUTPUTS", 4),
}  # fmt: skip
"""Flag -> (placeholder, trailing parts kept) for a machine-local path: a run folder keeps its run id
(``RUNS/<run id>``), an ns-train config its ``<experiment>/<method>/<timestamp>/config.yml``."""

OTHER_LOCAL_PATH = ("LOCAL", 1)
"""A machine-local path after any other flag (or none): ``LOCAL/<its name>``."""

PLACEHOLDERS = {
    "RUNS": "the runs folder (--runs-dir; a --run-dir is one run in it, named by its run id): the runs were "
            "written there",
    "WORK": "the scratch folder (--work-dir) the command wrote its runs and logs to",
    "OUT": "the folder (--out-dir, --out) the command wrote its files to; the committed ones were copied from it",
    "RESULTS": "the folder of results files (--results-dir) the command read",
    "DATA": "the folder holding the scenes (--data-root)",
    "SCENES": "the folder holding a scene folder that is not under --data-root (--scenes)",
    "OUTPUTS": "ns-train's --output-dir, holding <experiment>/<method>/<timestamp>/config.yml",
    "LOCAL": "a file or folder (its own name kept)",
}  # fmt: skip
"""What each placeholder stands for, in a report's ``paths`` line."""


def shown_path(path: Union[str, Path], flag: Optional[str] = None, under: Optional[Path] = None) -> str:
    """``path`` as a committed report names it: as typed when relative; relative to the repo root inside the repo;
    ``../shared/...`` in the shared folder beside it; otherwise (machine-local) the placeholder of ``flag``
    (:data:`LOCAL_PATHS`) and, below it, the path under ``under`` (the flag's own folder) or its kept last parts.

    ``shown_path("/tmp/s1/runs/lego__poro__ab12", "--run-dir")`` -> ``RUNS/lego__poro__ab12``;
    ``shown_path("/tmp/r/lego/steps9/config.yml", "--runs-dir", under=Path("/tmp/r"))`` ->
    ``RUNS/lego/steps9/config.yml``.
    """
    p = Path(path)
    if not p.is_absolute():
        return str(path)
    p = Path(os.path.normpath(p))
    for root, shown in ((REPO, ()), (REPO.parent / "shared", ("..", "shared"))):
        if p.is_relative_to(root):
            return "/".join((*shown, *p.relative_to(root).parts)) or "."
    placeholder, keep = LOCAL_PATHS.get(flag or "", OTHER_LOCAL_PATH)
    if under is not None and Path(under).is_absolute() and p.is_relative_to(os.path.normpath(under)):
        tail = p.relative_to(os.path.normpath(under)).parts
    else:
        tail = p.parts[len(p.parts) - keep:] if keep else ()
    return "/".join((placeholder, *tail))


def _shown_argv(argv: List[str]) -> List[str]:
    """``argv`` with every absolute path shown by :func:`shown_path` under the flag it follows (``--flag=PATH`` too)."""
    words, flag = [], None
    for word in argv:
        if word.startswith("-"):
            name, eq, value = word.partition("=")
            flag = name
            words.append(f"{name}={shown_path(value, name)}" if eq and value.startswith("/") else word)
        else:
            words.append(shown_path(word, flag) if word.startswith("/") else word)
    return words


def command_line(argv: Optional[List[str]] = None) -> str:
    """The command that runs this process, as a shell line: ``python -m benchmarks.scoreboard --quick``.

    A module run with ``python -m`` has the module file's full path in ``sys.argv[0]``; the line names the module
    instead (``__main__.__spec__``), so that it can be pasted in the repo root. Absolute paths are shown by
    :func:`shown_path`: a machine-local one as a placeholder (``--runs-dir RUNS``), explained by :func:`paths_note`.
    """
    argv = list(sys.argv if argv is None else argv)
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    python = Path(sys.executable).name
    if spec is not None and spec.name not in ("", "__main__"):
        words = [python, "-m", spec.name.removesuffix(".__main__"), *_shown_argv(argv[1:])]
    else:
        words = [python, *_shown_argv(argv)]
    return shlex.join(words)


def paths_note(command: str) -> Optional[str]:
    """What the placeholders of ``command`` (:func:`command_line`) stand for, or None when it has none:
    ``folders on the machine that ran the command, not committed: RUNS = the runs folder (...)``."""
    used = []
    for word in shlex.split(command):
        head = word.partition("=")[2] if word.startswith("-") else word
        name = head.split("/")[0]
        if name in PLACEHOLDERS and name not in used:
            used.append(name)
    if not used:
        return None
    return "folders on the machine that ran the command, not committed: " + "; ".join(
        f"{name} = {PLACEHOLDERS[name]}" for name in used)


def load_average() -> float:
    """The 1-minute load average (nan where the system has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def facts() -> Dict[str, str]:
    """Commit, machine, load, software, dtype, date and command (and ``paths``, what the command's placeholders
    stand for, when it has any), for the header of every report.

    Call it when the study starts (after setting torch's thread count), and :func:`finish` when it ends.
    """
    import torch

    command = command_line()
    note = paths_note(command)
    return {
        "commit": current_commit(),
        "machine": f"{os.cpu_count()} cores ({torch.get_num_threads()} torch threads), {cpu_model()}",
        "load": f"1-min load average {load_average():.2f} at start",
        "torch": torch.__version__,
        "nerfstudio": package_version("nerfstudio"),
        "python": platform.python_version(),
        "dtype": str(torch.get_default_dtype()).replace("torch.", ""),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": command,
        **({"paths": note} if note else {}),
    }


def finish(start: Dict[str, str]) -> Dict[str, str]:
    """``start`` (from :func:`facts`) with the load average at the end added: other jobs on a shared machine show
    in it (``1-min load average 0.41 at start, 1.97 at end``)."""
    return {**start, "load": f"{start['load']}, {load_average():.2f} at end"}
