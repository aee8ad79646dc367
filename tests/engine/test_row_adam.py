"""Tier 2 for the voxel grids' optimiser: each row follows torch.optim.Adam on its own gradient sequence."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.engine.row_adam import RowSparseAdam, summed_rows, swap_parameter


def sparse_rows(rows: torch.Tensor, values: torch.Tensor, num_rows: int) -> torch.Tensor:
    return torch.sparse_coo_tensor(rows[None], values, (num_rows, values.shape[1]))


def test_each_row_is_adam_on_the_steps_that_touched_it():
    # The twin: one torch.optim.Adam per row, stepped only when the row was touched, with that row's summed
    # gradient. A global step count (SparseAdam's bias correction) or unsummed duplicates fail here.
    torch.manual_seed(0)
    num_rows, channels, lr = 6, 3, 0.05
    start = torch.randn(num_rows, channels, dtype=torch.float64)
    param = torch.nn.Parameter(start.clone())
    opt = RowSparseAdam([param], lr=lr, eps=1e-8)
    twins = [torch.nn.Parameter(start[r].clone()) for r in range(num_rows)]
    twin_opts = [torch.optim.Adam([t], lr=lr, eps=1e-8) for t in twins]
    for _ in range(25):
        touched = torch.randint(0, num_rows, (5,))  # with repeats
        values = torch.randn(5, channels, dtype=torch.float64)
        param.grad = sparse_rows(touched, values, num_rows)
        opt.step()
        for r in touched.unique().tolist():
            twins[r].grad = values[touched == r].sum(0)
            twin_opts[r].step()
    torch.testing.assert_close(param.data, torch.stack([t.data for t in twins]), rtol=1e-12, atol=1e-12)


def test_untouched_rows_do_not_move():
    param = torch.nn.Parameter(torch.zeros(4, 2))
    opt = RowSparseAdam([param], lr=0.1)
    param.grad = sparse_rows(torch.tensor([1, 1]), torch.ones(2, 2), 4)
    opt.step()
    assert (param.data[[0, 2, 3]] == 0).all()
    torch.testing.assert_close(param.data[1], torch.full((2,), -0.1))  # Adam's first step: lr * sign(g)


def test_summed_rows_merges_duplicates():
    rows, values = summed_rows(sparse_rows(torch.tensor([3, 0, 3]), torch.tensor([[1.0], [2.0], [4.0]]), 5))
    assert rows.tolist() == [0, 3] and values[:, 0].tolist() == [2.0, 5.0]


def test_a_dense_gradient_is_a_type_error():
    param = torch.nn.Parameter(torch.zeros(3, 2))
    param.grad = torch.ones(3, 2)
    with pytest.raises(TypeError, match="sparse COO"):
        RowSparseAdam([param]).step()


def test_swap_parameter_moves_and_resamples_the_state():
    param = torch.nn.Parameter(torch.zeros(2, 1))
    opt = RowSparseAdam([param], lr=0.1)
    param.grad = sparse_rows(torch.tensor([0]), torch.ones(1, 1), 2)
    opt.step()

    def repeat(rows: torch.Tensor) -> torch.Tensor:
        return rows.repeat_interleave(2, dim=0)

    grown = torch.nn.Parameter(repeat(param.data))
    swap_parameter(opt, param, grown, repeat)
    assert opt.param_groups[0]["params"] == [grown] and param not in opt.state
    state = opt.state[grown]
    assert state["exp_avg"].shape == (4, 1) and state["steps"].tolist() == [1.0, 1.0, 0.0, 0.0]
    grown.grad = sparse_rows(torch.tensor([1, 3]), torch.ones(2, 1), 4)
    opt.step()  # the optimiser keeps working on the new parameter and its resampled state
    assert grown.data[3].item() == pytest.approx(-0.1, rel=1e-5)  # a fresh row: Adam's first step (float32)
    assert grown.data[1].item() < -0.1  # a row with the moments of its parent: its second step
    with pytest.raises(ValueError, match="not a parameter"):
        swap_parameter(opt, param, grown, repeat)
