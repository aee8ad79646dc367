"""The hash levels' coarse-to-fine window (``field.level_window``): its values, that it is the same as zeroing the
finer levels' table rows, that masked levels learn nothing, and that the model sets it from the training step."""

from __future__ import annotations

import pytest
import torch
from nerfstudio.data.scene_box import SceneBox

from poro_nerfstudio.fields.hash_field import PoroField, active_levels, level_window
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig
from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY, SCENE_SPREAD_KEY, SURROUND_SPREAD

BOX = torch.tensor([[-1.0] * 3, [1.0] * 3])


def small_field() -> PoroField:
    """Six levels, 2 features, a table of 2^10 rows per hashed level: dense coarse levels and hashed fine ones."""
    torch.manual_seed(0)
    field = PoroField(aabb=BOX, num_levels=6, features_per_level=2, log2_hashmap_size=10, min_res=4, max_res=64)
    with torch.no_grad():
        field.encoding.table.uniform_(-1.0, 1.0)  # features large enough to move the logit
    layout = field.encoding.layout
    assert any(layout.hashed) and not all(layout.hashed), "the test needs dense and hashed levels"
    return field


def level_rows(field: PoroField, level: int) -> slice:
    layout = field.encoding.layout
    return slice(layout.offsets[level], layout.offsets[level] + layout.level_rows(level))


def test_level_window_worked_example_and_schedule():
    torch.testing.assert_close(level_window(2.5, 4, 1), torch.tensor([1.0, 1.0, 0.5, 0.0]))
    torch.testing.assert_close(level_window(1.25, 3, 2), torch.tensor([1.0, 1.0, 0.25, 0.25, 0.0, 0.0]))
    assert level_window(4.0, 4, 2) is None and level_window(9.0, 4, 2) is None
    assert active_levels(0, 4, 16, 400) == 4.0
    assert active_levels(200, 4, 16, 400) == 10.0
    assert active_levels(400, 4, 16, 400) == active_levels(5000, 4, 16, 400) == 16.0
    assert active_levels(0, 4, 16, 0) == 16.0  # 0 steps: off


@pytest.mark.parametrize("active", [1, 3, 5])
def test_window_is_zeroing_the_finer_levels_table_rows(active):
    """With ``active`` whole levels on, the field equals the same field with the rows of every finer level set to 0
    and no window (trilinear interpolation of zero features is zero): an independent way to switch levels off."""
    field = small_field()
    reference = small_field()
    with torch.no_grad():
        for level in range(active, 6):
            reference.encoding.table[level_rows(reference, level)] = 0.0
    field.set_active_levels(float(active))
    x = torch.rand(500, 3) * 2 - 1
    a, features = field.logits_and_features(x)
    a_ref, features_ref = reference.logits_and_features(x)
    torch.testing.assert_close(a, a_ref, rtol=0, atol=1e-6)
    torch.testing.assert_close(features, features_ref, rtol=0, atol=1e-6)
    assert not torch.allclose(a, small_field().logits(x), atol=1e-3), "the switched-off levels must matter here"


def test_faded_level_is_scaled_and_masked_levels_learn_nothing():
    field = small_field()
    x = (torch.rand(500, 3) * 2 - 1)
    full = field._encode(field.normalize_positions(x)).detach()
    field.set_active_levels(2.5)
    windowed = field._encode(field.normalize_positions(x))
    torch.testing.assert_close(windowed[:, :4], full[:, :4])  # levels 0-1 pass
    torch.testing.assert_close(windowed[:, 4:6], 0.5 * full[:, 4:6])  # level 2 fades in
    assert torch.all(windowed[:, 6:] == 0)  # levels 3-5 off
    field.logits(x).sum().backward()
    grad = field.encoding.table.grad
    for level in range(6):
        moved = grad[level_rows(field, level)].abs().sum().item()
        assert (moved > 0) == (level <= 2), f"level {level}: table gradient {moved}"


def test_model_sets_the_window_from_the_step_before_each_step_and_on_load():
    """With ``hash_anneal_steps``, the window of step 0 at setup, the training callback's step before each
    iteration, and ``update_to_step`` (which nerfstudio's ``load_pipeline`` calls with the checkpoint's step)."""
    around = {SCENE_BOUNDED_KEY: False, SCENE_SPREAD_KEY: SURROUND_SPREAD}
    model = PoroNerfactoModelConfig(hash_anneal_steps=400, unseen_patches=0).setup(  # no prior: no cameras needed
        scene_box=SceneBox(aabb=BOX), num_train_data=4, metadata=around)
    torch.testing.assert_close(model.field.level_weights, level_window(4.0, 16, 2))
    (callback,) = [c for c in model.get_training_callbacks(None) if c.func == model.update_to_step]
    callback.run_callback_at_location(200, callback.where_to_run[0])
    torch.testing.assert_close(model.field.level_weights, level_window(10.0, 16, 2))
    model.update_to_step(400)
    assert model.field.level_weights is None
    model.update_to_step(100)  # a checkpoint saved mid-schedule is rendered with its own window
    torch.testing.assert_close(model.field.level_weights, level_window(7.0, 16, 2))
    off = PoroNerfactoModelConfig().setup(scene_box=SceneBox(aabb=BOX), num_train_data=4, metadata=around)
    assert off.field.level_weights is None  # the default: off


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(hash_anneal_steps=-1), "hash-anneal-steps"),
    (dict(hash_anneal_steps=400, hash_anneal_start_levels=0), "hash-anneal-start-levels"),
    (dict(hash_anneal_steps=400, hash_anneal_start_levels=17), "hash-anneal-start-levels"),
])
def test_bad_schedules_are_refused(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        PoroNerfactoModelConfig(**kwargs)


def test_start_levels_are_not_checked_while_the_window_is_off():
    """A small grid (2 levels) with the window off must build: the start level (4) is unused then."""
    PoroNerfactoModelConfig(num_levels=2)
