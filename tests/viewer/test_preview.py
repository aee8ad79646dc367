"""Tier 2, the viewer's moving frames: which frame the viewer asks for (poro_nerfstudio/viewer/render_thread.py), and the
coarser preview the model renders for it (PoroNerfactoModel.get_outputs_for_camera).

The viewer's render thread is nerfstudio's own ``RenderStateMachine`` class, built without its viewer (the attributes
the model reads are set by hand: ``benchmarks.bench_render.on_viewer_thread``), so the thread check is the one a real
viewer passes. References: the exact render
(the resting frame must be it, bit for bit, and the preview must not leak into the next exact render) and, for the
preview's quadrature, the closed-form transmittance of a constant field, ``exp(-(L / delta0) softplus(a))``; for
the interrupt, nerfstudio's own line tracer and ``check_interrupt`` installed as its ``_render_img`` installs them.
"""

from __future__ import annotations

import math
import sys
import threading

import pytest
import torch
from torch import Tensor

from benchmarks.bench_render import on_viewer_thread as in_render_thread
from poro_nerfstudio.viewer import preview as viewer_preview
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.viewer.projected_march import PinholeImage
from poro_nerfstudio.viewer.render_thread import ViewerFrame, current_viewer_frame
from tests.benchmarks.test_bench_render import small_camera
from tests.models.test_poro_nerfacto import BOX, DELTA0, BallField, fill_grid, make_model


def test_no_viewer_frame_outside_the_viewers_render_threads():
    assert current_viewer_frame() is None
    other = {}
    thread = threading.Thread(target=lambda: other.update(frame=current_viewer_frame()))
    thread.start()
    thread.join()
    assert other == {"frame": None}


@pytest.mark.parametrize("state, moving", [("low_move", True), ("low_static", True), ("high", False)])
def test_the_render_threads_state_and_shown_outputs_are_read(state, moving):
    frame = in_render_thread(current_viewer_frame, state, output="depth", split="normals")
    assert frame == ViewerFrame(moving=moving, shown=frozenset({"depth", "normals"}))
    assert in_render_thread(current_viewer_frame, state).shown == {"rgb"}  # no split view: its output is not shown


def test_a_render_thread_without_the_attributes_read_gives_no_frame():
    assert in_render_thread(current_viewer_frame, "low_move", panel=False) is None


def exact_and_preview(model, camera, state: str = "low_move", output: str = "rgb"):
    """The exact render (main thread), and ``state``'s frame on one viewer thread, which then renders the resting
    frame too, as the viewer's long-lived thread goes from moving to resting: that one must be the exact render."""

    def frames():
        first = model.get_outputs_for_camera(camera)
        threading.current_thread().state = "high"
        return first, model.get_outputs_for_camera(camera)

    with torch.no_grad():
        exact = model.get_outputs_for_camera(camera)
        preview, resting = in_render_thread(frames, state, output=output)
    for key in exact:
        assert torch.equal(resting[key], exact[key]), f"{key}: the preview leaked into the viewer thread's next frame"
    return exact, preview


@pytest.fixture(scope="module")
def ball_model():
    model = make_model(BallField(sharpness=60.0))
    fill_grid(model, updates=8)
    model.eval()
    return model


def test_the_resting_frame_is_the_exact_render(ball_model):
    exact, resting = exact_and_preview(ball_model, small_camera(), state="high")
    assert resting.keys() == exact.keys()
    for key in exact:
        assert torch.equal(resting[key], exact[key]), key


def test_a_moving_frame_marches_twice_as_coarse_and_keeps_the_outputs(ball_model):
    assert ball_model.viewer_preview_step == 2.0  # the bounded default
    exact, preview = exact_and_preview(ball_model, small_camera(40))  # the ball: ~40 pixels
    assert preview.keys() == exact.keys()  # the viewer's "Output type" list does not change between frames
    marched_exact, marched_preview = exact["marched_samples_per_ray"].sum(), preview["marched_samples_per_ray"].sum()
    assert 0.4 < float(marched_preview / marched_exact) < 0.6
    hit = exact["accumulation"] > 0.5
    assert hit.sum() > 20
    assert (preview["accumulation"][hit] - exact["accumulation"][hit]).abs().max() < 0.05
    assert (preview["rgb"] - exact["rgb"]).abs().mean() < 0.01
    assert torch.isnan(preview["normals"]).all()  # not shown: skipped (they cost six field evaluations per ray)
    assert not torch.isnan(exact["normals"]).any()


def test_a_moving_frame_that_shows_the_normals_computes_them(ball_model):
    _, preview = exact_and_preview(ball_model, small_camera(), output="normals")
    assert not torch.isnan(preview["normals"]).any()


def test_a_preview_step_of_one_renders_moving_frames_exactly():
    model = make_model(BallField(sharpness=60.0), viewer_preview_step=1.0, viewer_bake_vertices=0)
    fill_grid(model, updates=8)
    model.eval()
    exact, preview = exact_and_preview(model, small_camera(), output="normals")
    for key in exact:
        assert torch.equal(preview[key], exact[key]), key


def test_a_moving_frame_looks_up_the_bake_and_is_close_to_the_exact_frame(ball_model):
    """The ball's logit is a cone in ``|x - c|``, not trilinear: the bake differs from the field between its
    vertices, so the frame changes, by little (the sub-lattice is ~3 delta0 apart)."""
    model = make_model(BallField(sharpness=60.0), viewer_preview_step=1.0)
    fill_grid(model, updates=8)
    model.eval()
    exact, preview = exact_and_preview(model, small_camera(40))
    assert model._volume is not None and model._volume.subdivisions == 4
    assert not torch.equal(preview["accumulation"], exact["accumulation"])
    assert (preview["rgb"] - exact["rgb"]).abs().mean() < 2e-3
    assert (preview["accumulation"] - exact["accumulation"]).abs().max() < 0.05


def test_the_image_march_and_its_own_rays_change_the_frame_by_rounding_only(ball_model, monkeypatch):
    """The one-chunk path (pinhole_rays, march_image) against the chunked one (nerfstudio's rays, march_rays), both
    looking the bake up: the same frame up to float32 rounding of the rays."""
    camera = small_camera(40)
    one_chunk = in_render_thread(lambda: ball_model.get_outputs_for_camera(camera), "low_move")
    monkeypatch.setattr(PinholeImage, "from_camera", classmethod(lambda cls, camera: None))
    chunked = in_render_thread(lambda: ball_model.get_outputs_for_camera(camera), "low_move")
    assert one_chunk.keys() == chunked.keys()
    assert chunked["accumulation"].max() > 0.9
    for key in ("rgb", "accumulation", "depth"):
        torch.testing.assert_close(one_chunk[key], chunked[key], rtol=0, atol=1e-4)


def test_the_bake_is_reused_until_the_grid_changes_and_its_cost_has_passed(monkeypatch):
    model = make_model(BallField(sharpness=60.0))
    fill_grid(model, updates=8)
    model.eval()
    frame = lambda: in_render_thread(lambda: model.get_outputs_for_camera(small_camera(8)), "low_move")  # noqa: E731
    keys = set(model.state_dict())
    frame()
    first = model._volume
    frame()
    assert model._volume is first  # grid unchanged
    fill_grid(model, updates=1)  # the grid's update replaces its binaries
    monkeypatch.setattr(viewer_preview, "REBAKE_AFTER", 1e9)
    frame()
    assert model._volume is first  # stale, but its cost has not passed yet
    monkeypatch.setattr(viewer_preview, "REBAKE_AFTER", 0.0)
    frame()
    assert model._volume is not first and model._volume.is_current()
    assert set(model.state_dict()) == keys  # the bake is never saved
    in_render_thread(lambda: model.get_outputs_for_camera(small_camera(8)), "high")
    assert model._volume.is_current()  # the resting frame neither uses nor retakes it


def test_no_bake_when_the_budget_is_too_small_or_the_grid_is_off():
    for config in (dict(viewer_bake_vertices=1000), dict(viewer_bake_vertices=0), dict(skip_empty_space=False)):
        model = make_model(BallField(sharpness=60.0), **config)
        fill_grid(model, updates=8)
        model.eval()
        in_render_thread(lambda: model.get_outputs_for_camera(small_camera(8)), "low_move")
        assert getattr(model, "_volume", None) is None, config


class ConstantField(BallField):
    """The same logit everywhere: transmittance over a length ``L`` is ``exp(-(L / delta0) softplus(a))``."""

    def __init__(self, logit: float) -> None:
        super().__init__()
        self.logit = logit

    def logits_and_features(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        return torch.full(positions.shape[:-1], self.logit), positions


def test_the_preview_is_a_coarser_quadrature_of_the_same_optical_depth():
    """The preview's steps are twice as long and its weights still normalise by delta0: each ray's accumulation
    matches the closed form through the box. (Normalising by the step instead halves every optical depth.)"""
    softplus = 0.7 * DELTA0 / (2 * BOX)  # optical depth ~0.7 straight through the box
    model = make_model(ConstantField(math.log(math.expm1(softplus))), skip_empty_space=False)
    model.eval()
    camera = small_camera(12)
    exact, preview = exact_and_preview(model, camera)
    rays = camera.generate_rays(camera_indices=0)
    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    t_min, t_max, hit = ray_aabb_intersect(o, d, torch.tensor([-BOX] * 3 + [BOX] * 3))
    length = torch.where(hit, t_max - t_min.clamp(min=model.near_plane), torch.zeros_like(t_max))
    expected = 1.0 - torch.exp(-length / DELTA0 * softplus)
    assert expected.max() > 0.4
    for outputs, steps in ((exact, 1), (preview, 2)):
        got = outputs["accumulation"].reshape(-1)
        # a ray's last step may be cut at the box, or run past it by up to one step of the march
        assert (got - expected).abs().max() < steps * 1.1 * softplus, (steps, (got - expected).abs().max())


def test_viewer_frames_render_on_one_torch_thread_and_leave_the_main_threads_setting(ball_model):
    main_threads = torch.get_num_threads()

    def frame():
        torch.set_num_threads(2)  # a fresh render thread may start with more
        ball_model.get_outputs_for_camera(small_camera(8))
        return torch.get_num_threads()

    try:
        assert in_render_thread(frame, "high") == 1
        assert in_render_thread(frame, "low_move") == 1
        torch.set_num_threads(2)
        ball_model.get_outputs_for_camera(small_camera(8))  # not a viewer frame: the main thread's setting stays
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(main_threads)  # the global default for threads started later is set back too


def _under_the_viewers_tracer(fn, state: str = "high"):
    """``fn(thread)`` on a render thread inside nerfstudio's own ``SetTrace(thread.check_interrupt)``, as
    ``RenderStateMachine._render_img`` calls the model; returns (fn's result or the exception it raised, the trace
    function installed on the thread right after fn, inside the block)."""
    from nerfstudio.viewer_legacy.server import viewer_utils

    def run():
        thread = threading.current_thread()
        thread.interrupt_render_flag = False
        with viewer_utils.SetTrace(thread.check_interrupt):
            try:
                result = fn(thread)
            except viewer_utils.IOChangeException as error:
                result = error
            return result, sys.gettrace(), thread.check_interrupt

    return in_render_thread(run, state)


def test_the_viewers_line_tracer_is_off_inside_the_model_and_restored_after(ball_model):
    """Inside the model's steps no trace function runs (the per-line tracer costs a Python call per line); the
    frame is the exact render; the tracer is back on the thread after the frame, for nerfstudio's own lines."""
    seen = []
    march = ball_model.march

    def spy(*args, **kwargs):
        seen.append(sys.gettrace())
        return march(*args, **kwargs)

    ball_model.march = spy
    try:
        with torch.no_grad():
            exact = ball_model.get_outputs_for_camera(small_camera())
            seen.clear()
            for state in ("high", "low_move"):
                (outputs, after, tracer) = _under_the_viewers_tracer(
                    lambda _: ball_model.get_outputs_for_camera(small_camera()), state)
                assert after == tracer, "the viewer's tracer was not restored"
                if state == "high":
                    for key in exact:
                        assert torch.equal(outputs[key], exact[key]), key
    finally:
        del ball_model.march
    assert seen and all(t is None for t in seen), seen


def test_an_interrupt_abandons_the_frame_at_the_next_chunk(ball_model):
    """The viewer asks to abandon the resting frame (the camera moved) while its first chunk renders: the next chunk
    raises nerfstudio's IOChangeException before rendering, the flag is cleared, the tracer is back."""
    from nerfstudio.viewer_legacy.server import viewer_utils

    chunks = []
    march, chunk = ball_model.march, ball_model.config.eval_num_rays_per_chunk

    def frame(thread):
        def first_chunk_moves_the_camera(*args, **kwargs):
            chunks.append(1)
            thread.interrupt_render_flag = True  # what RenderStateMachine.action does on a move during "high"
            return march(*args, **kwargs)

        ball_model.march = first_chunk_moves_the_camera
        with torch.no_grad():
            return ball_model.get_outputs_for_camera(small_camera(16))  # 256 rays: 4 chunks of 64

    ball_model.config.eval_num_rays_per_chunk = 64
    try:
        result, after, tracer = _under_the_viewers_tracer(frame)
    finally:
        del ball_model.march
        ball_model.config.eval_num_rays_per_chunk = chunk
    assert isinstance(result, viewer_utils.IOChangeException)
    assert len(chunks) == 1  # abandoned at the second chunk's check, not after the whole frame
    assert after == tracer
    assert tracer.__self__.interrupt_render_flag is False  # cleared, as nerfstudio's check clears it


def test_another_tracer_is_left_on():
    """A debugger's or coverage tool's tracer on a render thread is not the viewer's: it stays on in the model."""
    from poro_nerfstudio.viewer.render_thread import interrupts_between_chunks

    def foreign(frame, event, arg):
        return None

    def run():
        sys.settrace(foreign)
        try:
            with interrupts_between_chunks() as bypassed:
                return bypassed, sys.gettrace()
        finally:
            sys.settrace(None)

    assert in_render_thread(run, "high") == (False, foreign)


@pytest.mark.parametrize("fps, expected", [(12.0, 12.0), (0.0, 30)])
def test_the_preview_frame_rate_is_set_on_the_render_thread_and_sizes_nerfstudios_preview(fps, expected):
    """nerfstudio's own sizing rule (``_calculate_image_res``, with its 100,000 rays/s when no writer has measured
    any) reads the rate the model set: 90 px high at 12 frames/s, 60 at nerfstudio's 30."""
    from nerfstudio.viewer.render_state_machine import RenderStateMachine

    model = make_model(BallField(), viewer_preview_fps=fps)
    fill_grid(model, updates=4)
    model.eval()

    def frame():
        thread = threading.current_thread()
        thread.target_fps, thread.viewer.control_panel.max_res = 30, 512  # as RenderStateMachine.__init__ sets them
        with torch.no_grad():
            model.get_outputs_for_camera(small_camera())
        return thread.target_fps, RenderStateMachine._calculate_image_res(thread, 1.0)

    target, (height, width) = in_render_thread(frame, "low_move")
    assert target == expected and height == width == int(round((100_000 / expected) ** 0.5, -1))
    assert not hasattr(threading.current_thread(), "target_fps")  # the main thread is left alone
