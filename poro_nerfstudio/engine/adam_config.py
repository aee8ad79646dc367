"""Adam with its betas as options: nerfstudio's ``AdamOptimizerConfig`` passes torch's defaults, ``(0.9, 0.999)``.

instant-ngp trains its hash grid with ``beta_2 = 0.99`` (Müller et al. 2022, §4): a table row that a step does not
touch gets a zero gradient, so with ``0.999`` the second moment of a row remembers gradients from ~1000 steps back, and
a row that is touched again moves by a step sized for its old gradients. With ``0.99`` it forgets after ~100 steps.
``--optimizers.fields.optimizer.betas 0.9 0.99`` sets them; the default is the one the committed studies ran with
(``docs/defaults.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple, Type

import torch
from nerfstudio.engine.optimizers import AdamOptimizerConfig


@dataclass
class AdamBetasOptimizerConfig(AdamOptimizerConfig):
    """``torch.optim.Adam`` with ``betas`` (each in [0, 1)) passed through ``setup``, as nerfstudio passes its other
    fields."""

    _target: Type = torch.optim.Adam
    betas: Tuple[float, float] = (0.9, 0.999)
    """Adam's decay rates of the first and second moments (torch's defaults)."""

    def setup(self, params) -> torch.optim.Optimizer:
        beta1, beta2 = self.betas
        if not (0.0 <= beta1 < 1.0 and 0.0 <= beta2 < 1.0):
            raise ValueError(f"betas must both be in [0, 1), got {tuple(self.betas)}; torch's defaults are 0.9 0.999, "
                             "instant-ngp's 0.9 0.99 (--optimizers.fields.optimizer.betas 0.9 0.99).")
        return super().setup(params)
