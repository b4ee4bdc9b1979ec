"""Process memory setting for the CPU hot loops: keep freed memory for reuse.

PyTorch's CPU tensors come from ``malloc``. glibc serves a large request (above a dynamic
threshold that starts at 128 KiB) with a fresh ``mmap`` and gives it back to the kernel on
``free``; memory freed at the top of the heap is also given back beyond a trim threshold. A
planner step allocates and frees the same few-MB activations ``H`` times, so every step pays
the kernel to map and zero those pages again: 25k page faults for one 7-step rollout of the
baoding ensemble (100 MB of fresh pages), about a third of its time on this machine. Raising
both thresholds makes glibc keep the freed memory and reuse it (``docs/results.md``, "One PDDM
iteration"). The process then keeps up to ``limit_bytes`` of freed memory instead of handing
it back to the system.
"""

from __future__ import annotations

import ctypes
import os
import platform

#: ``mallopt`` parameter numbers of glibc (``malloc.h``).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3

#: The environment variables through which glibc reads the same thresholds at start-up, so
#: that worker processes (collectors, ``ParallelEnv``) start with the setting.
_ENVIRONMENT = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def retain_freed_memory(limit_bytes: int = 1 << 30) -> bool:
    """Make glibc keep freed blocks up to ``limit_bytes`` for reuse instead of unmapping them.

    Sets glibc's mmap and trim thresholds in this process (``mallopt``) and exports them to
    the processes it starts later (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``;
    values already in the environment are kept). Does nothing where the C library is not glibc.

    Args:
        limit_bytes (int): allocations up to this size are served from (and returned to) the
            heap, and up to this much free memory is kept at the top of the heap. Defaults to
            1 GiB.

    Returns:
        bool: whether the thresholds were set (``False`` on a non-glibc system).

    Examples:
        >>> isinstance(retain_freed_memory(), bool)
        True
    """
    if (
        isinstance(limit_bytes, bool)
        or not isinstance(limit_bytes, int)
        or not (0 < limit_bytes < 2**31)
    ):
        raise ValueError(
            f"limit_bytes must be an integer in [1, 2**31 - 1] (a C int), got {limit_bytes!r}."
        )
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(None)
    applied = all(
        libc.mallopt(parameter, limit_bytes) == 1
        for parameter in (_M_MMAP_THRESHOLD, _M_TRIM_THRESHOLD)
    )
    for name in _ENVIRONMENT:
        os.environ.setdefault(name, str(limit_bytes))
    return applied
