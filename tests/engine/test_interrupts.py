"""Tier 4, wiring: SIGINT or SIGTERM during a real ns-train saves the last completed step and exits 128 + signal;
ns-train --load-dir resumes from that checkpoint; SIGKILL during a checkpoint's write leaves the previous checkpoint
loadable and the resume works beside the partial file.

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
from tests.test_end_to_end import flat, run, train_cmd

pytestmark = pytest.mark.slow  # every test here trains or starts processes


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
    # --max-num-iterations is the run's total: two iterations left after the restored step.
    resumed = run(train_cmd(tmp_path, step + 3, "--timestamp", "resumed", "--load-dir", str(ckpt_dir)), cwd=tmp_path)
    assert "Done loading Nerfstudio checkpoint" in flat(resumed.stdout)
    final = tmp_path / "mic" / "poro-nerfacto" / "resumed" / "nerfstudio_models" / f"step-{step + 2:09d}.ckpt"
    assert final.is_file(), "two more steps after the restored one"


def test_sigkill_during_a_save_keeps_the_last_whole_checkpoint_and_resumes(tmp_path: Path):
    """SIGKILL a real ns-train the moment a checkpoint's temporary file exists (every step is a save step, so the
    poll finds one within a few steps): the checkpoint folder holds only whole files, the newest of them loads, a
    trainer built with --load-dir restores exactly its tensors (model, grid, optimisers, schedulers, scaler, step,
    random state), and the same ns-train command with --load-dir resumes from it beside the partial file.

    Without the temporary file (``torch.save`` straight onto ``step-N.ckpt``, as nerfstudio does) the kill leaves a
    truncated ``step-N.ckpt`` in the folder, which --load-dir picks as the latest and fails to read."""
    import yaml
    from tests.engine.test_trainer import assert_same_state

    cmd = train_cmd(tmp_path, 100_000, "--steps-per-save", "1", "--save-only-latest-checkpoint", "False")
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    run_dir = tmp_path / "mic" / "poro-nerfacto" / "run"
    ckpt_dir = run_dir / "nerfstudio_models"
    log = tmp_path / "killed.log"  # a file, not a pipe: nobody reads the output while the test polls
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 300
        while True:
            while not list(run_dir.glob(".step-*.ckpt.partial")) or not list(ckpt_dir.glob("step-*.ckpt")):
                assert proc.poll() is None, f"ns-train exited early:\n{log.read_text()[-4000:]}"
                assert time.monotonic() < deadline, "ns-train wrote no checkpoint within 300 s"
                time.sleep(0.0005)
            # Freeze it and look again: the save the poll saw may have finished in between (a loaded machine
            # deschedules this process between the glob and the kill). Frozen, a partial file means mid-save.
            proc.send_signal(signal.SIGSTOP)
            if list(run_dir.glob(".step-*.ckpt.partial")):
                break
            proc.send_signal(signal.SIGCONT)
        proc.kill()  # SIGKILL (also ends a stopped process): no handler runs
    finally:
        proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    (partial,) = run_dir.glob(".step-*.ckpt.partial")  # killed while writing it: left behind, outside the folder
    killed_step = int(partial.name[len(".step-") : -len(".ckpt.partial")])
    ckpts = sorted(ckpt_dir.glob("step-*.ckpt"))
    assert ckpts[-1].name == f"step-{killed_step - 1:09d}.ckpt", (ckpts, partial)
    state = torch.load(ckpts[-1], map_location="cpu", weights_only=True)  # the newest whole checkpoint loads
    assert state["step"] == killed_step - 1
    for older in ckpts[:-1]:
        torch.load(older, map_location="cpu", weights_only=True)

    # The run's own config, as ns-train wrote it, with --load-dir: what a resumed run restores before its first step.
    config = yaml.load((run_dir / "config.yml").read_text(), Loader=yaml.Loader)
    config.load_dir, config.timestamp = ckpt_dir, "restored"
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    assert trainer._start_step == killed_step
    assert_same_state(dict(trainer.pipeline.state_dict()), state["pipeline"], "pipeline")
    assert_same_state({k: o.state_dict() for k, o in trainer.optimizers.optimizers.items()}, state["optimizers"], "optimizers")
    assert_same_state({k: s.state_dict() for k, s in trainer.optimizers.schedulers.items()}, state["schedulers"], "schedulers")
    assert_same_state(trainer.grad_scaler.state_dict(), state["scalers"], "scalers")
    assert torch.equal(torch.get_rng_state(), state["rng"]["torch"])

    # "Resume with the same command and --load-dir": the same run folder, where the partial file lies.
    resumed = run(train_cmd(tmp_path, killed_step + 2, "--steps-per-save", "1", "--load-dir", str(ckpt_dir)),
                  cwd=tmp_path)  # the total length: two iterations left
    out = flat(resumed.stdout)
    assert "Done loading Nerfstudio checkpoint from" in out and ckpts[-1].name in out.replace(" ", "")  # rich wraps
    assert f"Resuming at step {killed_step} of {killed_step + 2}: 2 iterations left" in out
    assert (ckpt_dir / f"step-{killed_step + 1:09d}.ckpt").is_file(), "two more steps after the restored one"
    assert not list(run_dir.glob(".step-*.ckpt.partial")), "the resumed run replaced the partial file"
