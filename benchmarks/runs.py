"""One benchmark run: a method on a scene, trained for fixed training-time budgets, evaluated at points, resumable.

A *run* (:class:`RunSpec`) trains through nerfstudio's own objects (``TrainerConfig.setup`` and ``Trainer.setup``),
one iteration at a time, as ``Trainer.train`` does minus the viewer and the logging, and the clock
(``time.perf_counter``) runs around exactly one iteration (:func:`train_iteration`):

.. code-block:: text

    pipeline.train(); BEFORE_TRAIN_ITERATION callbacks; trainer.train_iteration(step); AFTER_TRAIN_ITERATION callbacks

At each *point* (cumulative training seconds, or iterations with ``unit="steps"``) the clock stops and the run is
evaluated on the protocol's test views (:mod:`benchmarks.scenes`, :mod:`benchmarks.evaluation`); the row also holds
the training rays per second since the previous point.

Host memory: poro-nerfacto's model applies :func:`poro_nerfstudio.engine.host_memory.retain_freed_memory` (glibc keeps freed
memory for reuse: 1.37x over the first 160 training steps on lego_200, ``results/host_memory.md``). The setting is
process-wide and cannot be undone, so in one harness process a nerfacto run after a poro-nerfacto run would have it
and one before would not. :func:`run` applies it at the start of every run, for every method, so that all of them
train under the same malloc whatever their order; nerfacto's run id records it (``host_memory`` in its fingerprint).

Resume and skip: each run has a folder under ``runs_dir`` holding ``state.json`` (:data:`STATE_KEYS`: steps done,
cumulative training seconds, the rows evaluated so far, the model settings) and the checkpoint of its last point,
both written atomically. A run whose requested points are all evaluated is skipped without building a trainer; an
interrupted run resumes from its last point's checkpoint (the training time since that point is lost, not counted);
asking for later points extends a finished run. A point earlier than the run's progress cannot be evaluated any more
and is reported as not evaluated. Settings that change results (method, scene, rays, seed, device, views, unit,
overrides) are hashed into the run folder's name, so a changed setting starts a new run instead of resuming a
different one. The model's defaults are not in the name, but the state records every model setting: a run whose
settings differ from the method's now, because a default changed, stops with the fields named, whether it would be
resumed or only reported. A ``state.json`` of another layout (an older harness's) is refused with the fix (delete
the run folder and rerun); it is not converted. The code is not checked: each row records the commit it was
evaluated at, and a run whose rows come from another commit is reused with a warning.

Where it breaks: the clock measures wall time on a machine other processes may share; run one timing run at a time
(``flock LOCKFILE python -m benchmarks...`` serialises them). A resumed run re-seeds its random state, so it is not bit-identical to an
uninterrupted one. Points are reached at iteration boundaries, so a row's ``train_time_s`` is above its point by
up to one iteration; curves and ratios use ``train_time_s``. The first iteration carries one-off costs (lazy
initialisation; poro-nerfacto's first occupancy-grid update visits every cell) and took 20-60 s on the shared
2-core machine, so a tiny budget can be passed by one iteration: such a point is not evaluated and the reports say so.
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import math
import random
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch

from benchmarks.evaluation import evaluate, sync
from benchmarks.files import CSV_FIELDS, write_atomically, write_json
from benchmarks.methods import (
    DATAMANAGER_NOTE, LPIPS_NOTE, METHODS, NERFACTO_METHODS, NERFACTO_TUNED, build_config, lpips_stubbed,
    model_settings, samples_per_ray_from_config, set_dotted,
)  # fmt: skip
from benchmarks.provenance import current_commit
from benchmarks.scenes import PROTOCOL_VIEWS, protocol_scene, select_views

FIT_VIEWS = 3
"""Training views rendered from their own poses at each point (evenly spaced): the fit check beside test PSNR. A
scene that fits its training views poorly has a capacity or placement problem before any generalisation one."""
STATE_KEYS = frozenset({"run_id", "fingerprint", "model_settings", "steps_done", "train_time_s", "rows",
                        "checkpoint", "resumes", "status", "skipped_points"})  # fmt: skip
"""The keys of a run's ``state.json``; each of its ``rows`` has the keys of :data:`CSV_FIELDS`."""


def log(message: str) -> None:
    """Progress to stderr (the scripts' stdout holds their tables)."""
    print(f"[harness] {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class RunSpec:
    """One method on one scene, evaluated at ``points``."""

    scene: Path
    """A Blender-synthetic scene folder (``transforms_{train,val,test}.json`` and RGBA PNGs), or a real capture."""
    method: str
    """One of :data:`benchmarks.methods.METHODS`."""
    points: Tuple[float, ...]
    """Cumulative training seconds (``unit="s"``) or iterations (``unit="steps"``) at which to evaluate."""
    unit: Literal["s", "steps"] = "s"
    """What ``points`` count."""
    eval_views: int = PROTOCOL_VIEWS
    """How many of the 25 protocol views to evaluate on (evenly spaced, :func:`benchmarks.scenes.select_views`)."""
    rays_per_batch: Optional[int] = None
    """Training (and eval) rays per batch. None: the method's own (4096 for poro-nerfacto and nerfacto)."""
    seed: int = 42
    """nerfstudio's machine seed."""
    device: str = "cpu"
    """torch device to train and render on."""
    overrides: Tuple[Tuple[str, Any], ...] = ()
    """Extra config settings, ``(("pipeline.model.num_levels", 4), ...)`` (dotted paths into the TrainerConfig),
    applied last. Part of the run's identity. The smoke test uses them to shrink the model."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"RunSpec.method must be one of {METHODS}, got {self.method!r}.")
        if self.unit not in ("s", "steps"):
            raise ValueError(f"RunSpec.unit must be 's' or 'steps', got {self.unit!r}.")
        if not self.points or any(not p > 0 for p in self.points) or list(self.points) != sorted(set(self.points)):
            raise ValueError(f"RunSpec.points must be positive and increasing, got {self.points}.")
        if self.unit == "steps" and any(p != int(p) for p in self.points):
            raise ValueError(f"RunSpec.points must be whole iterations with unit='steps', got {self.points}.")

    @property
    def scene_name(self) -> str:
        return Path(self.scene).resolve().name

    def fingerprint(self) -> Dict[str, Any]:
        """The settings that change a run's results (not the points, which only say how far to go)."""
        return {
            "scene": str(Path(self.scene).resolve()),
            "method": self.method,
            "unit": self.unit,
            "eval_views": self.eval_views,
            "rays_per_batch": self.rays_per_batch,
            "seed": self.seed,
            "device": self.device,
            "tuned": NERFACTO_TUNED if self.method == "nerfacto-tuned" else None,
            # the malloc setting of the module doc; a key of nerfacto's only, so poro-nerfacto's run ids stay as they
            # were when the key came in
            **({"host_memory": "retain_freed_memory"} if self.method in NERFACTO_METHODS else {}),
            "overrides": [list(kv) for kv in self.overrides],
        }

    @property
    def run_id(self) -> str:
        digest = hashlib.sha1(json.dumps(self.fingerprint(), sort_keys=True, default=str).encode()).hexdigest()[:8]
        return f"{self.scene_name}__{self.method}__{digest}"


# -- state.json -------------------------------------------------------------------------------------------------------
def read_state(run_dir: Path) -> Optional[Dict[str, Any]]:
    """The run's ``state.json``, or None if it has none; a state of another layout is refused (RuntimeError)."""
    path = Path(run_dir) / "state.json"
    if not path.is_file():
        return None
    try:
        state = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        state, problem = None, f"not JSON: {exc}"
    else:
        problem = _schema_problem(state)
    if problem is not None:
        raise RuntimeError(f"{path} does not have this harness's run-state layout ({problem}): it was written by an "
                           f"older harness. Delete {run_dir} and rerun to retrain it.")  # fmt: skip
    return state


def _schema_problem(state: Any) -> Optional[str]:
    """What makes ``state`` other than :data:`STATE_KEYS` with rows of :data:`CSV_FIELDS`, or None."""
    if not isinstance(state, dict):
        return "not a JSON object"
    missing, unknown = sorted(STATE_KEYS - set(state)), sorted(set(state) - STATE_KEYS)
    if missing or unknown:
        return f"keys missing: {missing or 'none'}; unknown keys: {unknown or 'none'}"
    for row in state["rows"]:
        if not isinstance(row, dict) or set(row) != set(CSV_FIELDS):
            return f"a row's columns are not the CSV columns: {sorted(row) if isinstance(row, dict) else row!r}"
    return None


def new_state(spec: RunSpec, settings: Dict[str, str]) -> Dict[str, Any]:
    """The state of a run that has not trained yet, with the model ``settings`` it starts with."""
    return {"run_id": spec.run_id, "fingerprint": spec.fingerprint(), "model_settings": settings, "steps_done": 0,
            "train_time_s": 0.0, "rows": [], "checkpoint": None, "resumes": 0, "status": "trained",
            "skipped_points": []}  # fmt: skip


def _check_fingerprint(state: Dict[str, Any], spec: RunSpec, run_dir: Path) -> None:
    if state["fingerprint"] != json.loads(json.dumps(spec.fingerprint(), default=str)):
        raise RuntimeError(f"{run_dir / 'state.json'} belongs to other settings; delete {run_dir} or use another "
                           "--runs-dir.")  # fmt: skip


VIEWER_ONLY_SETTINGS = frozenset({"viewer_threads", "viewer_preview_step", "viewer_bake_vertices",
                                  "viewer_preview_fps"})
"""Model settings read only on the viewer's render thread (``PoroNerfactoModel.get_outputs_for_camera`` with a
:func:`poro_nerfstudio.viewer.render_thread.current_viewer_frame`): they change no training step and no frame the harness
evaluates, so a run trained before one of them existed (or with another value) is still the same run."""


def _check_model_settings(state: Dict[str, Any], settings: Dict[str, str], spec: RunSpec, run_dir: Path) -> None:
    then = state["model_settings"]
    changed = sorted(k for k in set(settings) | set(then)
                     if settings.get(k) != then.get(k) and k not in VIEWER_ONLY_SETTINGS)  # fmt: skip
    if changed:
        raise RuntimeError(
            f"{run_dir} was trained with other model settings than {spec.method}'s now (the defaults changed?): "
            + ", ".join(f"{k}: {then.get(k)} then, {settings.get(k)} now" for k in changed)
            + f". Delete {run_dir} to retrain it, or pin the old values with overrides (a new run id)."
        )


# -- checkpoints and one iteration ------------------------------------------------------------------------------------
def _save_checkpoint(trainer: Any, run_dir: Path, steps_done: int) -> str:
    """nerfstudio's checkpoint layout, numpy-free (``weights_only``-loadable), written atomically."""
    from poro_nerfstudio.engine.checkpoints import to_torch_native

    pipeline = trainer.pipeline.module if hasattr(trainer.pipeline, "module") else trainer.pipeline
    state = {
        "step": steps_done - 1,
        "pipeline": pipeline.state_dict(),
        "optimizers": {k: v.state_dict() for k, v in trainer.optimizers.optimizers.items()},
        "schedulers": {k: v.state_dict() for k, v in trainer.optimizers.schedulers.items()},
        "scalers": trainer.grad_scaler.state_dict(),
    }
    name = f"step-{steps_done:09d}.ckpt"
    write_atomically(run_dir / name, lambda f: torch.save(to_torch_native(state), f))
    return name


def _load_checkpoint(trainer: Any, path: Path) -> None:
    """The inverse of :func:`_save_checkpoint`, as nerfstudio's ``Trainer._load_checkpoint`` does it."""
    loaded = torch.load(path, map_location="cpu", weights_only=True)
    trainer.pipeline.load_pipeline(loaded["pipeline"], loaded["step"])
    trainer.optimizers.load_optimizers(loaded["optimizers"])
    trainer.optimizers.load_schedulers(loaded["schedulers"])
    trainer.grad_scaler.load_state_dict(loaded["scalers"])


def train_iteration(trainer: Any, step: int) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """One training iteration as ``Trainer.train`` runs it, minus the viewer and the logging (the module doc's
    clock runs around exactly this): ``pipeline.train()``, the BEFORE_TRAIN_ITERATION callbacks,
    ``trainer.train_iteration(step)``, the AFTER_TRAIN_ITERATION callbacks. Returns the loss and the metrics."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    trainer.pipeline.train()
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    loss, _, metrics_dict = trainer.train_iteration(step)
    for callback in trainer.callbacks:
        callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
    return loss, metrics_dict


# -- a run ------------------------------------------------------------------------------------------------------------
def loss_jitter(losses: Sequence[float]) -> Optional[float]:
    """The spread of a loss curve about its trend: the standard deviation of ``log(L_t / L_(t-1))`` over consecutive
    steps (0.1: a typical step changes the loss by about 10 %). None for fewer than 3 finite, positive losses (a
    non-finite or zero loss has no log; the run's guard stops at the first non-finite one)."""
    logs = [math.log(v) for v in losses if math.isfinite(v) and v > 0]
    if len(logs) < 3:
        return None
    return float(statistics.stdev(b - a for a, b in zip(logs, logs[1:])))


def _progress(state: Dict[str, Any], unit: str) -> float:
    return state["train_time_s"] if unit == "s" else state["steps_done"]


def run_config(method: str, scene: Path, device: str, rays_per_batch: Optional[int], seed: int,
               overrides: Sequence[Tuple[str, Any]], run_dir: Path) -> Any:
    """The TrainerConfig of the run in ``run_dir`` (under a runs folder, whose ``scenes/`` holds the protocol copies
    of the scenes): the method's config on the protocol scene, its settings, then ``overrides``."""
    config = build_config(
        method, protocol_scene(scene, run_dir.parent / "scenes"), run_dir / "nerfstudio",
        device=device, rays_per_batch=rays_per_batch, seed=seed,
    )  # fmt: skip
    for dotted, value in overrides:
        set_dotted(config, dotted, value)
    return config


def load_trained(run_dir: Path) -> Tuple[Any, int]:
    """The pipeline of a trained run (``state.json`` and its checkpoint, no ``config.yml``), rebuilt from the run's
    fingerprint by :func:`run_config` and in eval mode, and its step. Exits naming the problem if ``run_dir`` has no
    checkpoint."""
    state = read_state(run_dir)
    if state is None or not state.get("checkpoint"):
        raise SystemExit(f"--run-dir {run_dir}: no state.json with a checkpoint; pass a folder the benchmark harness "
                         "trained (benchmarks.runs), or --load-config for an ns-train run.")
    fp = state["fingerprint"]
    config = run_config(fp["method"], Path(fp["scene"]), fp["device"], fp["rays_per_batch"], fp["seed"],
                        fp["overrides"], run_dir)  # fmt: skip
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup(test_mode="test")
    _load_checkpoint(trainer, run_dir / state["checkpoint"])
    trainer.pipeline.eval()
    return trainer.pipeline, int(state["steps_done"])


def run(spec: RunSpec, runs_dir: Path, on_row: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
    """Train and evaluate ``spec`` up to its last point, resuming or skipping as the module doc says.

    Returns the run's state: ``rows`` (one dict per evaluated point, :data:`CSV_FIELDS`), ``status`` ("skipped",
    "trained" or "resumed"), ``steps_done``, ``train_time_s`` and ``skipped_points`` (points already passed).
    """
    from poro_nerfstudio.engine.host_memory import retain_freed_memory

    retain_freed_memory()  # every method, before anything is built: see the module doc ("Host memory")
    run_dir = Path(runs_dir) / spec.run_id
    state = read_state(run_dir)
    if state is not None:
        _check_fingerprint(state, spec, run_dir)
    config = run_config(spec.method, spec.scene, spec.device, spec.rays_per_batch, spec.seed, spec.overrides, run_dir)
    if state is None:
        state = new_state(spec, model_settings(config))
    else:
        _check_model_settings(state, model_settings(config), spec, run_dir)
    pending = _pending_points(state, spec, run_dir)
    if not pending:
        log(f"{spec.run_id}: no requested point is left to evaluate; skipped.")
        state["status"] = "skipped"
        return state
    session = _Session.start(spec, config, run_dir, state)
    for point in pending:
        if _progress(state, spec.unit) >= point:  # one iteration went past this point and the previous one
            state["skipped_points"].append(point)
            log(f"{spec.run_id}: point {point:g} {spec.unit} was passed by the iteration that reached the previous "
                f"point ({_progress(state, spec.unit):g}); not evaluated.")
            continue
        row = session.train_and_evaluate(point)
        _save_point(session.trainer, run_dir, state, row)
        if on_row is not None:
            on_row(row)
    del session
    gc.collect()  # free this run's model and optimiser state before the next run is built
    return state


def _pending_points(state: Dict[str, Any], spec: RunSpec, run_dir: Path) -> List[float]:
    """The requested points still to evaluate; records in ``state`` those the run is already past."""
    commits = {r.get("commit") for r in state["rows"]} - {current_commit()}
    if commits:
        log(f"{spec.run_id}: rows from commit(s) {sorted(map(str, commits))}, now {current_commit()}; the CSV's "
            f"commit column says which is which. Delete {run_dir} to retrain from scratch.")
    done = {float(r["point"]) for r in state["rows"]}
    progress = _progress(state, spec.unit)
    state["skipped_points"] = [float(p) for p in spec.points if float(p) not in done and float(p) <= progress]
    for p in state["skipped_points"]:
        log(f"{spec.run_id}: point {p:g} {spec.unit} is behind the run's progress ({progress:g}); not evaluated.")
    return [float(p) for p in spec.points if float(p) not in done and float(p) > progress]


def _save_point(trainer: Any, run_dir: Path, state: Dict[str, Any], row: Dict[str, Any]) -> None:
    """The point's checkpoint, then ``state.json`` with its row, then the previous checkpoint's removal."""
    old = state["checkpoint"]
    state["checkpoint"] = _save_checkpoint(trainer, run_dir, state["steps_done"])
    state["rows"].append(row)
    write_json(run_dir / "state.json", state)
    if old and old != state["checkpoint"]:
        (run_dir / old).unlink(missing_ok=True)
    log(f"{row['run_id']}: {row['point']:g} {row['unit']}: step {row['step']}, PSNR {row['psnr']:.2f} dB "
        f"on {row['n_eval_views']} views, {row['train_rays_per_s']:.0f} rays/s")  # fmt: skip


@dataclass
class _Session:
    """A run's trainer, set up (and resumed) once, and what its rows need; :meth:`train_and_evaluate` per point."""

    spec: RunSpec
    config: Any
    state: Dict[str, Any]
    trainer: Any
    views: List[int]
    fit_views: List[int]

    @classmethod
    def start(cls, spec: RunSpec, config: Any, run_dir: Path, state: Dict[str, Any]) -> "_Session":
        """Seed, set up the trainer (nerfacto's with LPIPS stubbed), and resume from the last checkpoint if any."""
        random.seed(spec.seed + state["resumes"])
        np.random.seed(spec.seed + state["resumes"])
        torch.manual_seed(spec.seed + state["resumes"])
        with lpips_stubbed() if spec.method in NERFACTO_METHODS else contextlib.nullcontext():
            trainer = config.setup(local_rank=0, world_size=1)
            trainer.setup(test_mode="test")  # the eval dataset is the (protocol) test split
        from nerfstudio.utils import writer

        writer.EVENT_WRITERS.clear()  # the harness logs no events; stops later runs' setup writing into this run's log
        for stale in run_dir.glob("step-*.ckpt"):  # left by a crash between a checkpoint and its state.json
            if stale.name != state["checkpoint"]:
                stale.unlink()
        resumed = state["steps_done"] > 0
        if resumed:
            _load_checkpoint(trainer, run_dir / state["checkpoint"])
            state["resumes"] += 1
            log(f"{spec.run_id}: resumed at step {state['steps_done']}, {state['train_time_s']:.1f} s of training.")
        state["status"] = "resumed" if resumed else "trained"
        views = select_views(spec.eval_views, len(trainer.pipeline.datamanager.eval_dataset))
        fit_views = select_views(FIT_VIEWS, len(trainer.pipeline.datamanager.train_dataset))
        return cls(spec=spec, config=config, state=state, trainer=trainer, views=views, fit_views=fit_views)

    def train_and_evaluate(self, point: float) -> Dict[str, Any]:
        """Train to ``point`` (on the clock), evaluate (off it), and return the point's row."""
        state, pipeline = self.state, self.trainer.pipeline
        device = torch.device(pipeline.device)
        steps0, time0 = state["steps_done"], state["train_time_s"]
        losses, train_psnrs = [], []
        while _progress(state, self.spec.unit) < point:
            t0 = time.perf_counter()
            loss, metrics_dict = train_iteration(self.trainer, state["steps_done"])
            sync(device)
            state["train_time_s"] += time.perf_counter() - t0
            state["steps_done"] += 1
            losses.append(float(loss.detach()))
            if "psnr" in metrics_dict:
                train_psnrs.append(float(metrics_dict["psnr"].detach()))
        pipeline.eval()
        metrics = evaluate(pipeline.model, pipeline.datamanager.eval_dataset, self.views)
        if self.spec.method not in NERFACTO_METHODS:  # the fit check: training views from their own poses
            fit = evaluate(pipeline.model, pipeline.datamanager.train_dataset, self.fit_views)
            metrics.update(fit_psnr=fit["psnr"], n_fit_views=fit["n_eval_views"])
        pipeline.train()
        if self.spec.method in NERFACTO_METHODS:
            metrics.update(samples_per_ray_from_config(self.config.pipeline.model))
        rays_per_batch = self.config.pipeline.datamanager.train_num_rays_per_batch
        interval_s = state["train_time_s"] - time0
        return self._row(point, metrics, {
            "train_rays_per_s": rays_per_batch * (state["steps_done"] - steps0) / max(interval_s, 1e-9),
            "rays_per_batch": rays_per_batch,
            "train_loss": float(statistics.fmean(losses)),
            "train_loss_jitter": loss_jitter(losses),
            "train_psnr": float(statistics.fmean(train_psnrs)) if train_psnrs else None,
            "device": str(device),
        })  # fmt: skip

    def _row(self, point: float, metrics: Dict[str, Any], training: Dict[str, Any]) -> Dict[str, Any]:
        spec, state = self.spec, self.state
        cameras = self.trainer.pipeline.datamanager.eval_dataset.cameras
        return {
            **dict.fromkeys(CSV_FIELDS),
            "run_id": spec.run_id,
            "scene": spec.scene_name,
            "resolution": f"{int(cameras.height[0])}x{int(cameras.width[0])}",
            "method": spec.method,
            "point": point,
            "unit": spec.unit,
            "step": state["steps_done"],
            "train_time_s": state["train_time_s"],
            **metrics,
            **training,
            "resumes": state["resumes"],
            "commit": current_commit(),
            "notes": f"{LPIPS_NOTE}; {DATAMANAGER_NOTE}" if spec.method in NERFACTO_METHODS else "",
        }
