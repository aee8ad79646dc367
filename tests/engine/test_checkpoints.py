"""The checkpoints' random streams across machines: a checkpoint written with some number of CUDA devices loads on
a machine with another number, or none (``engine.checkpoints.set_rng_state``).

No CUDA here: ``torch.cuda``'s device count and per-device setter are replaced by fakes that behave as torch's do on
a machine with ``visible`` devices (``set_rng_state`` on a device that does not exist raises, as torch's does).
"""

from __future__ import annotations

import pytest
import torch

from poro_nerfstudio.engine.checkpoints import rng_state, set_rng_state


def fake_cuda(monkeypatch, visible: int) -> dict:
    restored = {}

    def set_one(state, device=0):
        if not 0 <= device < visible:
            raise RuntimeError(f"CUDA error: invalid device ordinal {device}")
        restored[device] = state.clone()

    monkeypatch.setattr(torch.cuda, "is_available", lambda: visible > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: visible)
    monkeypatch.setattr(torch.cuda, "set_rng_state", set_one)
    return restored


def saved_with(devices: int) -> dict:
    state = rng_state()  # this machine's CPU, Python and numpy streams
    state["cuda"] = [torch.full((16,), device, dtype=torch.uint8) for device in range(devices)]
    return state


@pytest.mark.parametrize("saved, visible", [(4, 1), (2, 2), (1, 4), (2, 0)])
def test_a_checkpoint_of_n_gpus_resumes_on_m(monkeypatch, saved, visible):
    restored = fake_cuda(monkeypatch, visible)
    state = saved_with(saved)
    before = torch.get_rng_state()
    torch.rand(3)  # move the CPU stream on: the restore must bring it back
    if saved != visible and visible > 0:
        with pytest.warns(UserWarning, match=f"{saved} CUDA devices and this machine has {visible}"):
            set_rng_state(state)
    else:
        set_rng_state(state)
    assert torch.equal(torch.get_rng_state(), before)
    assert sorted(restored) == list(range(min(saved, visible)))
    for device, stream in restored.items():
        assert torch.equal(stream, state["cuda"][device])
