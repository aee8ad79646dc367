"""Host syncs per training step, held to a committed budget (a GPU serialises the step at each one).

:class:`benchmarks.host_syncs.HostSyncCounter` counts, on the CPU, the calls of this package's code that would stop
the host on CUDA (``.item()``, ``bool(t)``, ``nonzero``, boolean-mask indexing, ...). ``benchmarks/results/
train_step.md`` has the counts side by side with the code before the budget (40-45 per step), then 15-16, then 10.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from benchmarks.host_syncs import HostSyncCounter
from poro_nerfstudio.rendering.scan import packed_layout

SYNC_BUDGET = 10
"""Host syncs of one training step of the bundled scene past its first 100 steps, without a grid update (measured
10: the marcher's bounds and sizes 3, the selection's rounds 5 (each reads its size and its layout numbers together),
the kept samples' count and layout 1, the guard 1)."""
SYNC_BUDGET_WITH_UPDATE = 12
"""The same with the occupancy grid's update (every ``occ_update_every`` steps; measured 12)."""


def test_the_counter_counts_this_packages_syncs_and_only_those():
    ray_indices = torch.tensor([0, 0, 1, 3])
    with HostSyncCounter() as syncs:
        packed_layout(ray_indices, 4)  # its checks read four numbers back, once
        bool(ray_indices.sum() > 0)  # the test's own read: not this package's
    assert syncs.count == 1, syncs.sites
    assert all(site.startswith("rendering/scan.py:") for site in syncs.sites)


@pytest.mark.slow
def test_a_training_step_stays_within_the_sync_budget(tmp_path: Path):
    from nerfstudio.plugins.registry import discover_methods

    from benchmarks.bench_step import bundled_trainer
    from benchmarks.runs import train_iteration

    torch.manual_seed(42)
    trainer = bundled_trainer(discover_methods()[0]["poro-nerfacto"], tmp_path)
    for s in range(120):
        train_iteration(trainer, s)
    counts = []
    for s in range(120, 124):  # one of them updates the grid (occ_update_every 4)
        with HostSyncCounter() as syncs:
            train_iteration(trainer, s)
        counts.append((syncs.count, dict(syncs.sites)))
    plain = min(c for c, _ in counts)
    worst = max(c for c, _ in counts)
    assert plain <= SYNC_BUDGET, counts
    assert worst <= SYNC_BUDGET_WITH_UPDATE, counts
