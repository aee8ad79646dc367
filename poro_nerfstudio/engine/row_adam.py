r"""Adam on the rows a sparse gradient touches, with a per-row step count: the voxel grid's optimiser.

A voxel grid has ``R^3`` rows (17 M at ``R = 257``), and a training step touches a few hundred thousand of them.
Dense Adam reads and writes every row at every step (a 257^3 grid of 13 channels: 2.6 GB of parameters and moments),
and ``torch.optim.SparseAdam`` coalesces the gradient by sorting it with its values, about 3x slower than the
``unique`` and ``index_add_`` here (docs/design.md §6). For each parameter with a sparse COO gradient ([rows, C], as
:func:`poro_nerfstudio.fields.trilinear.trilinear` gives), :class:`RowSparseAdam`

1. sums the gradient's duplicate rows (``torch.unique`` and ``index_add_``; nothing to do when coalesced),
2. applies Adam to those rows only, each row with its own step count :math:`t_r` (how often it was touched):

.. math::

    m_r \leftarrow \beta_1 m_r + (1 - \beta_1) g_r, \quad v_r \leftarrow \beta_2 v_r + (1 - \beta_2) g_r^2, \quad
    t_r \leftarrow t_r + 1, \quad
    p_r \leftarrow p_r - \eta \, \frac{m_r / (1 - \beta_1^{t_r})}{\sqrt{v_r / (1 - \beta_2^{t_r})} + \epsilon}

so every row follows ``torch.optim.Adam`` on its own sequence of gradients, as if the steps that skipped it had not
happened (the twin in the tests). Rows that are not touched do not move, and their moments do not decay ("lazy"
Adam). With a global step count instead (``SparseAdam``'s), a row first touched at step 1000 would move by
:math:`(1 - \beta_1)/\sqrt{1 - \beta_2} = 3.2` learning rates.

The state (``exp_avg``, ``exp_avg_sq``: like the parameter; ``steps``: [rows], float) can be resampled with the
parameter when a grid grows (:func:`swap_parameter`).

Where it breaks: only 2-D parameters with sparse gradients (a dense gradient is a ``TypeError``: use Adam); no
weight decay, no AMSGrad, no closure re-evaluation beyond calling it.
"""

from __future__ import annotations

from typing import Callable, Iterable, Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor


def summed_rows(grad: Tensor) -> Tuple[Int[Tensor, "rows"], Float[Tensor, "rows channels"]]:
    """The distinct rows of a sparse COO gradient [N, C] and each one's summed gradient, rows ascending."""
    indices, values = grad._indices()[0], grad._values()
    if grad.is_coalesced():
        return indices, values
    rows, inverse = torch.unique(indices, return_inverse=True)
    return rows, values.new_zeros(rows.shape[0], values.shape[1]).index_add_(0, inverse, values)


class RowSparseAdam(torch.optim.Optimizer):
    """Adam with per-row step counts on the rows a sparse gradient touches (module docstring).

    Args:
        params: 2-D parameters whose gradients are sparse COO tensors (e.g. the grids of
            :class:`poro_nerfstudio.fields.voxel_field.VoxelField`).
        lr: the learning rate ``eta`` (> 0).
        betas: ``(beta_1, beta_2)``, each in [0, 1).
        eps: added to the root of the second moment (> 0).
    """

    def __init__(self, params: Iterable, lr: float = 1e-3, betas: Tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-15) -> None:  # fmt: skip
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"betas must be in [0, 1), got {betas}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        super().__init__(params, dict(lr=lr, betas=tuple(betas), eps=eps))

    @torch.no_grad()
    def step(self, closure: Callable | None = None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                if not p.grad.is_sparse or p.dim() != 2:
                    raise TypeError(
                        "RowSparseAdam takes 2-D parameters with sparse COO gradients (F.embedding(..., sparse=True)); "
                        f"got a {'dense' if not p.grad.is_sparse else 'sparse'} gradient of a {p.dim()}-D parameter. "
                        "Use torch.optim.Adam for dense gradients."
                    )
                rows, g = summed_rows(p.grad)
                state = self.state[p]
                if not state:
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros_like(p)
                    state["steps"] = p.new_zeros(p.shape[0])
                m = state["exp_avg"].index_select(0, rows).mul_(beta1).add_(g, alpha=1 - beta1)
                v = state["exp_avg_sq"].index_select(0, rows).mul_(beta2).addcmul_(g, g, value=1 - beta2)
                t = state["steps"].index_select(0, rows).add_(1.0)
                state["exp_avg"].index_copy_(0, rows, m)
                state["exp_avg_sq"].index_copy_(0, rows, v)
                state["steps"].index_copy_(0, rows, t)
                bias1 = 1.0 - torch.pow(beta1, t)[:, None]
                bias2 = 1.0 - torch.pow(beta2, t)[:, None]
                update = (m / bias1).div_((v / bias2).sqrt_().add_(group["eps"]))
                p.index_add_(0, rows, update, alpha=-group["lr"])
        return loss


def swap_parameter(optimizer: torch.optim.Optimizer, old: Tensor, new: Tensor,
                   resample: Callable[[Tensor], Tensor]) -> None:  # fmt: skip
    """Put ``new`` in ``old``'s place in ``optimizer`` (a grid grown by ``resample``: old rows [N, C] -> new rows
    [N', C], ``new = resample(old)``), with ``old``'s state resampled by the same function: the moments as [N, C],
    the step counts as one channel. A convex resampling (trilinear) keeps ``exp_avg_sq >= 0``. No state yet:
    only the parameter is swapped."""
    found = False
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            if p is old:
                group["params"][i], found = new, True
    if not found:
        raise ValueError("old is not a parameter of this optimiser")
    state = optimizer.state.pop(old, None)
    if not state:
        return
    for key in ("exp_avg", "exp_avg_sq"):
        state[key] = resample(state[key])
    state["steps"] = resample(state["steps"][:, None])[:, 0]
    if state["exp_avg"].shape != new.shape:
        raise ValueError(f"the resampled state {tuple(state['exp_avg'].shape)} does not match the new parameter "
                         f"{tuple(new.shape)}: resample the parameter with the same function")  # fmt: skip
    optimizer.state[new] = state
