"""The marcher's per-ray lattice of step boundaries ``t_k``, in closed form.

:func:`poro_nerfstudio.sampling.marching.march_rays` steps every ray on this lattice (uniform steps of ``delta0``, or cone
steps that grow with distance, faster again past a per-ray ``shell_start``). Writing ``t_k`` in closed form, rather
than accumulating ``t += dt``, lets the marcher compute any block of steps independently, and makes ``t_ends`` of
step ``k`` exactly ``t_starts`` of step ``k + 1``.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor


class Lattice:
    """Per-ray lattice ``t_k``, in closed form (no accumulated rounding, so any ``k`` is computed directly).

    .. math::

        t_0 = t_{\\min} + \\text{offset} \\cdot \\delta_0, \\qquad
        t_{k+1} = t_k + \\max(\\delta_0,\\ c(t_k)\\, t_k), \\qquad
        c(t) = \\begin{cases} c_1 & t < t_{\\text{shell}} \\\\ c_2 & t \\ge t_{\\text{shell}} \\end{cases}

    with ``c_1 = cone_angle`` and, when ``shell_start`` is given, ``c_2 = shell_cone_angle >= c_1`` from the per-ray
    ``t_shell`` on (where the ray leaves the finely resolved region). With ``c = 0`` everywhere this is
    ``t_k = t_0 + k \\delta_0``. Otherwise the lattice has up to three phases, each in closed form: linear steps of
    ``delta0`` up to ``K_A``, the first index with ``t_k > delta0 / c_1``, or with ``t_k >= t_shell`` and
    ``t_k > delta0 / c_2``; geometric growth by ``1 + c_1`` up to the first index ``K_B`` with ``t_k >= t_shell``;
    geometric growth by ``1 + c_2`` after. Without a shell (or with ``c_2 = c_1``) the last phase is absent, and the
    lattice is the two-phase one ``t_k = t_0 + k delta0`` for ``k <= K`` and ``t_k = t_K (1 + c)^{k - K}`` beyond.

    Example: ``delta0 = 0.1``, ``c_1 = 0.01``, ``c_2 = 0.5``, ``t_0 = t_shell = 1``: ``t_0`` is in the shell and
    ``0.5 t_0 > delta0``, so the steps grow at once: 1, 1.5, 2.25, ...

    Where it breaks: phase boundaries are decided in float64 against ``delta0 / c`` and ``t_shell``; a lattice point
    within rounding of one may fall on the other side than a step-by-step loop puts it (ties only).
    """

    def __init__(self, t0: Tensor, delta0: float, cone_angle: float, shell_start: Optional[Tensor] = None,
                 shell_cone_angle: float = 0.0) -> None:
        self.t0 = t0
        self.delta0 = delta0
        self.cone_angle = cone_angle
        self.shell = shell_start is not None and shell_cone_angle > cone_angle
        if self.shell:
            self._init_shell(shell_start, shell_cone_angle)
        elif cone_angle > 0:
            self.k_switch = self._first_past(delta0 / cone_angle).clamp(max=2.0**62).long()
            self.t_switch = t0 + self.k_switch.to(t0.dtype) * delta0
            self.log_growth = math.log1p(cone_angle)

    def _init_shell(self, shell_start: Tensor, shell_cone_angle: float) -> None:
        """The three-phase lattice's boundaries: ``K_A``, ``t_A = t_{K_A}``, ``K_B``, ``t_B = t_{K_B}`` per ray."""
        delta0, c1, c2 = self.delta0, self.cone_angle, shell_cone_angle
        t0_64, shell_64 = self.t0.to(torch.float64), shell_start.to(torch.float64)
        # The loop's rule: step k is linear unless t_k > delta0 / c1, or t_k >= t_shell and t_k > delta0 / c2.
        reaches_shell = torch.ceil((shell_64 - t0_64) / delta0).clamp(min=0)  # the first k with t_k >= t_shell
        k_a = torch.maximum(reaches_shell, self._first_past(delta0 / c2))
        if c1 > 0:
            k_a = torch.minimum(k_a, self._first_past(delta0 / c1))
        k_a = k_a.clamp(max=2.0**62)
        t_a = t0_64 + k_a * delta0
        self.log_growth = math.log1p(c1)
        self.shell_log_growth = math.log1p(c2)
        if c1 > 0:
            n_b = torch.ceil(torch.log(shell_64 / t_a) / self.log_growth).clamp(min=0)
            n_b = torch.where(t_a < shell_64, n_b, 0.0).clamp(max=2.0**62)
        else:
            n_b = torch.zeros_like(t_a)
        dtype = self.t0.dtype
        self.k_switch, self.t_switch = k_a.long(), t_a.to(dtype)
        self.k_outer = (k_a + n_b).clamp(max=2.0**62).long()
        self.t_outer = (t_a * torch.exp(n_b * self.log_growth)).to(dtype)

    def _first_past(self, t: float) -> Tensor:
        """Per ray, the first ``k`` with ``t_0 + k delta0 > t`` (float64): where linear steps end at ``t``."""
        t0_64 = self.t0.to(torch.float64)
        return torch.where(t0_64 > t, 0.0, torch.floor((t - t0_64) / self.delta0) + 1)

    def subset(self, ray: Int[Tensor, "m"]) -> "Lattice":
        """The lattice of the rays ``ray`` (repeats allowed): every per-ray tensor gathered, so ``subset(ray)``'s ray
        ``i`` is this lattice's ray ``ray[i]`` bit for bit."""
        sub = Lattice.__new__(Lattice)
        for name, value in vars(self).items():
            setattr(sub, name, value.index_select(0, ray) if isinstance(value, Tensor) else value)
        return sub

    def gather(self, ray: Int[Tensor, "m"]) -> Tuple[Tensor, ...]:
        """The lattice parameters of the rays ``ray``, for :meth:`at`."""
        t0 = self.t0.index_select(0, ray)
        if self.cone_angle == 0 and not self.shell:
            return (t0,)
        params = (t0, self.k_switch.index_select(0, ray).to(t0.dtype), self.t_switch.index_select(0, ray))
        if self.shell:
            params += (self.k_outer.index_select(0, ray).to(t0.dtype), self.t_outer.index_select(0, ray))
        return params

    def at(self, params: Tuple[Tensor, ...], k: Tensor) -> Tensor:
        """``t_k`` for gathered rays ``params`` and step indices ``k`` (integers held in the rays' float dtype;
        exact below 2^24 steps in float32). Broadcasts, and is monotone in ``k``."""
        t0 = params[0]
        linear = t0 + k * self.delta0
        if len(params) == 1:
            return linear
        k_switch, t_switch = params[1], params[2]
        geometric = t_switch * torch.exp((k - k_switch).clamp(min=0) * self.log_growth)
        if len(params) == 3:
            return torch.where(k < k_switch, linear, geometric)
        k_outer, t_outer = params[3], params[4]
        outer = t_outer * torch.exp((k - k_outer).clamp(min=0) * self.shell_log_growth)
        return torch.where(k < k_switch, linear, torch.where(k < k_outer, geometric, outer))

    def count_below(self, t: Float[Tensor, "num_rays"]) -> Int[Tensor, "num_rays"]:
        """Approximately how many steps have midpoints ``< t`` (within one step; float64, per ray)."""
        t = t.to(torch.float64)
        t0 = self.t0.to(torch.float64)
        linear = torch.ceil((t - t0) / self.delta0 - 0.5).clamp(min=0)
        if self.cone_angle == 0 and not self.shell:
            return linear.clamp(max=2.0**62).long()
        k_switch = self.k_switch.to(torch.float64)
        count = linear
        if self.cone_angle > 0:
            count = self._geometric_count(t, k_switch, self.t_switch, self.cone_angle, self.log_growth)
        if self.shell:
            k_outer = self.k_outer.to(torch.float64)
            c2 = math.expm1(self.shell_log_growth)
            outer = self._geometric_count(t, k_outer, self.t_outer, c2, self.shell_log_growth)
            count = torch.where(count < k_outer, count, outer)
        count = torch.where(linear < k_switch, linear, count)
        return count.clamp(max=2.0**62).long()

    @staticmethod
    def _geometric_count(t: Tensor, k_first: Tensor, t_first: Tensor, cone_angle: float, log_growth: float) -> Tensor:
        """Steps with midpoints below ``t`` in a geometric phase starting at step ``k_first``, ``t_first``: step ``j``
        of the phase has midpoint ``t_first (1 + c)^j (1 + c / 2)``."""
        ratio = (t / (t_first.to(torch.float64) * (1 + cone_angle / 2))).clamp(min=1e-300)
        return k_first + torch.ceil(torch.log(ratio) / log_growth).clamp(min=0)
