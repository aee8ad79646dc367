"""Tier 4, wiring: the frame-time benchmark (benchmarks/bench_render.py) times the model's own steps and leaves the
model as it found it.

The model is the one of tests/test_model.py (set up as ns-train does, with an analytic ball for a field), rendered
through nerfstudio's ``get_outputs_for_camera`` as the viewer renders. No time is asserted, only what is measured:
every step is timed, the timers change no output, and the model's methods are its own again afterwards.
"""

from __future__ import annotations

import torch

from nerfstudio.cameras.cameras import Cameras, CameraType

from benchmarks import bench_render
from poro_nerfstudio.models import diagnostics
from tests.models.test_poro_nerfacto import BallField, fill_grid, make_model


def small_camera(size: int = 24) -> Cameras:
    """A pinhole camera at radius 4 looking at the origin (OpenGL: -z forward), ``size`` x ``size`` pixels."""
    c2w = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 4.0], [0.0, -1.0, 0.0, 0.0]])  # looks along -y
    return Cameras(camera_to_worlds=c2w[None], fx=float(size), fy=float(size), cx=size / 2, cy=size / 2,
                   width=size, height=size, camera_type=CameraType.PERSPECTIVE)  # fmt: skip


def test_every_step_is_timed_and_the_model_is_left_as_it_was():
    model = make_model(BallField())
    fill_grid(model, updates=4)
    model.eval()
    camera = small_camera()
    before = bench_render.render(model, camera)["rgb"]
    assert before.shape == (24, 24, 3) and (before < 0.99).any()  # the ball is in view
    originals = (model.march, model.select_and_evaluate, model.composite, model.field.colour_logits,
                 diagnostics.sample_counts, diagnostics.export_outputs)  # fmt: skip
    result = bench_render.measure(model, camera, repeats=2)
    assert len(result["times"]) == 2 and result["rays"] == 24 * 24
    assert set(result["steps"]) == set(bench_render.STEPS)
    assert all(v > 0 for v in result["steps"].values()), result["steps"]  # each step ran under its timer
    assert sum(result["steps"].values()) <= result["wrapped_frame_s"] * 1.001
    assert "march" not in vars(model) and "colour_logits" not in vars(model.field)  # the instance shadows are gone
    after = (model.march, model.select_and_evaluate, model.composite, model.field.colour_logits,
             diagnostics.sample_counts, diagnostics.export_outputs)  # fmt: skip
    assert after == originals
    assert torch.equal(bench_render.render(model, camera)["rgb"], before)


def test_report_names_the_frame_and_the_steps():
    result = {"times": [0.5, 0.4, 0.6], "rays": 40000, "wrapped_frame_s": 0.5, "marched_per_ray": 6.4,
              "evaluated_per_ray": 6.1, "outputs": ["rgb", "depth"],
              "steps": {k: 0.05 for k in bench_render.STEPS}}  # fmt: skip
    facts = {"commit": "abc", "command": "python -m benchmarks.bench_render"}
    text = bench_render.report(result, facts, "cfg.yml", "test camera 0 at 200x200")
    assert "| 40000 | 0.500 | 0.400 | 0.600 | 2.00 | 80000 | 6.40 | 6.10 |" in text
    assert "| the rest (chunking, concatenation, ray generation) | 0.2000 | 40.0 |" in text


def test_a_viewer_state_renders_as_the_viewers_thread_and_scores_the_preview():
    model = make_model(BallField(sharpness=60.0))
    fill_grid(model, updates=4)
    model.eval()
    camera = small_camera(40)
    moving = bench_render.measure(model, camera, repeats=1, viewer_state="low_move")
    resting = bench_render.measure(model, camera, repeats=1, viewer_state="high")
    exact = bench_render.measure(model, camera, repeats=1)
    assert resting["psnr_vs_exact"] == float("inf") and exact["psnr_vs_exact"] is None
    assert 20 < moving["psnr_vs_exact"] < float("inf")  # the coarser march changes the frame, a little
    assert moving["marched_per_ray"] < 0.6 * exact["marched_per_ray"]
    text = bench_render.report(moving, {"commit": "abc"}, "cfg.yml", "a camera")
    assert "state `low_move`; PSNR of its rgb against the exact frame:" in text
    bake = moving["bake"]  # the ball's cells fit the default budget: the warm-up frame baked them all
    assert bake is not None and bake["cells"] == moving["occupied_cells"] == int(model.occupancy_grid.binaries.sum())
    assert bake["vertices"] == bake["cells"] * (bake["subdivisions"] + 1) ** 3
    assert f"The field baked in the warm-up frame: {bake['cells']:,} occupied cells" in text
    assert resting["bake"] is None and "baked" not in bench_render.report(resting, {"commit": "abc"}, "cfg.yml", "x")


def test_a_moving_frame_without_a_bake_says_so_and_how_many_cells_are_occupied():
    model = make_model(BallField(sharpness=60.0), viewer_bake_vertices=1000)  # fewer than the ball's cells need
    fill_grid(model, updates=4)
    model.eval()
    moving = bench_render.measure(model, small_camera(24), repeats=1, viewer_state="low_move")
    cells = int(model.occupancy_grid.binaries.sum())
    assert moving["bake"] is None and moving["occupied_cells"] == cells and cells * 27 > 1000
    assert f"No bake: {cells:,} occupied cells" in bench_render.report(moving, {"commit": "abc"}, "cfg.yml", "x")
