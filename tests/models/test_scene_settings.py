"""The per-scene settings resolved from the data (``models.scene_settings``), and the line training prints."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.data.scene import SCENE_BOUNDED_KEY, SCENE_NEAR_KEY, SCENE_REGION_KEY, SCENE_SPREAD_KEY
from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig
from poro_nerfstudio.models.scene_settings import resolve_scene_settings

BOX = torch.tensor([[-1.0] * 3, [1.0] * 3])
FACING = {SCENE_BOUNDED_KEY: False, SCENE_SPREAD_KEY: 0.02, SCENE_NEAR_KEY: 1.54,
          SCENE_REGION_KEY: [[-0.4, -0.3, -1.2], [0.4, 0.3, -0.4]]}  # fmt: skip


def test_a_forward_facing_capture_resolves_its_table_row_and_says_so():
    s = resolve_scene_settings(PoroNerfactoModelConfig(), FACING, BOX)
    assert (s.bounded, s.surround, s.cone_angle, s.shell_cone_angle, s.near_plane) == (False, False, 1 / 32, 0.0, 1.54)
    assert (s.background_color, s.max_samples_per_ray, s.max_res, s.grid_levels) == ("random", 48, 512, 4)
    torch.testing.assert_close(s.region, torch.tensor(FACING[SCENE_REGION_KEY]))  # focus margin 1 when facing
    line = s.describe("hash grid 16 to 512 over 16 levels", 6000)
    assert line.startswith("Scene: unbounded, cameras facing the subject (axis spread 0.02). Finely resolved box "
                           "[-0.4, -0.3, -1.2] to [0.4, 0.3, -0.4], contracted outside it (4 grid levels); near plane "
                           "1.54; hash grid 16 to 512 over 16 levels; steps of ")
    assert "growing as 1/32 of the distance; at most 48 samples per ray; background random" in line
    assert line.endswith("6000 iterations. Each is a --pipeline.model option (docs/defaults.md).")


@pytest.mark.parametrize("spread, margin, cone", [(0.31, 2.0, "1/256"), (0.02, 1.0, "1/32")])
def test_around_and_facing_captures_differ_only_where_the_table_says(spread, margin, cone):
    s = resolve_scene_settings(PoroNerfactoModelConfig(), {**FACING, SCENE_SPREAD_KEY: spread}, BOX)
    region = torch.tensor(FACING[SCENE_REGION_KEY])
    centre, half = region.mean(0), (region[1] - region[0]) / 2 * margin
    torch.testing.assert_close(s.region, torch.stack([centre - half, centre + half]))
    assert f"growing as {cone} of the distance" in s.describe("f", 1)
    prior = "depth smoothness on 4 unseen-view patches per step" if spread > 0.1 else "no unseen-view prior"
    assert (s.unseen_patches == 4) == (spread > 0.1) and f"; {prior}; 1 iterations." in s.describe("f", 1)


def test_a_bounded_scene_and_a_users_value_that_wins():
    s = resolve_scene_settings(PoroNerfactoModelConfig(cone_angle=0.01), {SCENE_BOUNDED_KEY: True}, BOX)
    assert s.bounded and s.cone_angle == 0.01 and s.background_color == "white" and s.delta0 == pytest.approx(
        float((BOX[1] - BOX[0]).norm()) / 512)
    assert s.describe("f", 1).startswith("Scene: bounded (every camera outside the scene box). Field box [-1, -1, -1] "
                                         "to [1, 1, 1], no contraction")
