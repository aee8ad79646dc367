"""The marcher's per-ray lattice of step boundaries ``t_k``, in closed form.

:func:`poro_nerfstudio.marching.march_rays` steps every ray on this lattice (uniform steps of ``delta0``, or cone
steps that grow with distance). Writing ``t_k`` in closed form, rather than accumulating ``t += dt``, lets the marcher
compute any block of steps independently, and makes ``t_ends`` of step ``k`` exactly ``t_starts`` of step ``k + 1``.
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor


class Lattice:
    """Per-ray lattice ``t_k``, in closed form (no accumulated rounding, so any ``k`` is computed directly).

    .. math::

        t_0 = t_{\\min} + \\text{offset} \\cdot \\delta_0, \\qquad
        t_{k+1} = t_k + \\max(\\delta_0,\\ c\\, t_k)

    With ``c = 0`` this is ``t_k = t_0 + k \\delta_0``. With ``c > 0`` the step is ``delta0`` while
    ``t_k <= delta0 / c`` and grows geometrically after: with ``K`` the first index past ``delta0 / c``,
    ``t_k = t_0 + k \\delta_0`` for ``k <= K`` and ``t_k = t_K (1 + c)^{k - K}`` beyond.
    """

    def __init__(self, t0: Tensor, delta0: float, cone_angle: float) -> None:
        self.t0 = t0
        self.delta0 = delta0
        self.cone_angle = cone_angle
        if cone_angle > 0:
            t_switch = delta0 / cone_angle
            t0_64 = t0.to(torch.float64)
            k_switch = torch.floor((t_switch - t0_64) / delta0) + 1
            self.k_switch = torch.where(t0_64 > t_switch, 0.0, k_switch).clamp(max=2.0**62).long()
            self.t_switch = t0 + self.k_switch.to(t0.dtype) * delta0
            self.log_growth = math.log1p(cone_angle)

    def gather(self, ray: Int[Tensor, "m"]) -> Tuple[Tensor, ...]:
        """The lattice parameters of the rays ``ray``, for :meth:`at`."""
        t0 = self.t0.index_select(0, ray)
        if self.cone_angle == 0:
            return (t0,)
        return t0, self.k_switch.index_select(0, ray).to(t0.dtype), self.t_switch.index_select(0, ray)

    def at(self, params: Tuple[Tensor, ...], k: Tensor) -> Tensor:
        """``t_k`` for gathered rays ``params`` and step indices ``k`` (integers held in the rays' float dtype;
        exact below 2^24 steps in float32). Broadcasts, and is monotone in ``k``."""
        t0 = params[0]
        linear = t0 + k * self.delta0
        if self.cone_angle == 0:
            return linear
        _, k_switch, t_switch = params
        geometric = t_switch * torch.exp((k - k_switch).clamp(min=0) * self.log_growth)
        return torch.where(k < k_switch, linear, geometric)

    def count_below(self, t: Float[Tensor, "num_rays"]) -> Int[Tensor, "num_rays"]:
        """Approximately how many steps have midpoints ``< t`` (within one step; float64, per ray)."""
        t = t.to(torch.float64)
        t0 = self.t0.to(torch.float64)
        linear = torch.ceil((t - t0) / self.delta0 - 0.5).clamp(min=0)
        if self.cone_angle == 0:
            return linear.clamp(max=2.0**62).long()
        k_switch = self.k_switch.to(torch.float64)
        t_switch = self.t_switch.to(torch.float64)
        # Geometric step j has midpoint t_K (1+c)^j (1 + c/2).
        ratio = (t / (t_switch * (1 + self.cone_angle / 2))).clamp(min=1e-300)
        geometric = k_switch + torch.ceil(torch.log(ratio) / self.log_growth).clamp(min=0)
        count = torch.where(linear < k_switch, linear, geometric)
        return count.clamp(max=2.0**62).long()
