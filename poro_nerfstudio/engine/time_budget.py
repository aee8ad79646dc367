"""A wall-clock budget for training: on a CPU a user plans by minutes, not iterations.

:class:`TimeBudget` is told each finished step (:meth:`TimeBudget.step_done`). After :data:`ESTIMATE_AFTER` steps
it measures the time per step so far and says how the run will end: at its last iteration, or at the budget, at
about which step. Once the budget is spent it asks the trainer to stop (nerfstudio's loop then saves its final
checkpoint, as at its last iteration). The budget counts this process's training loop only: setup, and the time of
a run resumed from, are not in it.

The learning-rate schedules keep their lengths (poro-nerfacto's decay over 5000 steps), so a run cut early by the
budget has a higher final rate than one that reaches its last iteration. Where it breaks: the early steps (a dense
occupancy grid) are slower than later ones, so the estimate at step 100 is pessimistic.
"""

from __future__ import annotations

import time
from typing import Callable, Optional

ESTIMATE_AFTER = 100
"""Steps timed before the estimate of the run's end is printed."""


class TimeBudget:
    """``minutes`` of training (None: no budget, only the estimate) for a run of ``last_step`` (exclusive) steps."""

    def __init__(self, minutes: Optional[float], last_step: int, clock: Callable[[], float] = time.perf_counter):
        self.seconds = None if minutes is None else 60.0 * minutes
        self.last_step, self.clock = last_step, clock
        self.start: Optional[float] = None
        self.first_step: Optional[int] = None

    def step_done(self, step: int) -> tuple[bool, Optional[str]]:
        """``(stop, message)`` after ``step``: stop once the budget is spent; a message at the estimate and at the stop."""
        now = self.clock()
        if self.start is None:
            self.start, self.first_step = now, step
            return False, None
        elapsed, done = now - self.start, step - self.first_step
        if self.seconds is not None and elapsed >= self.seconds and step + 1 < self.last_step:
            return True, (f"Stopping after step {step}: the training budget of {self.seconds / 60:g} minutes is spent "
                          f"(--max-train-minutes), {self.last_step - step - 1} iterations short of the run's length.")
        if done == ESTIMATE_AFTER:
            per_step = elapsed / done
            left = (self.last_step - step - 1) * per_step
            if self.seconds is None or elapsed + left <= self.seconds:
                return False, (f"At {per_step:.3f} s per step so far, training ends in about {left / 60:.1f} minutes, "
                               f"at its last iteration ({self.last_step}).")
            at = step + int((self.seconds - elapsed) / per_step)
            return False, (f"At {per_step:.3f} s per step so far, the {self.seconds / 60:g}-minute budget "
                           f"(--max-train-minutes) ends training in about {(self.seconds - elapsed) / 60:.1f} minutes, "
                           f"near step {at} of {self.last_step}.")
        return False, None
