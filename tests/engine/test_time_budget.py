"""The wall-clock budget (engine.time_budget) on a fake clock, and in the trainer: it stops the loop and saves."""

from __future__ import annotations

import pytest

from poro_nerfstudio.engine.time_budget import ESTIMATE_AFTER, TimeBudget


class Clock:
    def __init__(self, per_step: float):
        self.t, self.per_step = 0.0, per_step

    def __call__(self) -> float:
        self.t += self.per_step
        return self.t


def run(budget: TimeBudget, first: int, last: int):
    messages = []
    for step in range(first, last):
        stop, message = budget.step_done(step)
        if message:
            messages.append(message)
        if stop:
            return step, messages
    return None, messages


def test_a_run_that_fits_is_estimated_and_not_stopped():
    stopped, messages = run(TimeBudget(10.0, 1000, Clock(0.1)), 0, 1000)  # 100 s of a 600 s budget
    assert stopped is None
    assert len(messages) == 1 and "0.100 s per step" in messages[0] and "last iteration (1000)" in messages[0]
    assert "1.5 minutes" in messages[0]  # 899 steps left at 0.1 s


def test_a_run_too_long_for_the_budget_stops_when_it_is_spent():
    stopped, messages = run(TimeBudget(1.0, 6000, Clock(0.5)), 0, 6000)  # 120 steps fit in 60 s
    assert stopped == 120  # the step at which 60 s have passed since the first step's end
    assert "near step 120 of 6000" in messages[0]
    assert "Stopping after step 120" in messages[1] and "5879 iterations short" in messages[1]


def test_no_budget_only_estimates_and_a_resumed_run_counts_its_own_loop():
    assert run(TimeBudget(None, 500, Clock(10.0)), 0, 500)[0] is None
    stopped, _ = run(TimeBudget(1.0, 6000, Clock(0.5)), 3000, 6000)
    assert stopped == 3120


@pytest.mark.slow
def test_ns_train_stops_at_the_budget_and_saves(tmp_path):
    """ns-train's own loop on the bundled scene with a budget of 0.05 minutes (3 s): it stops well before its 1000
    iterations, says so, and writes the final checkpoint of the step it reached."""
    import subprocess
    import sys
    from pathlib import Path

    ns_train = Path(sys.executable).parent / "ns-train"
    result = subprocess.run([str(ns_train), "poro-nerfacto", "--output-dir", str(tmp_path), "--experiment-name", "b",
                             "--timestamp", "t", "--vis", "tensorboard", "--max-train-minutes", "0.05"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    out = " ".join(result.stdout.split())
    assert "Stopping after step" in out and "--max-train-minutes" in out
    checkpoints = list((tmp_path / "b" / "poro-nerfacto" / "t" / "nerfstudio_models").glob("step-*.ckpt"))
    assert len(checkpoints) == 1 and int(checkpoints[0].stem.split("-")[1]) < 1000
