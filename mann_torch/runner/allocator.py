r"""Opt-in tuning of glibc's ``malloc`` for big batched solves (an application's choice, not the library's).

PyTorch's CPU tensors come straight from ``malloc``. glibc serves a block above its mmap
threshold with a fresh ``mmap``, and gives the top of the heap back to the system when more
than the trim threshold is free -- so in a batched solve, where every step allocates and frees
state-sized temporaries (the ``(7, B, D)`` stage stack among them), every step page-faults its
memory in anew. :func:`retain_freed_memory` keeps that memory for reuse; the effect on big
batches is measured in docs/performance.md.

The same effect without code: start the process with
``GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=4294967295``.
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def retain_freed_memory(trim_threshold: int = 2**31 - 1) -> bool:
    """Make glibc keep freed memory for reuse: no ``mmap`` for big blocks, no heap trimming.

    Process-wide and irreversible in effect (glibc stops adapting its thresholds): the
    process's resident memory no longer shrinks after a big solve. Call it at the start of
    a program that runs large batches (for example a sweep command), not from a library.

    Parameters
    ----------
    trim_threshold:
        Free bytes at the top of the heap before glibc returns them to the system.

    Returns
    -------
    bool
        ``True`` if glibc accepted both settings; ``False`` on a non-glibc C library.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    trim = max(0, min(int(trim_threshold), 2**31 - 1))  # mallopt takes an int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, trim))
