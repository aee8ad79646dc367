"""The trainer's safety nets: numpy-free checkpoints, atomic writes, and the non-finite guard."""

from __future__ import annotations

import math
import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from poro_nerfstudio.engine.checkpoints import save_atomically, to_torch_native
from poro_nerfstudio.engine.trainer import NonFiniteError, check_finite


def test_numpy_state_becomes_weights_only_loadable(tmp_path: Path):
    # What nerfstudio's ExponentialDecayScheduler leaves in a LambdaLR state dict: numpy float64 learning rates.
    state = {"schedulers": {"fields": {"_last_lr": [np.float64(0.01)], "base_lrs": [0.01], "last_epoch": np.int64(7)}},
             "table": np.arange(3, dtype=np.float32), "step": 7}  # fmt: skip
    raw = tmp_path / "raw.ckpt"
    torch.save(state, raw)
    with pytest.raises(Exception):  # the trap nerfstudio 1.1.5 hits under torch >= 2.6
        torch.load(raw, weights_only=True)
    clean = tmp_path / "clean.ckpt"
    torch.save(to_torch_native(state), clean)
    loaded = torch.load(clean, weights_only=True)
    assert loaded["schedulers"]["fields"]["_last_lr"] == [0.01]
    assert type(loaded["schedulers"]["fields"]["last_epoch"]) is int and loaded["schedulers"]["fields"]["last_epoch"] == 7
    assert torch.equal(loaded["table"], torch.arange(3, dtype=torch.float32))


def test_a_crash_mid_write_keeps_the_old_checkpoint(tmp_path: Path, monkeypatch):
    path = tmp_path / "nerfstudio_models" / "step-000000001.ckpt"
    save_atomically({"step": 1, "w": torch.ones(3)}, path)

    def crash(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        save_atomically({"step": 1, "w": torch.zeros(3)}, path)
    monkeypatch.undo()
    assert torch.equal(torch.load(path, weights_only=True)["w"], torch.ones(3)), "the old checkpoint is intact"
    assert [p.name for p in path.parent.iterdir()] == [path.name], "nothing partial where --load-dir looks"


def test_check_finite_names_the_step_and_the_tensor():
    good = torch.nn.Linear(2, 1)
    good.weight.grad = torch.zeros_like(good.weight)
    check_finite(3, {"rgb_loss": torch.tensor(0.5)}, good.named_parameters())  # finite: no error
    with pytest.raises(NonFiniteError, match=r"step 3: loss term 'rgb_loss' is nan"):
        check_finite(3, {"rgb_loss": torch.tensor(math.nan)}, good.named_parameters())
    good.weight.grad[0, 1] = math.inf
    with pytest.raises(NonFiniteError, match=r"step 9: gradient of 'weight' has 1 non-finite entries"):
        check_finite(9, {"rgb_loss": torch.tensor(0.5)}, good.named_parameters())


def tiny_trainer(tmp_path: Path, log_gradients: bool = False, **overrides):
    """poro-nerfacto's registered config on the bundled scene, tiny (this checks the trainer, not quality);
    ``overrides`` set TrainerConfig fields before setup (e.g. ``load_dir``)."""
    import copy

    from nerfstudio.plugins.registry import discover_methods

    config = copy.deepcopy(discover_methods()[0]["poro-nerfacto"])  # never mutate the registered config
    config.output_dir = tmp_path
    config.timestamp = "run"
    config.vis = "tensorboard"
    config.max_num_iterations = 6
    config.steps_per_save = 1
    config.save_only_latest_checkpoint = False
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**6
    config.log_gradients = log_gradients  # nerfstudio: --log-gradients
    config.pipeline.datamanager.train_num_rays_per_batch = 64
    model = config.pipeline.model
    model.num_levels, model.grid_resolution, model.delta0 = 4, 16, 0.05
    for key, value in overrides.items():
        setattr(config, key, value)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def test_nerfstudio_iteration_runs_with_the_guard_and_logs_gradients(tmp_path: Path):
    """The guard is a hook on nerfstudio's own train_iteration, so its --log-gradients block runs."""
    trainer = tiny_trainer(tmp_path, log_gradients=True)
    before = trainer.pipeline.model.field.encoding.table.detach().clone()
    _, _, metrics = trainer.train_iteration(0)
    assert float(metrics["Gradients/Total"]) > 0 and "Gradients/field.encoding.table" in metrics
    assert not torch.equal(before, trainer.pipeline.model.field.encoding.table), "the optimiser stepped"


@pytest.mark.parametrize("bfloat16", [False, True])
def test_cpu_bfloat16_runs_the_forward_pass_under_autocast(tmp_path: Path, bfloat16: bool):
    """``--cpu-bfloat16 True``: the field's MLPs run in bfloat16 during training (nerfstudio's autocast block), with
    no grad scaler; off (the default), they run in float32. The step is finite and moves the table either way."""
    trainer = tiny_trainer(tmp_path, cpu_bfloat16=bfloat16)
    seen = []
    hook = trainer.pipeline.model.field.mlp_base.register_forward_hook(lambda m, i, out: seen.append(out.dtype))
    before = trainer.pipeline.model.field.encoding.table.detach().clone()
    loss, _, _ = trainer.train_iteration(0)
    hook.remove()
    assert seen and set(seen) == {torch.bfloat16 if bfloat16 else torch.float32}
    assert not trainer.grad_scaler.is_enabled()
    assert torch.isfinite(loss) and loss.dtype == torch.float32
    assert not torch.equal(before, trainer.pipeline.model.field.encoding.table)


def test_training_stops_on_nan_and_writes_no_bad_checkpoint(tmp_path: Path, monkeypatch):
    trainer = tiny_trainer(tmp_path)
    real = trainer.pipeline.model.get_loss_dict

    def poisoned(outputs, batch, metrics_dict=None):
        losses = real(outputs, batch, metrics_dict)
        if trainer.step == 2:
            losses["rgb_loss"] = losses["rgb_loss"] * math.nan
        return losses

    monkeypatch.setattr(trainer.pipeline.model, "get_loss_dict", poisoned)
    before = trainer.pipeline.model.field.encoding.table.detach().clone()
    with pytest.raises(NonFiniteError, match=r"step 2: loss term 'rgb_loss' is nan"):
        trainer.train()
    saved = sorted(p.name for p in trainer.checkpoint_dir.glob("*.ckpt"))
    # nerfstudio saves every steps_per_save steps but not at step 0: step 1 is the last good one, and nothing later.
    assert saved == ["step-000000001.ckpt"], "no checkpoint at or after the bad step"
    assert torch.isfinite(trainer.pipeline.model.field.encoding.table).all(), "the optimiser step was not taken"
    assert not torch.equal(before, trainer.pipeline.model.field.encoding.table), "steps 0 and 1 did train"
    trainer.save_checkpoint(2)  # e.g. an exit handler: refused, the state is marked bad
    assert sorted(p.name for p in trainer.checkpoint_dir.glob("*.ckpt")) == saved


def test_auto_iterations_rule():
    from poro_nerfstudio.engine.trainer import auto_iterations

    assert auto_iterations(50 * 100 * 100, 2048, 2.0, 1000, 6000) == 1000  # bundled scene: the floor
    assert auto_iterations(100 * 200 * 200, 2048, 2.0, 1000, 6000) == 3907  # lego_200: ceil(2 * 4e6 / 2048)
    assert auto_iterations(54 * 504 * 378, 2048, 2.0, 1000, 6000) == 6000  # horns: the cap
    assert auto_iterations(54 * 504 * 378, 2048, 2.0, 1000, 12) == 12  # an explicit small cap wins over the floor
    assert auto_iterations(10, 2048, None, 1000, 777) == 777  # None: exactly max_num_iterations


def test_ns_train_default_length_follows_the_data(tmp_path):
    """The registered method's defaults give the bundled scene 1000 iterations (its README numbers) through setup."""
    import copy
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="nerfstudio.method_configs") if e.name == "poro-nerfacto"]
    config = copy.deepcopy(ep.load().config)
    config.output_dir = tmp_path
    config.vis = "tensorboard"
    config.machine.device_type = "cpu"
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    assert trainer.config.max_num_iterations == 1000


def scaled_trainer(tmp_path: Path, max_skipped: int):
    """tiny_trainer with torch's own GradScaler, enabled on the CPU (torch >= 2.3 supports it there; nerfstudio's
    torch.cuda.amp.GradScaler disables itself without CUDA), as nerfstudio uses it under --mixed-precision."""
    trainer = tiny_trainer(tmp_path)
    trainer.config.max_skipped_steps = max_skipped
    trainer.grad_scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10, enabled=True)
    assert trainer.grad_scaler.is_enabled()
    return trainer


def test_grad_scaler_skips_are_reported_counted_and_stop_training(tmp_path: Path, capsys):
    """A NaN loss at steps 2-4: the real GradScaler skips each step (the parameters stay those of step 1), each skip
    is reported with the loss term, and the third in a row stops training; no checkpoint at or after it. Without the
    count the run would go on skipping silently to the last step."""
    trainer = scaled_trainer(tmp_path, max_skipped=3)
    real = trainer.pipeline.model.get_loss_dict
    tables = {}

    def poisoned(outputs, batch, metrics_dict=None):
        tables[trainer.step] = trainer.pipeline.model.field.encoding.table.detach().clone()
        losses = real(outputs, batch, metrics_dict)
        if trainer.step >= 2:
            losses["rgb_loss"] = losses["rgb_loss"] * math.nan
        return losses

    trainer.pipeline.model.get_loss_dict = poisoned
    with pytest.raises(NonFiniteError, match=r"step 4: the grad scaler skipped 3 optimiser steps in a row \(steps 2-4"):
        trainer.train()
    out = capsys.readouterr().out
    assert out.count("the grad scaler skipped the optimiser step (loss term 'rgb_loss' is nan)") == 3, out[-3000:]
    assert trainer.grad_scaler.get_scale() == 2.0**10 / 8, "three backoffs of 1/2"
    assert torch.equal(tables[2], tables[4]) and torch.equal(tables[4], trainer.pipeline.model.field.encoding.table)
    assert not torch.equal(tables[0], tables[2]), "steps 0 and 1 did train"
    saved = sorted(p.name for p in trainer.checkpoint_dir.glob("*.ckpt"))
    assert saved == [f"step-{k:09d}.ckpt" for k in (1, 2, 3)], saved  # skipped steps changed nothing; none at 4


def test_grad_scaler_count_resets_after_a_good_step_and_names_the_gradient(tmp_path: Path):
    """An Inf gradient (finite loss) at steps 1, 2, then 4, 5, 6: the good step 3 resets the count, so with
    max_skipped_steps 3 training stops at step 6, naming the parameter whose gradient was not finite."""
    trainer = scaled_trainer(tmp_path, max_skipped=3)
    trainer.config.max_num_iterations = 10
    table = trainer.pipeline.model.field.encoding.table
    bad = {1, 2, 4, 5, 6}
    table.register_hook(lambda g: g.index_fill(0, torch.tensor([0]), math.inf) if trainer.step in bad else g)
    with pytest.raises(NonFiniteError, match=r"step 6: .* 3 optimiser steps in a row \(steps 4-6.*gradient of "
                                             r"'field.encoding.table' has \d+ non-finite entries"):  # fmt: skip
        trainer.train()


def test_max_skipped_steps_is_checked():
    from poro_nerfstudio.engine.trainer import PoroTrainerConfig

    with pytest.raises(ValueError, match="--max-skipped-steps must be an int >= 1"):
        PoroTrainerConfig(max_skipped_steps=0)


def test_checkpoint_is_durable_before_the_previous_one_is_deleted(tmp_path: Path, monkeypatch):
    """With --save-only-latest-checkpoint: the new file is fsynced, renamed, its folder fsynced, and only then is the
    old checkpoint unlinked (os.fsync, os.replace and Path.unlink are recorded in order; an fsync's target is read
    from /proc/self/fd)."""
    trainer = tiny_trainer(tmp_path)
    trainer.config.save_only_latest_checkpoint = True
    trainer.save_checkpoint(1)
    events = []
    real_fsync, real_replace, real_unlink = os.fsync, os.replace, Path.unlink

    def fsync(fd):
        events.append(("fsync", Path(os.readlink(f"/proc/self/fd/{fd}"))))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", Path(dst)))
        return real_replace(src, dst)

    def unlink(self, *args, **kwargs):
        events.append(("unlink", self))
        return real_unlink(self, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(Path, "unlink", unlink)
    trainer.save_checkpoint(2)
    monkeypatch.undo()
    ckpt_dir = trainer.checkpoint_dir.resolve()
    new, old = ckpt_dir / "step-000000002.ckpt", ckpt_dir / "step-000000001.ckpt"
    names = [(kind, p.resolve() if kind != "fsync" else p) for kind, p in events]
    tmp_fsync = next(i for i, (k, p) in enumerate(names) if k == "fsync" and p.name == ".step-000000002.ckpt.partial")
    renamed = names.index(("replace", new))
    dir_fsync = next(i for i, e in enumerate(names) if e == ("fsync", ckpt_dir) and i > renamed)
    deleted = names.index(("unlink", old))
    assert tmp_fsync < renamed < dir_fsync < deleted, names
    assert ("fsync", ckpt_dir.parent) in names[renamed:deleted], "the temporary name's folder too"
    assert sorted(p.name for p in ckpt_dir.glob("*.ckpt")) == [new.name]


def record_losses(trainer) -> dict:
    """``{step: {loss term: float}}`` of every training step from here on (wraps the pipeline's loss dict)."""
    seen: dict = {}
    compute = trainer.pipeline.get_train_loss_dict

    def recorded(step: int):
        out = compute(step=step)
        seen[step] = {k: v.item() for k, v in out[1].items()}
        return out

    trainer.pipeline.get_train_loss_dict = recorded
    return seen


def assert_same_state(restored, saved, where: str) -> None:
    """Nested dicts / lists of tensors and numbers are equal, key for key (no key missing on either side)."""
    if isinstance(saved, dict):
        assert isinstance(restored, dict) and set(restored) == set(saved), (where, set(saved) ^ set(restored))
        for key in saved:
            assert_same_state(restored[key], saved[key], f"{where}.{key}")
    elif isinstance(saved, (list, tuple)):
        assert len(restored) == len(saved), where
        for i, (r, s_) in enumerate(zip(restored, saved)):
            assert_same_state(r, s_, f"{where}[{i}]")
    elif isinstance(saved, torch.Tensor):
        assert torch.equal(torch.as_tensor(restored), saved), where
    else:
        assert restored == saved, (where, restored, saved)


@pytest.mark.slow
def test_resume_restores_everything_and_the_next_steps_match_an_uninterrupted_run(tmp_path: Path):
    """Run A trains steps 0-5 and saves each step; run B, a fresh pipeline, resumes from step 3's checkpoint. B holds
    exactly the checkpoint's model (every key: nerfstudio's load would fall back to strict=False without a word),
    occupancy grid, optimiser, scheduler and grad-scaler state, the step and the random streams, and its steps 4
    and 5 have exactly run A's losses (CPU, same threads: bitwise). Without the random state in the checkpoint
    step 4 draws other rays and the losses differ."""
    from nerfstudio.scripts.train import _set_random_seed

    # ns-train seeds Python, numpy and torch from --machine.seed before building anything: the datamanager's image
    # cache is a random.sample permutation drawn at setup, outside any checkpoint, the same in both runs only so.
    _set_random_seed(42)
    a = tiny_trainer(tmp_path / "a")
    losses_a = record_losses(a)
    a.train()
    ckpt = a.checkpoint_dir / "step-000000003.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert {"step", "pipeline", "optimizers", "schedulers", "scalers", "rng"} <= set(state)

    _set_random_seed(42)
    b = tiny_trainer(tmp_path / "b", load_dir=a.checkpoint_dir, load_step=3)
    b.config.max_num_iterations = 2
    assert b._start_step == 4
    model_state = b.pipeline.state_dict()
    assert set(model_state) == set(state["pipeline"]), set(model_state) ^ set(state["pipeline"])
    assert any(k.endswith("occupancy_grid.occupancy") for k in model_state), "the grid is part of the state"
    assert_same_state(dict(model_state), state["pipeline"], "pipeline")
    assert_same_state({k: o.state_dict() for k, o in b.optimizers.optimizers.items()}, state["optimizers"], "optimizers")
    assert_same_state({k: s.state_dict() for k, s in b.optimizers.schedulers.items()}, state["schedulers"], "schedulers")
    assert_same_state(b.grad_scaler.state_dict(), state["scalers"], "scalers")
    assert torch.equal(torch.get_rng_state(), state["rng"]["torch"])
    assert list(random.getstate()[1]) == state["rng"]["python"][1]
    assert np.array_equal(np.random.get_state()[1], state["rng"]["numpy"][1].numpy())

    losses_b = record_losses(b)
    b.train()
    assert sorted(losses_b) == [4, 5]
    for step in (4, 5):
        assert losses_b[step] == losses_a[step], (step, losses_b[step], losses_a[step])


def test_resume_names_what_the_checkpoint_lacks(tmp_path: Path, capsys):
    """A checkpoint without one model entry, one optimiser group and the random state (an older or a hand-edited
    file): nerfstudio loads it with strict=False and says nothing; the trainer names each missing piece."""
    a = tiny_trainer(tmp_path / "a")
    a.save_checkpoint(0)
    path = a.checkpoint_dir / "step-000000000.ckpt"
    state = torch.load(path, weights_only=True)
    dropped = next(k for k in state["pipeline"] if k.endswith("occupancy_grid.occupancy"))
    del state["pipeline"][dropped], state["rng"]
    group = sorted(state["optimizers"])[0]
    del state["optimizers"][group]
    torch.save(state, path)
    capsys.readouterr()
    tiny_trainer(tmp_path / "b", load_dir=a.checkpoint_dir)
    out = " ".join(capsys.readouterr().out.split())
    assert f"has no model entries {dropped} (1)" in out, out[-2000:]
    assert f"has no optimiser groups {group} (1)" in out
    assert "has no random state" in out


def test_a_resumed_run_ends_at_the_uninterrupted_runs_last_step(tmp_path: Path, capsys):
    """max_num_iterations is the run's total: resuming step 3's checkpoint of a 6-iteration run trains steps 4 and 5
    (nerfstudio's loop would train 6 more, to step 9), and resuming its last checkpoint trains and writes nothing."""
    a = tiny_trainer(tmp_path / "a")
    a.train()
    b = tiny_trainer(tmp_path / "b", load_dir=a.checkpoint_dir, load_step=3)
    assert "Resuming at step 4 of 6: 2 iterations left" in " ".join(capsys.readouterr().out.split())
    losses = record_losses(b)
    b.train()
    assert sorted(losses) == [4, 5]
    assert sorted(p.name for p in b.checkpoint_dir.glob("*.ckpt")) == ["step-000000004.ckpt", "step-000000005.ckpt"]
    c = tiny_trainer(tmp_path / "c", load_dir=a.checkpoint_dir)  # the latest: step 5
    assert "nothing to train" in " ".join(capsys.readouterr().out.split())
    losses = record_losses(c)
    c.train()
    assert losses == {} and not list(c.checkpoint_dir.glob("*.ckpt"))
