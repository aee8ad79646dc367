"""A device bug that only a GPU would show, caught on the CPU: every tensor the models create is on their device.

The model lives on the CPU while torch's default device is ``meta`` (``with torch.device("meta")``): a tensor that
the code creates without naming a device (``torch.tensor([...])``, ``torch.arange(n)``) lands on meta, and the first
op that mixes it with the model's tensors raises, where on CUDA it would raise "Expected all tensors to be on the
same device". The run covers what a GPU user meets: the training callbacks (the occupancy grid's update), a training
step (forward, metrics, losses, backward), an eval image with its metrics, the viewer's moving and resting frames and
a checkpoint's round trip; for a bounded scene (normals), an unbounded one around its subject (contraction, shell,
distortion loss, sample budget, the unseen-view prior's poses and patches) and poro-plenoxels' voxel field (trilinear
gathers, total variation, growth).
"""

from __future__ import annotations

import io
from types import SimpleNamespace

import pytest
import torch

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation

from benchmarks.bench_render import on_viewer_thread
from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY, SCENE_NEAR_KEY, SCENE_REGION_KEY, SCENE_SPREAD_KEY
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig
from poro_nerfstudio.models.poro_plenoxels import PoroPlenoxelsModelConfig
from tests.benchmarks.test_bench_render import small_camera
from tests.models.test_poro_nerfacto import camera_rays
from tests.models.test_unseen_view_prior import ring_cameras

BOUNDED = {SCENE_BOUNDED_KEY: True}
UNBOUNDED = {SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], SCENE_NEAR_KEY: 0.3,
             SCENE_SPREAD_KEY: 0.5}  # fmt: skip


def build(kind: str):
    scene_box = SceneBox(aabb=torch.tensor([[-1.5] * 3, [1.5] * 3]))
    if kind == "plenoxels":
        cfg = PoroPlenoxelsModelConfig(grid_resolutions=(9, 17), grow_steps=(1,), tv_vertices=64)
        metadata = BOUNDED
    else:
        cfg = PoroNerfactoModelConfig(log2_hashmap_size=12, grid_resolution=16, eval_num_rays_per_chunk=256,
                                      viewer_bake_vertices=2**16, viewer_preview_step=2.0)
        metadata = BOUNDED if kind == "bounded" else UNBOUNDED
    return cfg.setup(scene_box=scene_box, num_train_data=4, metadata=metadata)


def assert_on_cpu(*results: dict) -> None:
    """Every tensor in the results (nested dicts included) is on the model's device, none on meta."""
    for result in results:
        for key, value in result.items():
            if isinstance(value, dict):
                assert_on_cpu(value)
            elif isinstance(value, torch.Tensor):
                assert value.device.type == "cpu", f"{key} is on {value.device}"


def train_steps(model, rays: RayBundle, image: torch.Tensor, train_cameras: Cameras, steps: int = 2) -> None:
    pipeline = SimpleNamespace(datamanager=SimpleNamespace(train_dataset=SimpleNamespace(cameras=train_cameras)))
    callbacks = model.get_training_callbacks(TrainingCallbackAttributes(optimizers=None, grad_scaler=None, trainer=None,
                                                                        pipeline=pipeline))
    model.train()
    for step in range(steps):
        for callback in callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        outputs = model.get_outputs(rays)
        batch = {"image": image}
        metrics = model.get_metrics_dict(outputs, batch)
        losses = model.get_loss_dict(outputs, batch, metrics)
        sum(losses.values()).backward()
        assert_on_cpu(outputs, metrics, losses)


def render_everything(model, camera, batch) -> None:
    model.eval()
    outputs = model.get_outputs_for_camera(camera)
    metrics, images = model.get_image_metrics_and_images(outputs, batch)
    assert_on_cpu(outputs, images)
    for state in ("low_move", "high"):
        def frame():
            with torch.device("meta"):  # the default device is per thread: set it on the render thread too
                return model.get_outputs_for_camera(camera)

        assert_on_cpu(on_viewer_thread(frame, state))
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    buffer.seek(0)
    model.load_state_dict(torch.load(buffer, map_location="cpu", weights_only=True))
    model.update_to_step(10)


def on_the_cpu(fn):
    """``fn`` with torch's default device back on the CPU: for nerfstudio's ray generation and torchmetrics' metrics,
    which create tensors on the default device (their code, not this project's; the model and cameras here are on the
    CPU)."""

    def run(*args, **kwargs):
        with torch.device("cpu"):
            return fn(*args, **kwargs)

    return run


@pytest.mark.parametrize("kind", ["bounded", "unbounded", "plenoxels"])
def test_no_tensor_is_created_off_the_models_device(kind, monkeypatch):
    monkeypatch.setattr(Cameras, "generate_rays", on_the_cpu(Cameras.generate_rays))
    torch.manual_seed(0)
    model = build(kind)
    monkeypatch.setattr(type(model.psnr), "forward", on_the_cpu(type(model.psnr).forward))
    monkeypatch.setattr(model, "ssim", on_the_cpu(model.ssim))
    rays, image = camera_rays(8), torch.rand(64, 3)
    camera, batch = small_camera(16), {"image": torch.rand(16, 16, 3)}
    train_cameras = ring_cameras()  # on the CPU, as the datamanager's are
    with torch.device("meta"):
        train_steps(model, rays, image, train_cameras)
        if kind == "unbounded":
            assert model.unseen_sampler is not None  # the prior ran in those steps
        with torch.no_grad():
            render_everything(model, camera, batch)


def test_the_check_finds_a_tensor_created_without_a_device():
    """The mechanism itself: a CPU constant made without a device, mixed with the model's tensors, raises."""
    x = torch.ones(3, device="cpu")
    with torch.device("meta"), pytest.raises((RuntimeError, NotImplementedError)):
        (x * torch.tensor([1.0, 2.0, 3.0])).sum().item()
