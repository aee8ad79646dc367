"""Count the host synchronisations a piece of code would make on a GPU, on any device (a torch function mode).

Used by ``benchmarks.bench_step`` and by the sync-budget test (tests/engine/test_host_syncs.py).

On CUDA a host sync stops the CPU until the GPU has finished all queued work: reading a value back (``.item()``,
``.tolist()``, ``bool(t)``, ``int(t)``), and every op whose output size depends on the data (``nonzero``,
``unique``, ``masked_select``, boolean-mask indexing, ``repeat_interleave`` without ``output_size``). Each one
serialises the step. ``torch.cuda.set_sync_debug_mode`` reports them only where CUDA exists; :class:`HostSyncCounter`
sees the same calls through ``__torch_function__`` on the CPU, so a test can hold the count to a budget.

Only calls made by this package's code are counted: the innermost caller outside torch is a ``poro_nerfstudio``
module (nerfstudio's pixel sampler and cameras, even when our trainer calls them, are not ours to change). Where it breaks: ops that sync inside their CUDA
kernel without a data-dependent shape in Python (``torch.bincount``'s size from ``max``, ``torch.multinomial``) are
not seen; this package avoids them on the training path.
"""

from __future__ import annotations

import collections
import traceback
from typing import Counter

import torch
from torch.overrides import TorchFunctionMode

SYNCING = frozenset({"item", "tolist", "__bool__", "__int__", "__float__", "__index__", "nonzero", "argwhere",
                     "masked_select", "unique", "unique_consecutive", "equal", "allclose"})  # fmt: skip
"""Tensor methods and torch functions that read a device value back, or size their output by the data."""

_INDEXING = frozenset({"__getitem__", "__setitem__", "index_put_", "index_put"})


def _syncs(func, args, kwargs) -> bool:
    name = getattr(func, "__name__", "")
    if name in SYNCING:
        return True
    if name in _INDEXING and len(args) > 1:
        index = args[1] if isinstance(args[1], tuple) else (args[1],)
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in index)
    if name == "repeat_interleave":
        repeats = args[1] if len(args) > 1 else kwargs.get("repeats")
        return isinstance(repeats, torch.Tensor) and kwargs.get("output_size") is None
    return False


class HostSyncCounter(TorchFunctionMode):
    """``with HostSyncCounter() as syncs: ...``; then ``syncs.count`` and ``syncs.sites`` (``"module.py:line name"``
    -> calls), counting only calls from ``poro_nerfstudio``'s code."""

    def __init__(self) -> None:
        super().__init__()
        self.sites: Counter[str] = collections.Counter()

    @property
    def count(self) -> int:
        return sum(self.sites.values())

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if _syncs(func, args, kwargs):
            callers = [f for f in traceback.extract_stack(limit=16)[:-1]
                       if "/torch/" not in f.filename.replace("\\", "/") and not f.filename.endswith("host_syncs.py")]
            site = callers[-1] if callers else None
            if site is not None and "poro_nerfstudio" in site.filename:
                where = site.filename.replace("\\", "/").split("poro_nerfstudio/")[-1]
                self.sites[f"{where}:{site.lineno} {getattr(func, '__name__', func)}"] += 1
        return func(*args, **kwargs)
