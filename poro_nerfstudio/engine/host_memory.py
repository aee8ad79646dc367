"""Host memory: keep freed memory in the process, so that each training step reuses pages instead of faulting in
fresh ones.

A training step on the CPU allocates and frees the same few hundred MiB of tensors every iteration. glibc's
``malloc`` serves every block above its mmap threshold (128 KiB, growing to at most 32 MiB) with a fresh
``mmap`` and gives it back with ``munmap`` when torch frees it, and it trims the top of its heap back to the OS.
The next step's tensors then touch new pages, and the kernel takes one minor page fault per 4 KiB page and zeroes
it. Measured on lego_200 with poro-nerfacto's defaults (``benchmarks/bench_host_memory.py``,
``benchmarks/results/host_memory.md``): about 110,000 faults per training step over the first 160 steps, and a
quarter of the process's CPU time in the kernel.

:func:`retain_freed_memory` sets glibc's ``mallopt`` so that ``malloc`` never serves a block by ``mmap``
(``M_MMAP_MAX = 0``) and trims its heap only when 2 GiB at its top are free (``M_TRIM_THRESHOLD``, the largest
value the ``int`` argument takes), growing it in 64 MiB steps (``M_TOP_PAD``). Freed blocks stay in the heap and
the next step reuses them, already faulted in.

What it costs: the process keeps its peak heap until it exits (peak RSS +20% in the measurement above), and it is
process-wide and cannot be undone: it also applies to everything else in the process. Where it breaks: on a C library
other than glibc (musl, macOS, Windows) there is no ``mallopt`` with these options, and nothing is changed. It does
not touch CUDA memory, which torch's caching allocator already keeps.

Transparent huge pages would remove most of the remaining faults (torch's ``THP_MEM_ALLOC_ENABLE=1``), but torch
reads that variable once, at its first allocation, which nerfstudio's imports make before this package is loaded:
it can only be set in the environment that starts ``ns-train``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
from typing import Optional

M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_MAX = -4
TRIM_THRESHOLD = 2**31 - 1  # bytes free at the heap's top before glibc trims it: the largest int
TOP_PAD = 64 << 20  # grow the heap 64 MiB at a time: fewer brk calls

_applied: Optional[bool] = None  # None: not tried yet in this process


def _glibc() -> Optional[ctypes.CDLL]:
    """glibc's ``libc``, or None on another C library."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def retain_freed_memory() -> bool:
    """Make glibc ``malloc`` keep freed memory for reuse (see the module docstring). Idempotent.

    Returns:
        True when the settings are in effect (now or from an earlier call), False where there is no glibc.

    Raises:
        RuntimeError: glibc refused one of the settings (``mallopt`` returned 0), naming it.
    """
    global _applied
    if _applied is not None:
        return _applied
    libc = _glibc()
    if libc is None:
        _applied = False
        return False
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    for option, value, name in ((M_MMAP_MAX, 0, "M_MMAP_MAX"), (M_TRIM_THRESHOLD, TRIM_THRESHOLD, "M_TRIM_THRESHOLD"),
                                (M_TOP_PAD, TOP_PAD, "M_TOP_PAD")):  # fmt: skip
        if libc.mallopt(option, value) != 1:
            raise RuntimeError(f"glibc mallopt({name}, {value}) failed; set --pipeline.model.retain-freed-memory "
                               "False to run without it.")
    _applied = True
    return True
