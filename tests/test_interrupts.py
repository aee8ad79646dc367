"""Tier 4, wiring: SIGINT or SIGTERM during a real ns-train saves the last completed step and exits 128 + signal;
ns-train --load-dir resumes from that checkpoint.

The run trains the bundled scene with nerfstudio's periodic checkpoints out of reach (``--steps-per-save`` 10^6), so
the only checkpoint is the one the interrupt writes. No timing is asserted: the signal is sent once training has
written its first files and a few steps have run, and the test waits for the process however long it takes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from test_end_to_end import flat, run, train_cmd


def interrupted_run(out: Path, sig: signal.Signals) -> tuple[subprocess.CompletedProcess, Path]:
    """Start ns-train, wait until it trains, send ``sig``; returns the finished process and the checkpoint folder."""
    cmd = train_cmd(out, 100_000, "--steps-per-save", str(10**6))
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen(cmd, cwd=out, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    run_dir = out / "mic" / "poro-nerfacto" / "run"
    deadline = time.monotonic() + 300
    while not (run_dir / "dataparser_transforms.json").exists():  # written when Trainer.train starts
        assert proc.poll() is None, f"ns-train exited early:\n{proc.communicate()[1][-4000:]}"
        assert time.monotonic() < deadline, "ns-train did not start training within 300 s"
        time.sleep(0.2)
    time.sleep(3.0)  # a few iterations
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=300)
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr), run_dir / "nerfstudio_models"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_saves_the_last_step_and_resumes(tmp_path: Path, sig: signal.Signals):
    done, ckpt_dir = interrupted_run(tmp_path, sig)
    assert done.returncode == 128 + sig, f"exit {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    ckpts = sorted(ckpt_dir.glob("step-*.ckpt"))
    assert len(ckpts) == 1, ckpts  # the interrupt's checkpoint, and no partial file beside it
    state = torch.load(ckpts[0], map_location="cpu", weights_only=True)
    step = state["step"]
    assert step >= 1 and ckpts[0].name == f"step-{step:09d}.ckpt"
    assert f"Saved step {step}" in flat(done.stdout)
    if sig != signal.SIGINT:
        return  # one resume is enough: the checkpoint is the same kind
    resumed = run(train_cmd(tmp_path, 2, "--timestamp", "resumed", "--load-dir", str(ckpt_dir)), cwd=tmp_path)
    assert "Done loading Nerfstudio checkpoint" in flat(resumed.stdout)
    final = tmp_path / "mic" / "poro-nerfacto" / "resumed" / "nerfstudio_models" / f"step-{step + 2:09d}.ckpt"
    assert final.is_file(), "two more steps after the restored one"
