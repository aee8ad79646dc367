"""benchmarks.limits: the part timer's attribution and the cost model's exact terms (no timing is asserted)."""

from __future__ import annotations

import types

import torch

from benchmarks.limits import PartTimer, cost_model, part_rows


class _Thing:
    def outer(self, x):
        return self.inner(x) + 1

    def inner(self, x):
        return x * 2

    def counted(self, x):
        return x


def test_a_call_inside_another_part_is_the_outer_parts_time_and_inner_counts_see_every_call():
    thing = _Thing()
    timer = PartTimer()
    timer.wrap(thing, "outer", "outer", lambda x: 1)
    timer.wrap(thing, "inner", "inner", lambda x: 10)
    timer.wrap(thing, "counted", "counted", lambda x: x, inner=True)
    assert thing.outer(3) == 7  # inactive: nothing recorded
    assert not timer.seconds and not timer.points
    timer.active = True
    thing.outer(3)
    thing.inner(3)
    thing.counted(5)
    thing.counted(2)
    assert timer.points == {"outer": 1, "inner": 10, "counted": 7}  # the nested inner call is not counted
    assert set(timer.seconds) == {"outer", "inner"}  # an inner-count wrapper times nothing
    timer.unwrap()
    assert thing.outer.__func__ is _Thing.outer


def test_the_mlp_flops_are_two_per_weight_per_point():
    base = torch.nn.Sequential(torch.nn.Linear(32, 64), torch.nn.ReLU(), torch.nn.Linear(64, 16))
    head = torch.nn.Sequential(torch.nn.Linear(31, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(),
                               torch.nn.Linear(64, 3))
    encoding = types.SimpleNamespace(num_levels=16, features_per_level=2)
    field = types.SimpleNamespace(encoding=encoding, mlp_base=base, mlp_head=head, sh_degree=4)
    costs = cost_model(types.SimpleNamespace(field=field))
    assert costs["rho_mlp"][0] == 2 * (32 * 64 + 64 * 16)
    assert costs["colour_head"][0] == 2 * (31 * 64 + 64 * 64 + 64 * 3) + 4 * 16
    assert costs["encoder"][2] == 16 * 8 * 2 * 4  # every corner's two float32 features gathered


def test_the_rows_account_for_the_whole_step_and_name_the_bound():
    costs = {"encoder": (100.0, 1000.0, 500.0), "rho_mlp": (6000.0, 500.0, 0.0), "colour_head": (12000.0, 600.0, 0.0),
             "encoder_backward": (64.0, 1000.0, 1000.0), "sample": (40.0, 48.0, 0.0), "adam_param": (12.0, 32.0, 0.0)}
    parts = {"scene": "s", "total_s": 1.0, "rays": 100, "params": 1000, "first_step": 0, "steps": 1, "costs": costs,
             "seconds": {"march": 0.25, "field forward (grad)": 0.25, "backward": 0.2},
             "points": {"field forward (grad)": 1000}, "backward_split": {"encoder": 1.0, "MLPs": 1.0}}
    peak = {"mlp_matmul_gflops": 1e-3, "copy_gbs": 1.0, "gather_gbs": 1.0}
    rows = {r[0]: r for r in part_rows(parts, peak)}
    assert rows["rest of the iteration"][1] == "300.0"  # 1 s less the 0.7 s accounted
    assert rows["backward: encoder"][1] == "100.0"  # the backward split in the profiled proportions
    # 1000 points x 6100 FLOPs in 0.25 s = 24.4 MFLOP/s, 24.4x a 1 MFLOP/s peak; 1.5 MB in 0.25 s of 1 GB/s
    assert rows["field forward (grad)"][-3:] == ["24.400", "0.006", "0.002"]
    assert rows["march"][-3:] == ["-", "-", "-"]  # no cost counted
