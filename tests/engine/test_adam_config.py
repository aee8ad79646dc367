"""engine.adam_config: the betas reach torch's Adam, and a bad pair is refused naming the option."""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.engine.adam_config import AdamBetasOptimizerConfig


def test_the_betas_reach_the_optimiser_and_its_steps():
    p = torch.nn.Parameter(torch.zeros(3))
    q = torch.nn.Parameter(torch.zeros(3))
    ours = AdamBetasOptimizerConfig(lr=0.1, eps=1e-15, betas=(0.9, 0.99)).setup([p])
    twin = torch.optim.Adam([q], lr=0.1, eps=1e-15, betas=(0.9, 0.99))
    assert ours.defaults["betas"] == (0.9, 0.99)
    for g in ([1.0, -2.0, 0.5], [0.0, 0.0, 0.0], [3.0, 1.0, -1.0]):  # a zero gradient: the step a row is not touched
        for param, opt in ((p, ours), (q, twin)):
            param.grad = torch.tensor(g)
            opt.step()
    torch.testing.assert_close(p.detach(), q.detach(), rtol=0, atol=0)
    default = AdamBetasOptimizerConfig(lr=0.1).setup([torch.nn.Parameter(torch.zeros(1))])
    assert default.defaults["betas"] == (0.9, 0.999)  # torch's, as nerfstudio's AdamOptimizerConfig


@pytest.mark.parametrize("betas", [(0.9, 1.0), (-0.1, 0.99), (1.0, 0.9)])
def test_betas_outside_0_1_are_refused_naming_the_option(betas):
    with pytest.raises(ValueError, match="optimizers.fields.optimizer.betas"):
        AdamBetasOptimizerConfig(lr=0.1, betas=betas).setup([torch.nn.Parameter(torch.zeros(1))])


def test_poro_nerfacto_trains_its_field_with_it():
    from poro_nerfstudio.method_configs.poro_nerfacto import poro_nerfacto

    assert isinstance(poro_nerfacto.config.optimizers["fields"]["optimizer"], AdamBetasOptimizerConfig)
