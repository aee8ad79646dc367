"""Tiers 1-3 for the voxel field: its interface against independent twins, growth, checkpoints, the model's setup.

The twins: ``reference_trilinear`` (grid_sample, float64) for the grids, ``reference_spherical_harmonics`` (the
Legendre recurrence) for the colour, central differences for the logit's gradient.
"""

from __future__ import annotations

import math

import pytest
import torch

from poro_nerfstudio.engine.row_adam import RowSparseAdam, swap_parameter
from poro_nerfstudio.fields.spherical_harmonics import reference_spherical_harmonics
from poro_nerfstudio.fields.trilinear import reference_trilinear
from poro_nerfstudio.fields.voxel_field import VoxelField

BOX = torch.tensor([[-1.5, -1.0, -0.5], [1.5, 2.0, 1.0]])  # not a cube: a swapped axis in the normalisation fails


def random_field(resolution: int = 5, sh_degree: int = 2, seed: int = 0) -> VoxelField:
    field = VoxelField(BOX, resolution, sh_degree=sh_degree, logit_init=-2.0)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for grid in field.grids():
            grid.copy_(torch.randn(grid.shape, generator=g))
    return field


def world_points(n: int, seed: int = 1) -> torch.Tensor:
    u = torch.rand(n, 3, generator=torch.Generator().manual_seed(seed))
    return BOX[0] + u * (BOX[1] - BOX[0])


def unit_directions(n: int, seed: int = 2) -> torch.Tensor:
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))
    return d / d.norm(dim=-1, keepdim=True)


def test_fresh_field_is_transparent_grey():
    field = VoxelField(BOX, 3, sh_degree=3, logit_init=-6.6)
    x = world_points(10)
    logits, features = field.logits_and_features(x)
    assert torch.allclose(logits, torch.full((10,), -6.6)) and features.shape == (10, 27)
    assert torch.equal(torch.sigmoid(field.colour_logits(features, unit_directions(10))), torch.full((10, 3), 0.5))


def test_logits_and_colours_match_the_twins():
    field = random_field()
    x, d = world_points(200), unit_directions(200)
    unit = ((x - BOX[0]) / (BOX[1] - BOX[0])).double()
    logits, features = field.logits_and_features(x)
    torch.testing.assert_close(logits.double(), reference_trilinear(field.logit_grid.data, unit, 5)[:, 0],
                               rtol=1e-5, atol=1e-5)  # float32 field against float64 grid_sample  # fmt: skip
    coefficients = reference_trilinear(field.sh_grid.data, unit, 5).reshape(200, 3, 4)
    expected = (coefficients * reference_spherical_harmonics(d.double(), 2)[:, None, :]).sum(-1)
    torch.testing.assert_close(field.colour_logits(features, d).double(), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(field.rho(x), torch.sigmoid(logits))


def test_logit_gradients_match_central_differences_inside_a_cell():
    field = random_field(resolution=3)
    x = world_points(50, seed=4)
    h = 1e-3  # world units, far below a cell (1.5 units): both sides stay in one cell almost surely
    eye = torch.eye(3) * h
    fd = torch.stack([(field.logits(x + eye[k]) - field.logits(x - eye[k])) / (2 * h) for k in range(3)], dim=-1)
    with torch.no_grad():  # exact gradients whatever the caller's mode (ns-export calls under no_grad)
        exact = field.logit_gradients(x)
    torch.testing.assert_close(exact, fd, rtol=2e-3, atol=2e-3)  # float32 differences of step 2e-3
    assert field.logit_grid.grad is None


def test_growth_keeps_the_field():
    field = random_field(resolution=5)
    x, d = world_points(300), unit_directions(300)
    before_logits, before_features = field.logits_and_features(x)
    field.grow(9)  # 9 - 1 = 2 (5 - 1): exact
    assert field.grid_resolution == 9 and field.logit_grid.shape == (9**3, 1) and field.sh_grid.shape == (9**3, 12)
    assert [name for name, _ in field.named_parameters()] == ["logit_grid", "sh_grid"]
    after_logits, after_features = field.logits_and_features(x)
    torch.testing.assert_close(after_logits, before_logits, rtol=1e-5, atol=1e-5)  # float32 rounding only
    torch.testing.assert_close(field.colour_logits(after_features, d), field.colour_logits(before_features, d),
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    with pytest.raises(ValueError, match="must exceed"):
        field.grow(9)


def test_optimiser_keeps_working_after_growth():
    # Fit a target logit at fixed points; grow halfway with the optimiser's state resampled; the loss keeps falling
    # and the state has the grown shape. The graph of the last step before growth is kept alive, as nerfstudio's loop
    # keeps its loss: growing the old parameters' .data in place fails here (their gradient accumulators check shapes).
    field = random_field(resolution=3)
    x = world_points(256, seed=6)
    target = torch.sin(3 * x[:, 0]) + x[:, 1]
    opt = RowSparseAdam([field.logit_grid], lr=0.05)

    kept = []

    def step() -> float:
        opt.zero_grad()
        loss = (field.logits(x) - target).square().mean()
        loss.backward()
        opt.step()
        kept[:] = [loss]
        return loss.item()

    losses = [step() for _ in range(60)]
    old = field.logit_grid
    resample = field.grow(5)
    swap_parameter(opt, old, field.logit_grid, resample)
    assert opt.state[field.logit_grid]["exp_avg"].shape == (125, 1)
    after = [step() for _ in range(60)]
    assert after[0] == pytest.approx(losses[-1], rel=0.05), "growth must not disturb the fit"
    assert after[-1] < 0.8 * losses[-1], "the finer grid keeps fitting"


def test_checkpoint_of_a_grown_field_loads_into_a_fresh_one():
    trained = random_field(resolution=3)
    trained.grow(5)
    fresh = VoxelField(BOX, 3, sh_degree=2)
    fresh.load_state_dict(trained.state_dict())
    assert fresh.grid_resolution == 5
    x = world_points(100)
    torch.testing.assert_close(fresh.logits(x), trained.logits(x), rtol=0, atol=0)


def test_plenoxels_model_sets_up_on_a_bounded_box_and_refuses_an_unbounded_one():
    from nerfstudio.data.scene_box import SceneBox

    from poro_nerfstudio.models.poro_plenoxels import PoroPlenoxelsModelConfig
    from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY

    box = SceneBox(aabb=torch.tensor([[-1.5] * 3, [1.5] * 3]))
    cfg = PoroPlenoxelsModelConfig(grid_resolutions=(3, 5), grow_steps=(10,))
    model = cfg.setup(scene_box=box, num_train_data=2, metadata={SCENE_BOUNDED_KEY: True})
    assert isinstance(model.field, VoxelField) and model.field.grid_resolution == 3
    assert [model.resolution_at(s) for s in (0, 9, 10, 1000)] == [3, 3, 5, 5]
    assert set(model.get_param_groups()) == {"voxel_logits", "voxel_sh"}
    # The fresh field accumulates init_accumulation (0.5) over the box's diagonal, as poro-nerfacto's does.
    a = model.field.logits(torch.zeros(1, 3)).item()
    diagonal = 3.0 * math.sqrt(3)
    tau = torch.nn.functional.softplus(torch.tensor(a)).item() * diagonal / model.delta0
    assert 1 - math.exp(-tau) == pytest.approx(0.5, rel=1e-3)
    with pytest.raises(ValueError, match="unbounded.*poro-nerfacto"):
        cfg.setup(scene_box=box, num_train_data=2, metadata={SCENE_BOUNDED_KEY: False})


@pytest.mark.parametrize("kwargs, message", [
    (dict(grid_resolutions=(65, 33)), "increasing ints"),
    (dict(grid_resolutions=(65, 129), grow_steps=(10, 20)), "1 increasing steps"),
    (dict(tv_logit_mult=-1.0), "tv-logit-mult"),
    (dict(bounded=False), "bounded scenes"),
    (dict(use_appearance_embedding=True), "appearance"),
])  # fmt: skip
def test_bad_plenoxels_options_fail_when_the_config_is_built(kwargs, message):
    from poro_nerfstudio.models.poro_plenoxels import PoroPlenoxelsModelConfig

    with pytest.raises(ValueError, match=message):
        PoroPlenoxelsModelConfig(**kwargs)
