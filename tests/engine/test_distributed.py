"""Multi-process training (nerfstudio's DDP): every rank holds the same parameters and the same occupancy grid.

Two CPU processes over the gloo backend, started with ``torch.multiprocessing`` (nerfstudio's own launcher asserts
that CUDA is available), each seeded as nerfstudio seeds rank ``r`` (``--machine.seed + r``), so their random draws
differ as they would on a cluster. Each rank writes its final state to a file; the test compares the files.
Each test also runs once with the grid's synchronisation turned off
(:func:`poro_nerfstudio.sampling.occupancy_update.distributed_rank` patched to None): the grids must then differ, which shows
the comparison can fail.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

pytestmark = pytest.mark.slow  # every test here trains or starts processes

WORLD = 2


def _init(rank: int, init_file: Path, sync: bool) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    torch.set_num_threads(1)  # two processes on a shared machine
    if not sync:
        import poro_nerfstudio.sampling.occupancy_update as occupancy_update

        occupancy_update.distributed_rank = lambda: None


def ball_rho(positions: torch.Tensor) -> torch.Tensor:
    """rho of a soft ball of radius 0.3 about (0.5, 0.5, 0.5): 1/2 on its surface, ~1 inside, ~0 far outside."""
    return torch.sigmoid(20.0 * (0.3 - (positions - 0.5).norm(dim=-1)))


def _grid_worker(rank: int, init_file: Path, out: Path, sync: bool) -> None:
    from poro_nerfstudio.sampling.occupancy_grid import OccupancyGrid

    _init(rank, init_file, sync)
    torch.manual_seed(42 + rank)
    calls = []
    grid = OccupancyGrid(torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]), resolution=8, levels=2)
    for step in (0, 16, 256, 272, 288):  # warm-up (every cell, jittered points), then random cells as well
        grid.update(step, lambda p: (calls.append(p.shape[0]), ball_rho(p))[1], warmup_steps=256)
    torch.save({"occupancy": grid.occupancy, "binaries": grid.binaries, "calls": sum(calls)}, out / f"{rank}.pt")
    dist.destroy_process_group()


def spawn(worker, tmp_path: Path, sync: bool) -> list:
    out = tmp_path / ("sync" if sync else "nosync")
    out.mkdir()
    mp.spawn(worker, args=(out / "init", out, sync), nprocs=WORLD, join=True)
    return [torch.load(out / f"{r}.pt", weights_only=True) for r in range(WORLD)]


def test_grid_updates_are_identical_on_every_rank(tmp_path: Path):
    """Five updates with the ranks' own random streams: both ranks end with rank 0's occupancy and mask, bitwise,
    and only rank 0 evaluated rho. Without the broadcast the jittered points differ, and so do the grids."""
    r0, r1 = spawn(_grid_worker, tmp_path, sync=True)
    assert torch.equal(r0["occupancy"], r1["occupancy"]) and torch.equal(r0["binaries"], r1["binaries"])
    assert 0 < r0["binaries"].float().mean() < 1, "the ball carved the grid: the comparison is not of empty grids"
    assert r0["calls"] > 0 and r1["calls"] == 0, "the other ranks receive the grid instead of evaluating it"
    n0, n1 = spawn(_grid_worker, tmp_path, sync=False)
    assert not torch.equal(n0["occupancy"], n1["occupancy"]), "without the sync each rank carves its own grid"


def _patch_nerfstudio_ddp_for_cpu() -> None:
    """nerfstudio's pipeline wraps the model in ``DDP(model, device_ids=[local_rank])`` and calls
    ``dist.barrier(device_ids=[local_rank])``: both CUDA-only arguments. Drop them (CPU, gloo)."""
    from nerfstudio.pipelines import base_pipeline
    from torch.nn.parallel import DistributedDataParallel

    class CPUDistributedDataParallel(DistributedDataParallel):  # a class: nerfstudio tests isinstance(m, DDP)
        def __init__(self, module, device_ids=None, **kwargs):
            super().__init__(module, **kwargs)

    barrier = dist.barrier
    base_pipeline.DDP = CPUDistributedDataParallel
    dist.barrier = lambda *args, device_ids=None, **kwargs: barrier(*args, **kwargs)


def _pipeline_worker(rank: int, init_file: Path, out: Path, sync: bool) -> None:
    import copy

    from nerfstudio.engine.callbacks import TrainingCallbackLocation
    from nerfstudio.plugins.registry import discover_methods
    from nerfstudio.scripts.train import _set_random_seed

    _init(rank, init_file, sync)
    _patch_nerfstudio_ddp_for_cpu()
    config = copy.deepcopy(discover_methods()[0]["poro-nerfacto"])
    config.machine.seed = 42
    _set_random_seed(config.machine.seed + rank)  # what nerfstudio's launcher does in each process
    config.output_dir, config.timestamp, config.vis = out / f"rank{rank}", "run", "tensorboard"
    config.max_num_iterations, config.steps_per_save = 3, 10**6
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**6
    config.pipeline.datamanager.train_num_rays_per_batch = 64
    model = config.pipeline.model
    model.num_levels, model.grid_resolution, model.delta0, model.occ_update_every = 4, 16, 0.05, 2
    # No decay: each update keeps its own draws. With the default 0.95 the running max hides the ranks' different
    # draws while rho falls early in training (0.95 x the last max beats every new value), grid sync or not.
    model.occ_ema_decay = 0.0
    trainer = config.setup(local_rank=rank, world_size=WORLD)
    trainer.setup()
    trainer.train()  # steps 0-2: grid updates (warm-up, every cell at a jittered point) before steps 0 and 2
    # The next step's callbacks (a grid update, step 4), as the training loop would run them before its forward.
    for callback in trainer.callbacks:
        callback.run_callback_at_location(4, TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    state = {k: v.detach().clone() for k, v in trainer.pipeline.model.state_dict().items()}
    torch.save(state, out / f"{rank}.pt")
    dist.destroy_process_group()


@pytest.mark.filterwarnings("ignore")
def test_ddp_training_keeps_parameters_and_grid_identical_across_ranks(tmp_path: Path):
    """nerfstudio's pipeline on two gloo ranks, three steps of poro-nerfacto on the bundled scene and one more grid
    update: every parameter and buffer, the grid's among them, is bitwise the same on both ranks. Without the grid's
    broadcast the last update leaves each rank its own grid (torch's DDP copies rank 0's buffers only at the next
    forward of the wrapped model)."""
    r0, r1 = spawn(_pipeline_worker, tmp_path, sync=True)
    assert set(r0) == set(r1)
    grid_keys = [k for k in r0 if "occupancy_grid" in k]
    assert any(k.endswith("occupancy_grid.occupancy") for k in grid_keys)
    different = [k for k in r0 if not torch.equal(r0[k], r1[k])]
    assert different == [], different
    assert float(r0[next(k for k in grid_keys if k.endswith(".occupancy"))].max()) > 0, "the grid was updated"
    n0, n1 = spawn(_pipeline_worker, tmp_path, sync=False)
    assert any(not torch.equal(n0[k], n1[k]) for k in grid_keys), "without the sync the ranks' grids differ"
    assert all(torch.equal(n0[k], n1[k]) for k in n0 if k not in grid_keys), "DDP alone keeps the parameters equal"


def _shared_folder_worker(rank: int, init_file: Path, out: Path, phase: str) -> None:
    """Two ranks with one output folder, as users run DDP: ``train`` 4 steps with a checkpoint every 2 (each rank
    touches ``wrote<rank>`` when it writes one), ``resume`` from that folder (each rank saves what it loaded)."""
    import copy

    from nerfstudio.plugins.registry import discover_methods
    from nerfstudio.scripts.train import _set_random_seed

    import poro_nerfstudio.engine.trainer as trainer_module

    _init(rank, init_file, sync=True)
    _patch_nerfstudio_ddp_for_cpu()
    write = trainer_module.write_checkpoint

    def recorded_write(*args, **kwargs):
        (out / f"wrote{rank}").touch()
        return write(*args, **kwargs)

    trainer_module.write_checkpoint = recorded_write
    config = copy.deepcopy(discover_methods()[0]["poro-nerfacto"])
    _set_random_seed(42 + rank)
    config.output_dir, config.timestamp, config.vis = out / "shared", "run", "tensorboard"
    config.experiment_name = "mic"
    config.max_num_iterations, config.steps_per_save, config.train_epochs = 4, 2, None
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 10**6
    config.pipeline.datamanager.train_num_rays_per_batch = 64
    model = config.pipeline.model
    model.num_levels, model.grid_resolution, model.delta0 = 4, 16, 0.05
    if phase == "resume":
        config.load_dir = out / "shared" / "mic" / "poro-nerfacto" / "run" / "nerfstudio_models"
    trainer = config.setup(local_rank=rank, world_size=WORLD)
    trainer.setup()
    if phase == "train":
        trainer.train()
    state = {k: v.detach().clone() for k, v in trainer.pipeline.model.state_dict().items()}
    torch.save({"state": state, "start_step": trainer._start_step}, out / f"{phase}{rank}.pt")
    dist.barrier()
    dist.destroy_process_group()


@pytest.mark.filterwarnings("ignore")
def test_ddp_ranks_share_one_output_folder_and_resume_from_it(tmp_path: Path):
    """Only rank 0 writes checkpoints into the shared folder (every rank writing one file through one temporary path
    would race); a resume from that folder gives every rank the trained state and the next step."""
    out = tmp_path / "shared_run"
    out.mkdir()
    mp.spawn(_shared_folder_worker, args=(out / "init", out, "train"), nprocs=WORLD, join=True)
    assert (out / "wrote0").exists() and not (out / "wrote1").exists(), "only rank 0 writes checkpoints"
    checkpoints = sorted((out / "shared" / "mic" / "poro-nerfacto" / "run" / "nerfstudio_models").glob("*.ckpt"))
    assert [c.name for c in checkpoints] == ["step-000000003.ckpt"]
    mp.spawn(_shared_folder_worker, args=(out / "init2", out, "resume"), nprocs=WORLD, join=True)
    trained = torch.load(out / "train0.pt", weights_only=True)["state"]
    for rank in range(WORLD):
        resumed = torch.load(out / f"resume{rank}.pt", weights_only=True)
        assert resumed["start_step"] == 4
        different = [k for k in trained if not torch.equal(trained[k], resumed["state"][k])]
        assert different == [], (rank, different)
