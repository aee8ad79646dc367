"""nerfstudio's Trainer, made safe for CPU runs: a CPU fallback, safe checkpoints, interrupts that save, a NaN guard.

- **CPU fallback.** ``--machine.device-type cuda`` (nerfstudio's default) on a machine without CUDA trains on the CPU,
  and says so, instead of failing; mixed precision is turned off there, unless ``--cpu-bfloat16 True`` asks for
  CPU autocast in bfloat16 (no grad scaler: bfloat16 has float32's range).
- **Checkpoints** are atomic, durable and numpy-free (``weights_only``-loadable), and hold the random streams
  (:mod:`poro_nerfstudio.engine.checkpoints` writes and reads them).
- **A resumed run ends where the uninterrupted one would.** ``--max-num-iterations`` (or the automatic length) is the
  run's total: resuming from step ``s`` trains the iterations left, not that many again (nerfstudio's loop).
- **Resume restores the random streams.** Checkpoints also hold the torch, CUDA, Python and numpy random states
  (:func:`poro_nerfstudio.engine.checkpoints.rng_state`), restored after nerfstudio's own loading, so a resumed run draws the same rays, jitter and grid
  cells as an uninterrupted one; what the checkpoint lacks (model entries, optimiser groups, schedulers) is named
  instead of silently left at its initial value.
- **Interrupts save.** SIGINT (Ctrl-C) or SIGTERM (what a scheduler sends before it kills a job) during training
  lets the current iteration finish, writes a checkpoint of it (atomically) and exits with status 128 + the signal
  (130, 143); ``ns-train ... --load-dir <run>/nerfstudio_models`` resumes from it. A second signal exits at once
  (the checkpoints already written are whole). nerfstudio's own launcher only prints a ``KeyboardInterrupt``.
- **Non-finite guard.** A NaN or Inf in the loss or in a gradient stops training before the optimiser step, with an
  error naming the step and the tensor; no checkpoint is written after it, so the last checkpoint holds good state.
  It is hooked into nerfstudio's own ``train_iteration``, not a copy of it, so ``--log-gradients`` works as there.
  With a grad scaler (``--mixed-precision``), which skips such steps by itself, each skipped step is reported with
  the tensor, and ``--max-skipped-steps`` (10) in a row stop training the same way.
- **A time budget.** ``--max-train-minutes`` (18) stops training at that wall-clock time if the run's length has not
  been reached, and the end is estimated after 100 steps (:mod:`poro_nerfstudio.engine.time_budget`).
- **Background and data agree.** ``--pipeline.model.background-color black`` on images composited on white is an
  error at setup, before the first step (:func:`poro_nerfstudio.data.checks.check_background_matches_images`).
"""

from __future__ import annotations

import math
import signal
import threading
from dataclasses import dataclass, field
from typing import Optional, Type

import torch

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.decorators import check_main_thread
from nerfstudio.utils.rich_utils import CONSOLE

from poro_nerfstudio.engine.checkpoints import checkpoint_to_load, report_missing, rng_state, set_rng_state, write_checkpoint
from poro_nerfstudio.data.checks import check_background_matches_images
from poro_nerfstudio.engine.time_budget import TimeBudget


def dataparser_subcommand(dataparser_config) -> str:
    """The ``ns-train`` subcommand that selects this dataparser config (``poro-data`` for poro-nerfacto's default):
    a dataparser's options are typed after it, e.g. ``... poro-data --alpha-color black``."""
    from nerfstudio.configs.dataparser_configs import all_dataparsers

    names = [name for name, config in all_dataparsers.items() if type(config) is type(dataparser_config)]
    return names[0] if names else "poro-data"


class NonFiniteError(RuntimeError):
    """Training produced a NaN or an Inf."""


def first_nonfinite(loss_dict: dict, named_parameters) -> Optional[str]:
    """What is not finite, first among the loss terms, then the gradients: ``"loss term 'rgb_loss' is nan"``,
    ``"gradient of 'field.encoding.table' has 3 non-finite entries"``; None if everything is finite. One host sync
    when everything is finite (the common case: one reduction over all the checks), more only to name the culprit."""
    named = [(name, param.grad._values() if param.grad.is_sparse else param.grad)  # a voxel grid's sparse COO grad
             for name, param in named_parameters if param.grad is not None]
    checks = [torch.isfinite(value).all() for value in loss_dict.values()]
    checks += [torch.isfinite(grad).all() for _, grad in named]
    if not checks or bool(torch.stack(checks).all()):
        return None
    for name, value in loss_dict.items():
        if not torch.isfinite(value).all():
            return f"loss term '{name}' is {value.detach().flatten()[0].item()}"
    for name, grad in named:
        if not torch.isfinite(grad).all():
            return f"gradient of '{name}' has {(~torch.isfinite(grad)).sum().item()} non-finite entries"
    return None


def check_finite(step: int, loss_dict: dict, named_parameters) -> None:
    """Raise :class:`NonFiniteError` naming the step and the first non-finite loss term or gradient."""
    what = first_nonfinite(loss_dict, named_parameters)
    if what is not None:
        raise NonFiniteError(
            f"step {step}: {what}. Training stopped before the optimiser step; the last checkpoint is untouched. "
            "Try a smaller learning rate, or report the config."
        )


@dataclass
class PoroTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig, with a Trainer that falls back to the CPU and checkpoints safely."""

    _target: Type = field(default_factory=lambda: PoroTrainer)
    train_epochs: Optional[float] = 2.0
    """Training length as passes over the training pixels: ``iterations = min(max_num_iterations,
    max(min_num_iterations, ceil(train_epochs * pixels / rays_per_batch)))``, fixed once the data is loaded.
    None: exactly ``max_num_iterations``. See :func:`auto_iterations`."""
    min_num_iterations: int = 1000
    """Floor of the automatic length (the bundled 100x100 scene passes 30 dB by then)."""
    max_train_minutes: Optional[float] = 18.0
    """Stop training after this many minutes of the training loop (None: no limit), whichever of it and the run's
    length comes first; the estimate of the end is printed after 100 steps (engine/time_budget.py). 18: a full-size
    capture's default run, setup included, ends within 20 minutes on 2 CPU cores (docs/defaults.md)."""
    max_skipped_steps: int = 10
    """With a grad scaler (``--mixed-precision``, ``--use-grad-scaler``): stop after this many optimiser steps in a
    row that the scaler skipped for a non-finite loss or gradient. Each skip halves the scale (65536 -> 64 after 10),
    which cures float16 gradient overflow within a few steps; a NaN, or an inf in the forward pass, it never cures."""

    cpu_bfloat16: bool = False
    """On the CPU: run the forward pass and the loss under ``torch.autocast("cpu", dtype=torch.bfloat16)`` (what
    ``--mixed-precision`` does on CUDA, in float16 there). Autocast casts the MLPs' matmuls to bfloat16; the encoder's
    gathers, the renderer and the losses compute in float32 on bfloat16 inputs (docs/half_precision.md). No grad
    scaler: bfloat16 has float32's exponent range. Ignored on CUDA, where ``--mixed-precision`` decides."""

    def __post_init__(self) -> None:
        value = self.max_skipped_steps
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(
                f"--max-skipped-steps must be an int >= 1 (consecutive steps the grad scaler may skip), got "
                f"{self.max_skipped_steps!r}; the default is 10."
            )


def auto_iterations(pixels: int, rays_per_batch: int, epochs: Optional[float], min_iterations: int,
                    max_iterations: int) -> int:
    """Training iterations for a data set of ``pixels`` training pixels (see ``PoroTrainerConfig.train_epochs``).

    Example: the bundled scene (50 views of 100x100 = 500,000 pixels) at 2048 rays and 2 epochs needs 489
    iterations, raised to the floor of 1000; horns (54 views of 504x378 = 10.3 M pixels) needs 10,048, capped
    by ``max_num_iterations`` (poro-nerfacto's default 6000). A ``max_num_iterations`` below the floor wins.
    """
    if epochs is None:
        return max_iterations
    wanted = math.ceil(epochs * pixels / max(1, rays_per_batch))
    return min(max_iterations, max(min_iterations, wanted))


class PoroTrainer(Trainer):
    """See the module docstring."""

    def setup_optimizers(self):
        # Called by Trainer.setup right after the pipeline (and so the data) is built, before the writer and the
        # training loop read max_num_iterations: the one place to fix the length from the data.
        cfg = self.config
        if isinstance(cfg, PoroTrainerConfig) and cfg.train_epochs is not None:
            dataset = self.pipeline.datamanager.train_dataset
            pixels = int((dataset.cameras.width * dataset.cameras.height).sum())
            rays = self.pipeline.datamanager.config.train_num_rays_per_batch
            chosen = auto_iterations(pixels, rays, cfg.train_epochs, cfg.min_num_iterations, cfg.max_num_iterations)
            passes = chosen * rays / max(1, pixels)
            CONSOLE.print(
                f"Training for {chosen} iterations ({passes:.2g} passes over {pixels:,} training pixels at {rays} rays "
                f"per batch; --train-epochs {cfg.train_epochs:g} within [{cfg.min_num_iterations}, "
                f"{cfg.max_num_iterations}], --min-num-iterations, --max-num-iterations), or "
                + (f"{cfg.max_train_minutes:g} minutes (--max-train-minutes), whichever comes first."
                   if cfg.max_train_minutes is not None else "without a time limit.")
            )
            cfg.max_num_iterations = chosen
        optimizers = super().setup_optimizers()
        self._guard_optimizer_step(optimizers)
        return optimizers

    def __init__(self, config: TrainerConfig, local_rank: int = 0, world_size: int = 1) -> None:
        if config.machine.device_type == "cuda" and not torch.cuda.is_available():
            CONSOLE.print("[yellow]No CUDA device here: training on the CPU, without mixed precision.")
            config.machine.device_type = "cpu"
        if config.machine.device_type == "cpu":
            config.mixed_precision = False
        super().__init__(config, local_rank=local_rank, world_size=world_size)
        if self.device == "cpu" and getattr(config, "cpu_bfloat16", False):
            self.mixed_precision = True  # nerfstudio's train_iteration: torch.autocast("cpu"), bfloat16 by default
            CONSOLE.print("Training on the CPU under bfloat16 autocast (--cpu-bfloat16).")
        self._nonfinite = False
        self._interrupted: Optional[int] = None  # the signal received during training, if any
        self._scale_before: Optional[float] = None  # the grad scaler's scale at this step's optimiser step
        self._nonfinite_at_step: Optional[str] = None  # what was not finite then (first_nonfinite)
        self._skipped_in_a_row = 0
        self._nothing_to_train = False  # resumed from a checkpoint at or past the run's length

    def setup(self, test_mode="val") -> None:
        super().setup(test_mode=test_mode)
        model = self.pipeline.model
        settings = getattr(model, "settings", None)  # poro-nerfacto's (and poro-plenoxels') per-scene choices
        if settings is not None:
            CONSOLE.print(settings.describe(model.field_description(), self.config.max_num_iterations))
        check_background_matches_images(str(model.background_color), self.pipeline.datamanager.train_dataset,
                                        dataparser=dataparser_subcommand(self.config.pipeline.datamanager.dataparser))
        self.callbacks.append(
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self._save_and_exit_if_interrupted)
        )
        self._budget = TimeBudget(getattr(self.config, "max_train_minutes", None),
                                  self._start_step + self.config.max_num_iterations)  # nerfstudio's loop's end
        self.callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self._spend_budget))

    def _spend_budget(self, step: int) -> None:
        stop, message = self._budget.step_done(step)
        if message is not None:
            CONSOLE.print(message)
        if stop:
            self.stop_training = True  # nerfstudio's loop stops before the next step and saves its final checkpoint

    def train(self) -> None:
        """nerfstudio's training loop, with SIGINT and SIGTERM turned into a checkpoint and a clean exit."""
        if self._nothing_to_train:
            return
        if threading.current_thread() is not threading.main_thread():  # signal handlers are the main thread's
            return super().train()
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            super().train()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _on_signal(self, signum: int, frame) -> None:
        if self._interrupted is not None:
            CONSOLE.print(f"[red]{signal.Signals(signum).name} again: exiting now, without saving this step.")
            raise SystemExit(128 + signum)
        self._interrupted = signum
        CONSOLE.print(
            f"[yellow]{signal.Signals(signum).name}: saving a checkpoint after this iteration, then exiting "
            "(send it again to exit at once)."
        )

    def _save_and_exit_if_interrupted(self, step: int) -> None:
        if self._interrupted is None:
            return
        self.save_checkpoint(step)
        CONSOLE.print(
            f"Saved step {step} to {self.checkpoint_dir}. Resume with the same command and "
            f"--load-dir {self.checkpoint_dir}"
        )
        raise SystemExit(128 + self._interrupted)

    def train_iteration(self, step: int):
        """nerfstudio's iteration; with a grad scaler, a skipped optimiser step is reported and counted after it."""
        self._scale_before = None
        out = super().train_iteration(step)
        if self._scale_before is not None:
            self._count_skipped_step(step, self.grad_scaler.get_scale())
        return out

    def _count_skipped_step(self, step: int, scale_after: float) -> None:
        """A scale that went down means the scaler skipped the step (nerfstudio's own test before its scheduler
        step): warn, and raise :class:`NonFiniteError` after ``max_skipped_steps`` in a row."""
        if not scale_after < self._scale_before:
            self._skipped_in_a_row = 0
            return
        self._skipped_in_a_row += 1
        what = self._nonfinite_at_step or "a non-finite gradient outside the model's parameters"
        limit = getattr(self.config, "max_skipped_steps", 10)
        CONSOLE.print(
            f"[yellow]step {step}: the grad scaler skipped the optimiser step ({what}); scale {self._scale_before:g} -> "
            f"{scale_after:g}, {self._skipped_in_a_row} skipped in a row (training stops at {limit})."
        )
        if self._skipped_in_a_row >= limit:
            self._nonfinite = True
            raise NonFiniteError(
                f"step {step}: the grad scaler skipped {self._skipped_in_a_row} optimiser steps in a row "
                f"(steps {step - self._skipped_in_a_row + 1}-{step}, --max-skipped-steps {limit}); at step {step} the "
                f"{what}. The parameters are those of the last step taken, and no checkpoint is written from here. "
                "Try a smaller learning rate, training without --mixed-precision, or report the config."
            )

    @check_main_thread
    def save_checkpoint(self, step: int) -> None:
        """Write the checkpoint of ``step`` (:func:`~poro_nerfstudio.engine.checkpoints.write_checkpoint`), on rank 0
        only: under DDP every rank shares the output folder (nerfstudio's ``check_main_thread``, as its own)."""
        if self._nonfinite:
            CONSOLE.print(f"[red]Not writing a checkpoint at step {step}: the state is not finite.")
            return
        model = self.pipeline.module if hasattr(self.pipeline, "module") else self.pipeline
        state = {
            "step": int(step),
            "pipeline": model.state_dict(),
            "optimizers": {k: v.state_dict() for (k, v) in self.optimizers.optimizers.items()},
            "schedulers": {k: v.state_dict() for (k, v) in self.optimizers.schedulers.items()},
            "scalers": self.grad_scaler.state_dict(),
            "rng": rng_state(),
        }
        write_checkpoint(state, self.checkpoint_dir, step, self.config.save_only_latest_checkpoint)

    def _load_checkpoint(self) -> None:
        """nerfstudio's resume (model, optimisers, schedulers, grad scaler, step), then the random streams, and a
        warning for anything the checkpoint lacks (:func:`poro_nerfstudio.engine.checkpoints.report_missing`)."""
        super()._load_checkpoint()
        cfg = self.config
        path = checkpoint_to_load(cfg.load_dir, cfg.load_step, cfg.load_checkpoint)
        if path is None:
            return
        self._train_to_the_same_last_step()
        state = torch.load(path, map_location="cpu", weights_only=True)
        pipeline = self.pipeline.module if hasattr(self.pipeline, "module") else self.pipeline
        schedulers = self.optimizers.schedulers if cfg.load_scheduler else None
        report_missing(path, state, pipeline.state_dict(), self.optimizers.optimizers, schedulers)
        if self.world_size > 1:
            pass  # each rank keeps its own stream (nerfstudio seeds --machine.seed + rank); the file holds rank 0's
        elif "rng" in state:
            set_rng_state(state["rng"])
        else:
            CONSOLE.print(f"[yellow]{path} has no random state (written by an older version): the resumed run draws "
                          "other rays than an uninterrupted one would.")  # fmt: skip

    def _train_to_the_same_last_step(self) -> None:
        """Make ``max_num_iterations`` (here the run's total length) the iterations left after the restored step.

        nerfstudio's loop runs ``max_num_iterations`` iterations from the restored step on, so the same command with
        ``--load-dir`` would train a whole run's length again (1000 more steps after step 635 of the bundled run),
        and end elsewhere than the uninterrupted run. Here a resumed run ends at the step the uninterrupted one ends
        at: ``--max-num-iterations`` (or the automatic length, ``--train-epochs``) is the total; raise it to train
        longer. A checkpoint at or past the total leaves nothing to train, and :meth:`train` returns at once.
        """
        total = self.config.max_num_iterations
        left = total - self._start_step
        self.config.max_num_iterations = max(0, left)
        if left > 0:
            CONSOLE.print(f"Resuming at step {self._start_step} of {total}: {left} iterations left "
                          "(--max-num-iterations / --train-epochs set the total; raise them to train longer).")
        else:
            self._nothing_to_train = True
            CONSOLE.print(f"[yellow]The checkpoint is of step {self._start_step - 1}, at or past the run's length "
                          f"({total} iterations): nothing to train. Raise --max-num-iterations (or --train-epochs, "
                          "--min-num-iterations) to train longer.")

    def _guard_optimizer_step(self, optimizers) -> None:
        """Run :func:`check_finite` inside nerfstudio's own ``train_iteration``, between its backward pass and its
        optimiser step: the pipeline's loss dict is recorded as it is computed, and the step is wrapped."""
        pipeline = self.pipeline
        compute_losses = pipeline.get_train_loss_dict
        step_some = optimizers.optimizer_scaler_step_some
        seen: dict = {}

        def recorded_losses(step: int):
            out = compute_losses(step=step)
            seen["step"], seen["losses"] = step, out[1]
            return out

        def checked_step(grad_scaler, param_groups):
            if "losses" in seen and grad_scaler.is_enabled():
                # The scaler skips a non-finite step itself; record what it will skip for (gradients are still
                # scaled here, which leaves their finiteness alone) and let train_iteration count it.
                self._scale_before = grad_scaler.get_scale()
                self._nonfinite_at_step = first_nonfinite(seen["losses"], pipeline.model.named_parameters())
            elif "losses" in seen:
                try:
                    check_finite(seen["step"], seen["losses"], pipeline.model.named_parameters())
                except NonFiniteError:
                    self._nonfinite = True
                    raise
            return step_some(grad_scaler, param_groups)

        pipeline.get_train_loss_dict = recorded_losses
        optimizers.optimizer_scaler_step_some = checked_step
