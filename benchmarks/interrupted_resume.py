"""The main job interrupted by Ctrl-C and resumed reaches the uninterrupted run's test PSNR (issue #13's "done when").

One command, from the repository root (each ``ns-train`` is the README's main job, ~3 minutes of both cores here):

.. code-block:: bash

    python -m benchmarks.interrupted_resume --work-dir benchmarks/runs/interrupted_resume

1. ``full``: the main job's ``ns-train poro-nerfacto`` (bundled scene, defaults, seed 42), uninterrupted.
2. ``interrupted``: the same command; once its periodic checkpoint of step 500 exists it is left to train on for
   ``--delay`` seconds and then sent SIGINT, as a Ctrl-C would; it must exit 130 with a checkpoint of a step that is
   not a save step (not a multiple of ``--steps-per-save`` 500).
3. ``resumed``: the same command with ``--load-dir`` of run 2's checkpoints, to the end.
4. ``ns-eval`` of runs 1 and 3 on the bundled test views; the report holds both PSNRs, their difference (which must
   be within ``--tolerance-db`` 0.1), and the largest difference between the two final checkpoints' model tensors.

The report (``benchmarks/results/interrupted_resume.md``) names the command, the commit and the machine. The script
exits 1 when a check fails, after writing what it measured.
Where it breaks: the step the signal lands on depends on the machine's speed (the report names it); a step that
happens to be a save step fails the run (run it again, or change ``--delay``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

import torch

from benchmarks.provenance import REPO, facts, finish
from benchmarks.reports import markdown_header, markdown_table

BIN = Path(sys.executable).parent
STEPS_PER_SAVE = 500  # poro-nerfacto's default --steps-per-save


def train_cmd(work: Path, timestamp: str, *extra: str) -> List[str]:
    """The README's main-job ``ns-train`` line, in ``work``, under run name ``timestamp``."""
    return [str(BIN / "ns-train"), "poro-nerfacto", "--output-dir", str(work), "--experiment-name", "mic",
            "--timestamp", timestamp, *extra]  # fmt: skip


def run_dir(work: Path, timestamp: str) -> Path:
    return work / "mic" / "poro-nerfacto" / timestamp


def checked(cmd: List[str], log: Path) -> float:
    """Run ``cmd`` with its output in ``log``; its wall seconds, or SystemExit naming the log when it fails."""
    start = time.monotonic()
    with open(log, "w") as f:
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO).returncode
    if code != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {code}; see {log}")
    return time.monotonic() - start


def interrupt(work: Path, delay: float, log: Path) -> Dict[str, object]:
    """Run 2: train, SIGINT ``delay`` seconds after the step-500 checkpoint appears; exit code and saved step."""
    ckpts = run_dir(work, "interrupted") / "nerfstudio_models"
    with open(log, "w") as f:
        proc = subprocess.Popen(train_cmd(work, "interrupted"), stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
        while not (ckpts / f"step-{STEPS_PER_SAVE:09d}.ckpt").exists():
            if proc.poll() is not None:
                raise SystemExit(f"the run to interrupt exited {proc.returncode} before step {STEPS_PER_SAVE}; see {log}")
            time.sleep(0.05)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        code = proc.wait()
    saved = sorted(ckpts.glob("step-*.ckpt"))
    step = torch.load(saved[-1], map_location="cpu", weights_only=True)["step"] if saved else None
    return {"exit": code, "step": step, "files": [p.name for p in saved]}


def psnr(work: Path, timestamp: str, log: Path) -> float:
    """ns-eval of a run on the bundled test views; its mean PSNR."""
    out = work / f"{timestamp}_eval.json"
    checked([str(BIN / "ns-eval"), "--load-config", str(run_dir(work, timestamp) / "config.yml"),
             "--output-path", str(out)], log)  # fmt: skip
    return float(json.loads(out.read_text())["results"]["psnr"])


def final_state(work: Path, timestamp: str) -> Dict[str, torch.Tensor]:
    (path,) = sorted((run_dir(work, timestamp) / "nerfstudio_models").glob("step-*.ckpt"))
    state = torch.load(path, map_location="cpu", weights_only=True)
    return {"step": state["step"], **state["pipeline"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work-dir", type=Path, default=Path("benchmarks/runs/interrupted_resume"))
    parser.add_argument("--delay", type=float, default=15.0, help="seconds of training after the step-500 save")
    parser.add_argument("--tolerance-db", type=float, default=0.1)
    parser.add_argument("--report", type=Path, default=REPO / "benchmarks" / "results" / "interrupted_resume.md")
    args = parser.parse_args()
    start = facts()
    work = args.work_dir.resolve()
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)

    seconds = {"full": checked(train_cmd(work, "full"), work / "full_train.log")}
    t0 = time.monotonic()
    stop = interrupt(work, args.delay, work / "interrupted_train.log")
    seconds["interrupted"] = time.monotonic() - t0
    load_dir = run_dir(work, "interrupted") / "nerfstudio_models"
    seconds["resumed"] = checked(train_cmd(work, "resumed", "--load-dir", str(load_dir)), work / "resumed_train.log")
    psnrs = {name: psnr(work, name, work / f"{name}_eval.log") for name in ("full", "resumed")}

    full, resumed = final_state(work, "full"), final_state(work, "resumed")
    same_keys = set(full) == set(resumed)
    max_diff = max(
        (float((full[k].double() - resumed[k].double()).abs().max()) if full[k].numel() else 0.0)
        for k in full if k != "step" and full[k].is_floating_point()
    ) if same_keys else float("nan")  # fmt: skip
    step = stop["step"]
    checks = {
        "the interrupted run exited 130 (128 + SIGINT)": stop["exit"] == 128 + signal.SIGINT,
        f"its checkpoint is of a step that is not a save step (not a multiple of {STEPS_PER_SAVE})":
            isinstance(step, int) and step % STEPS_PER_SAVE != 0 and step != full["step"],
        "the resumed run ended at the uninterrupted run's last step": resumed["step"] == full["step"],
        f"|PSNR resumed - PSNR full| <= {args.tolerance_db} dB":
            abs(psnrs["resumed"] - psnrs["full"]) <= args.tolerance_db,
    }  # fmt: skip
    report = markdown_header(
        "Interrupted and resumed main job against an uninterrupted one",
        finish(start),
        ["scene: the bundled mic_100 (50 train / 25 test views), poro-nerfacto defaults, --machine.seed 42",
         f"interrupt: SIGINT {args.delay:g} s after the step-{STEPS_PER_SAVE} checkpoint appeared; the run saved "
         f"step {step} ({', '.join(stop['files'])}) and exited {stop['exit']}; resumed with "
         "`--load-dir <interrupted run>/nerfstudio_models`"],
    )  # fmt: skip
    report += markdown_table(
        ["run", "last step", "wall s (train)", "test PSNR (dB)"],
        [["uninterrupted", full["step"], f"{seconds['full']:.0f}", f"{psnrs['full']:.3f}"],
         ["interrupted, then resumed", f"{step} + {resumed['step'] - step}",
          f"{seconds['interrupted']:.0f} + {seconds['resumed']:.0f}", f"{psnrs['resumed']:.3f}"]],
    )  # fmt: skip
    report += (
        f"\nPSNR difference (resumed - uninterrupted): {psnrs['resumed'] - psnrs['full']:+.4f} dB. "
        f"Largest difference between the two final checkpoints' model tensors: {max_diff:.3g}"
        f"{'' if same_keys else ' (the checkpoints hold different keys)'}.\n\n"
    )
    report += "\n".join(f"- [{'x' if ok else ' '}] {what}" for what, ok in checks.items()) + "\n"
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(report)
    print(report)
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
