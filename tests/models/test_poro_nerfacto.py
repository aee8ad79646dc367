"""Tier 2-3, the model's skipping: early termination and the occupancy grid change the image by a bounded amount.

The model is built as ns-train builds it (``PoroNerfactoModelConfig.setup`` on the Blender scene box), then its
learnt field is replaced by an analytic one, :class:`BallField`: a ball of rho = 1 in empty space, with a smooth
shell and a colour that varies with position and direction. That makes the true image known in shape, the skipped
mass computable, and the tests independent of training.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.scene_box import SceneBox

from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY, SCENE_NEAR_KEY, SCENE_REGION_KEY, SCENE_SPREAD_KEY, SURROUND_SPREAD
from poro_nerfstudio.sampling.geometry import ray_aabb_intersect
from poro_nerfstudio.rendering.losses import reference_mle_loss
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

BOX = 1.5  # the Blender scene box, [-1.5, 1.5]^3
DELTA0 = 2 * BOX * math.sqrt(3) / 512  # the model's default delta0 on that box: 0.0101


class BallField(nn.Module):
    """An analytic porosity field: logit ``a(x) = k (r0 - |x - c|)``, colour logits from position and direction.

    ``k`` sets the shell: rho = sigmoid(a) falls from 0.5 at the surface to 0.01 (the grid's threshold) at
    ``4.6 / k`` outside it. The geometry features are the position itself, so the colour head is a fixed linear map.
    """

    def __init__(self, centre=(0.2, -0.1, 0.05), radius: float = 0.3, sharpness: float = 200.0) -> None:
        super().__init__()
        self.register_buffer("centre", torch.tensor(centre))
        self.radius, self.sharpness = radius, sharpness

    def logits_and_features(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        r = (positions - self.centre).norm(dim=-1)
        return self.sharpness * (self.radius - r), positions

    def logits(self, positions: Tensor) -> Tensor:
        return self.logits_and_features(positions)[0]

    def rho(self, positions: Tensor) -> Tensor:
        return torch.sigmoid(self.logits(positions))

    def colour_logits(self, geo_features: Tensor, directions: Tensor, camera_indices=None) -> Tensor:
        return 4.0 * (geo_features - self.centre) + directions

    def set_active_levels(self, levels) -> None:
        """The model's ``update_to_step`` sets the hash grid's level window; an analytic field has no levels."""


def make_model(field: nn.Module, **config) -> torch.nn.Module:
    """A poro-nerfacto model on the Blender box, as ns-train sets it up, with ``field`` in place of the hash grid."""
    scene_box = SceneBox(aabb=torch.tensor([[-BOX] * 3, [BOX] * 3]))
    cfg = PoroNerfactoModelConfig(**config)
    model = cfg.setup(scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: True})
    model.field = field
    return model


def camera_rays(num: int, seed: int = 0) -> RayBundle:
    """``num`` x ``num`` rays of a pinhole camera at radius 4 looking at the origin (a Blender-like view)."""
    origin = torch.tensor([0.0, -4.0, 0.5])
    forward = -origin / origin.norm()
    right = torch.linalg.cross(forward, torch.tensor([0.0, 0.0, 1.0]))
    right = right / right.norm()
    up = torch.linalg.cross(right, forward)
    s = torch.linspace(-0.35, 0.35, num)  # about a 39-degree field of view: the box fills the image
    u, v = torch.meshgrid(s, s, indexing="xy")
    d = forward + u[..., None] * right + v[..., None] * up
    d = (d / d.norm(dim=-1, keepdim=True)).reshape(-1, 3)
    n = d.shape[0]
    return RayBundle(
        origins=origin.expand(n, 3).clone(),
        directions=d,
        pixel_area=torch.full((n, 1), 1e-6),
        camera_indices=torch.zeros(n, 1, dtype=torch.long),
    )


def render(model, rays: RayBundle, training: bool, seed: int = 0) -> dict:
    """One forward pass, in training mode (jittered, two-pass) or eval mode, with a fixed jitter seed."""
    model.train(training)
    torch.manual_seed(seed)
    with torch.set_grad_enabled(training):
        out = model.get_outputs(rays)
    return {k: v.detach() for k, v in out.items() if isinstance(v, Tensor)}


def fill_grid(model, updates: int = 32) -> None:
    """Warm-up updates of the occupancy grid from the analytic field (every cell, jittered, EMA of the max)."""
    torch.manual_seed(1)
    for step in range(updates):
        model.occupancy_grid.update(step=step, rho_fn=model.field.rho, warmup_steps=10**9)


@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
@pytest.mark.parametrize("sharpness", [20.0, 200.0])
def test_early_termination_changes_composites_by_at_most_eps(training: bool, sharpness: float):
    # Dropping the samples after T < eps removes at most T_cut * |c - background| <= eps of colour per channel and
    # T_cut <= eps of accumulation: 1e-4 is the bound the issue asks for, no slack added.
    eps = 1e-4
    field = BallField(sharpness=sharpness)
    with_et = make_model(field, early_stop_eps=eps, max_samples_per_ray=0)  # no budget: termination alone
    without = make_model(field, early_stop_eps=0.0, max_samples_per_ray=0)
    fill_grid(with_et)
    without.occupancy_grid.load_state_dict(with_et.occupancy_grid.state_dict())
    rays = camera_rays(48)
    a, b = render(with_et, rays, training), render(without, rays, training)
    assert torch.equal(a["marched_samples_per_ray"], b["marched_samples_per_ray"]), "same jitter, same march"
    dropped = (b["samples_per_ray"] - a["samples_per_ray"]).sum().item()
    assert dropped > 0.3 * b["samples_per_ray"].sum().item(), "the opaque ball must make early termination bite"
    assert (a["rgb"] - b["rgb"]).abs().max().item() <= eps
    assert (a["accumulation"] - b["accumulation"]).abs().max().item() <= eps
    assert b["accumulation"].max().item() > 1 - 1e-6, "some rays must hit the ball and become opaque"


@pytest.mark.parametrize(
    ("sharpness", "max_tol", "mean_tol"),
    [
        # A soft shell (rho from 0.5 to 0.01 over 0.023, 2.3 steps): a ray grazing it crosses several steps whose
        # rho is just below the grid's 0.01 threshold, in cells the grid calls empty, and loses their mass; that is
        # what the threshold means. Measured: max |rgb diff| 1.1e-2 (max |acc diff| 1.6e-2) on a few grazing
        # pixels, mean 1.8e-5. Tolerances about 2-5x those.
        (200.0, 3e-2, 1e-4),
        # A sharp surface, as training makes (shell 0.005 thick, half a step): measured max 5.2e-5, mean 1.6e-7.
        (1000.0, 5e-4, 2e-6),
    ],
)
def test_skipping_matches_uniform_sampling_on_a_mostly_empty_scene(sharpness: float, max_tol: float, mean_tol: float):
    # A ball of radius 0.3 in the 3-unit box: 0.4% of its volume. The grid (64^3 cells of 0.047, 32 warm-up
    # updates) keeps the cells where rho reaches the threshold min(0.01, mean occupancy).
    field = BallField(sharpness=sharpness)
    skipping = make_model(field, max_samples_per_ray=0)
    uniform = make_model(field, skip_empty_space=False, early_stop_eps=0.0, max_samples_per_ray=0)
    fill_grid(skipping)
    rays = camera_rays(64)
    a, b = render(skipping, rays, training=False), render(uniform, rays, training=False)
    assert b["accumulation"].max().item() > 0.999 and b["accumulation"].min().item() < 1e-6, "ball and empty pixels"
    rgb_err = (a["rgb"] - b["rgb"]).abs()
    assert rgb_err.max().item() <= max_tol
    assert rgb_err.mean().item() <= mean_tol
    assert (a["accumulation"] - b["accumulation"]).abs().max().item() <= 2 * max_tol
    # Far fewer samples: uniform marches every delta0 step inside the box, 276 per ray on average here; skipping
    # keeps under one (0.4-0.7 measured: most rays miss the ball, and early termination stops the rest).
    assert b["samples_per_ray"].mean().item() > 200
    assert a["samples_per_ray"].mean().item() < b["samples_per_ray"].mean().item() / 50


def test_uniform_sampling_does_not_touch_the_grid():
    model = make_model(BallField(), skip_empty_space=False)
    before = {k: v.clone() for k, v in model.occupancy_grid.state_dict().items()}
    (callback,) = [c for c in model.get_training_callbacks(None) if c.func.__name__ == "update_occupancy_grid"]
    for step in range(40):
        callback.run_callback_at_location(step, callback.where_to_run[0])
    after = model.occupancy_grid.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize("bounded, spread", [(True, 0.31), (False, 0.31), (False, 0.017)])
def test_per_scene_defaults(bounded, spread):
    """What the config docstring's table promises, resolved from the data's bounded flag and axis spread (0.31:
    dtu_scan65's, cameras around the subject; 0.017: horns', facing it)."""
    scene_box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    metadata = {SCENE_BOUNDED_KEY: bounded, SCENE_SPREAD_KEY: spread}
    model = PoroNerfactoModelConfig().setup(scene_box=scene_box, num_train_data=4, metadata=metadata)
    cone = 1 / 256 if spread >= SURROUND_SPREAD else 1 / 32
    expected = (
        dict(background_color="white", min_weight=0.0, distortion_loss_mult=0.0, cone_angle=0.0, levels=1, shell=0.0)
        if bounded
        else dict(background_color="random", min_weight=1e-3, distortion_loss_mult=0.01, cone_angle=cone, levels=4,
                  shell=1 / 32 if cone < 1 / 32 else 0.0)  # 0: the shell's steps equal the cube's (no third phase)
    )
    assert model.max_samples_per_ray == (0 if bounded else 48)
    assert model.settings.unseen_patches == (4 if not bounded and spread >= SURROUND_SPREAD else 0)  # the prior
    assert model.field.level_weights is None  # coarse-to-fine hash levels: off for every scene by default
    assert model.eval_normals == bounded  # export outputs: off where whole-image renders are the slow part
    assert model.field.encoding.max_res == (1024 if bounded else 512)
    got = dict(background_color=model.background_color, min_weight=model.min_weight,
               distortion_loss_mult=model.distortion_loss_mult, cone_angle=model.cone_angle,
               levels=model.occupancy_grid.levels, shell=model.shell_cone_angle)  # fmt: skip
    assert got == expected
    assert (model.field.spatial_distortion is None) == bounded
    assert model.field.embedding_appearance is None  # off for every scene by default
    assert PoroNerfactoModelConfig(use_appearance_embedding=True).setup(
        scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: bounded}
    ).field.embedding_appearance.weight.shape == (4, 32)


def test_random_background_trains_and_renders_black():
    """'random': one fresh colour per ray in training (prediction and target), black in evaluation."""
    model = make_model(BallField(), background_color="random")
    model.train()
    a, b = model.background(5, torch.device("cpu")), model.background(5, torch.device("cpu"))
    assert a.shape == (5, 3) and not torch.equal(a, b) and ((a >= 0) & (a <= 1)).all()
    model.eval()
    assert torch.equal(model.background(5, torch.device("cpu")), torch.zeros(5, 3))


def test_unbounded_field_and_grid_follow_the_focus_region():
    """The datamanager's region, not the parser's box, is what contraction leaves as it is and the grid's inner level."""
    scene_box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    region = torch.tensor([[3.0, 4.0, 5.0], [5.0, 6.0, 7.0]])
    model = PoroNerfactoModelConfig(focus_margin=1.0).setup(
        scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: region}
    )
    points = torch.tensor([[4.0, 5.0, 6.0], [5.0, 6.0, 7.0], [3.0, 4.0, 5.0], [0.0, 0.0, 0.0]])
    got = model.field.normalize_positions(points)
    torch.testing.assert_close(got[0], torch.full((3,), 0.5))
    torch.testing.assert_close(got[1], torch.full((3,), 0.75))  # the region's corner: contraction starts at |x| = 1
    torch.testing.assert_close(got[2], torch.full((3,), 0.25))
    assert bool((got[3] < 0.25).all())  # the parser's origin is outside the region now: contracted
    torch.testing.assert_close(model.occupancy_grid.aabbs[0], region.flatten())
    wide = PoroNerfactoModelConfig(focus_margin=2.0).setup(
        scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: region}
    )  # the focus cube scaled about its centre (4, 5, 6): half-size 1 -> 2
    torch.testing.assert_close(wide.field.aabb.flatten(), torch.tensor([2.0, 3.0, 4.0, 6.0, 7.0, 8.0]))
    torch.testing.assert_close(wide.occupancy_grid.aabbs[0], wide.field.aabb.flatten())
    margin = lambda spread: PoroNerfactoModelConfig().setup(  # noqa: E731
        scene_box=scene_box, num_train_data=4,
        metadata={SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: region, SCENE_SPREAD_KEY: spread},
    ).field.aabb.flatten()
    torch.testing.assert_close(margin(SURROUND_SPREAD), wide.field.aabb.flatten())  # around the subject: 2
    torch.testing.assert_close(margin(SURROUND_SPREAD / 2), region.flatten())  # forward-facing: 1
    off = PoroNerfactoModelConfig(focus_region=False).setup(
        scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: region}
    )
    torch.testing.assert_close(off.occupancy_grid.aabbs[0], scene_box.aabb.flatten())
    near = PoroNerfactoModelConfig().setup(
        scene_box=scene_box, num_train_data=4,
        metadata={SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: region, SCENE_NEAR_KEY: 0.83},
    )
    assert near.near_plane == 0.83 and off.near_plane == 0.05
    assert PoroNerfactoModelConfig(near_plane=0.2).setup(
        scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: False, SCENE_NEAR_KEY: 0.83}
    ).near_plane == 0.2


def test_sample_budget_caps_samples_and_keeps_a_smooth_composite():
    """max_samples_per_ray thins dense rays to the budget; on a smooth field the composite barely moves."""
    field = BallField(sharpness=5.0)
    dense = make_model(field, skip_empty_space=False, early_stop_eps=0.0, max_samples_per_ray=0)
    thin = make_model(field, skip_empty_space=False, early_stop_eps=0.0, max_samples_per_ray=32)
    rays = camera_rays(24)
    a, b = render(dense, rays, False), render(thin, rays, False)
    assert a["samples_per_ray"].max() > 200 and b["samples_per_ray"].max() <= 32
    torch.testing.assert_close(b["accumulation"], a["accumulation"], atol=0.02, rtol=0)
    torch.testing.assert_close(b["rgb"], a["rgb"], atol=0.03, rtol=0)


def test_a_checkpoint_from_another_region_is_refused():
    """delta0, the marcher's bounds and the near plane follow from the region: loading another one must fail loudly."""
    scene_box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    meta = lambda lo: {SCENE_BOUNDED_KEY: False, SCENE_REGION_KEY: torch.tensor([[lo] * 3, [lo + 2.0] * 3])}  # noqa: E731
    a = PoroNerfactoModelConfig().setup(scene_box=scene_box, num_train_data=4, metadata=meta(3.0))
    same = PoroNerfactoModelConfig().setup(scene_box=scene_box, num_train_data=4, metadata=meta(3.0))
    same.load_state_dict(a.state_dict())
    other = PoroNerfactoModelConfig().setup(scene_box=scene_box, num_train_data=4, metadata=meta(0.0))
    with pytest.raises(ValueError, match="focus-region False"):
        other.load_state_dict(a.state_dict())


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(near_plane=2.0, far_plane=1.0), r"near-plane \(2.0\) must be below --pipeline.model.far-plane"),
        (dict(focus_margin=0.0), "focus-margin must be > 0"),
        (dict(min_weight=1.0), "min-weight must be in"),
        (dict(mle_eps=0.5), "mle-eps must be in"),
        (dict(max_samples_per_ray=-1), "max-samples-per-ray must be >= 0"),
        (dict(unseen_patches=-1), r"unseen-patches must be an integer >= 0 \(0: no unseen-view prior\)"),
        (dict(unseen_patch_size=1), r"unseen-patch-size must be an integer >= 2"),
        (dict(depth_smoothness_mult=-0.1), "depth-smoothness-mult must be >= 0"),
        (dict(unseen_extrapolation=-1.0), "unseen-extrapolation must be >= 0"),
        (dict(init_accumulation=1.0), "init-accumulation must be in"),
        (dict(early_stop_eps=1.0), "early-stop-eps must be in"),
        (dict(mle_temp=1e-39), "mle-temp must be >= 1.18e-38"),
        (dict(loss="mle", mle_start_step=-1), "mle-start-step must be an integer >= 0"),
        (dict(loss="mle", mle_mse_mult=-1.0), "mle-mse-mult must be >= 0"),
        (dict(mle_start_step=100), "but --pipeline.model.loss is 'mse'. Add --pipeline.model.loss mle"),
        (dict(viewer_preview_step=0.5), r"viewer-preview-step must be >= 1 \(1: the exact march\)"),
        (dict(viewer_threads=-1), r"viewer-threads must be an integer >= 0 \(0: torch's setting\)"),
        (dict(viewer_preview_fps=-1.0), r"viewer-preview-fps must be a number >= 0 \(0: nerfstudio's 30\)"),
        (dict(viewer_bake_vertices=-1), r"viewer-bake-vertices must be an int >= 0 \(0: no bake\)"),
    ],
    ids=["near>=far", "focus_margin", "min_weight", "mle_eps", "budget", "unseen_patches", "unseen_patch_size",
         "depth_smoothness_mult", "unseen_extrapolation", "init_accumulation", "early_stop", "mle_temp",
         "mle_start_step", "mle_mse_mult", "schedule_without_mle", "viewer_preview_step",
         "viewer_threads", "viewer_preview_fps", "viewer_bake_vertices"],
)
def test_bad_config_values_fail_when_the_config_is_built(kwargs, message):
    """Before any data is read or any step is taken: the config's own checks, each naming the flag."""
    with pytest.raises(ValueError, match=message):
        PoroNerfactoModelConfig(**kwargs)


@pytest.mark.parametrize("min_weight", [0.0, 1e-3])
def test_rendering_reuses_the_selection_pass_and_gives_the_two_pass_image(min_weight):
    """Without autograd get_outputs keeps the selection pass's field outputs instead of evaluating the kept samples
    again; the image must be the one the two-pass path (taken whenever autograd is on) gives, pixel for pixel."""
    field = BallField(sharpness=50.0)
    model = make_model(field, min_weight=min_weight, max_samples_per_ray=24)
    fill_grid(model)
    calls = {"points": 0}
    original = field.logits_and_features

    def counting(positions):
        calls["points"] += positions.shape[0]
        return original(positions)

    field.logits_and_features = counting
    rays = camera_rays(40)
    model.eval()
    with torch.no_grad():
        reused = model.get_outputs(rays)
    reused_calls, calls["points"] = calls["points"], 0
    with torch.enable_grad():
        two_pass = model.get_outputs(rays)
    kept = int(two_pass["samples_per_ray"].sum())
    assert kept > 0 and torch.equal(reused["samples_per_ray"], two_pass["samples_per_ray"].detach())
    assert calls["points"] - reused_calls == kept, "the no-grad path must skip exactly the second evaluation"
    for key in ("rgb", "accumulation", "depth"):
        torch.testing.assert_close(reused[key], two_pass[key].detach(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("shell_in_training", [False, True])
def test_shell_steps_apply_in_rendering_and_only_optionally_in_training(shell_in_training, monkeypatch):
    """An unbounded scene's rays march past the field's cube with ``shell_cone_angle`` (1/32 by default) when
    rendering; in training only with ``shell_in_training``. The shell starts where each ray leaves the cube."""
    import poro_nerfstudio.models.poro_nerfacto as model_module

    scene_box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    model = PoroNerfactoModelConfig(bounded=False, cone_angle=1 / 256, shell_in_training=shell_in_training).setup(
        scene_box=scene_box, num_train_data=4, metadata={SCENE_BOUNDED_KEY: False})
    seen = []
    real = model_module.march_rays
    monkeypatch.setattr(model_module, "march_rays", lambda *a, **k: seen.append(dict(k, t_min=a[2])) or real(*a, **k))
    rays = camera_rays(4)
    for training in (True, False):
        model.train(training)
        with torch.no_grad():
            model.get_outputs(rays)
    train_kw, render_kw = seen
    assert render_kw["shell_cone_angle"] == 1 / 32
    assert train_kw["shell_cone_angle"] == (1 / 32 if shell_in_training else 0.0)
    # The camera at (0, -4, 0.5) looks at the origin: the rays through the cube [-1, 1]^3 leave it at t = 3.4-5.2; the
    # others are in the shell from their start.
    cube = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])  # the field's box: level 0 of the grid, not its cascade
    assert torch.equal(model.occupancy_grid.aabbs[0], cube)
    _, t_exit, hit = ray_aabb_intersect(rays.origins, rays.directions, cube)
    assert 0 < hit.sum() < hit.numel() and (t_exit[hit] > 3.3).all()
    torch.testing.assert_close(render_kw["shell_start"], torch.where(hit, t_exit, render_kw["t_min"]))


def test_shell_finer_than_the_resolved_cone_is_refused():
    """shell_cone_angle 1/64 passes the config's check (cone_angle left to the data), but a forward-facing capture's
    cone is 1/32: the model refuses it at setup, before any step, instead of dropping the shell silently."""
    scene_box = SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    metadata = {SCENE_BOUNDED_KEY: False, SCENE_SPREAD_KEY: 0.017}
    with pytest.raises(ValueError, match="shell-cone-angle"):
        PoroNerfactoModelConfig(shell_cone_angle=1 / 64).setup(scene_box=scene_box, num_train_data=4, metadata=metadata)
    with pytest.raises(ValueError, match="shell-cone-angle"):
        PoroNerfactoModelConfig(shell_cone_angle=math.inf)
    model = PoroNerfactoModelConfig(shell_cone_angle=1 / 16).setup(scene_box=scene_box, num_train_data=4,
                                                                   metadata=metadata)
    assert model.cone_angle == 1 / 32 and model.shell_cone_angle == 1 / 16


def test_depth_does_not_depend_on_the_chunk_a_ray_is_rendered_in():
    """ns-eval, ns-render and the viewer render an image in chunks of ``eval_num_rays_per_chunk`` rays. A ray's
    depth must not depend on which rays share its chunk: clipping each chunk to its own nearest sample (nerfstudio's
    ``DepthRenderer`` clips to the batch's) gave empty rays a per-chunk value, horizontal bands in the viewer's depth.
    The ball fills the middle of the image only, so the rows of the lower half miss it and the upper rows hit it."""
    model = make_model(BallField())
    fill_grid(model)  # carve the empty space, so that rays that miss the ball have no sample at all
    model.eval()
    rays = camera_rays(24)
    with torch.no_grad():
        whole = model.get_outputs(rays)
        top, bottom = rays[: 24 * 12], rays[24 * 12 :]
        halves = torch.cat([model.get_outputs(top)["depth"], model.get_outputs(bottom)["depth"]])
    empty = whole["samples_per_ray"].reshape(-1) == 0
    assert empty.any() and (~empty).any(), "the test needs rays that miss the ball and rays that hit it"
    torch.testing.assert_close(halves, whole["depth"], rtol=0, atol=1e-6)
    assert torch.all(whole["depth"][empty] == model.near_plane), "a ray with no sample has the near plane's depth"


@pytest.mark.parametrize("anchor", [0.0, 30.0])
def test_the_mle_schedule_uses_mse_before_its_start_step_and_mle_plus_the_anchor_from_it(anchor):
    """``mle_start_step`` K and ``mle_mse_mult`` c: before step K the loss is the composite's MSE alone; from K on it
    is MLE (checked against the float64 loop :func:`losses.reference_mle_loss` on the same samples) plus c times the
    MSE (checked against a hand-written mean of squares). The step comes from ``update_to_step``, as in training."""
    model = make_model(BallField(sharpness=50.0), loss="mle", mle_start_step=5, mle_mse_mult=anchor)
    fill_grid(model)
    model.train()
    torch.manual_seed(0)
    outputs = model.get_outputs(camera_rays(12))
    gt = torch.rand(outputs["rgb"].shape[0], 3, generator=torch.Generator().manual_seed(3))
    mse = ((outputs["rgb"].detach().double() - gt.double()) ** 2).mean()
    sm = outputs["samples"]
    assert sm["logits"].numel() > 0, "the test needs rays that hit the ball"
    mle = reference_mle_loss(
        sm["logits"].detach().double(), sm["colour_logits"].detach().double(), gt.double(),
        sm["background"].double(), sm["ray_indices"], sm["num_rays"], deltas=sm["deltas"].detach().double(),
        delta0=model.delta0,
    ).mean()

    model.update_to_step(4)
    before = model.get_loss_dict(outputs, {"image": gt})
    assert set(before) == {"rgb_loss"}
    torch.testing.assert_close(before["rgb_loss"].double(), mse, rtol=1e-5, atol=0)

    model.update_to_step(5)
    after = model.get_loss_dict(outputs, {"image": gt})
    assert set(after) == ({"mle_loss", "rgb_loss"} if anchor else {"mle_loss"})
    torch.testing.assert_close(after["mle_loss"].double(), mle, rtol=1e-4, atol=0)
    if anchor:
        torch.testing.assert_close(after["rgb_loss"].double(), anchor * mse, rtol=1e-5, atol=0)
