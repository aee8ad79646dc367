"""The trainer's safety nets: numpy-free checkpoints, atomic writes, and the non-finite guard."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from poro_nerfstudio.trainer import NonFiniteError, check_finite, save_atomically, to_torch_native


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


def tiny_trainer(tmp_path: Path, log_gradients: bool = False):
    """poro-nerfacto's registered config on the bundled scene, tiny (this checks the trainer, not quality)."""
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
    from poro_nerfstudio.trainer import auto_iterations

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
