"""Tier 2, behaviour: retain_freed_memory keeps freed blocks for reuse, so re-allocating does not fault pages in.

Each case is a fresh interpreter (the setting is process-wide and cannot be undone). The child allocates, fills and
frees a 64 MiB tensor 48 times and counts the minor page faults (``getrusage``) of each round: without the
setting glibc ``mmap``s and ``munmap``s every such block, so every round faults in all 16,384 of its 4 KiB pages;
with it, once the heap has grown to its working size, the rounds reuse it and fault almost nothing. How many rounds
the heap takes to settle depends on what the process allocated before (1 to 8 rounds here; a round can also reuse a
block once and then fault again while the heap is still growing), so the test does not fix it: it asserts that with
the setting the last 16 rounds are all settled (each faults in fewer than an eighth of a block), and that without it
no round ever is. No timing is measured.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

CHILD = """
import json, resource, sys
import torch
from poro_nerfstudio.engine import host_memory
applied = host_memory.retain_freed_memory() if sys.argv[1] == "on" else None
again = host_memory.retain_freed_memory() if sys.argv[1] == "on" else None
def block():
    x = torch.ones(16 << 20)  # 64 MiB of float32, every page written
    del x
per_round = []
for _ in range(48):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block()
    per_round.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(json.dumps({"applied": applied, "again": again, "faults": per_round}))
"""

PAGES = (64 << 20) // 4096  # 16,384 pages of 4 KiB in one block

glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's options are glibc's")


def faults(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc_only
@pytest.mark.slow
def test_retained_memory_is_reused_without_page_faults():
    off, on = faults("off"), faults("on")
    assert on["applied"] is True and on["again"] is True  # idempotent: the second call reports the same
    assert min(off["faults"]) >= PAGES  # every 64 MiB block faulted in afresh (huge pages would need madvise)
    settled = [n < PAGES / 8 for n in on["faults"]]  # reused: a small fraction of one block's pages
    assert all(settled[-16:]), on["faults"]  # the heap has settled by round 32 and stays reused to the end


def test_without_glibc_nothing_changes(monkeypatch: pytest.MonkeyPatch):
    from poro_nerfstudio.engine import host_memory

    monkeypatch.setattr(host_memory, "_applied", None)
    monkeypatch.setattr(host_memory.platform, "libc_ver", lambda: ("", ""))
    assert host_memory.retain_freed_memory() is False
    assert host_memory._applied is False  # remembered: later calls do not look again


@pytest.mark.parametrize("flag, device", [(True, "cpu"), (False, "cpu"), (True, "cuda")])
def test_model_applies_it_only_when_asked_and_on_a_cpu(monkeypatch: pytest.MonkeyPatch, flag: bool, device: str):
    import torch
    from nerfstudio.data.scene_box import SceneBox

    from poro_nerfstudio.engine import host_memory
    from poro_nerfstudio.models.poro_nerfacto_config import PoroNerfactoModelConfig

    calls = []
    monkeypatch.setattr(host_memory, "retain_freed_memory", lambda: calls.append(1) or True)
    cfg = PoroNerfactoModelConfig(retain_freed_memory=flag, num_levels=2, log2_hashmap_size=10, max_res=32)
    cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3])), num_train_data=2, metadata={},
              device=device)  # as nerfstudio's pipeline passes it; the model is not moved here, so no GPU is needed
    assert calls == ([1] if flag and device == "cpu" else [])
