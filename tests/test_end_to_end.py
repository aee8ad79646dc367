"""Tier 4, wiring: the entry point loads, and ns-train -> ns-eval -> ns-render run end to end on the bundled scene.

These run the real nerfstudio command-line tools in subprocesses, as a user would, on the bundled 100x100 mic scene.
Training is a few iterations: this checks the wiring, not the quality (the README's main job checks that).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest
import torch

BIN = Path(sys.executable).parent
ITERS = 12  # enough to cross the occupancy grid's first updates and write a checkpoint, cheap on CPU
RAYS = 1024  # rays per batch: keeps each iteration well under a second here


def run(cmd: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run a nerfstudio CLI; fail with its output when it exits non-zero."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, f"{' '.join(cmd)} exited {proc.returncode}\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


def flat(text: str) -> str:
    """CLI output as one line: tyro and rich wrap messages in boxes, so drop the box drawing and the line breaks."""
    return " ".join(re.sub(r"[\u2500-\u257f]", " ", text).split())


def method_train_cmd(method: str, out: Path, iters: int, *extra: str) -> list[str]:
    """ns-train ``method`` on the bundled scene into ``out/mic/<method>/run``, small and quick."""
    return [
        str(BIN / "ns-train"), method,
        "--output-dir", str(out), "--experiment-name", "mic", "--timestamp", "run",
        "--max-num-iterations", str(iters), "--steps-per-save", "10",
        "--pipeline.datamanager.train-num-rays-per-batch", str(RAYS),
        # A coarse lattice and a small grid keep ns-eval/ns-render of 25 views quick: this tests wiring, not quality.
        "--pipeline.model.grid-resolution", "32", "--pipeline.model.delta0", "0.04", "--vis", "tensorboard", *extra,
    ]  # fmt: skip


def train_cmd(out: Path, iters: int, *extra: str) -> list[str]:
    return method_train_cmd("poro-nerfacto", out, iters, "--pipeline.model.num-levels", "8", *extra)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One short ns-train run on the bundled scene (no --data); returns the run folder."""
    out = tmp_path_factory.mktemp("e2e")
    proc = run(train_cmd(out, ITERS), cwd=out)
    run_dir = out / "mic" / "poro-nerfacto" / "run"
    assert (run_dir / "config.yml").is_file()
    (run_dir / "train_output.txt").write_text(proc.stdout + proc.stderr)
    return run_dir


def test_entry_point_registers_method():
    names = {ep.name: ep for ep in entry_points(group="nerfstudio.method_configs")}
    assert "poro-nerfacto" in names
    spec = names["poro-nerfacto"].load()
    assert spec.config.method_name == "poro-nerfacto"
    assert type(spec.config.pipeline.model).__name__ == "PoroNerfactoModelConfig"


@pytest.mark.slow
def test_training_starts_by_saying_what_it_chose_for_the_scene(trained: Path):
    text = flat((trained / "train_output.txt").read_text())
    assert ("Scene: bounded (every camera outside the scene box). Field box [-1.5, -1.5, -1.5] to [1.5, 1.5, 1.5], no "
            "contraction; near plane 0.05; hash grid 16 to 1024 over 8 levels; steps of 0.04; no sample budget; "
            "background white; distortion loss 0; no unseen-view prior; 12 iterations.") in text, text[-3000:]


@pytest.mark.slow
def test_train_writes_weights_only_loadable_checkpoint(trained: Path):
    ckpts = sorted((trained / "nerfstudio_models").glob("step-*.ckpt"))
    assert [c.name for c in ckpts] == [f"step-{ITERS - 1:09d}.ckpt"]
    state = torch.load(ckpts[-1], map_location="cpu", weights_only=True)  # torch >= 2.6 default; no numpy inside
    assert state["step"] == ITERS - 1
    keys = state["pipeline"].keys()
    assert any("occupancy_grid" in k for k in keys), "the occupancy grid must be saved with the model"
    assert not any("lpips" in k for k in keys), "LPIPS must never be stored in a checkpoint"
    assert not list(trained.parent.glob("*.partial")), "no temporary checkpoint may be left behind"


@pytest.mark.slow
def test_eval_writes_psnr_and_ssim(trained: Path):
    out = trained / "eval.json"
    run([str(BIN / "ns-eval"), "--load-config", str(trained / "config.yml"), "--output-path", str(out)], cwd=trained)
    results = json.loads(out.read_text())["results"]
    for key in ("psnr", "ssim", "samples_per_ray", "useful_sample_fraction", "occupancy_fraction"):
        assert key in results, key
    assert 5.0 < results["psnr"] < 60.0  # a real number of dB, not NaN: 12 iterations of a 100 px scene
    assert 0.0 <= results["ssim"] <= 1.0


@pytest.mark.slow
def test_render_dataset_writes_images(trained: Path):
    out = trained / "renders_dataset"
    run(
        [str(BIN / "ns-render"), "dataset", "--load-config", str(trained / "config.yml"), "--output-path", str(out),
         "--split", "test", "--rendered-output-names", "rgb", "depth"],
        cwd=trained,
    )  # fmt: skip
    rgb = sorted(out.glob("test/rgb/*"))
    assert len(rgb) == 25, "every bundled test view is rendered"
    assert len(sorted(out.glob("test/depth/*"))) == 25


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ns-render's camera-path modes need ffmpeg (see README)")
def test_render_interpolate_writes_images(trained: Path):
    # (nerfstudio 1.1.5's `spiral` fails on CPU with "expected scalar type Float but found Double", inside
    # nerfstudio's get_spiral_path, whatever the model; `interpolate` is the camera-path mode that works.)
    out = trained / "renders_interp"
    run(
        [str(BIN / "ns-render"), "interpolate", "--load-config", str(trained / "config.yml"), "--output-path",
         str(out), "--output-format", "images", "--interpolation-steps", "1", "--pose-source", "eval"],
        cwd=trained,
    )  # fmt: skip
    frames = sorted(out.glob("*.jpg")) + sorted(out.glob("*.png"))
    assert len(frames) >= 24, "one frame per step between the 25 eval poses"


@pytest.mark.slow
def test_resume_continues_from_checkpoint(trained: Path, tmp_path: Path):
    ckpt_dir = trained / "nerfstudio_models"
    out = tmp_path / "resumed"
    proc = run(train_cmd(out, ITERS + 4, "--load-dir", str(ckpt_dir)), cwd=tmp_path)  # the total: 4 left
    assert f"Done loading Nerfstudio checkpoint from {ckpt_dir / f'step-{ITERS - 1:09d}.ckpt'}" in flat(proc.stdout)
    resumed = sorted((out / "mic" / "poro-nerfacto" / "run" / "nerfstudio_models").glob("step-*.ckpt"))
    assert [c.name for c in resumed] == [f"step-{ITERS + 3:09d}.ckpt"], "training continued after the loaded step"


@pytest.mark.slow
def test_mle_loss_through_train_eval_render(tmp_path: Path):
    # The loss switch reaches the model through ns-train, is saved in config.yml, and the MLE run evaluates and
    # renders like the MSE one (ns-eval and ns-render rebuild the model from that config).
    run(train_cmd(tmp_path, ITERS, "--pipeline.model.loss", "mle"), cwd=tmp_path)
    run_dir = tmp_path / "mic" / "poro-nerfacto" / "run"
    config = (run_dir / "config.yml").read_text()
    assert re.search(r"^\s+loss: mle$", config, re.M), "config.yml must record the MLE loss"
    out = run_dir / "eval.json"
    run([str(BIN / "ns-eval"), "--load-config", str(run_dir / "config.yml"), "--output-path", str(out)], cwd=run_dir)
    results = json.loads(out.read_text())["results"]
    assert 5.0 < results["psnr"] < 60.0 and 0.0 <= results["ssim"] <= 1.0
    renders = run_dir / "renders"
    run(
        [str(BIN / "ns-render"), "dataset", "--load-config", str(run_dir / "config.yml"), "--output-path",
         str(renders), "--split", "test", "--rendered-output-names", "rgb"],
        cwd=run_dir,
    )  # fmt: skip
    assert len(sorted(renders.glob("test/rgb/*"))) == 25


@pytest.mark.slow
def test_missing_data_folder_is_a_clear_error(tmp_path: Path):
    missing = tmp_path / "no_such_scene"
    cmd = train_cmd(tmp_path, 1, "--data", str(missing))
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    text = proc.stdout + proc.stderr
    assert f"--data {missing} is neither a folder nor a transforms .json file" in flat(text)


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--pipeline.model.delta0", "0", "delta0 must be a positive step length"),
        ("--pipeline.model.delta0", "-0.01", "delta0 must be a positive step length"),
        ("--pipeline.model.mle-temp", "0", "mle-temp must be >= 1.18e-38"),
    ],
)
@pytest.mark.slow
def test_bad_config_values_are_clear_errors(tmp_path: Path, flag: str, value: str, message: str):
    proc = subprocess.run(
        train_cmd(tmp_path, 1, flag, value), cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode != 0
    assert message in flat(proc.stdout + proc.stderr)


def test_unknown_background_is_a_clear_error():
    from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

    with pytest.raises(ValueError, match="background-color must be one of"):
        PoroNerfactoModelConfig(background_color="purple")  # type: ignore[arg-type]


# -- poro-plenoxels --------------------------------------------------------------------------------------------------
PLENOXELS_GROWN = 33  # the tiny run's grid: 17^3 vertices, grown to 33^3 at step 6 (exact: 32 = 2 * 16); 12 SH channels


def plenoxels_train_cmd(out: Path, iters: int, *extra: str) -> list[str]:
    grids = ("--pipeline.model.grid-resolutions", "17", str(PLENOXELS_GROWN), "--pipeline.model.grow-steps", "6",
             "--pipeline.model.tv-vertices", "4096")  # fmt: skip
    return method_train_cmd("poro-plenoxels", out, iters, *grids, *extra)


@pytest.fixture(scope="module")
def plenoxels_trained(tmp_path_factory) -> Path:
    """One short ns-train poro-plenoxels run on the bundled scene, across one growth of the grid."""
    out = tmp_path_factory.mktemp("e2e_plenoxels")
    run(plenoxels_train_cmd(out, ITERS), cwd=out)
    return out / "mic" / "poro-plenoxels" / "run"


def test_plenoxels_entry_point_registers_method():
    names = {ep.name: ep for ep in entry_points(group="nerfstudio.method_configs")}
    spec = names["poro-plenoxels"].load()
    assert spec.config.method_name == "poro-plenoxels"
    assert type(spec.config.pipeline.model).__name__ == "PoroPlenoxelsModelConfig"


@pytest.mark.slow
def test_plenoxels_checkpoint_holds_the_grown_grid_and_its_moments(plenoxels_trained: Path):
    (ckpt,) = sorted((plenoxels_trained / "nerfstudio_models").glob("step-*.ckpt"))
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert int(state["pipeline"]["_model.field.resolution"]) == PLENOXELS_GROWN
    assert state["pipeline"]["_model.field.sh_grid"].shape == (PLENOXELS_GROWN**3, 12)
    moments = state["optimizers"]["voxel_sh"]["state"][0]
    assert moments["exp_avg"].shape == (PLENOXELS_GROWN**3, 12), "the optimiser's state must follow the growth"


@pytest.mark.slow
def test_plenoxels_eval_and_render_load_the_grown_grid(plenoxels_trained: Path):
    # ns-eval and ns-render build a fresh model at the first resolution (17) and load the 33^3 checkpoint into it.
    out = plenoxels_trained / "eval.json"
    run([str(BIN / "ns-eval"), "--load-config", str(plenoxels_trained / "config.yml"), "--output-path", str(out)],
        cwd=plenoxels_trained)  # fmt: skip
    results = json.loads(out.read_text())["results"]
    assert 5.0 < results["psnr"] < 60.0 and 0.0 <= results["ssim"] <= 1.0
    renders = plenoxels_trained / "renders"
    run(
        [str(BIN / "ns-render"), "dataset", "--load-config", str(plenoxels_trained / "config.yml"), "--output-path",
         str(renders), "--split", "test", "--rendered-output-names", "rgb", "depth"],
        cwd=plenoxels_trained,
    )  # fmt: skip
    assert len(sorted(renders.glob("test/rgb/*"))) == 25 and len(sorted(renders.glob("test/depth/*"))) == 25


@pytest.mark.slow
def test_plenoxels_resume_past_the_growth_and_mle(plenoxels_trained: Path, tmp_path: Path):
    # Resuming loads the grown grid and its optimiser state into a trainer set up at 17^3 and trains on; the MLE
    # loss switch reaches the voxel model as it reaches poro-nerfacto's.
    ckpt_dir = plenoxels_trained / "nerfstudio_models"
    out = tmp_path / "resumed"
    run(plenoxels_train_cmd(out, ITERS + 3, "--load-dir", str(ckpt_dir), "--pipeline.model.loss", "mle"), cwd=tmp_path)
    (resumed,) = sorted((out / "mic" / "poro-plenoxels" / "run" / "nerfstudio_models").glob("step-*.ckpt"))
    assert resumed.name == f"step-{ITERS + 2:09d}.ckpt"
    state = torch.load(resumed, map_location="cpu", weights_only=True)
    assert int(state["pipeline"]["_model.field.resolution"]) == PLENOXELS_GROWN
